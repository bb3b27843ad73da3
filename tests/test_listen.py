"""Tests of kdlabel.replay.listen: collecting, recording, scoring and the CLI.

A fake daemon (an XPUB on a random loopback port, waiting for the
listener's subscriptions) sends labels made with
``daemon.protocol.LabelsEncoder``; recordings are written with the C3D
writer and read back.  The last test runs the whole chain over real sockets:
replay -> daemon service (with an oracle labeler) -> listener -> C3D file.
Every test socket is closed with linger 0 and every receive is under a
timeout.
"""

from __future__ import annotations

import argparse
import asyncio
import threading

import numpy as np
import pytest
import zmq
import zmq.asyncio
from _shared import shared_path
from kdlabel.daemon.protocol import (
    CalibrationProgress,
    LabelsEncoder,
    Status,
    decode_labels,
    encode_status,
)
from kdlabel.replay import listen
from kdlabel.replay.c3dio import read_c3d
from kdlabel.replay.listen import (
    LabelRecording,
    Listener,
    LiveSummary,
    RecordError,
    TruthScorer,
    format_status,
    infer_rate_hz,
    record_labels,
    write_recording,
)
from kdlabel.replay.stream import FrameSource, publish

TIMEOUT_S = 10.0  # bound on every wait; never reached when things work
MARKERS = ("LASI", "RASI", "LPSI", "RPSI")
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 10_000_000  # 100 Hz


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


class Sockets:
    def __init__(self):
        self.ctx = zmq.asyncio.Context()
        self.all = []

    def socket(self, kind):
        sock = self.ctx.socket(kind)
        self.all.append(sock)
        sock.setsockopt(zmq.LINGER, 0)
        return sock

    def close(self):
        for sock in self.all:
            sock.close(linger=0)
        self.ctx.term()


@pytest.fixture
def socks():
    s = Sockets()
    try:
        yield s
    finally:
        s.close()


def positions(frame, m=len(MARKERS)):
    """Deterministic float32-exact positions of frame `frame`."""
    return (np.arange(m * 3, dtype=np.float32).reshape(m, 3) + 100.0 * frame + 0.5)


def labels_parts(frame, *, subject="bob", markers=MARKERS, missing=(), state="labeling",
                 calibration="c1", t_capture_ns=None, t_received_ns=None):
    m = len(markers)
    pos = positions(frame, m)
    index = np.arange(m, dtype=np.int32)
    conf = np.full(m, 0.9, dtype=np.float32)
    for i in missing:
        pos[i] = np.nan
        index[i] = -1
        conf[i] = 0.0
    t_capture = T0_NS + frame * PERIOD_NS if t_capture_ns is None else t_capture_ns
    t_received = t_capture + 1_000_000 if t_received_ns is None else t_received_ns
    return LabelsEncoder(subject=subject, markers=markers).encode(
        frame=frame, t_capture_ns=t_capture, t_received_ns=t_received, state=state,
        calibration=calibration, positions_mm=pos, index=index, confidence=conf,
        n_unlabeled=0, t_published_ns=t_received + 500_000)


def labels_msg(frame, **kwargs):
    return decode_labels(labels_parts(frame, **kwargs))


def status_parts(subject="bob"):
    return encode_status(Status(
        state="labeling", subject=subject, t_status_ns=T0_NS, frames_in=10, frames_out=9,
        frames_dropped=1, bad_messages={"parts": 2},
        calibration=CalibrationProgress(frames=5, needed_frames=5, fraction=1.0,
                                        motion_ok=True),
        calibration_id="c1"))


async def wait_subscriptions(xpub, wanted):
    """Wait until every subscription in `wanted` reached the fake daemon's XPUB."""
    wanted = set(wanted)
    while wanted:
        event = await asyncio.wait_for(xpub.recv(), TIMEOUT_S)
        if event[:1] == b"\x01":
            wanted.discard(event[1:])


