"""Tests of kdlabel.daemon.service (and the CLI in daemon_cli) with a fake labeler.

Real ZeroMQ sockets on random loopback ports (inproc where a test needs a
tiny queue); every socket is tracked and closed with linger 0, every receive
is under a timeout.  The fake labeler is deterministic: it calibrates after
``calibrate_after`` frames, then labels marker i with input row i, raises on
a frame whose first point has x == RAISE_X, and reports the drift events it
is given.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import itertools
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
import zmq.asyncio
from kdlabel.daemon import daemon_cli, service
from kdlabel.daemon.config import DaemonConfig, load_config
from kdlabel.daemon.protocol import (
    REASONS,
    Status,
    decode_labels,
    decode_reply,
    decode_status,
    encode_frame,
)
from kdlabel.daemon.service import (
    COUNTED_REASONS,
    DaemonError,
    LabelerLoadError,
    LabelingService,
    send_nowait,
    serve,
    state_path,
    write_text_atomic,
)

TIMEOUT_S = 10.0  # bound on every wait; never reached when things work
RAISE_X = -999.0  # the fake labeler raises on a frame whose first point has this x
_ids = itertools.count(1)


# ---------------------------------------------------------------------------
# fake labeler
# ---------------------------------------------------------------------------


@dataclass
class FakeFrameLabels:
    positions_mm: np.ndarray
    index: np.ndarray
    confidence: np.ndarray
    state: str
    n_unlabeled: int


class FakeLabeler:
    def __init__(self, markers, *, calibrate_after=5, calibration_id=""):
        self.markers = tuple(markers)
        self.calibrate_after = calibrate_after
        self.calibration_id = calibration_id
        self.state = "labeling" if calibration_id else "calibrating"
        self.frames = 0
        self.pushes = 0
        self.recalibrations = 0
        self.drift = []
        self.last_ids = None

    def push(self, points_mm, *, ids=None, t_capture_ns=None):
        self.pushes += 1
        self.last_ids = ids
        m = len(self.markers)
        if points_mm.shape[0] and points_mm[0, 0] == RAISE_X:
            raise RuntimeError("fake labeler failure")
        if self.state == "calibrating":
            self.frames += 1
            if self.frames < self.calibrate_after:
                return FakeFrameLabels(
                    np.full((m, 3), np.nan, np.float32),
                    np.full(m, -1, np.int32),
                    np.zeros(m, np.float32),
                    "calibrating",
                    points_mm.shape[0],
                )
            self.state = "labeling"
            self.calibration_id = f"cal-{next(_ids)}"
        k = min(m, points_mm.shape[0])
        positions = np.full((m, 3), np.nan, np.float32)
        positions[:k] = points_mm[:k]
        index = np.full(m, -1, np.int32)
        index[:k] = np.arange(k)
        confidence = np.zeros(m, np.float32)
        confidence[:k] = 1.0
        return FakeFrameLabels(positions, index, confidence, self.state, points_mm.shape[0] - k)

    def progress(self):
        done = self.state != "calibrating"
        return {
            "frames": self.frames,
            "needed_frames": self.calibrate_after,
            "fraction": 1.0 if done else self.frames / self.calibrate_after,
            "motion_ok": True,
        }

    def drift_events(self):
        return list(self.drift)

    def recalibrate(self):
        self.recalibrations += 1
        self.state = "calibrating"
        self.calibration_id = ""
        self.frames = 0

    def state_dict(self):
        return {"fake": 1, "markers": list(self.markers), "calibration_id": self.calibration_id}

    @classmethod
    def from_state_dict(cls, markers, data, **kwargs):
        if not isinstance(data, dict) or data.get("markers") != list(markers):
            raise ValueError("saved calibration is for other markers")
        if not data.get("calibration_id"):
            raise ValueError("saved calibration has no id")
        return cls(markers, calibration_id=data["calibration_id"], **kwargs)


class FakeFactory:
    """``factory(config, state=None)``: markers from ``config.model`` ("A,B,C")."""

    def __init__(self, *, calibrate_after=5):
        self.calibrate_after = calibrate_after
        self.made = []
        self.states = []

    def __call__(self, config, *, state=None):
        if config.model == "broken":
            raise ValueError("no such model: broken")
        markers = tuple(config.model.split(","))
        self.states.append(state)
        if state is None:
            labeler = FakeLabeler(markers, calibrate_after=self.calibrate_after)
        else:
            labeler = FakeLabeler.from_state_dict(
                markers, state, calibrate_after=self.calibrate_after
            )
        self.made.append(labeler)
        return labeler


# ---------------------------------------------------------------------------
# harness
# ---------------------------------------------------------------------------


class Sockets:
    """Creates test-side sockets and closes every one of them with linger 0."""

    def __init__(self):
        self.ctx = zmq.asyncio.Context()
        self.all = []

    def socket(self, kind, *, ctx=None, **options):
        sock = (ctx or self.ctx).socket(kind)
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


async def recv(sock, timeout_s=TIMEOUT_S):
    return await asyncio.wait_for(sock.recv_multipart(), timeout_s)


class Rig:
    """A running service with a frames source, a labels/status reader and a control client."""

    def __init__(self, socks, svc, xpub, sub, subject):
        self.socks = socks
        self.svc = svc
        self.xpub = xpub
        self.sub = sub
        self.subject = subject
        self.req = None
        self.statuses = []

    def send(self, frame, points, *, t_capture_ns=None, ids=None):
        parts = encode_frame(
            frame=frame,
            t_capture_ns=1_000_000 + frame if t_capture_ns is None else t_capture_ns,
            points_mm=points,
            ids=ids,
        )
        return self.send_raw(parts)

    def send_raw(self, parts):
        return self.xpub.send_multipart(parts)

    async def labels(self):
        """The next labels message (status messages seen meanwhile are kept)."""
        while True:
            parts = await recv(self.sub)
            if parts[0] == b"status":
                self.statuses.append(decode_status(parts))
                continue
            return decode_labels(parts)

    async def status_message(self):
        while True:
            parts = await recv(self.sub)
            if parts[0] == b"status":
                return decode_status(parts)

    async def control(self, request, *, raw=False):
        if self.req is None:
            self.req = self.socks.socket(zmq.REQ)
            self.req.connect(self.svc.endpoints["control"])
        if raw:
            await self.req.send_multipart(request)
        else:
            await self.req.send(msgpack.packb(request))
        (reply,) = await recv(self.req)
        return decode_reply(reply)

    async def status(self):
        reply = await self.control({"cmd": "status"})
        assert reply["ok"] is True
        return Status.from_dict(reply["status"])


def make_config(port, **overrides):
    values = dict(
        model="A,B,C",
        subject="bob",
        input=f"tcp://127.0.0.1:{port}",
        output="tcp://127.0.0.1:*",
        control="tcp://localhost:*",
        status_interval_s=0.05,
        max_points=100,
    )
    values.update(overrides)
    return DaemonConfig(**values)


async def wait_started(svc, task):
    started = asyncio.ensure_future(svc.started.wait())
    done, _ = await asyncio.wait({started, task}, timeout=TIMEOUT_S, return_when="FIRST_COMPLETED")
    if started not in done:
        started.cancel()
        if task in done:
            task.result()  # raises what made run() fail
        raise AssertionError("service did not start")


@contextlib.asynccontextmanager
async def running(
    socks, *, factory=None, config_loader=None, context=None, xpub=None, sub_options=None, **cfg
):
    """Start a service wired to a fresh XPUB source and a subscribed reader."""
    if xpub is None:
        xpub = socks.socket(zmq.XPUB)
        port = xpub.bind_to_random_port("tcp://127.0.0.1")
    else:
        port = int(xpub.getsockopt(zmq.LAST_ENDPOINT).decode().rsplit(":", 1)[1])
    config = cfg.pop("config", None) or make_config(port, **cfg)
    factory = factory if factory is not None else FakeFactory()
    svc = LabelingService(
        config, labeler_factory=factory, config_loader=config_loader, context=context
    )
    stop = asyncio.Event()
    task = asyncio.create_task(svc.run(shutdown_trigger=stop.wait), name="test-service")
    try:
        await wait_started(svc, task)
        # The daemon's subscription must reach the source before frames are sent.
        while True:
            (event,) = await recv(xpub)
            if event == b"\x01frames":
                break
        sub = socks.socket(zmq.SUB, ctx=context, **(sub_options or {}))
        sub.connect(svc.endpoints["output"])
        sub.setsockopt(zmq.SUBSCRIBE, b"labels." + config.subject.encode())
        sub.setsockopt(zmq.SUBSCRIBE, b"status")
        rig = Rig(socks, svc, xpub, sub, config.subject)
        await rig.status_message()  # subscriptions are now in place on the PUB
        rig.task = task
        rig.stop = stop
        rig.factory = factory
        yield rig
    finally:
        stop.set()
        await asyncio.wait_for(task, TIMEOUT_S)


def pts(n=3, x0=0.0):
    return np.arange(n * 3, dtype=np.float64).reshape(n, 3) + x0


def kdlabel_tasks():
    return [t for t in asyncio.all_tasks() if t.get_name().startswith("kdlabel-") and not t.done()]


# ---------------------------------------------------------------------------
# frames in, labels out
# ---------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_every_frame_answered_once_in_order(socks):
    n_frames, k = 500, 10
    async with running(socks, factory=FakeFactory(calibrate_after=k)) as rig:
        for i in range(n_frames):
            await rig.send(i, pts(4, x0=i), t_capture_ns=10**18 + 7 * i, ids=[5, 6, 7, 8])
        got = [await rig.labels() for _ in range(n_frames)]
        status = await rig.status()
    assert [lab.frame for lab in got] == list(range(n_frames))
    assert [lab.t_capture_ns for lab in got] == [10**18 + 7 * i for i in range(n_frames)]
    assert all(lab.subject == "bob" and lab.markers == ("A", "B", "C") for lab in got)
    assert all(lab.t_received_ns <= lab.t_published_ns for lab in got)
    assert [lab.state for lab in got] == ["calibrating"] * (k - 1) + ["labeling"] * (
        n_frames - k + 1
    )
    for lab in got[: k - 1]:
        assert np.isnan(lab.positions_mm).all()
        assert (lab.index == -1).all() and (lab.confidence == 0).all()
        assert lab.calibration == ""
    cal = got[k - 1].calibration
    assert cal.startswith("cal-")
    for i, lab in enumerate(got[k - 1 :], start=k - 1):
        assert lab.calibration == cal
        np.testing.assert_array_equal(lab.positions_mm, pts(3, x0=i).astype(np.float32))
        np.testing.assert_array_equal(lab.index, [0, 1, 2])
        assert lab.n_unlabeled == 1
    labeler = rig.factory.made[-1]
    np.testing.assert_array_equal(labeler.last_ids, [5, 6, 7, 8])
    assert (status.frames_in, status.frames_out, status.frames_dropped) == (n_frames, n_frames, 0)
    assert status.state == "labeling" and status.calibration_id == cal
    assert status.bad_messages_total == 0


def _raw(header=None, payload=None, *extra, topic=b"frames"):
    h = {"v": 1, "frame": 0, "t_capture_ns": 1, "n": 1, "dtype": "<f4"}
    h.update(header or {})
    h = {k: v for k, v in h.items() if v is not None}
    body = np.zeros((1, 3), "<f4").tobytes() if payload is None else payload
    return [topic, msgpack.packb(h), body, *extra]


BAD_MESSAGES = {
    "parts": [b"frames", msgpack.packb({"v": 1})],
    "bad_topic": _raw(topic=b"frames" + b"x" * 300),
    "header_size": [b"frames", b"\x00" * 5000, b""],
    "bad_msgpack": [b"frames", b"\xc1", b""],
    "bad_type": [b"frames", msgpack.packb([1, 2]), b""],
    "missing_key": _raw({"t_capture_ns": None}),
    "bad_version": _raw({"v": 2}),
    "bad_value": _raw({"frame": -1}),
    "bad_dtype": _raw({"dtype": "<i2"}),
    "absurd_n": _raw({"n": 101}, b""),
    "payload_size": _raw({"n": 2}),
    "bad_ids": _raw({"ids": True}),
}


@pytest.mark.asyncio
async def test_bad_messages_counted_by_reason_and_next_frame_answered(socks):
    assert set(BAD_MESSAGES) <= set(REASONS)
    async with running(socks, factory=FakeFactory(calibrate_after=1)) as rig:
        frame = 0
        for parts in BAD_MESSAGES.values():
            await rig.send_raw(parts)
            await rig.send_raw(parts)  # twice: counts, not flags
            await rig.send(frame, pts(3, x0=frame))
            frame += 1
        got = [await rig.labels() for _ in range(frame)]
        status = await rig.status()
    assert [lab.frame for lab in got] == list(range(frame))
    assert all(lab.state == "labeling" for lab in got)
    np.testing.assert_array_equal(got[-1].positions_mm, pts(3, x0=frame - 1).astype("f4"))
    assert dict(status.bad_messages) == {reason: 2 for reason in BAD_MESSAGES}
    assert status.to_dict()["bad_messages"]["total"] == 2 * len(BAD_MESSAGES)
    assert (status.frames_in, status.frames_out) == (frame, frame)


@pytest.mark.asyncio
async def test_labeler_exception_counted_answered_and_warned_once(socks, caplog):
    caplog.set_level(logging.WARNING, logger="kdlabel.daemon.service")
    async with running(socks, factory=FakeFactory(calibrate_after=1)) as rig:
        await rig.send(0, pts())
        for i in (1, 2, 3):
            await rig.send(i, pts(x0=0.0) * 0 + RAISE_X)
        await rig.send(4, pts(x0=4))
        got = [await rig.labels() for _ in range(5)]
        status = await rig.status()
    assert [lab.frame for lab in got] == [0, 1, 2, 3, 4]
    for lab in got[1:4]:
        assert lab.state == "labeling"  # the labeler's current state
        assert lab.calibration == got[0].calibration
        assert np.isnan(lab.positions_mm).all()
        assert (lab.index == -1).all() and (lab.confidence == 0).all()
    np.testing.assert_array_equal(got[4].index, [0, 1, 2])
    assert status.bad_messages == {"labeler_error": 3}
    assert (status.frames_in, status.frames_out) == (5, 5)
    warnings = [r for r in caplog.records if "labeler failed" in r.getMessage()]
    assert len(warnings) == 1  # rate-limited
    assert warnings[0].exc_info is not None


@pytest.mark.asyncio
async def test_labeler_returning_garbage_is_a_labeler_error(socks):
    class Garbage(FakeLabeler):
        def push(self, points_mm, **kwargs):
            out = super().push(points_mm, **kwargs)
            out.confidence = np.full(len(self.markers), 7.0, np.float32)  # outside [0, 1]
            return out

    def factory(config, *, state=None):
        return Garbage(("A", "B", "C"), calibrate_after=1)

    async with running(socks, factory=factory) as rig:
        await rig.send(0, pts())
        lab = await rig.labels()
        status = await rig.status()
    assert (lab.index == -1).all()
    assert status.bad_messages == {"labeler_error": 1}


# ---------------------------------------------------------------------------
# status and control
# ---------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_status_published_periodically_and_answered_on_control(socks):
    async with running(socks, factory=FakeFactory(calibrate_after=3)) as rig:
        labeler = rig.factory.made[-1]
        labeler.drift = [
            {
                "frame": 3,
                "segment": "pelvis",
                "markers": ["A"],
                "kind": "drift",
                "residual_mm": 17.5,
            },
            {"frame": -1, "segment": "bad"},  # malformed: left out
        ]
        first = [await rig.status_message() for _ in range(3)]
        await rig.send(0, pts())
        await rig.labels()
        polled = await rig.status()
    assert len({s.t_status_ns for s in first}) == 3
    assert all(s.subject == "bob" and s.state == "calibrating" for s in first)
    assert polled.calibration.frames == 1 and polled.calibration.needed_frames == 3
    assert polled.calibration.fraction == pytest.approx(1 / 3)
    assert polled.frames_in == 1 and polled.frames_out == 1
    assert [ev.to_dict() for ev in polled.drift_events] == [
        {"frame": 3, "segment": "pelvis", "markers": ["A"], "kind": "drift", "residual_mm": 17.5}
    ]


@pytest.mark.asyncio
async def test_status_not_starved_by_a_backlog_of_frames(socks):
    class Slow(FakeLabeler):
        def push(self, points_mm, **kwargs):
            time.sleep(0.002)  # 200 queued frames: 0.4 s of CPU-bound work, 8 status periods
            return super().push(points_mm, **kwargs)

    def factory(config, *, state=None):
        return Slow(("A", "B", "C"), calibrate_after=1)

    async with running(socks, factory=factory) as rig:
        n = 200
        for i in range(n):
            await rig.send(i, pts())
        rig.statuses.clear()
        frames = [(await rig.labels()).frame]
        seen_status_before_last = 0
        while frames[-1] < n - 1:
            frames.append((await rig.labels()).frame)
            if frames[-1] < n - 1:
                seen_status_before_last = len(rig.statuses)
    assert frames == list(range(n))
    assert seen_status_before_last >= 1  # status went out while the backlog was worked off


@pytest.mark.asyncio
async def test_control_errors_are_answered(socks):
    async with running(socks) as rig:
        unknown = await rig.control({"cmd": "restart"})
        no_cmd = await rig.control({"command": "status"})
        not_msgpack = await rig.control([b"\xc1"], raw=True)
        multipart = await rig.control([msgpack.packb({"cmd": "status"}), b"x"], raw=True)
        still_ok = await rig.control({"cmd": "status"})
    assert unknown["ok"] is False and "restart" in unknown["error"]
    assert no_cmd["ok"] is False and "cmd" in no_cmd["error"]
    assert not_msgpack["ok"] is False and "msgpack" in not_msgpack["error"]
    assert multipart["ok"] is False and "got 2" in multipart["error"]
    assert still_ok["ok"] is True


@pytest.mark.asyncio
async def test_recalibrate_via_control(socks):
    async with running(socks, factory=FakeFactory(calibrate_after=2)) as rig:
        for i in range(3):
            await rig.send(i, pts())
        states = [(await rig.labels()).state for _ in range(3)]
        reply = await rig.control({"cmd": "recalibrate"})
        await rig.send(3, pts())
        after = await rig.labels()
        status = await rig.status()
    assert states == ["calibrating", "labeling", "labeling"]
    assert reply == {"ok": True}
    assert rig.factory.made[-1].recalibrations == 1
    assert after.state == "calibrating" and after.calibration == ""
    assert status.state == "calibrating" and status.calibration_id == ""


def _write_config(path, port, **values):
    base = dict(
        model="A,B,C",
        subject="bob",
        input=f"tcp://127.0.0.1:{port}",
        output="tcp://127.0.0.1:*",
        control="tcp://localhost:*",
        status_interval_s=0.05,
    )
    base.update(values)
    lines = [f"{k} = {json.dumps(v)}" for k, v in base.items()]
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.asyncio
async def test_reload_via_control_swaps_only_on_success(socks, tmp_path):
    xpub = socks.socket(zmq.XPUB)
    port = xpub.bind_to_random_port("tcp://127.0.0.1")
    path = tmp_path / "daemon.toml"
    _write_config(path, port)
    loader = functools.partial(load_config, path)
    factory = FakeFactory(calibrate_after=1)
    async with running(
        socks, factory=factory, config_loader=loader, xpub=xpub, config=loader()
    ) as rig:
        await rig.send(0, pts())
        before = await rig.labels()

        _write_config(path, port, model="X,Y")
        ok = await rig.control({"cmd": "reload"})
        await rig.send(1, pts())
        swapped = await rig.labels()

        _write_config(path, port, model="broken")
        bad_model = await rig.control({"cmd": "reload"})
        path.write_text("model = [unterminated\n")
        bad_toml = await rig.control({"cmd": "reload"})
        _write_config(path, port, model="X,Y", subject="bob", calibration_max_s=-1)
        bad_value = await rig.control({"cmd": "reload"})
        await rig.send(2, pts())
        kept = await rig.labels()

        _write_config(path, port, model="X,Y", output="tcp://127.0.0.1:1")
        restart = await rig.control({"cmd": "reload"})
        output_after = rig.svc.config.output
    assert before.markers == ("A", "B", "C")
    assert ok == {"ok": True, "restart_required": []}
    assert swapped.markers == ("X", "Y") and swapped.frame == 1
    assert bad_model["ok"] is False and "broken" in bad_model["error"]
    assert bad_toml["ok"] is False and "TOML" in bad_toml["error"]
    assert bad_value["ok"] is False and "calibration_max_s" in bad_value["error"]
    assert kept.markers == ("X", "Y") and kept.frame == 2
    assert restart == {"ok": True, "restart_required": ["output"]}
    assert output_after == "tcp://127.0.0.1:*"


@pytest.mark.asyncio
async def test_request_reload_runs_in_the_background(socks):
    async with running(socks) as rig:
        rig.svc.request_reload()
        (task,) = [t for t in kdlabel_tasks() if t.get_name() == "kdlabel-reload"]
        await asyncio.wait_for(task, TIMEOUT_S)
    assert len(rig.factory.made) == 2  # the initial labeler and the reloaded one


# ---------------------------------------------------------------------------
# shutdown, start-up failures
# ---------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_shutdown_trigger_stops_cleanly(socks):
    async with running(socks) as rig:
        owned = list(rig.svc._sockets)
        names = {t.get_name() for t in kdlabel_tasks()}
        output = rig.svc.endpoints["output"]
    assert {"kdlabel-frames", "kdlabel-status", "kdlabel-control"} <= names
    assert rig.task.done() and rig.task.result() is None
    assert kdlabel_tasks() == []
    assert owned and all(sock.closed for sock in owned)
    rebind = socks.socket(zmq.PUB)
    rebind.bind(output)  # the port was released


@pytest.mark.asyncio
async def test_serve_function_and_shutdown_during_startup(socks):
    xpub = socks.socket(zmq.XPUB)
    port = xpub.bind_to_random_port("tcp://127.0.0.1")
    gate = asyncio.Event()

    async def trigger():
        await gate.wait()

    def slow_factory(config, *, state=None):
        time.sleep(0.2)
        return FakeLabeler(("A",))

    task = asyncio.create_task(
        serve(make_config(port), shutdown_trigger=trigger, labeler_factory=slow_factory)
    )
    gate.set()  # stop while the model is still loading
    await asyncio.wait_for(task, TIMEOUT_S)
    assert kdlabel_tasks() == []


@pytest.mark.asyncio
async def test_labeler_load_error_at_startup(socks):
    def factory(config, *, state=None):
        raise ValueError("no such model")

    svc = LabelingService(make_config(1), labeler_factory=factory)
    with pytest.raises(LabelerLoadError, match="no such model"):
        await asyncio.wait_for(svc.run(shutdown_trigger=asyncio.Event().wait), TIMEOUT_S)
    assert kdlabel_tasks() == []


@pytest.mark.asyncio
async def test_bind_error_is_a_daemon_error(socks):
    taken = socks.socket(zmq.PUB)
    taken.bind("tcp://127.0.0.1:*")
    endpoint = taken.getsockopt(zmq.LAST_ENDPOINT).decode()
    svc = LabelingService(make_config(1, output=endpoint), labeler_factory=FakeFactory())
    with pytest.raises(DaemonError, match="cannot bind the output socket"):
        await asyncio.wait_for(svc.run(shutdown_trigger=asyncio.Event().wait), TIMEOUT_S)
    assert kdlabel_tasks() == []


@pytest.mark.asyncio
async def test_dead_task_stops_the_service_with_an_error(socks, monkeypatch):
    def broken_decode(parts, **kwargs):
        raise RuntimeError("bug in the hot path")

    with pytest.raises(DaemonError, match="kdlabel-frames stopped unexpectedly"):
        async with running(socks) as rig:
            monkeypatch.setattr(service, "decode_frame", broken_decode)
            await rig.send(0, pts())
            await asyncio.wait_for(rig.task, TIMEOUT_S)
    assert kdlabel_tasks() == []


# ---------------------------------------------------------------------------
# calibration state
# ---------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_calibration_saved_and_resumed_by_a_second_serve(socks, tmp_path):
    state_dir = tmp_path / "state"
    async with running(socks, factory=FakeFactory(calibrate_after=3), state_dir=state_dir) as rig:
        for i in range(5):
            await rig.send(i, pts())
        first = [await rig.labels() for _ in range(5)]
    cal = first[-1].calibration
    assert [lab.state for lab in first] == ["calibrating"] * 2 + ["labeling"] * 3
    saved = state_dir / "bob.calibration.json"
    assert saved == state_path(rig.svc.config)
    assert json.loads(saved.read_text()) == {
        "fake": 1,
        "markers": ["A", "B", "C"],
        "calibration_id": cal,
    }
    assert [p.name for p in state_dir.iterdir()] == [saved.name]  # no temp file left

    factory = FakeFactory(calibrate_after=3)
    async with running(socks, factory=factory, state_dir=state_dir) as rig:
        for i in range(3):
            await rig.send(i, pts())
        second = [await rig.labels() for _ in range(3)]
    assert factory.states[0] == json.loads(saved.read_text())
    assert [lab.state for lab in second] == ["labeling"] * 3
    assert {lab.calibration for lab in second} == {cal}


@pytest.mark.asyncio
async def test_recalibration_removes_the_saved_calibration(socks, tmp_path):
    async with running(socks, factory=FakeFactory(calibrate_after=1), state_dir=tmp_path) as rig:
        await rig.send(0, pts())
        await rig.labels()
        await rig.control({"cmd": "recalibrate"})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.asyncio
@pytest.mark.parametrize(
    "content", ["{not json", json.dumps({"fake": 1, "markers": ["Q"], "calibration_id": "c"})]
)
async def test_unusable_saved_calibration_calibrates_afresh(socks, tmp_path, caplog, content):
    caplog.set_level(logging.WARNING, logger="kdlabel.daemon.service")
    (tmp_path / "bob.calibration.json").write_text(content)
    async with running(socks, factory=FakeFactory(calibrate_after=2), state_dir=tmp_path) as rig:
        await rig.send(0, pts())
        lab = await rig.labels()
    assert lab.state == "calibrating"
    assert any("bob.calibration.json" in r.getMessage() for r in caplog.records)


def _stub_engine(monkeypatch):
    """Stand-ins for kdlabel.engine.live and kdlabel.replay.modelio (the brief's interface)."""
    import types

    class ModelError(Exception):
        pass

    calls = []

    class LiveLabeler(FakeLabeler):
        def __init__(self, template, **kwargs):
            calls.append(("new", template, kwargs))
            super().__init__(template)

        @classmethod
        def from_state_dict(cls, template, data, **kwargs):
            calls.append(("resume", template, data, kwargs))
            return cls(template, **kwargs)

    def load_model(spec):
        if spec == "missing":
            raise ModelError("unknown model 'missing'")
        return tuple(spec.split(","))

    live = types.ModuleType("kdlabel.engine.live")
    live.LiveLabeler = LiveLabeler
    modelio = types.ModuleType("kdlabel.replay.modelio")
    modelio.ModelError, modelio.load_model = ModelError, load_model
    monkeypatch.setitem(sys.modules, "kdlabel.engine.live", live)
    monkeypatch.setitem(sys.modules, "kdlabel.replay.modelio", modelio)
    return calls


def test_default_labeler_factory_wiring(monkeypatch):
    calls = _stub_engine(monkeypatch)
    config = DaemonConfig(
        model="P,Q", calibration_min_s=1.5, calibration_max_s=4.0, drift_threshold_mm=9.0
    )
    pool = object()
    monkeypatch.setattr(service, "worker_pool", lambda: pool)
    kwargs = {"calibration_max_s": 4.0, "calibration_min_s": 1.5, "drift_threshold_mm": 9.0,
              "defer_checks": True, "executor": pool}
    labeler = service.default_labeler_factory(config)
    assert labeler.markers == ("P", "Q")
    service.default_labeler_factory(config, state={"k": 1})
    assert calls[0] == ("new", ("P", "Q"), kwargs)
    assert calls[1] == ("resume", ("P", "Q"), {"k": 1}, kwargs)
    del kwargs["executor"]
    service.default_labeler_factory(config.replace(worker_process=False))
    assert calls[-1] == ("new", ("P", "Q"), kwargs)
    with pytest.raises(LabelerLoadError, match="unknown model 'missing'"):
        service.default_labeler_factory(DaemonConfig(model="missing"))


def test_default_labeler_factory_without_engine(monkeypatch):
    monkeypatch.setitem(sys.modules, "kdlabel.engine.live", None)  # import raises ImportError
    with pytest.raises(LabelerLoadError, match="engine is not available"):
        service.default_labeler_factory(DaemonConfig(model="cmu41"))


def test_write_text_atomic_replaces_and_cleans_up(tmp_path):
    target = tmp_path / "sub" / "x.json"
    write_text_atomic(target, "one")
    write_text_atomic(target, "two")
    assert target.read_text() == "two"
    assert [p.name for p in target.parent.iterdir()] == ["x.json"]


def test_state_path_requires_a_state_dir():
    with pytest.raises(ValueError, match="state_dir"):
        state_path(DaemonConfig(model="m"))


# ---------------------------------------------------------------------------
# slow subscribers
# ---------------------------------------------------------------------------


class FullSocket:
    def __init__(self):
        self.calls = 0

    def send_multipart(self, parts, flags=0):
        self.calls += 1
        assert flags & zmq.NOBLOCK
        raise zmq.Again()


class OkSocket:
    def __init__(self):
        self.sent = []

    def send_multipart(self, parts, flags=0):
        assert flags & zmq.NOBLOCK
        self.sent.append(list(parts))


def test_send_nowait():
    full, ok = FullSocket(), OkSocket()
    assert send_nowait(full, [b"a"]) is False and full.calls == 1
    assert send_nowait(ok, [b"a", b"b"]) is True and ok.sent == [[b"a", b"b"]]


@pytest.mark.asyncio
async def test_stuck_subscriber_drops_are_counted_and_do_not_block(socks):
    ctx = zmq.asyncio.Context()
    try:
        async with running(
            socks,
            context=ctx,
            output="inproc://kdlabel-test-out",
            sndhwm=1,
            sub_options={"RCVHWM": 1},  # never read after the first status
            factory=FakeFactory(calibrate_after=1),
        ) as rig:
            n = 200
            for i in range(n):
                await rig.send(i, pts())
            deadline = asyncio.get_running_loop().time() + TIMEOUT_S
            while (status := await rig.status()).frames_in < n:  # the loop still answers
                assert asyncio.get_running_loop().time() < deadline, "frames not processed"
                await asyncio.sleep(0.01)
        assert status.frames_dropped > 0
        assert status.frames_out + status.frames_dropped == n
    finally:
        for sock in socks.all:
            sock.close(linger=0)
        ctx.term()


# ---------------------------------------------------------------------------
# systemd notifications
# ---------------------------------------------------------------------------


@pytest.fixture
def notify_socket(tmp_path):
    base = tmp_path if len(str(tmp_path)) < 80 else Path(tempfile.mkdtemp(dir="/tmp"))
    path = base / "n.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.setblocking(False)
    sock.bind(str(path))
    try:
        yield str(path), sock
    finally:
        sock.close()
        if base is not tmp_path:
            shutil.rmtree(base, ignore_errors=True)


async def _datagram(sock, timeout_s=TIMEOUT_S):
    return (
        await asyncio.wait_for(asyncio.get_running_loop().sock_recv(sock, 4096), timeout_s)
    ).decode()


@pytest.mark.asyncio
async def test_ready_watchdog_and_stopping_notifications(socks, notify_socket, monkeypatch):
    path, sock = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "100000")  # ping every 50 ms
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    got = []
    async with running(socks):
        while sum(m == "WATCHDOG=1" for m in got) < 2:
            got.append(await _datagram(sock))
    while "STOPPING=1" not in got:
        got.append(await _datagram(sock))
    assert got[0].startswith("READY=1\nSTATUS=calibrating: subject bob")
    assert "STOPPING=1" in got


