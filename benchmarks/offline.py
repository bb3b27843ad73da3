#!/usr/bin/env python3
"""Offline labeling speed on the shared real trials, against ezc3d I/O.

For every trial of the accuracy requirements, in two variants

* ``recorded``: the shared file as it is (``label_file`` never uses its labels);
* ``fragmented``: every point column cut into fragments of 0.5-3 s with
  gaps of at most 0.2 s, columns shuffled, labels replaced by ``*k``,
  written to a temporary C3D (declared model outputs -- angles, forces --
  left out, as label_file leaves them out of a recorded file; no analogs;
  see ``_common.write_unlabeled_copy``),

this runs ``kdlabel.replay.offline.label_file`` (the code behind
``kdlabel label``) ``--repeat`` times and prints the median wall time of
every stage (read, model load, prepare, calibration statistics, clustering,
matching, labeling, write, other), the end-to-end total, frames per second,
and -- in the same repeat, on the same input and output files -- what ezc3d
alone takes to read that input (``ezc3d.c3d(path)``) and to write that
output (an ``ezc3d.c3d`` object of the output file, ``.write(tmp)``), and
the ratio end-to-end / (ezc3d read + write) (median of the per-repeat
ratios).

Targets (printed PASS/FAIL, never asserted):

* labeling itself (end-to-end minus read and write) of cmu_02_05 (1,854
  frames, 41 markers) under 0.5 s (the requirement names a 1,500-frame
  41-marker trial: ``--frames 1500`` labels the first 1,500 frames of every
  trial, so the reference trial is exactly that size);
* calibration statistics under 100 ms;
* end to end within 1.5x of ezc3d read + write.

Usage::

    python benchmarks/offline.py                   # 11 trials x 2 variants, median of 3
    python benchmarks/offline.py --quick           # 1 repeat, cmu_02_05 + vicon_PLB4_walk
    python benchmarks/offline.py --trials cmu_02_05 --repeat 5 --json out.json
    python benchmarks/offline.py --trials cmu_02_05 --frames 1500   # the target's trial size
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402
from _common import median  # noqa: E402

#: Stages of label_file's report, in print order (engine stages between model and write).
STAGES = ("read", "model", "prepare", "calibration", "clustering", "matching", "labeling", "write")
VARIANTS = ("recorded", "fragmented")

LABEL_TARGET_S = 0.5
CALIBRATION_TARGET_S = 0.100
RATIO_TARGET = 1.5


def _ezc3d_read(path: str) -> tuple[float, object]:
    import ezc3d

    t = time.perf_counter()
    c = ezc3d.c3d(path)
    return time.perf_counter() - t, c


def _ezc3d_write(out_path: str, tmp_path: str) -> float:
    """Seconds ezc3d takes to write an ezc3d object of ``out_path`` (read untimed)."""
    import ezc3d

    c = ezc3d.c3d(out_path)
    t = time.perf_counter()
    c.write(tmp_path)
    dt = time.perf_counter() - t
    os.remove(tmp_path)
    return dt


def run_one(in_path: str, out_path: str, ez_tmp: str, *, model_spec: str, method: str) -> dict:
    """One repeat: ezc3d read of the input, label_file, ezc3d write of its output."""
    from kdlabel.replay.offline import label_file

    ez_read, _ = _ezc3d_read(in_path)
    t = time.perf_counter()
    report = label_file(in_path, model_spec=model_spec, out_path=out_path, method=method)
    wall = time.perf_counter() - t
    ez_write = _ezc3d_write(out_path, ez_tmp)
    tim = dict(report["timings_s"])
    known = sum(tim.get(s, 0.0) for s in STAGES)
    tim["other"] = max(0.0, wall - known)
    tim["total"] = wall
    tim["label_only"] = wall - tim.get("read", 0.0) - tim.get("write", 0.0)
    return {
        "timings_s": tim,
        "ezc3d_read_s": ez_read,
        "ezc3d_write_s": ez_write,
        "ratio": wall / (ez_read + ez_write) if ez_read + ez_write > 0 else float("nan"),
        "n_markers_found": report["n_markers_found"],
        "n_labeled_marker_frames": report["n_labeled_marker_frames"],
        "n_unidentified_points": report["n_unidentified_points"],
        "info": {k: v for k, v in report["info"].items() if k not in ("clusters",)},
    }


def summarize(runs: list[dict], *, n_frames: int) -> dict:
    keys = list(STAGES) + ["other", "total", "label_only"]
    med = {k: median([r["timings_s"].get(k) for r in runs]) for k in keys}
    ez_r = median([r["ezc3d_read_s"] for r in runs])
    ez_w = median([r["ezc3d_write_s"] for r in runs])
    return {
        "median_s": med,
        "ezc3d_read_s": ez_r,
        "ezc3d_write_s": ez_w,
        "ratio": median([r["ratio"] for r in runs]),
        "fps_end_to_end": n_frames / med["total"] if med["total"] > 0 else None,
        "fps_labeling": n_frames / med["label_only"] if med["label_only"] > 0 else None,
    }


def targets(name: str, s: dict) -> dict:
    med = s["median_s"]
    out = {}
    if name == _common.REFERENCE_TRIAL:
        out["label<0.5s"] = med["label_only"] < LABEL_TARGET_S
    if med["calibration"] == med["calibration"]:  # not NaN (similarity-kdtree has none)
        out["calib<100ms"] = med["calibration"] < CALIBRATION_TARGET_S
    out["e2e<=1.5x"] = s["ratio"] <= RATIO_TARGET
    return out


def _fmt(x, width=7, digits=3) -> str:
    if x is None or x != x:
        return f"{'-':>{width}}"
    return f"{x:>{width}.{digits}f}"


HEAD_COLS = ("read", "model", "prep", "calib", "clust", "match", "label", "write", "other",
             "total", "fps", "lfps", "ez_rd", "ez_wr", "ratio")


def header() -> str:
    h = f"{'trial':<20} {'variant':<10} {'frames':>6} {'cols':>5} " + " ".join(
        f"{c:>7}" for c in HEAD_COLS)
    return h + "  targets"


def row(name: str, variant: str, n_frames: int, n_cols: int, s: dict | None, error: str | None) -> str:
    lead = f"{name:<20} {variant:<10} {n_frames:>6} {n_cols:>5} "
    if s is None:
        return lead + f"ERROR: {error}"
    med = s["median_s"]
    cells = [_fmt(med[k]) for k in ("read", "model", "prepare", "calibration", "clustering",
                                    "matching", "labeling", "write", "other", "total")]
    cells += [_fmt(s["fps_end_to_end"], digits=0), _fmt(s["fps_labeling"], digits=0),
              _fmt(s["ezc3d_read_s"]), _fmt(s["ezc3d_write_s"]), _fmt(s["ratio"], digits=1)]
    tg = "  ".join(f"{k} {'PASS' if ok else 'FAIL'}" for k, ok in s["targets"].items())
    return lead + " ".join(cells) + "  " + tg


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=None, help="repeats per trial and variant; "
                    "medians are printed (default 3, 1 with --quick)")
    ap.add_argument("--trials", help="comma-separated trial names (default: all 8)")
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help="comma-separated: recorded, fragmented (default both)")
    ap.add_argument("--quick", action="store_true",
                    help="1 repeat, 2 trials (cmu_02_05, vicon_PLB4_walk) unless --trials/--repeat given")
    ap.add_argument("--method", default="local-kdtree",
                    choices=("local-kdtree", "similarity-kdtree"))
    ap.add_argument("--seed", type=int, default=0, help="fragmentation/shuffle seed (default 0)")
    ap.add_argument("--frames", type=int, default=None, metavar="N",
                    help="label only the first N frames of every trial (both variants are then "
                         "written to a temporary C3D first; default: whole trials)")
    ap.add_argument("--json", metavar="OUT.json", help="also write all samples and medians as JSON")
    ap.add_argument("--keep", metavar="DIR", help="write the temporary files to DIR and keep them")
    args = ap.parse_args(argv)
    repeat = args.repeat if args.repeat is not None else (1 if args.quick else 3)
    if repeat < 1:
        ap.error("--repeat must be >= 1")
    if args.frames is not None and args.frames < 10:
        ap.error(f"--frames: expected at least 10 frames, got {args.frames}")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        ap.error(f"--variants: unknown {', '.join(bad)}")
    trials = _common.select_trials(args.trials, quick=args.quick)
    _common.quiet_engine_warnings()

    from kdlabel.replay.c3dio import read_c3d

    with _common.work_dir(args.keep, prefix="kdlabel-bench-offline-") as work:
        t = time.perf_counter()
        models = _common.prepare_models(work, {tr.model for tr in trials})
        model_s = time.perf_counter() - t
        env = _common.environment()
        print(f"# kdlabel offline benchmark: method {args.method}, median of {repeat} repeat(s)"
              f"{f', first {args.frames} frames of every trial' if args.frames else ''}; "
              f"{env['cpu_count']} CPUs, load average {', '.join(f'{x:.2f}' for x in env['load_average'] or [])}; "
              f"git {env['git_commit']}{' (engine/replay/daemon modified)' if env['engine_replay_daemon_modified'] else ''}")
        for key, m in models.items():
            print(f"# model {key}: {m['how']}")
        print(f"# models prepared in {model_s:.1f} s (not in the timings)")
        print("# seconds per stage (median); fps = frames / total, lfps = frames / (total - read - write);")
        print("# ez_rd / ez_wr = ezc3d alone reading the input / writing the output; ratio = total / (ez_rd + ez_wr)")
        print(header(), flush=True)

        results = []
        jobs = [(tr, v) for tr in trials for v in variants]
        for i, (tr, variant) in enumerate(jobs, 1):
            src = str(_common.shared_file(tr.file))
            entry = {"trial": tr.name, "variant": variant, "model": models[tr.model]["how"],
                     "method": args.method, "runs": []}
            error = None
            n_frames = n_cols = 0
            try:
                trial = read_c3d(src)
                cropped = args.frames is not None and trial.n_frames > args.frames
                if cropped:
                    trial = _common.first_frames(trial, args.frames)
                n_frames = trial.n_frames
                if variant == "recorded" and not cropped:
                    in_path, n_cols = src, trial.n_points
                elif variant == "recorded":
                    in_path = os.path.join(work, f"{tr.name}_first{args.frames}.c3d")
                    n_cols = _common.write_labeled_copy(trial, in_path)
                else:
                    in_path = os.path.join(work, f"{tr.name}_fragmented.c3d")
                    info = _common.write_unlabeled_copy(
                        trial, in_path, rng=_common.trial_rng(args.seed, tr.name, variant),
                        fragmented=True)
                    n_cols = info["n_columns"]
                    entry["unlabeled_copy"] = {k: v for k, v in info.items() if k != "source_column"}
                del trial
                out_path = os.path.join(work, f"{tr.name}_{variant}_labeled.c3d")
                ez_tmp = os.path.join(work, f"{tr.name}_{variant}_ezc3d.c3d")
                _ezc3d_read(in_path)  # page cache warm-up for both readers (untimed)
                for r in range(repeat):
                    t = time.perf_counter()
                    entry["runs"].append(run_one(in_path, out_path, ez_tmp,
                                                 model_spec=models[tr.model]["spec"],
                                                 method=args.method))
                    print(f"  [{i}/{len(jobs)}] {tr.name} {variant} repeat {r + 1}/{repeat}: "
                          f"{time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True)
            except Exception as exc:  # noqa: BLE001 - a benchmark reports and goes on
                error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
            entry.update(n_frames=n_frames, n_columns=n_cols)
            summary = None
            if entry["runs"] and error is None:
                summary = summarize(entry["runs"], n_frames=n_frames)
                summary["targets"] = targets(tr.name, summary)
                entry["summary"] = summary
            entry["error"] = error
            results.append(entry)
            print(row(tr.name, variant, n_frames, n_cols, summary, error), flush=True)

        ok = [e for e in results if e.get("summary")]
        n_pass = sum(v for e in ok for v in e["summary"]["targets"].values())
        n_all = sum(len(e["summary"]["targets"]) for e in ok)
        print(f"# targets: {n_pass}/{n_all} PASS"
              + (f"; {len(results) - len(ok)} run(s) failed" if len(ok) < len(results) else ""))
        if args.json:
            _common.write_json(args.json, {
                "benchmark": "offline", "repeat": repeat, "method": args.method,
                "seed": args.seed, "frames": args.frames, "environment": env, "models": models,
                "targets": {"label_only_s": LABEL_TARGET_S, "calibration_s": CALIBRATION_TARGET_S,
                            "ratio": RATIO_TARGET, "reference_trial": _common.REFERENCE_TRIAL},
                "results": results})
            print(f"# wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