# ---------------------------------------------------------------------------
# Listener
# ---------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_listener_collects_labels_and_status_of_its_subject(socks):
    xpub = socks.socket(zmq.XPUB)
    port = xpub.bind_to_random_port("tcp://127.0.0.1")
    seen = []
    async with Listener(endpoint=f"tcp://127.0.0.1:{port}", subject="bob", status=True,
                        on_labels=seen.append) as lst:
        assert lst.topics == (b"labels.bob", b"status")
        await wait_subscriptions(xpub, lst.topics)
        await xpub.send_multipart(status_parts())
        await xpub.send_multipart(labels_parts(0, subject="bobby"))  # prefix match: ignored
        await xpub.send_multipart([b"labels.bob", b"\xc1", b"", b"", b""])  # undecodable
        for k in range(20):
            await xpub.send_multipart(labels_parts(k, missing=(1,) if k % 2 else ()))
        result = await lst.run(count=20, timeout_s=TIMEOUT_S)
    assert result.end == "count"
    assert result.n_labels == 20 and len(result.labels) == 20 and seen == list(result.labels)
    assert [m.frame for m in result.labels] == list(range(20))
    assert all(m.subject == "bob" for m in result.labels)
    assert result.n_statuses == 1 and result.statuses[0].frames_dropped == 1
    assert result.bad_messages == 1
    np.testing.assert_array_equal(result.labels[3].positions_mm[0], positions(3)[0])


@pytest.mark.asyncio
async def test_listener_without_subject_takes_every_subject_and_can_skip_keeping(socks):
    xpub = socks.socket(zmq.XPUB)
    port = xpub.bind_to_random_port("tcp://127.0.0.1")
    seen = []
    async with Listener(endpoint=f"tcp://127.0.0.1:{port}", keep=False,
                        on_labels=seen.append) as lst:
        assert lst.topics == (b"labels.",)
        await wait_subscriptions(xpub, lst.topics)
        await xpub.send_multipart(status_parts())  # not subscribed: never arrives
        for k in range(3):
            await xpub.send_multipart(labels_parts(k, subject="alice"))
            await xpub.send_multipart(labels_parts(k, subject="bob"))
        result = await lst.run(count=6, timeout_s=TIMEOUT_S)
    assert result.n_labels == 6 and result.labels == () and result.n_statuses == 0
    assert [m.subject for m in seen] == ["alice", "bob"] * 3


@pytest.mark.asyncio
async def test_listener_ends_on_silence_or_stop(socks):
    xpub = socks.socket(zmq.XPUB)
    port = xpub.bind_to_random_port("tcp://127.0.0.1")
    endpoint = f"tcp://127.0.0.1:{port}"
    async with Listener(endpoint=endpoint) as lst:
        await wait_subscriptions(xpub, lst.topics)
        await xpub.send_multipart(labels_parts(0))
        result = await lst.run(timeout_s=0.2)
    assert result.end == "timeout" and result.n_labels == 1
    stop = asyncio.Event()
    asyncio.get_running_loop().call_later(0.05, stop.set)
    async with Listener(endpoint=endpoint) as lst:
        result = await lst.run(stop=stop)
    assert result.end == "stopped" and result.n_labels == 0
    with pytest.raises(ValueError, match="end condition"):
        async with Listener(endpoint=endpoint) as lst:
            await lst.run()


@pytest.mark.asyncio
async def test_listen_function_and_errors(socks):
    xpub = socks.socket(zmq.XPUB)
    port = xpub.bind_to_random_port("tcp://127.0.0.1")

    async def send():
        await wait_subscriptions(xpub, [b"labels.bob"])
        for k in range(5):
            await xpub.send_multipart(labels_parts(k))

    sender = asyncio.create_task(send())
    result = await listen.listen(endpoint=f"tcp://127.0.0.1:{port}", subject="bob", count=5,
                                 timeout_s=TIMEOUT_S)
    await sender
    assert result.n_labels == 5
    with pytest.raises(listen.ListenError, match="cannot connect"):
        Listener(endpoint="nonsense://x").open()
    with pytest.raises(ValueError, match="subject"):
        Listener(subject="a.b")


# ---------------------------------------------------------------------------
# recording
# ---------------------------------------------------------------------------


