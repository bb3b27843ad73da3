"""Tests of kdlabel.replay.stream: the frame source, the pacing and the XPUB publisher.

Sources are checked frame by frame against the trajectories they come from
(a real CMU file with gaps, synthetic subjects, hand-made arrays).  The
publisher runs over real loopback sockets on random ports (inproc where a
test needs a tiny queue); every test socket is tracked and closed with
linger 0 and every receive is under a timeout.  Pacing is checked on the
computed schedule with a fake clock, never on wall time.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import threading

import numpy as np
import pytest
import zmq
import zmq.asyncio
from _shared import shared_path
from kdlabel.daemon.protocol import decode_frame
from kdlabel.replay import stream
from kdlabel.engine.markersets import builtin_marker_set
from kdlabel.replay.c3dio import read_c3d, write_new_c3d
from kdlabel.replay.stream import (
    FramePublisher,
    FrameSource,
    NoSubscriberError,
    Schedule,
    SourceFrame,
    StreamError,
    publish,
    replay_frames,
)

TIMEOUT_S = 10.0  # bound on every wait; never reached when things work
_names = itertools.count()


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


class Sockets:
    """Test-side sockets, every one closed with linger 0."""

    def __init__(self):
        self.ctx = zmq.asyncio.Context()
        self.all = []

    def socket(self, kind, **options):
        sock = self.ctx.socket(kind)
        self.all.append(sock)
        sock.setsockopt(zmq.LINGER, 0)
        for name, value in options.items():
            sock.setsockopt(getattr(zmq, name), value)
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


async def recv_frames(sub, n, *, delay_every=0):
    """Receive and decode exactly n frames messages (each under TIMEOUT_S)."""
    out = []
    for i in range(n):
        parts = await asyncio.wait_for(sub.recv_multipart(), TIMEOUT_S)
        out.append(decode_frame(parts))
        if delay_every and i % delay_every == 0:
            await asyncio.sleep(0.001)
    return out


async def nothing_more(sub, wait_s=0.1):
    """True when no further message arrives within wait_s (the stream has ended)."""
    return not await sub.poll(int(wait_s * 1000))


def sorted_rows(points):
    points = np.asarray(points, dtype=np.float64)
    return points[np.lexsort(points.T[::-1])] if len(points) else points


def small_source(**kwargs):
    kwargs.setdefault("duration_s", 1.0)
    return FrameSource.synthetic(**kwargs)


# ---------------------------------------------------------------------------
# FrameSource on real data
# ---------------------------------------------------------------------------


def test_real_file_frames_are_exactly_the_visible_points_shuffled():
    path = shared_path("cmu_07_12.c3d")  # 42 points, 2.4 % of the samples missing
    trial = read_c3d(path)
    source = FrameSource.from_c3d(path, seed=5)
    assert source.names == tuple(trial.names)
    assert source.labels == tuple(trial.labels)
    assert source.rate_hz == trial.rate_hz
    assert len(source) == trial.n_frames
    frames = list(source)
    assert [f.index for f in frames] == list(range(trial.n_frames))
    assert [f.c3d_frame for f in frames] == [trial.first_frame + k for k in range(trial.n_frames)]
    counts = set()
    shuffled = 0
    for k, f in enumerate(frames):
        visible = np.flatnonzero(~np.isnan(trial.points_mm[k]).any(axis=1))
        counts.add(f.n_points)
        assert f.points_mm.shape == (visible.size, 3)
        assert np.isfinite(f.points_mm).all()
        assert not (f.points_mm == 0.0).all(axis=1).any()
        # truth: each row is exactly the sample of the marker it names ...
        assert f.truth.min() >= 0
        np.testing.assert_array_equal(f.points_mm, trial.points_mm[k, f.truth])
        # ... and the rows are the visible points, each once
        np.testing.assert_array_equal(np.sort(f.truth), visible)
        assert f.ids is None
        shuffled += not np.array_equal(f.truth, visible)
    assert len(counts) > 1  # the number of points varies with the gaps
    assert shuffled >= 0.9 * len(frames)


def test_first_last_select_frames_and_number_them_like_the_file():
    path = shared_path("cmu_07_01.c3d")
    trial = read_c3d(path)
    source = FrameSource.from_c3d(path, first=10, last=19)
    assert len(source) == 10
    assert source.first_frame == trial.first_frame + 10
    for f in source:
        assert f.c3d_frame == trial.first_frame + 10 + f.index
        np.testing.assert_array_equal(f.points_mm, trial.points_mm[10 + f.index, f.truth])
    with pytest.raises(ValueError, match="frames 10..5"):
        FrameSource.from_c3d(path, first=10, last=5)
    with pytest.raises(ValueError, match="316 frames"):
        FrameSource.from_c3d(path, first=316)


def test_model_outputs_and_computed_points_are_not_sent_unless_asked():
    # 239 points: 82 declared model outputs (80 angles, forces, moments and powers, and
    # CentreOfMass and CentreOfMassFloor in POINT:MODELED_MARKERS).
    path = shared_path("pycgm_test_movement.c3d")
    trial = read_c3d(path)
    source = FrameSource.from_c3d(path, last=4)
    # The model's 76 computed points (PELO, LFEO ... : 19 segment origins and their axes,
    # exactly rigid with the markers they come from) are left out too; what stays is the 39
    # markers of the marker set and the 42 unlabeled extra markers.
    assert source.left_out == {"model outputs": 82, "computed points": 76}
    assert source.n_markers == 239 - 82 - 76 == 39 + 42
    kept = set(source.names)
    assert {"PELO", "LFEO", "RFEO"}.isdisjoint(kept)
    assert set(builtin_marker_set("pig").markers) <= kept
    assert not any(out for n, out in zip(trial.names, trial.is_model_output) if n in kept)
    assert "left out: 82 model outputs, 76 computed points" in source.describe()
    everything = FrameSource.from_c3d(path, last=4, include_model_outputs=True)
    assert everything.n_markers == 239 and everything.left_out == {}


def test_a_computed_point_in_a_written_file_is_not_sent(tmp_path):
    rng = np.random.default_rng(2)
    n = 200
    markers = rng.normal(scale=300.0, size=(1, 4, 3)) + rng.normal(scale=20.0, size=(n, 4, 3))
    markers += rng.normal(scale=0.3, size=markers.shape)  # camera noise: no two exactly rigid
    # a joint centre computed at a fixed offset from marker A, inside the body
    inward = markers.mean(axis=(0, 1)) - markers[:, 0].mean(axis=0)
    centre = markers[:, :1] + 30.0 * inward / np.linalg.norm(inward)
    path = tmp_path / "virtual.c3d"
    write_new_c3d(path, labels=["A", "B", "C", "D", "AB0"],
                  points_mm=np.concatenate([markers, centre], axis=1), rate_hz=100.0)
    source = FrameSource.from_c3d(path)
    assert source.names == ("A", "B", "C", "D") and source.left_out == {"computed points": 1}


def test_measured_points_far_from_the_body_are_sent():
    # vicon_PLB4_walk's *37 and *48 are far from the body in most frames (the labeler's test
    # for angles stored as points flags them); a capture system sends such points too.
    source = FrameSource.from_c3d(shared_path("vicon_PLB4_walk.c3d"))
    assert {"*37", "*48"} <= set(source.names) and source.left_out == {}


# ---------------------------------------------------------------------------
# FrameSource: conventions, perturbations, reproducibility
# ---------------------------------------------------------------------------


def test_nan_inf_and_zero_samples_are_never_sent():
    pts = np.arange(4 * 5 * 3, dtype=float).reshape(4, 5, 3) + 1.0
    pts[0, 1] = 0.0  # C3D gap convention
    pts[1, 2, 1] = np.nan
    pts[2, 3, 2] = np.inf
    pts[3] = np.nan  # an empty frame
    pts[2, 0] = (0.0, 5.0, 0.0)  # a zero coordinate is not a gap
    frames = list(FrameSource(pts, rate_hz=100.0))
    assert sorted(frames[0].truth.tolist()) == [0, 2, 3, 4]
    assert sorted(frames[1].truth.tolist()) == [0, 1, 3, 4]
    assert sorted(frames[2].truth.tolist()) == [0, 1, 2, 4]
    assert frames[3].n_points == 0 and frames[3].points_mm.shape == (0, 3)
    for k, f in enumerate(frames[:3]):
        np.testing.assert_array_equal(f.points_mm, pts[k, f.truth])
    assert FrameSource(pts, rate_hz=100.0).names == ("M0", "M1", "M2", "M3", "M4")


def test_same_seed_same_frames_other_seed_other_order():
    def draw(seed, repeat=0):
        src = small_source(seed=seed, occlude=0.1, ghosts=1.0, with_ids=True)
        return list(src.frames(repeat=repeat))

    a, b, c = draw(3), draw(3), draw(4)
    for fa, fb in zip(a, b):
        np.testing.assert_array_equal(fa.points_mm, fb.points_mm)
        np.testing.assert_array_equal(fa.truth, fb.truth)
        np.testing.assert_array_equal(fa.ids, fb.ids)
    assert any(not np.array_equal(fa.truth, fc.truth) for fa, fc in zip(a, c))
    # another pass: same points (same occlusions and ghosts), new order and noise
    again = draw(3, repeat=1)
    for fa, fr in zip(a, again):
        assert sorted(fa.truth.tolist()) == sorted(fr.truth.tolist())
    assert any(not np.array_equal(fa.truth, fr.truth) for fa, fr in zip(a, again))


def test_occlusion_hides_the_requested_fraction_in_short_episodes():
    rate = 120.0
    source = FrameSource.synthetic(duration_s=60.0, rate_hz=rate, occlude=0.1, seed=2)
    assert source.occluded_fraction == pytest.approx(0.1, abs=0.015)
    # hidden samples are never sent, all the others are
    sent = np.zeros((source.n_frames, source.n_markers), dtype=bool)
    for f in source:
        sent[f.index, f.truth] = True
    np.testing.assert_array_equal(sent, ~source.occluded)
    # runs of hidden samples: episodes of 0.05-0.5 s (merged where they overlap)
    lo, hi = round(0.05 * rate), round(0.5 * rate)
    lengths = []
    for col in range(source.n_markers):
        hidden = source.occluded[:, col].astype(np.int8)
        edges = np.diff(np.concatenate([[0], hidden, [0]]))
        starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        lengths += [b - a for a, b in zip(starts, stops) if b < source.n_frames]
    lengths = np.array(lengths)
    assert lengths.size > 100
    assert lengths.min() >= lo
    assert np.mean(lengths <= hi) > 0.85
    assert lo < np.median(lengths) <= hi


def test_ghosts_are_short_lived_points_near_the_body():
    rate = 120.0
    source = FrameSource.synthetic(duration_s=30.0, rate_hz=rate, ghosts=2.0, seed=1,
                                   noise_mm=0.0)
    per_frame = []
    for f in source:
        ghost = f.truth == -1
        per_frame.append(int(ghost.sum()))
        if ghost.any():
            markers = f.points_mm[~ghost]
            d = np.linalg.norm(f.points_mm[ghost][:, None] - markers[None], axis=2).min(axis=1)
            assert d.max() <= stream.GHOST_MAX_DISTANCE_MM + 1e-6
        np.testing.assert_array_equal(
            f.points_mm[~ghost], source.markers_mm[f.index, f.truth[~ghost]])
    assert np.mean(per_frame) == pytest.approx(2.0, rel=0.25)
    ghost_cols = np.flatnonzero(source.column_truth == -1)
    life = source.visible[:, ghost_cols].sum(axis=0)
    assert life.max() <= round(0.5 * rate) and life.min() >= 1


def test_noise_is_gaussian_per_frame():
    source = FrameSource.synthetic(duration_s=5.0, noise_mm=2.0, seed=7)
    errors = np.concatenate(
        [f.points_mm - source.markers_mm[f.index, f.truth] for f in source])
    assert abs(errors.mean()) < 0.05
    assert errors.std() == pytest.approx(2.0, rel=0.05)
    assert FrameSource.synthetic(duration_s=1.0).noise_mm == stream.SYNTHETIC_NOISE_MM


def test_ids_are_stable_within_a_visible_run_and_new_after_a_gap():
    pts = np.ones((20, 3, 3)) * np.array([[1.0], [2.0], [3.0]])
    pts[10:13, 0] = np.nan  # marker 0 disappears for 3 frames
    pts[5, 2] = 0.0  # marker 2 has a one-frame (0, 0, 0) gap
    frames = list(FrameSource(pts, rate_hz=100.0, with_ids=True, seed=1))
    ids = np.full((20, 3), -1)
    for f in frames:
        assert f.ids.dtype == np.int32 and len(set(f.ids.tolist())) == f.n_points
        ids[f.index, f.truth] = f.ids
    assert len(set(ids[:, 1])) == 1  # always visible: one id
    assert len(set(ids[:10, 0])) == 1 and len(set(ids[13:, 0])) == 1
    assert ids[13, 0] != ids[9, 0] and (ids[10:13, 0] == -1).all()
    assert ids[6, 2] != ids[4, 2] and ids[5, 2] == -1
    # an id is never reused for another trajectory
    runs = {(c, i) for c in range(3) for i in ids[:, c] if i >= 0}
    assert len({i for _, i in runs}) == len(runs) == 5


def test_ids_follow_occlusions_and_ghosts_and_say_nothing_of_marker_order():
    source = FrameSource.synthetic(duration_s=10.0, occlude=0.1, ghosts=1.0, with_ids=True,
                                   seed=3)
    visible, ids = source.visible, source.column_ids
    assert (ids[~visible] == -1).all() and (ids[visible] > 0).all()
    starts = visible.copy()
    starts[1:] &= ~visible[:-1]
    cont = visible.copy()
    cont[0] = False
    cont[1:] &= visible[:-1]
    prev = np.vstack([ids[:1], ids[:-1]])
    assert (ids[cont] == prev[cont]).all()  # same id while continuously visible
    assert len(np.unique(ids[starts])) == starts.sum()  # every run start gets a new id
    first = next(iter(source))
    assert not np.array_equal(np.argsort(first.ids), np.argsort(first.truth))


def test_invalid_source_arguments_are_rejected():
    pts = np.zeros((3, 2, 3)) + 1.0
    with pytest.raises(ValueError, match="occlude"):
        FrameSource(pts, rate_hz=100.0, occlude=1.0)
    with pytest.raises(ValueError, match="ghosts"):
        FrameSource(pts, rate_hz=100.0, ghosts=-1)
    with pytest.raises(ValueError, match="rate_hz"):
        FrameSource(pts, rate_hz=0.0)
    with pytest.raises(ValueError, match="shape"):
        FrameSource(pts[0], rate_hz=100.0)
    with pytest.raises(ValueError, match="names"):
        FrameSource(pts, rate_hz=100.0, names=["A"])
    with pytest.raises(TypeError, match="seed"):
        FrameSource(pts, rate_hz=100.0, seed=1.5)
    with pytest.raises(ValueError, match="visible"):
        FrameSource(np.full((3, 2, 3), np.nan), rate_hz=100.0, ghosts=1.0)


# ---------------------------------------------------------------------------
# pacing
# ---------------------------------------------------------------------------


def test_schedule_times_follow_the_rate_and_due_times_the_speed():
    s = Schedule(rate_hz=120.0, t_start_ns=1_000, speed=2.0)
    assert s.t_capture_ns(0) == 1_000
    assert s.t_capture_ns(1) == 1_000 + 8_333_333
    assert s.t_capture_ns(120) == 1_000 + 1_000_000_000
    assert s.t_capture_ns(10**7) == 1_000 + round(10**7 * 1e9 / 120)
    assert s.due_s(240) == pytest.approx(1.0)
    assert Schedule(rate_hz=120.0, t_start_ns=0, speed=float("inf")).due_s(10**6) == 0.0
    with pytest.raises(ValueError, match="speed"):
        Schedule(rate_hz=120.0, t_start_ns=0, speed=0.0)


class FakeClock:
    """A clock that only moves when the publisher sleeps."""

    def __init__(self):
        self.now = 100.0
        self.sleeps = []

    def time(self):
        return self.now

    async def sleep(self, delay_s):
        self.sleeps.append(delay_s)
        self.now += delay_s


@pytest.mark.asyncio
@pytest.mark.parametrize("speed", [1.0, 2.5])
async def test_each_frame_is_sent_when_due(speed):
    clock = FakeClock()
    frames = [np.ones((2, 3)) * k for k in range(10)]
    sent_at = []
    async with FramePublisher(endpoint="tcp://127.0.0.1:*", clock=clock.time,
                              sleep=clock.sleep) as pub:
        real_send = pub._send

        async def send(parts, stop):
            sent_at.append(clock.now)
            return await real_send(parts, stop)

        pub._send = send
        stats = await pub.stream(frames, rate_hz=100.0, speed=speed)
    assert stats.frames_sent == 10 and stats.max_lag_s == 0.0
    np.testing.assert_allclose(np.array(sent_at) - 100.0, np.arange(10) / (100.0 * speed))
    assert stats.duration_s == pytest.approx(9 / (100.0 * speed))
    assert stats.effective_rate_hz == pytest.approx(100.0 * speed)


@pytest.mark.asyncio
async def test_max_rate_never_sleeps_and_a_late_frame_is_sent_at_once():
    clock = FakeClock()
    async with FramePublisher(endpoint="tcp://127.0.0.1:*", clock=clock.time,
                              sleep=clock.sleep) as pub:
        await pub.stream([np.ones((1, 3))] * 5, rate_hz=100.0, max_rate=True)
        assert clock.sleeps == []

        def late_clock():  # every reading 1 s later than the previous one
            clock.now += 1.0
            return clock.now

        pub.clock = late_clock
        stats = await pub.stream([np.ones((1, 3))] * 3, rate_hz=100.0)
    assert clock.sleeps == [] and stats.frames_sent == 3
    assert stats.max_lag_s > 0.9


# ---------------------------------------------------------------------------
# publishing over sockets
# ---------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_bound_xpub_waits_for_the_subscriber_then_every_frame_arrives(socks):
    source = small_source(ghosts=1.0, occlude=0.05, with_ids=True, seed=4)
    expected = list(source)
    async with FramePublisher(endpoint="tcp://127.0.0.1:*") as pub:
        assert pub.endpoint.startswith("tcp://127.0.0.1:") and not pub.endpoint.endswith("*")
        sub = socks.socket(zmq.SUB)
        sub.connect(pub.endpoint)
        sub.setsockopt(zmq.SUBSCRIBE, b"frames")
        assert await pub.wait_for_subscriber(timeout_s=TIMEOUT_S)
        receiver = asyncio.create_task(recv_frames(sub, len(expected)))
        stats = await pub.stream(source, max_rate=True)
        got = await receiver
        assert await nothing_more(sub)
    assert stats.frames_sent == len(expected) == 120 and stats.passes == 1
    assert not stats.stopped
    for k, (msg, src) in enumerate(zip(got, expected)):
        assert msg.topic == b"frames"
        assert msg.frame == k
        assert msg.t_capture_ns == stats.t_start_ns + round(k * 1e9 / 120.0)
        np.testing.assert_array_equal(msg.points_mm, src.points_mm.astype("<f4"))
        np.testing.assert_array_equal(msg.ids, src.ids)
    assert len({m.n_points for m in got}) > 1


@pytest.mark.asyncio
@pytest.mark.parametrize("kind", ["source", "arrays", "pairs"])
async def test_publish_connects_to_a_bound_subscriber(socks, kind):
    source = FrameSource.synthetic(duration_s=0.5, rate_hz=100.0, with_ids=True, seed=2)
    expected = list(source)
    items = {
        "source": source,
        "arrays": [f.points_mm for f in expected],
        "pairs": [(f.points_mm, f.ids) for f in expected],
    }[kind]
    sub = socks.socket(zmq.SUB)
    port = sub.bind_to_random_port("tcp://127.0.0.1")
    sub.setsockopt(zmq.SUBSCRIBE, b"frames.test")
    receiver = asyncio.create_task(recv_frames(sub, len(expected)))
    stats = await publish(items, endpoint=f"tcp://127.0.0.1:{port}", bind=False,
                          topic=b"frames.test", rate_hz=100.0, max_rate=True,
                          frame_numbers="c3d", dtype="<f8", wait_subscriber_s=TIMEOUT_S)
    got = await receiver
    assert await nothing_more(sub)
    assert stats.frames_sent == len(expected)
    for k, (msg, src) in enumerate(zip(got, expected)):
        assert msg.topic == b"frames.test"
        assert msg.frame == (src.c3d_frame if kind == "source" else k)
        np.testing.assert_array_equal(msg.points_mm, src.points_mm)  # <f8: exact
        if kind == "arrays":
            assert msg.ids is None
        else:
            np.testing.assert_array_equal(msg.ids, src.ids)


@pytest.mark.asyncio
async def test_max_rate_never_drops_a_frame_on_a_full_queue(socks):
    endpoint = f"inproc://replay-{next(_names)}"
    frames = [np.full((3, 3), float(k)) for k in range(300)]
    async with FramePublisher(endpoint=endpoint, sndhwm=5, context=socks.ctx) as pub:
        sub = socks.socket(zmq.SUB, RCVHWM=5)
        sub.connect(endpoint)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        await pub.wait_for_subscriber(timeout_s=TIMEOUT_S)
        receiver = asyncio.create_task(recv_frames(sub, len(frames), delay_every=10))
        stats = await pub.stream(frames, rate_hz=100.0, max_rate=True)
        got = await receiver
    assert stats.frames_sent == 300
    assert stats.send_waits > 0  # the queue (5 + 5) was full: it waited, it did not drop
    assert [m.frame for m in got] == list(range(300))
    assert [m.points_mm[0, 0] for m in got] == [float(k) for k in range(300)]


@pytest.mark.asyncio
async def test_loop_until_max_frames_with_increasing_capture_times(socks):
    source = FrameSource.synthetic(duration_s=0.05, rate_hz=100.0)  # 5 frames
    async with FramePublisher(endpoint="tcp://127.0.0.1:*") as pub:
        sub = socks.socket(zmq.SUB)
        sub.connect(pub.endpoint)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        await pub.wait_for_subscriber(timeout_s=TIMEOUT_S)
        receiver = asyncio.create_task(recv_frames(sub, 12))
        stats = await pub.stream(source, max_rate=True, loop=True, max_frames=12)
        got = await receiver
        assert await nothing_more(sub)
        frames_c3d = await pub.stream(source, max_rate=True, loop=True, max_frames=7,
                                      frame_numbers="c3d")
        assert frames_c3d.passes == 2
        c3d = [m.frame for m in await recv_frames(sub, 7)]
    assert stats.frames_sent == 12 and stats.passes == 3 and not stats.stopped
    assert [m.frame for m in got] == list(range(12))
    assert np.all(np.diff([m.t_capture_ns for m in got]) == 10_000_000)
    assert c3d == [0, 1, 2, 3, 4, 0, 1]
    with pytest.raises(ValueError, match="re-iterable"):
        async with FramePublisher(endpoint="tcp://127.0.0.1:*") as pub:
            await pub.stream(iter([np.ones((1, 3))]), rate_hz=100.0, loop=True)


@pytest.mark.asyncio
async def test_stop_event_ends_a_looping_stream(socks):
    stop = asyncio.Event()
    source = FrameSource.synthetic(duration_s=0.1, rate_hz=100.0)
    sub = socks.socket(zmq.SUB)
    port = sub.bind_to_random_port("tcp://127.0.0.1")
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    task = asyncio.create_task(publish(source, endpoint=f"tcp://127.0.0.1:{port}", bind=False,
                                       max_rate=True, loop=True, stop=stop))
    await recv_frames(sub, 50)
    stop.set()
    stats = await asyncio.wait_for(task, TIMEOUT_S)
    assert stats.stopped and stats.frames_sent >= 50 and stats.passes >= 5


@pytest.mark.asyncio
async def test_stop_while_waiting_for_a_subscriber():
    stop = asyncio.Event()
    asyncio.get_running_loop().call_soon(stop.set)
    stats = await publish([np.ones((1, 3))], endpoint="tcp://127.0.0.1:*", rate_hz=100.0,
                          wait_subscriber_s=TIMEOUT_S, stop=stop)
    assert stats.stopped and stats.frames_sent == 0


@pytest.mark.asyncio
async def test_replay_frames_helper(socks):
    sub = socks.socket(zmq.SUB)
    port = sub.bind_to_random_port("tcp://127.0.0.1")
    sub.setsockopt(zmq.SUBSCRIBE, b"frames")
    frames = [np.full((k + 1, 3), float(k)) for k in range(20)]
    receiver = asyncio.create_task(recv_frames(sub, 20))
    stats = await replay_frames(frames, endpoint=f"tcp://127.0.0.1:{port}", bind=False)
    got = await receiver
    assert stats.frames_sent == 20
    assert [m.n_points for m in got] == list(range(1, 21))
    assert got[1].t_capture_ns - got[0].t_capture_ns == round(1e9 / 120.0)


@pytest.mark.asyncio
async def test_no_subscriber_in_time_is_an_error():
    async with FramePublisher(endpoint="tcp://127.0.0.1:*") as pub:
        with pytest.raises(NoSubscriberError, match="no subscriber"):
            await pub.wait_for_subscriber(timeout_s=0.1)


@pytest.mark.asyncio
async def test_socket_errors_and_bad_frames(socks):
    holder = socks.socket(zmq.XPUB)
    port = holder.bind_to_random_port("tcp://127.0.0.1")
    with pytest.raises(StreamError, match="cannot bind"):
        async with FramePublisher(endpoint=f"tcp://127.0.0.1:{port}"):
            pass
    with pytest.raises(StreamError, match="cannot connect"):
        FramePublisher(endpoint="nonsense://x", bind=False).open()
    with pytest.raises(ValueError, match="topic"):
        FramePublisher(topic=b"labels")
    async with FramePublisher(endpoint="tcp://127.0.0.1:*") as pub:
        with pytest.raises(ValueError, match="frame 1: points_mm"):
            await pub.stream([np.ones((2, 3)), np.ones((2, 2))], rate_hz=100.0, max_rate=True)
        with pytest.raises(ValueError, match="rate_hz"):
            await pub.stream([np.ones((2, 3))])
        with pytest.raises(ValueError, match="frame_numbers"):
            await pub.stream([np.ones((2, 3))], rate_hz=1.0, frame_numbers="qtm")


def test_source_frame_points_are_writable_copies():
    source = small_source()
    f = next(iter(source))
    f.points_mm[:] = 0.0  # does not touch the source
    assert np.isfinite(next(iter(source)).points_mm).all()
    assert not next(iter(source)).points_mm.__eq__(0.0).all()
    assert isinstance(f, SourceFrame)
    with pytest.raises(ValueError):
        source.columns_mm[0, 0, 0] = 1.0


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------


def parse(argv):
    parser = argparse.ArgumentParser(prog="kdlabel replay")
    stream.add_arguments(parser)
    return parser.parse_args(argv)


def one_error_line(err, prefix="kdlabel replay: error: "):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(prefix)
    return lines[0]


def test_run_unreadable_file_exits_2_with_one_line(capsys):
    path = shared_path("phoenix_dance_ezc3d_fails.c3d")
    assert stream.run(parse([str(path)])) == 2
    captured = capsys.readouterr()
    assert "phoenix_dance_ezc3d_fails.c3d" in one_error_line(captured.err)
    assert captured.out == ""


@pytest.mark.parametrize("argv, match", [
    ([], "no input"),
    (["/nonexistent/trial.c3d"], "trial.c3d"),
    (["x.c3d", "--synthetic"], "not both"),
    (["--synthetic", "--first", "3"], "--first"),
    (["--synthetic", "--topic", "labels"], "--topic"),
    (["--synthetic", "--sndhwm", "0"], "--sndhwm"),
])
def test_run_argument_errors_exit_2(capsys, argv, match):
    assert stream.run(parse(argv)) == 2
    assert match in one_error_line(capsys.readouterr().err)


def test_run_first_last_outside_the_file_exits_2(capsys):
    path = shared_path("cmu_07_01.c3d")
    assert stream.run(parse([str(path), "--first", "400"])) == 2
    assert "316 frames" in one_error_line(capsys.readouterr().err)


def test_run_without_subscriber_exits_1(capsys):
    argv = ["--synthetic", "--duration-s", "0.1", "--publish", "tcp://127.0.0.1:*",
            "--wait-subscriber-s", "0.1"]
    assert stream.run(parse(argv)) == 1
    assert "no subscriber" in one_error_line(capsys.readouterr().err)


def test_run_without_waiting_sends_and_prints_a_summary(capsys):
    argv = ["--synthetic", "--duration-s", "0.5", "--max-rate", "--publish",
            "tcp://127.0.0.1:*", "--wait-subscriber-s", "0", "--ghosts", "1", "--with-ids"]
    assert stream.run(parse(argv)) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("kdlabel replay: sent 60 frames in ")
    assert "effective rate" in out[-1]


def test_run_streams_a_file_to_a_connected_subscriber(capsys):
    path = shared_path("cmu_07_01.c3d")
    trial = read_c3d(path)
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    try:
        port = sub.bind_to_random_port("tcp://127.0.0.1")
        sub.setsockopt(zmq.SUBSCRIBE, b"frames")
        argv = [str(path), "--connect", "--publish", f"tcp://127.0.0.1:{port}",
                "--first", "100", "--last", "129", "--max-rate", "--c3d-frames",
                "--wait-subscriber-s", str(TIMEOUT_S)]
        status = []
        worker = threading.Thread(target=lambda: status.append(stream.run(parse(argv))))
        worker.start()
        got = []
        try:
            for _ in range(30):
                assert sub.poll(int(TIMEOUT_S * 1000)), "frame not received"
                got.append(decode_frame(sub.recv_multipart()))
        finally:
            worker.join(TIMEOUT_S)
        assert not worker.is_alive() and status == [0]
        assert sub.poll(100) == 0
    finally:
        sub.close(linger=0)
        ctx.term()
    assert [m.frame for m in got] == [trial.first_frame + 100 + k for k in range(30)]
    for k, msg in enumerate(got):
        np.testing.assert_array_equal(sorted_rows(msg.points_mm),
                                      sorted_rows(trial.points_mm[100 + k].astype("<f4")))
    out = capsys.readouterr().out
    assert "sent 30 frames" in out.strip().splitlines()[-1]
