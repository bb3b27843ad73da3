#!/usr/bin/env python3
"""Live labeling: latency, sustained rate and CPU per frame of ``kdlabel daemon``.

The daemon runs as a subprocess (``python -m kdlabel.daemon.daemon_cli``,
what ``kdlabel daemon`` runs: built-in ``cmu41`` model, a temporary state
directory, loopback TCP); this process publishes the frames
(:class:`kdlabel.replay.stream.FramePublisher`), subscribes to the labels
and status (:class:`kdlabel.replay.listen.Listener`) and asks the control
socket for the counters.  One 41-marker subject: a shared CMU trial
(default cmu_02_05, 1,854 frames at 120 Hz) played forwards and backwards in
a loop (so that the trajectories stay continuous), rows shuffled, 1 %
occluded, no tracking ids.

1. Calibration: the stream runs in real time until the first ``labeling``
   message (calibration is wall-clock work in a background thread).
2. Two seconds of warm-up at 120 Hz.
3. Rate steps (``--rates``, default 120, 500, 1000, 2000, 4000, 8000 Hz):
   ``max(--step-s x rate, --min-frames)`` frames each, paced by the
   publisher at that rate (``t_capture_ns`` follows it; the recorded motion
   then plays faster than real time, which does not change the work per
   frame); after ``--max-failures`` consecutive steps that are not sustained
   the higher rates are skipped.  Then one step as fast as the daemon takes
   the frames.  Every step is waited for until its last labels arrived (or
   none came for 5 s), so a backlog never spills into the next step.

Per step: the daemon's own latency ``t_published_ns - t_received_ns``
(p50/p99/max, both stamped by the daemon), the end-to-end latency
``t_published_ns - t_capture_ns`` (queueing included: it grows without
bound when the daemon falls behind), the rate the labels actually came out
at, ``frames_dropped`` from the daemon's status (control socket, before and
after), frames missing or duplicated at the subscriber, and the daemon
process's CPU time (``/proc/<pid>/stat`` utime + stime) per frame -- all of
it, its worker process (calibrations and refits, ``worker_process``)
included, and its main thread alone (the event loop with the per-frame
labeling; the rest is ZeroMQ's I/O thread and the worker) -- and per wall
second (1.0 = one core busy).

A frame missing at the subscriber is located with the daemon's own counts over
its step (control socket): lost before the daemon (fewer taken in than sent),
inside it (taken in, not published, not counted as dropped) or after it
published (``missing_frames``, ``daemon_in``, ``daemon_out`` in the JSON).

A rate is *sustained* when no frame was dropped or lost, each was answered
exactly once, the labels came out at >= 95 % of the rate, and the
end-to-end p99 stayed under 1 s (no backlog growing through the step).

Targets (printed PASS/FAIL, never asserted):

* p99 of ``t_published - t_received`` <= 1 ms at 120 Hz;
* 2,000 Hz sustained with no frame lost.

Usage::

    python benchmarks/stream.py
    python benchmarks/stream.py --rates 120,2000 --step-s 3 --json out.json

Progress goes to stderr, the table to stdout; ``--json OUT.json`` also
writes every step and the environment.  Linux only (``/proc``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402

RATES_HZ = (120, 500, 1000, 2000, 4000, 8000)
DAEMON_P99_TARGET_MS = 1.0
SUSTAIN_TARGET_HZ = 2000
E2E_P99_LIMIT_MS = 1000.0
THROUGHPUT_FRACTION = 0.95
SUBJECT = "bench"
DRAIN_SILENCE_S = 5.0  # a step's labels are waited for until none came for this long
_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _log(text: str) -> None:
    sys.stderr.write(f"stream.py: {text}\n")
    sys.stderr.flush()


def _free_tcp_port() -> int:
    """A loopback port free right now (the daemon binds it a moment later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _children(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (the daemon's worker process for calibrations
    and refits, multiprocessing's resource tracker)."""
    parent: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii") as fh:
                text = fh.read()
        except OSError:
            continue
        parent[int(entry)] = int(text[text.rindex(")") + 2:].split()[1])
    found, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        found += kids
        todo += kids
    return found


def _tree_cpu_s(pid: int) -> float:
    """CPU seconds of the daemon and its live descendants (its worker process)."""
    total = _proc_cpu_s(pid)
    for child in _children(pid):
        try:
            total += _proc_cpu_s(child)
        except OSError:  # ended meanwhile
            pass
    return total


def _proc_cpu_s(pid: int, *, main_thread: bool = False) -> float:
    """utime + stime of a process (or of its main thread), seconds.

    ``/proc/<pid>/stat`` fields 14 and 15 (every thread, the finished ones
    included), or ``/proc/<pid>/task/<pid>/stat`` for the main thread alone
    (the event loop: decoding, labeling, encoding, sending).
    """
    path = f"/proc/{pid}/task/{pid}/stat" if main_thread else f"/proc/{pid}/stat"
    with open(path, encoding="ascii") as fh:
        text = fh.read()
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def _ping_pong(source, **perturbations):
    import numpy as np

    from kdlabel.replay.stream import FrameSource

    p = np.asarray(source.markers_mm)
    return FrameSource(np.concatenate([p, p[-2:0:-1]]), rate_hz=source.rate_hz,
                       names=source.names, labels=source.labels, **perturbations)


class _Control:
    """A REQ client of the daemon's control socket (every reply under a timeout)."""

    def __init__(self, ctx, endpoint: str) -> None:
        import zmq

        self._zmq = zmq
        self.ctx = ctx
        self.endpoint = endpoint
        self.sock = None

    def _open(self) -> None:
        sock = self.ctx.socket(self._zmq.REQ)
        sock.setsockopt(self._zmq.LINGER, 0)
        sock.connect(self.endpoint)
        self.sock = sock

    async def status(self, *, timeout_s: float = 10.0):
        from kdlabel.daemon.protocol import Status, decode_reply, encode_request

        if self.sock is None:
            self._open()
        await self.sock.send(encode_request(cmd="status"))
        try:
            reply = decode_reply(await asyncio.wait_for(self.sock.recv(), timeout_s))
        except TimeoutError:
            self.close()  # a REQ socket without its reply is stuck: start afresh next time
            raise
        if not reply.get("ok"):
            raise RuntimeError(f"status request failed: {reply}")
        return Status.from_dict(reply["status"])

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close(linger=0)
            self.sock = None


@contextlib.contextmanager
def _daemon_process(args: list[str], log_path: Path):
    """The daemon subprocess; SIGTERM (then SIGKILL) on exit."""
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=15)


async def _drain(log, target: int) -> bool:
    """Wait for ``target`` labels messages in all while they keep coming (a backlog drains
    at the daemon's pace); False when none arrived for :data:`DRAIN_SILENCE_S`."""
    while log.n_messages < target:
        before = log.n_messages
        if await log.wait_messages(target, timeout_s=DRAIN_SILENCE_S):
            return True
        if log.n_messages == before:
            return False
    return True


async def _measure_step(*, name, rate_hz, n_frames, max_rate, pub, feed, log, control, pid):
    from kdlabel.replay.demo_live import latency_summary_ms, stream_phase

    st0 = await control.status()
    cpu0, main0, t0 = _tree_cpu_s(pid), _proc_cpu_s(pid, main_thread=True), time.monotonic()
    start, messages0 = feed.position, log.n_messages
    stats = await stream_phase(pub, feed, rate_hz=rate_hz, max_rate=max_rate,
                               max_frames=n_frames)
    end = feed.position
    complete = await _drain(log, messages0 + stats.frames_sent)
    cpu1, main1, t1 = _tree_cpu_s(pid), _proc_cpu_s(pid, main_thread=True), time.monotonic()
    st1 = await control.status()
    check = log.frames_check(end, first=start)
    got = log.count[start:end] > 0
    daemon = log.daemon_ns[start:end][got]
    e2e = log.capture_ns[start:end][got]
    pub_ns = log.published_ns[start:end][got]
    span_s = (int(pub_ns.max()) - int(pub_ns.min())) / 1e9 if pub_ns.size > 1 else math.nan
    out_hz = (pub_ns.size - 1) / span_s if span_s and span_s > 0 else math.nan
    # At max rate the publisher's capture schedule runs ahead of the clock: no e2e latency.
    d, e = latency_summary_ms(daemon), latency_summary_ms(e2e[:0] if max_rate else e2e)
    states = {s for s in log.states_of(start, end) if s}
    dropped = st1.frames_dropped - st0.frames_dropped
    cpu_s = cpu1 - cpu0
    target = (rate_hz if not max_rate else math.nan)
    sustained = (check["ok"] and complete and dropped == 0
                 and (max_rate or out_hz >= THROUGHPUT_FRACTION * rate_hz)
                 and (max_rate or e["p99_ms"] <= E2E_P99_LIMIT_MS))
    return {
        "step": name, "target_hz": target, "frames": stats.frames_sent,
        "sent_hz": stats.effective_rate_hz, "labels_hz": out_hz,
        "daemon_p50_ms": d["p50_ms"], "daemon_p99_ms": d["p99_ms"], "daemon_max_ms": d["max_ms"],
        "e2e_p50_ms": e["p50_ms"], "e2e_p99_ms": e["p99_ms"], "e2e_max_ms": e["max_ms"],
        "dropped": dropped, "missing": check["n_missing"], "duplicated": check["n_duplicated"],
        "missing_frames": list(check["missing"])[:10],
        # Where a frame the subscriber never saw was lost: the daemon's own counts over the step.
        "daemon_in": st1.frames_in - st0.frames_in, "daemon_out": st1.frames_out - st0.frames_out,
        "publisher_waits": stats.send_waits, "publisher_max_lag_ms": 1e3 * stats.max_lag_s,
        "cpu_ms_per_frame": 1e3 * cpu_s / max(stats.frames_sent, 1),
        "cpu_main_ms_per_frame": 1e3 * (main1 - main0) / max(stats.frames_sent, 1),
        "cpu_per_wall_s": cpu_s / max(t1 - t0, 1e-9), "wall_s": t1 - t0,
        "states": sorted(states), "sustained": bool(sustained),
        "bad_messages": st1.bad_messages_total - st0.bad_messages_total,
    }


async def _run(args) -> dict:
    import zmq.asyncio

    from kdlabel.replay.demo_live import FrameFeed, LabelsLog, listening
    from kdlabel.replay.stream import FramePublisher, FrameSource

    trial_path = _common.shared_file(f"{args.trial}.c3d")
    plain = FrameSource.from_c3d(trial_path)
    source = _ping_pong(plain, occlude=args.occlude, seed=args.seed)
    feed = FrameFeed(source, cached_passes=3)
    log = LabelsLog()
    ctx = zmq.asyncio.Context()
    result: dict = {"trial": args.trial, "n_markers": plain.n_markers,
                    "source_rate_hz": plain.rate_hz, "steps": [], "skipped": []}
    try:
        with tempfile.TemporaryDirectory(prefix="kdlabel-bench-") as tmp:
            async with FramePublisher(endpoint="tcp://127.0.0.1:*", context=ctx,
                                      linger_s=0.0) as pub:
                output = f"tcp://127.0.0.1:{_free_tcp_port()}"
                control_ep = f"tcp://127.0.0.1:{_free_tcp_port()}"
                cmd = [sys.executable, "-m", "kdlabel.daemon.daemon_cli", "--model", "cmu41",
                       "--subject", SUBJECT, "--input", pub.endpoint, "--output", output,
                       "--control", control_ep, "--state-dir", str(Path(tmp) / "state"),
                       "--status-interval-s", "0.5", "--log-level", "INFO"]
                if not args.worker_process:
                    cmd.append("--no-worker-process")
                log_path = Path(tmp) / "daemon.log"
                with _daemon_process(cmd, log_path) as proc:
                    control = _Control(ctx, control_ep)
                    try:
                        _log(f"daemon pid {proc.pid}: waiting for its subscription")
                        await pub.wait_for_subscriber(timeout_s=120.0)
                        async with listening(output, log, subject=SUBJECT,
                                             status_timeout_s=20.0):
                            result["daemon"] = await _session(
                                args, pub=pub, feed=feed, log=log, control=control,
                                pid=proc.pid, result=result)
                    finally:
                        control.close()
                        if proc.poll() is not None:
                            _log(f"the daemon exited with status {proc.returncode}")
                    tail = log_path.read_text(errors="replace").splitlines()[-15:]
                    result["daemon_log_tail"] = tail
    finally:
        ctx.term()
    return result


async def _session(args, *, pub, feed, log, control, pid, result) -> dict:
    from kdlabel.replay.demo_live import stream_phase, stream_until_labeling

    t0 = time.monotonic()
    _log("calibrating: streaming in real time until the first labeling message")
    await stream_until_labeling(pub, feed, log, timeout_s=args.calibration_timeout_s,
                                task_name="kdlabel-bench-calibration-watch")
    first = log.first_labeling_frame
    result["calibration"] = {
        "first_labeling_frame": first,
        "stream_s": first / feed.rate_hz if first is not None else None,
        "wall_s": time.monotonic() - t0,
    }
    if first is None:
        _log(f"no calibration within {args.calibration_timeout_s:g} s; stopping")
        return {"calibrated": False}
    _log(f"calibrated at frame {first} ({first / feed.rate_hz:.1f} s of stream); warm-up")
    await stream_phase(pub, feed, speed=1.0, max_frames=int(2 * feed.rate_hz))
    failures = 0
    for rate in args.rates:
        if failures >= args.max_failures:
            _log(f"step {rate:g} Hz skipped ({failures} slower rates not sustained)")
            result["skipped"].append(rate)
            continue
        n = max(int(args.step_s * rate), args.min_frames)
        _log(f"step {rate:g} Hz: {n} frames")
        step = await _measure_step(name=f"{rate:g} Hz", rate_hz=float(rate), n_frames=n,
                                   max_rate=False, pub=pub, feed=feed, log=log,
                                   control=control, pid=pid)
        result["steps"].append(step)
        failures = 0 if step["sustained"] else failures + 1
    n = args.max_rate_frames
    _log(f"step max rate: {n} frames")
    result["steps"].append(await _measure_step(
        name="max rate", rate_hz=feed.rate_hz, n_frames=n, max_rate=True, pub=pub, feed=feed,
        log=log, control=control, pid=pid))
    final = await control.status()
    return {"calibrated": True, "final_state": final.state,
            "frames_in": final.frames_in, "frames_out": final.frames_out,
            "frames_dropped": final.frames_dropped,
            "drift_events": len(final.drift_events)}


def _fmt(v, spec: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def _table(result: dict) -> str:
    cols = [("step", "step", "s"), ("frames", "frames", "d"), ("sent Hz", "sent_hz", ".0f"),
            ("labels Hz", "labels_hz", ".0f"), ("p50 ms", "daemon_p50_ms", ".3f"),
            ("p99 ms", "daemon_p99_ms", ".3f"), ("max ms", "daemon_max_ms", ".2f"),
            ("e2e p99 ms", "e2e_p99_ms", ".2f"), ("dropped", "dropped", "d"),
            ("missing", "missing", "d"), ("dup", "duplicated", "d"),
            ("cpu ms/frame", "cpu_ms_per_frame", ".3f"),
            ("main thread", "cpu_main_ms_per_frame", ".3f"), ("cpu/s", "cpu_per_wall_s", ".2f"),
            ("sustained", "sustained", "")]
    rows = [[c[0] for c in cols]]
    for st in result["steps"]:
        row = []
        for _, key, spec in cols:
            v = st.get(key)
            row.append(("yes" if v else "NO") if key == "sustained" else _fmt(v, spec))
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(cols))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _verdicts(result: dict) -> list[str]:
    steps = {st["step"]: st for st in result["steps"]}
    out = []
    s120 = steps.get("120 Hz")
    if s120 is not None:
        p99 = s120["daemon_p99_ms"]
        ok = math.isfinite(p99) and p99 <= DAEMON_P99_TARGET_MS
        out.append(f"{'PASS' if ok else 'FAIL'}  p99 t_published - t_received at 120 Hz: "
                   f"{_fmt(p99, '.3f')} ms (target <= {DAEMON_P99_TARGET_MS:g} ms)")
    else:
        out.append("FAIL  p99 at 120 Hz: not measured (120 not in --rates)")
    s2k = steps.get(f"{SUSTAIN_TARGET_HZ:g} Hz")
    if s2k is not None:
        lost = s2k["dropped"] + s2k["missing"]
        out.append(f"{'PASS' if s2k['sustained'] else 'FAIL'}  {SUSTAIN_TARGET_HZ} Hz sustained: "
                   f"{lost} frames lost, labels at {_fmt(s2k['labels_hz'], '.0f')} Hz, e2e p99 "
                   f"{_fmt(s2k['e2e_p99_ms'], '.1f')} ms")
    else:
        out.append(f"FAIL  {SUSTAIN_TARGET_HZ} Hz: not measured")
    paced = [st for st in result["steps"] if st["step"] != "max rate"]
    best = None
    for st in paced:  # the highest rate of an unbroken run of sustained steps from the lowest
        if not st["sustained"]:
            break
        best = st["target_hz"]
    skipped = result.get("skipped") or []
    tried = ", ".join(st["step"] for st in paced)
    out.append(f"      highest rate sustained with zero drops: "
               f"{'none' if best is None else f'{best:g} Hz'} (steps {tried}"
               + (f"; skipped {', '.join(f'{r:g} Hz' for r in skipped)}" if skipped else "")
               + ")")
    for st in result["steps"]:
        if st["missing"]:
            side = ("before the daemon (it took in fewer than were sent)" if st["daemon_in"] < st["frames"]
                    else "after the daemon published" if st["daemon_out"] >= st["frames"]
                    else "inside the daemon (taken in, not published, not counted as dropped)")
            out.append(f"      step {st['step']}: {st['missing']} frame(s) missing at the subscriber "
                       f"(frames {st['missing_frames']}): the daemon took in {st['daemon_in']} and "
                       f"published {st['daemon_out']} of {st['frames']} sent: lost {side}")
    mx = steps.get("max rate")
    if mx is not None:
        out.append(f"      as fast as it goes: {_fmt(mx['labels_hz'], '.0f')} labels/s, "
                   f"{_fmt(mx['cpu_ms_per_frame'], '.3f')} ms CPU/frame, lost "
                   f"{mx['dropped'] + mx['missing']}")
    return out


def _rates(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated rates in Hz, got {text!r}")
    if not vals or any(not (math.isfinite(v) and v > 0) for v in vals):
        raise argparse.ArgumentTypeError(f"expected rates > 0, got {text!r}")
    return sorted(vals)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trial", default=_common.REFERENCE_TRIAL,
                        help="shared CMU trial, 41 markers (default: cmu_02_05)")
    parser.add_argument("--rates", type=_rates, default=list(RATES_HZ), metavar="HZ,HZ,...",
                        help="rate steps (default: 120,500,1000,2000,4000,8000)")
    parser.add_argument("--step-s", type=float, default=5.0, metavar="S",
                        help="seconds of stream per step (default: 5)")
    parser.add_argument("--min-frames", type=int, default=1200, metavar="N",
                        help="fewest frames per step (default: 1200)")
    parser.add_argument("--max-failures", type=int, default=2, metavar="N",
                        help="skip the higher rates after N consecutive steps not sustained "
                        "(default: 2)")
    parser.add_argument("--max-rate-frames", type=int, default=6000, metavar="N",
                        help="frames of the final as-fast-as-possible step (default: 6000)")
    parser.add_argument("--occlude", type=float, default=0.01, metavar="P",
                        help="occluded fraction of the marker samples (default: 0.01)")
    parser.add_argument("--seed", type=int, default=0, help="row order and occlusions")
    parser.add_argument("--calibration-timeout-s", type=float, default=180.0, metavar="S",
                        help="give up when not calibrated after this long (default: 180)")
    parser.add_argument("--worker-process", action=argparse.BooleanOptionalAction, default=True,
                        help="the daemon's worker_process setting (default: yes, as the daemon)")
    parser.add_argument("--json", metavar="OUT.json", help="also write every step as JSON")
    args = parser.parse_args(argv)
    if not sys.platform.startswith("linux"):
        raise SystemExit("stream.py reads /proc/<pid>/stat: Linux only")
    _common.quiet_engine_warnings()
    t = time.monotonic()
    result = asyncio.run(_run(args))
    result["wall_s"] = time.monotonic() - t
    result["environment"] = _common.environment()
    cal = result.get("calibration", {})
    print(f"kdlabel daemon, one {result['n_markers']}-marker subject ({args.trial} "
          f"forwards and backwards, {100 * args.occlude:g} % occluded, rows shuffled, no ids); "
          f"daemon in a subprocess, publisher and listener here, loopback TCP")
    if cal.get("first_labeling_frame") is not None:
        print(f"calibration: labeling from frame {cal['first_labeling_frame']} "
              f"({cal['stream_s']:.1f} s of stream at real time)")
    else:
        print("calibration: did not complete; no steps measured")
    if result["steps"]:
        print(_table(result))
        print()
        print("\n".join(_verdicts(result)))
    d = result.get("daemon") or {}
    if d.get("calibrated"):
        print(f"daemon totals: in {d['frames_in']} out {d['frames_out']} dropped "
              f"{d['frames_dropped']}, {d['drift_events']} drift events, final state "
              f"{d['final_state']}; load average {result['environment']['load_average']}")
    if args.json:
        _common.write_json(args.json, result)
        _log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