def test_record_places_rows_by_frame_and_writes_a_c3d_that_reads_back(tmp_path):
    frames = [k for k in range(20) if k != 5]  # frame 5 was dropped by the daemon
    msgs = [labels_msg(k, missing=(2,) if k >= 10 else ()) for k in frames]
    rec = record_labels(msgs)
    assert rec.labels == MARKERS and rec.markers == MARKERS
    assert rec.positions_mm.shape == (20, 4, 3)
    assert rec.rate_hz == pytest.approx(100.0)
    assert rec.first_frame == 0 and rec.skipped == 0
    assert rec.frames[5] == -1 and np.isnan(rec.positions_mm[5]).all()
    assert rec.states[5] == "" and rec.states[4] == "labeling"
    assert np.isnan(rec.positions_mm[10:, 2]).all() and (rec.confidence[10:, 2] == 0).all()
    np.testing.assert_array_equal(rec.positions_mm[7], positions(7))
    path = tmp_path / "rec.c3d"
    write_recording(path, rec)
    trial = read_c3d(path)
    assert trial.labels == list(MARKERS)
    assert trial.rate_hz == pytest.approx(100.0)
    assert trial.n_frames == 20
    np.testing.assert_array_equal(np.isnan(trial.points_mm), np.isnan(rec.positions_mm))
    np.testing.assert_allclose(trial.points_mm, rec.positions_mm, rtol=0, atol=1e-3)


def test_record_offsets_first_frame_and_uses_arrival_order_when_frames_jump():
    rec = record_labels([labels_msg(k) for k in range(100, 110)])
    assert rec.first_frame == 100 and rec.n_frames == 10
    # frame numbers far apart: arrival order from 0
    rec = record_labels([labels_msg(k * 100) for k in range(5)])
    assert rec.n_frames == 5 and rec.first_frame == 0 and rec.frames.tolist()[1] == 100


def test_record_of_a_looped_file_keeps_the_last_pass_of_each_frame_number():
    # replay --loop --c3d-frames of frames 7..10: numbers repeat; the recording lines up
    # with the file (rows by frame number, first frame 7), each from its latest message
    msgs = [labels_msg(7 + k % 4, t_capture_ns=T0_NS + k * PERIOD_NS,
                       missing=(k % 4,) if k < 4 else (), state="calibrating" if k < 4
                       else "labeling") for k in range(10)]
    rec = record_labels(msgs)
    assert rec.n_frames == 4 and rec.first_frame == 7 and rec.frames.tolist() == [7, 8, 9, 10]
    assert rec.skipped == 6
    assert rec.rate_hz == pytest.approx(100.0)
    assert set(rec.states) == {"labeling"} and np.isfinite(rec.positions_mm).all()
    np.testing.assert_array_equal(rec.positions_mm[2], positions(9))
    # the first pass alone (one message per number) is recorded as it is
    first = record_labels(msgs[:4])
    assert first.n_frames == 4 and first.skipped == 0 and np.isnan(first.positions_mm[0, 0]).all()


def test_record_several_subjects_prefixes_labels_and_aligns_rows():
    msgs = []
    for k in range(5):
        msgs.append(labels_msg(k, subject="alice", markers=("A", "B")))
        if k != 2:
            msgs.append(labels_msg(k, subject="bob", markers=("A", "B", "C")))
    rec = record_labels(msgs)
    assert rec.labels == ("alice:A", "alice:B", "bob:A", "bob:B", "bob:C")
    assert rec.subjects == ("alice",) * 2 + ("bob",) * 3
    assert rec.positions_mm.shape == (5, 5, 3)
    assert np.isnan(rec.positions_mm[2, 2:]).all() and np.isfinite(rec.positions_mm[2, :2]).all()
    only_bob = record_labels(msgs, subject="bob")
    assert only_bob.labels == ("A", "B", "C") and only_bob.n_frames == 5
    assert record_labels(msgs, subject="bob", prefix_subject=True).labels[0] == "bob:A"


def test_record_skips_a_changed_marker_list_and_repeats():
    msgs = [labels_msg(k) for k in range(4)]
    msgs.append(labels_msg(4, markers=("X", "Y")))
    msgs.append(labels_msg(3))  # same frame twice
    rec = record_labels(msgs)
    assert rec.labels == MARKERS and rec.skipped == 2 and rec.n_frames == 5
    assert np.isnan(rec.positions_mm[4]).all()


