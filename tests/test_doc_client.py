"""The client in docs/protocol.md drives a real daemon process.

Issue 3 asks that a client written only from the protocol document can use
the daemon.  These tests take the document's three Python blocks (sending
frames, reading labels, control) as they are, run them without kdlabel's
own protocol module, and drive ``kdlabel daemon`` started as a separate
process on free loopback ports: frames of a subject go in shuffled per
frame (plus a few ghost points), one labels message per frame must come
back, and the labels are scored against which row was which marker (the
daemon never sees that).  The daemon is stopped with SIGTERM and must exit
0.  Every receive is under a timeout; sockets are closed with linger 0.
Calibration time and accuracy have the end-to-end tests' targets and floors
(a run between them is an xfail with its numbers); the protocol checks are
exact.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"
TIMEOUT_S = 30.0  # bound on every wait; never reached when things work
RATE_HZ = 120.0
# Targets as in test_e2e_daemon.py; a run between its floors and its targets (a busy machine
# slowing the calibration worker) is reported as an xfail with its numbers, below a floor fails.
CALIBRATION_TARGET_S, CALIBRATION_FLOOR_S = 10.0, 15.0
CORRECT_TARGET, CORRECT_FLOOR = 0.995, 0.95
FALSE_TARGET, FALSE_CEILING = 0.001, 0.03


def _doc_client() -> dict:
    """The document's Python blocks executed into one namespace (main() not run)."""
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(encoding="utf-8"), re.S)
    names = ("def frame_parts", "def parse_labels", "def control")
    ns: dict = {"__name__": "doc_client"}
    for key in names:
        (code,) = [b for b in blocks if key in b]
        exec(compile(code, f"{DOC.name}:{key}", "exec"), ns)
    return ns


def _free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


class _Daemon:
    """``kdlabel daemon`` in a child process, on free loopback ports."""

    def __init__(self, model: str, tmp_path: Path) -> None:
        p_in, p_out, p_ctl = _free_ports(3)
        self.input = f"tcp://127.0.0.1:{p_in}"
        self.output = f"tcp://127.0.0.1:{p_out}"
        self.control = f"tcp://127.0.0.1:{p_ctl}"
        self.log_path = tmp_path / "daemon.log"
        argv = [sys.executable, "-c", "import sys; from kdlabel.daemon.cli import main; "
                "sys.exit(main())", "daemon", "-m", model, "--input", self.input,
                "--output", self.output, "--control", self.control,
                "--state-dir", str(tmp_path / "state")]
        env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(argv, env=env, stderr=self._log, stdout=subprocess.DEVNULL)

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


def _frames(points_mm: np.ndarray, *, seed: int, ghosts: int):
    """Yield (rows, truth): rows (n, 3) shuffled, truth (n,) marker column or -1 (ghost)."""
    rng = np.random.default_rng(seed)
    for f in range(len(points_mm)):
        p = points_mm[f]
        seen = np.flatnonzero(~np.isnan(p).any(axis=1))
        rows = p[seen]
        truth = seen
        if ghosts:
            centre = np.nanmean(rows, axis=0)
            g = centre + rng.uniform(-800.0, 800.0, size=(ghosts, 3))
            rows = np.concatenate([rows, g])
            truth = np.concatenate([truth, np.full(ghosts, -1)])
        order = rng.permutation(len(rows))
        yield rows[order], truth[order]