# ---------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------


@pytest.fixture
def restore_kdlabel_logger():
    logger = logging.getLogger("kdlabel")
    level = logger.level
    yield
    logger.setLevel(level)


def _parse(argv):
    parser = daemon_cli.argparse.ArgumentParser()
    daemon_cli.add_arguments(parser)
    return parser.parse_args(argv)


def test_cli_has_one_flag_per_config_field_all_defaulting_to_none():
    args = _parse([])
    for name in DaemonConfig.field_names():
        assert getattr(args, name) is None, name
    assert args.config is None
    args = _parse(
        [
            "-m",
            "pig",
            "--input-bind",
            "--calibration-max-s",
            "5",
            "--max-points",
            "7",
            "--log-level",
            "debug",
            "--state-dir",
            "/s",
        ]
    )
    assert (args.model, args.input_bind, args.calibration_max_s) == ("pig", True, 5.0)
    assert (args.max_points, args.log_level, args.state_dir) == (7, "DEBUG", "/s")
    assert _parse(["--no-input-bind"]).input_bind is False


def test_cli_bad_config_path_exits_2_with_one_line(tmp_path, capsys):
    missing = tmp_path / "nope.toml"
    assert daemon_cli.main(["--config", str(missing)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nope.toml" in err and "Traceback" not in err


def test_cli_invalid_value_exits_2(capsys):
    assert daemon_cli.main(["-m", "x", "--status-interval-s", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "status_interval_s" in err


def test_cli_model_error_exits_2(monkeypatch, capsys, restore_kdlabel_logger):
    def factory(config, *, state=None):
        raise LabelerLoadError(f"model {config.model!r}: no such model\nsecond line")

    monkeypatch.setattr(service, "default_labeler_factory", factory)
    assert daemon_cli.main(["-m", "nope", "--input", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such model" in err and "Traceback" not in err


_CHILD = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {here!r})
    from test_service import FakeFactory
    from kdlabel.daemon import daemon_cli, service
    service.default_labeler_factory = FakeFactory()
    sys.exit(daemon_cli.main(sys.argv[1:]))
    """
)


def test_cli_process_sighup_reloads_and_sigterm_exits_0(tmp_path, notify_socket):
    path, sock = notify_socket
    sock.setblocking(True)
    sock.settimeout(TIMEOUT_S)
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(here=str(Path(__file__).parent)))
    env = dict(os.environ, NOTIFY_SOCKET=path)
    env.pop("WATCHDOG_USEC", None)
    argv = [
        sys.executable,
        str(script),
        "-m",
        "A,B",
        "--input",
        "tcp://127.0.0.1:1",
        "--output",
        "tcp://127.0.0.1:*",
        "--control",
        "tcp://localhost:*",
    ]
    proc = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE, text=True)

    def expect(prefix):  # skips STATUS= updates; the socket timeout bounds the wait
        while not (data := sock.recv(4096)).startswith(prefix):
            assert data.startswith(b"STATUS="), data

    try:
        expect(b"READY=1")
        proc.send_signal(signal.SIGHUP)
        expect(b"RELOADING=1\nMONOTONIC_USEC=")
        expect(b"READY=1")
        proc.send_signal(signal.SIGTERM)
        expect(b"STOPPING=1")
        _, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "reloaded: model A,B" in err and "SIGTERM received" in err
    assert "Traceback" not in err


def test_counted_reasons():
    assert (*REASONS, "labeler_error") == COUNTED_REASONS