def test_record_errors_and_rate():
    with pytest.raises(RecordError, match="no labels messages"):
        record_labels([])
    with pytest.raises(RecordError, match="no labels messages of subject 'eve'"):
        record_labels([labels_msg(0)], subject="eve")
    with pytest.raises(RecordError, match="frame rate"):
        record_labels([labels_msg(0)])
    rec = record_labels([labels_msg(0)], rate_hz=250.0)
    assert rec.rate_hz == 250.0 and rec.n_frames == 1
    assert infer_rate_hz(frames=[0, 1, 3, 4], t_capture_ns=[0, 8_333_333, 25_000_000,
                                                          33_333_333]) == pytest.approx(120.0)
    assert isinstance(rec, LabelRecording)


# ---------------------------------------------------------------------------
# truth and live lines
# ---------------------------------------------------------------------------


def test_truth_scorer_counts_correct_wrong_and_missed():
    truth = np.stack([positions(k) for k in range(3)]).astype(np.float64)
    truth[1, 3] = np.nan  # RPSI absent in truth frame 1
    scorer = TruthScorer(names=list(MARKERS) + ["EXTRA"], tol_mm=1.0,
                         points_mm=np.concatenate([truth, np.zeros((3, 1, 3))], axis=1))
    s = scorer.score(labels_msg(0))
    assert (s.correct, s.wrong, s.missed, s.frames) == (4, 0, 0, 1)
    s = scorer.score(labels_msg(1, missing=(0,)))  # LASI not labeled; RPSI labeled, not there
    assert (s.correct, s.wrong, s.missed) == (2, 1, 1)
    s = scorer.score(labels_msg(5))  # frame 5 -> truth row 5 % 3 = 2, positions of frame 5
    assert (s.correct, s.wrong, s.missed) == (0, 4, 0)
    assert scorer.score(labels_msg(0, state="calibrating")).frames == 0
    s.add(scorer.score(labels_msg(2)))
    assert s.text() == "50.0% correct, 50.0% wrong, 0.0% missed of 8"


def test_truth_scorer_from_the_replayed_file():
    path = shared_path("cmu_07_01.c3d")
    trial = read_c3d(path)
    scorer = TruthScorer.from_c3d(path, first=10, last=19)
    m = len(trial.names)
    enc = LabelsEncoder(subject="s", markers=trial.names)
    parts = enc.encode(frame=3, t_capture_ns=0, t_received_ns=0, state="labeling",
                       calibration="", positions_mm=trial.points_mm[13],
                       index=np.arange(m), confidence=np.ones(m))
    s = scorer.score(decode_labels(parts))
    assert (s.correct, s.wrong, s.missed) == (m, 0, 0)
    # replay --c3d-frames --first 10: the stream's frame numbers are the file's own
    by_c3d = TruthScorer.from_c3d(path, first=10, last=19, c3d_frames=True)
    assert by_c3d.frame_offset == trial.first_frame + 10
    parts = enc.encode(frame=trial.first_frame + 13, t_capture_ns=0, t_received_ns=0,
                       state="labeling", calibration="", positions_mm=trial.points_mm[13],
                       index=np.arange(m), confidence=np.ones(m))
    s = by_c3d.score(decode_labels(parts))
    assert (s.correct, s.wrong, s.missed) == (m, 0, 0)
    assert scorer.score(decode_labels(parts)).correct < m   # the index numbering's row is another


def test_live_summary_lines_and_status_line():
    truth = np.stack([positions(k) for k in range(10)]).astype(np.float64)
    summary = LiveSummary(truth=TruthScorer(names=MARKERS, points_mm=truth))
    for k in range(10):
        summary.add(labels_msg(k, missing=(1,) if k < 5 else ()))
    (line,) = summary.lines(interval_s=0.5)
    assert line.startswith("bob labeling cal c1 | frame 9 | 20/s | labeled 3.5/4 | conf 0.90")
    assert "daemon 0.50 ms" in line and "capture->pub 1.50 ms" in line
    assert line.endswith("truth 87.5%")
    assert summary.lines(interval_s=1.0) == []  # reset after each line
    assert summary.n_messages == 10 and summary.score.total == 40
    status = listen.decode_status(status_parts())
    text = format_status(status)
    assert text.startswith("status bob labeling | in 10 out 9 dropped 1 bad 2")
    assert "calibration c1" in text


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------


def parse(argv):
    parser = argparse.ArgumentParser(prog="kdlabel listen")
    listen.add_arguments(parser)
    return parser.parse_args(argv)


def one_error_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("kdlabel listen: error: ")
    return lines[0]