def _drive(ns: dict, daemon: _Daemon, points_mm: np.ndarray, names: list[str], *,
           rate_hz: float = RATE_HZ, realtime_frames: int, speedup: float, ghosts: int,
           seed: int) -> dict:
    """Stream points through the daemon with the document's client; score what comes back."""
    ctx = zmq.Context()
    xpub = ctx.socket(zmq.XPUB)
    sub = ctx.socket(zmq.SUB)
    for s in (xpub, sub):
        s.setsockopt(zmq.LINGER, 0)
    result: dict = {"labels": {}, "status": [], "states": {}}
    try:
        xpub.bind(daemon.input)  # the daemon's --input connects here, as in the doc
        sub.connect(daemon.output)
        sub.setsockopt(zmq.SUBSCRIBE, b"labels.subject")
        sub.setsockopt(zmq.SUBSCRIBE, b"status")

        def take(timeout_ms: int) -> bool:
            if not sub.poll(timeout_ms):
                return False
            parts = sub.recv_multipart()
            if parts[0] == b"status":
                result["status"].append(msgpack.unpackb(parts[1], raw=False))
                return True
            header, positions, index, confidence = ns["parse_labels"](parts)
            frame = header["frame"]
            if frame in result["labels"]:
                result.setdefault("duplicates", []).append(frame)
            result["labels"][frame] = (header, index.copy(), confidence.copy())
            return True

        ns["wait_for_subscriber"](xpub, timeout_s=TIMEOUT_S)
        deadline = time.monotonic() + TIMEOUT_S  # the doc's slow-joiner caveat: see a status first
        while not result["status"]:
            if time.monotonic() > deadline:
                raise TimeoutError("no status message from the daemon")
            take(200)

        truths = {}
        t0 = time.monotonic()
        bad_sent_at = len(points_mm) // 2
        for f, (rows, truth) in enumerate(_frames(points_mm, seed=seed, ghosts=ghosts)):
            t_s = f / rate_hz if f < realtime_frames else (
                realtime_frames / rate_hz + (f - realtime_frames) / (rate_hz * speedup))
            while (wait_s := t0 + t_s - time.monotonic()) > 0:
                take(max(1, int(wait_s * 1000)))
            if f == bad_sent_at:  # a payload that does not match n: rejected, counted
                parts = ns["frame_parts"](10**6, time.time_ns(), rows)
                xpub.send_multipart(parts[:2] + [parts[2][:-4]])
            xpub.send_multipart(ns["frame_parts"](f, int(f * 1e9 / rate_hz), rows))
            truths[f] = truth
            while take(0):
                pass
        deadline = time.monotonic() + TIMEOUT_S
        while len(result["labels"]) < len(points_mm) and time.monotonic() < deadline:
            take(200)
        time.sleep(1.2)  # one more status, after the last frame
        while take(200):
            pass
        result["reply_status"] = ns["control"]("status", daemon.control)
        with pytest.raises(RuntimeError):
            ns["control"]("no-such-command", daemon.control)
        result["reply_recalibrate"] = ns["control"]("recalibrate", daemon.control)
    finally:
        xpub.close()
        sub.close()
        ctx.term()

    correct = false = total = 0
    first_labeling = None
    for f, (header, index, _) in sorted(result["labels"].items()):
        result["states"][header["state"]] = result["states"].get(header["state"], 0) + 1
        if header["state"] == "calibrating":
            continue
        if first_labeling is None:
            first_labeling = f
            result["markers"] = header["markers"]
        truth = truths[f]
        seen = {names[t] for t in truth if t >= 0}
        for k, row in enumerate(index):
            marker = header["markers"][k]
            if row >= 0:
                ok = truth[row] >= 0 and names[truth[row]] == marker
                correct += ok
                false += not ok
            total += marker in seen
    result.update(
        first_labeling=first_labeling,
        first_labeling_s=None if first_labeling is None else first_labeling / rate_hz,
        correct=correct / max(total, 1),
        false=false / max(total, 1),
        total=total,
    )
    return result


def _check(result: dict, daemon_rc: int, daemon_log: str, n_frames: int) -> None:
    assert daemon_rc == 0, daemon_log
    assert "Traceback" not in daemon_log, daemon_log
    assert sorted(result["labels"]) == list(range(n_frames)), "every frame answered once"
    assert not result.get("duplicates")
    assert result["first_labeling"] is not None, result["states"]
    assert result["first_labeling_s"] <= CALIBRATION_FLOOR_S, result["first_labeling_s"]
    last = result["status"][-1]
    assert last["frames_in"] == n_frames and last["frames_out"] == n_frames, last
    assert last["frames_dropped"] == 0
    assert last["bad_messages"]["total"] == 1, last["bad_messages"]
    reply = result["reply_status"]
    assert reply["ok"] and reply["status"]["state"] in ("labeling", "rematching"), reply
    assert reply["status"]["frames_out"] == n_frames
    assert result["reply_recalibrate"]["ok"]
    text = (f"{result['correct']:.2%} correct, {result['false']:.2%} false after calibration, "
            f"from {result['first_labeling_s']:.1f} s of stream")
    print(text)
    assert result["correct"] >= CORRECT_FLOOR and result["false"] <= FALSE_CEILING, text
    if (result["first_labeling_s"] > CALIBRATION_TARGET_S or result["correct"] < CORRECT_TARGET
            or result["false"] > FALSE_TARGET):
        pytest.xfail(f"between the floors and the targets: {text}")


def test_doc_client_drives_the_daemon_on_a_synthetic_subject(tmp_path):
    from kdlabel.engine.synthetic import generate_trial

    ns = _doc_client()
    # One continuous motion: a stream that jumps from one pose to another (as
    # the demo's does) would measure re-identification, not the client.
    trial = generate_trial(marker_set="cmu41", motion="rom", duration_s=14.0, rate_hz=RATE_HZ,
                           seed=3, noise_mm=0.5, soft_tissue_mm=2.0)
    points = trial.points_mm
    names = list(trial.labels)
    daemon = _Daemon("cmu41", tmp_path)
    try:
        result = _drive(ns, daemon, points, names, realtime_frames=int(8 * RATE_HZ),
                        speedup=4.0, ghosts=2, seed=3)
    finally:
        rc = daemon.stop()
    assert result.get("markers", names) == names
    _check(result, rc, daemon.log(), len(points))


def test_doc_client_drives_the_daemon_on_a_real_trial(tmp_path, shared_file):
    from kdlabel.engine.markersets import builtin_marker_set
    from kdlabel.replay.c3dio import read_c3d

    trial = read_c3d(shared_file("cmu_02_05.c3d"))
    ms = builtin_marker_set("cmu41")
    cols = [list(trial.names).index(next(n for n in trial.names if n.split(":")[-1] == m))
            for m in ms.markers]
    points = np.asarray(trial.points_mm)[:, cols]
    ns = _doc_client()
    daemon = _Daemon("cmu41", tmp_path)
    try:
        result = _drive(ns, daemon, points, list(ms.markers), rate_hz=trial.rate_hz,
                        realtime_frames=int(8 * trial.rate_hz), speedup=4.0, ghosts=2, seed=5)
    finally:
        rc = daemon.stop()
    _check(result, rc, daemon.log(), len(points))