def run_in_thread(argv):
    status = []
    worker = threading.Thread(target=lambda: status.append(listen.run(parse(argv))))
    worker.start()
    return worker, status


def test_run_records_the_stream_to_a_c3d(tmp_path, capsys):
    out = tmp_path / "live.c3d"
    ctx = zmq.Context()
    xpub = ctx.socket(zmq.XPUB)
    xpub.setsockopt(zmq.LINGER, 0)
    try:
        port = xpub.bind_to_random_port("tcp://127.0.0.1")
        worker, status = run_in_thread(
            ["--connect", f"tcp://127.0.0.1:{port}", "--subject", "bob", "--status",
             "--count", "30", "-o", str(out), "--interval-s", "0.000001",
             "--timeout-s", str(TIMEOUT_S)])
        try:
            wanted = {b"labels.bob", b"status"}
            while wanted:
                assert xpub.poll(int(TIMEOUT_S * 1000)), "listener did not subscribe"
                wanted.discard(xpub.recv()[1:])
            xpub.send_multipart(status_parts())
            for k in range(30):
                xpub.send_multipart(labels_parts(k, missing=(0,) if k == 7 else ()))
        finally:
            worker.join(TIMEOUT_S)
        assert not worker.is_alive() and status == [0]
    finally:
        xpub.close(linger=0)
        ctx.term()
    lines = capsys.readouterr().out.strip().splitlines()
    assert any(line.startswith("status bob labeling") for line in lines)
    assert any(line.startswith("bob labeling cal c1 | frame") for line in lines)
    assert lines[-2].startswith("kdlabel listen: received 30 labels messages")
    assert lines[-1] == f"kdlabel listen: wrote {out}: 30 frames, 4 markers at 100 Hz"
    trial = read_c3d(out)
    assert trial.labels == list(MARKERS) and trial.n_frames == 30
    assert trial.rate_hz == pytest.approx(100.0)
    assert np.isnan(trial.points_mm[7, 0]).all() and np.isfinite(trial.points_mm[8]).all()


@pytest.mark.parametrize("argv, code, match", [
    (["--subject", "a.b"], 2, "subject"),
    (["--truth", "/nonexistent/t.c3d", "--timeout-s", "1"], 2, "t.c3d"),
    (["-o", "/nonexistent/folder/out.c3d", "--timeout-s", "1"], 2, "no folder"),
    (["--connect", "nonsense://x", "--timeout-s", "1"], 1, "cannot connect"),
])
def test_run_errors_are_one_line(capsys, argv, code, match):
    assert listen.run(parse(argv)) == code
    assert match in one_error_line(capsys.readouterr().err)


def test_run_unreadable_truth_file_exits_2(capsys):
    path = shared_path("phoenix_dance_ezc3d_fails.c3d")
    assert listen.run(parse(["--truth", str(path), "--timeout-s", "1"])) == 2
    assert "phoenix_dance_ezc3d_fails.c3d" in one_error_line(capsys.readouterr().err)


def test_run_with_nothing_received_writes_nothing_and_exits_1(tmp_path, capsys):
    out = tmp_path / "none.c3d"
    # a free port with nobody behind it: connecting works, nothing ever arrives
    ctx = zmq.Context()
    holder = ctx.socket(zmq.PUB)
    holder.setsockopt(zmq.LINGER, 0)
    port = holder.bind_to_random_port("tcp://127.0.0.1")
    try:
        code = listen.run(parse(["--connect", f"tcp://127.0.0.1:{port}", "--timeout-s", "0.2",
                                 "-o", str(out)]))
    finally:
        holder.close(linger=0)
        ctx.term()
    assert code == 1 and not out.exists()
    captured = capsys.readouterr()
    assert "received 0 labels messages" in captured.out
    assert "nothing written" in one_error_line(captured.err)


# ---------------------------------------------------------------------------
# the whole chain: replay -> daemon service -> listen
# ---------------------------------------------------------------------------


class OracleLabeler:
    """Labels every frame exactly, from the replay source's ground truth.

    It expects the frames in order, without loss: the k-th push must carry
    the points of the source's k-th frame, else it raises (and the daemon
    publishes that frame unlabeled, which the test would see).
    """

    def __init__(self, source):
        self.markers = source.names
        self.frames = list(source)
        self.pushed = 0
        self.state = "labeling"
        self.calibration_id = "oracle"

    def push(self, points_mm, *, ids=None, t_capture_ns=None):
        src = self.frames[self.pushed]
        self.pushed += 1
        if not np.array_equal(points_mm, src.points_mm.astype(np.float32)):
            raise RuntimeError("frames out of order or lost")
        m = len(self.markers)
        index = np.full(m, -1, dtype=np.int32)
        real = src.truth >= 0
        index[src.truth[real]] = np.flatnonzero(real)
        pos = np.full((m, 3), np.nan, dtype=np.float32)
        pos[index >= 0] = points_mm[index[index >= 0]]

        class Out:
            pass

        out = Out()
        out.positions_mm, out.index, out.state = pos, index, self.state
        out.confidence = (index >= 0).astype(np.float32)
        out.n_unlabeled = int((~real).sum())
        return out

    def progress(self):
        return {"frames": 0, "needed_frames": 0, "fraction": 1.0, "motion_ok": True}

    def drift_events(self):
        return []

    def recalibrate(self):
        pass

    def state_dict(self):
        return {}


@pytest.mark.asyncio
async def test_replay_through_the_daemon_to_a_recorded_c3d(tmp_path, socks):
    from kdlabel.daemon.config import DaemonConfig
    from kdlabel.daemon.service import LabelingService

    path = shared_path("cmu_07_12.c3d")  # real gaps, plus occlusions and ghosts on top
    source = FrameSource.from_c3d(path, last=119, occlude=0.05, ghosts=1.0, with_ids=True,
                                  seed=9)
    probe = socks.socket(zmq.XPUB)  # only to find a free port for the replay's XPUB
    port = probe.bind_to_random_port("tcp://127.0.0.1")
    probe.close(linger=0)
    config = DaemonConfig(model="oracle", subject="liu", input=f"tcp://127.0.0.1:{port}",
                          output="tcp://127.0.0.1:*", control="tcp://localhost:*",
                          status_interval_s=0.05)
    labeler = OracleLabeler(source)
    svc = LabelingService(config, labeler_factory=lambda cfg, *, state=None: labeler)
    stop = asyncio.Event()
    daemon = asyncio.create_task(svc.run(shutdown_trigger=stop.wait), name="test-daemon")
    try:
        started = asyncio.ensure_future(svc.started.wait())
        await asyncio.wait({started, daemon}, timeout=TIMEOUT_S,
                           return_when=asyncio.FIRST_COMPLETED)
        assert svc.started.is_set(), daemon.result() if daemon.done() else "not started"
        subscribed = asyncio.Event()
        async with Listener(endpoint=svc.endpoints["output"], subject="liu", status=True,
                            on_status=lambda status: subscribed.set()) as lst:
            collecting = asyncio.create_task(lst.run(count=len(source), timeout_s=TIMEOUT_S))
            # the listener's subscriptions are in place once a status reaches it
            await asyncio.wait_for(subscribed.wait(), TIMEOUT_S)
            stats = await publish(source, endpoint=f"tcp://127.0.0.1:{port}",
                                  max_rate=True, wait_subscriber_s=TIMEOUT_S)
            result = await asyncio.wait_for(collecting, TIMEOUT_S)
    finally:
        stop.set()
        await asyncio.wait_for(daemon, TIMEOUT_S)
    assert stats.frames_sent == 120 and result.end == "count"
    assert labeler.pushed == 120 and result.n_statuses > 0
    assert [m.frame for m in result.labels] == list(range(120))
    out = tmp_path / "labeled.c3d"
    rec = record_labels(result.labels)
    write_recording(out, rec)
    back = read_c3d(out)
    trial = read_c3d(path)
    assert back.labels == list(source.names) and back.rate_hz == pytest.approx(trial.rate_hz)
    expected = trial.points_mm[:120].copy()
    expected[source.occluded] = np.nan
    np.testing.assert_array_equal(np.isnan(back.points_mm), np.isnan(expected))
    np.testing.assert_allclose(back.points_mm, expected, rtol=0, atol=1e-3)
    score = LiveSummary(truth=TruthScorer.from_c3d(path, last=119, tol_mm=0.01))
    for msg in result.labels:
        score.add(msg)
    assert score.score.wrong == 0
    assert score.score.missed == int(source.occluded.sum())
