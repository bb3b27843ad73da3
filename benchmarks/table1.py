#!/usr/bin/env python3
"""The paper's Table 1 on the shared real trials: labeled frames, ours vs the similarity k-d tree.

For every trial (the CMU trials, the PiG trials, PLB4 walk, the Qualisys AUC walk, the Vicon
squat and the athlete with a barbell) the labeler is
given an unlabeled copy of the recorded trial, written to a temporary C3D:
labels replaced by ``*0 .. *n``, point columns shuffled, declared model
outputs (angles, forces ...) left out (``_common.write_unlabeled_copy``);
with ``--fragmented`` also a copy whose columns are first cut into
fragments of 0.5-3 s with gaps of at most 0.2 s. Each copy is labeled with
``kdlabel.replay.offline.label_file`` by our method (``local-kdtree``) and
by the per-frame similarity k-d tree baseline (``similarity-kdtree``), and
the output is scored against the original labeled file with
``kdlabel.replay.evaluate.evaluate_files`` (markers matched by name through
the model's marker set; positions within 0.5 mm):

* labeled frames: fully-correct frames -- every truth marker present in the
  frame labeled correctly and nothing falsely labeled;
* correct %: correct marker-frames / truth marker-frames (the marker-frames
  present in what the labeler was given: a fragmented copy's gaps hold no
  point to label and are not counted);
* false %: false marker-frames (a label where the truth has none, or at
  another point) / truth marker-frames; in parentheses the part of them
  whose point is, in the truth file, not a marker of the set (an unlabeled
  track ``*37`` ..., a duplicate such as ``RWRB-1``, a virtual point): on an
  unlabeled track the label may be right and the truth file incomplete.

Models are those of ``offline.py``: the cmu41 model built from cmu_02_05
(so cmu_02_05 is labeled with a model of its own subject), the built-in
``pig``, and the PLB4 model built from vicon_PLB4_static with
``examples/markersets/plb4.toml``, and the AUC model built from qtm_auc_static
with ``examples/markersets/auc23.toml``, and the vicon53 and athlete68 models built
from their trials themselves; ``--builtin`` uses the built-in ``cmu41`` for the CMU
trials (the others have no built-in model: still the built ones).

Usage::

    python benchmarks/table1.py                     # text table
    python benchmarks/table1.py --markdown          # Markdown, for the README
    python benchmarks/table1.py --fragmented --json table1.json
    python benchmarks/table1.py --trials cmu_02_05,vicon_PLB4_walk --builtin
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common  # noqa: E402

METHODS = (("local-kdtree", "ours"), ("similarity-kdtree", "sim"))


def evaluate_one(copy_path: str, truth_path: str, out_path: str, *, model_spec: str,
                 method: str) -> dict:
    from kdlabel.replay.evaluate import evaluate_files
    from kdlabel.replay.modelio import load_model
    from kdlabel.replay.offline import label_file

    t = time.perf_counter()
    report = label_file(copy_path, model_spec=model_spec, out_path=out_path, method=method)
    wall = time.perf_counter() - t
    ms = load_model(model_spec).marker_set
    ev = evaluate_files(out_path, truth_path=truth_path, marker_set=ms)
    d = ev.to_dict()
    false_unlabeled = false_on_unlabeled(out_path, truth_path, ms, tolerance_mm=ev.tolerance_mm)
    return {
        "n_frames": ev.n_frames,
        "labeled_frames": ev.n_fully_correct_frames,
        "labeled_frames_fraction": ev.fully_correct_fraction,
        "correct_fraction": ev.correct_fraction,
        "missed_fraction": ev.missed_fraction,
        "false_fraction": ev.false_fraction,
        "false_on_unlabeled_marker_frames": false_unlabeled,
        "false_on_unlabeled_fraction": (false_unlabeled / ev.total_truth if ev.total_truth
                                        else float("nan")),
        "truth_marker_frames": ev.total_truth,
        "n_truth_markers": int((ev.n_truth > 0).sum()),
        "n_model_markers": len(ev.markers),
        "markers_absent_from_truth": d["info"]["markers_absent_from_truth"],
        "per_marker": d["markers"],
        "seconds_end_to_end": wall,
        "timings_s": report["timings_s"],
    }


def false_on_unlabeled(out_path: str, truth_path: str, ms, *, tolerance_mm: float) -> int:
    """Labeled marker-frames of OUT whose point is, in the truth file, not a marker of ``ms``.

    That is an unlabeled track (``*37`` ...), a duplicate (``RWRB-1``) or a
    virtual/model point: such a label counts as false, but on an unlabeled
    track it may well be the marker, only never labeled in the truth file.
    Frames are aligned by absolute index as in ``evaluate_files``.
    """
    import numpy as np

    from kdlabel.replay.c3dio import read_c3d

    out, truth = read_c3d(out_path), read_c3d(truth_path)
    start = max(out.first_frame, truth.first_frame)
    stop = min(out.first_frame + out.n_frames, truth.first_frame + truth.n_frames)
    if stop <= start:
        return 0
    o = out.points_mm[start - out.first_frame:stop - out.first_frame]
    t = truth.points_mm[start - truth.first_frame:stop - truth.first_frame]
    labeled = [j for j, n in enumerate(out.names) if n and not n.startswith("*")
               and ms.canonical(n) is not None]
    other = [j for j, n in enumerate(truth.names)
             if not truth.is_model_output[j] and (not n or ms.canonical(n) is None)]
    if not labeled or not other:
        return 0
    ol = o[:, labeled]  # (F, K, 3)
    hit = np.zeros(ol.shape[:2], dtype=bool)
    for j in other:  # few hundred columns at most: (F, K) per column
        d = np.linalg.norm(ol - t[:, j][:, None, :], axis=2)
        hit |= d <= tolerance_mm  # NaN compares False
    return int(hit.sum())


def _pct(x) -> str:
    return "-" if x is None or x != x else f"{100.0 * x:.1f}"


def _frames(r: dict | None) -> str:
    if r is None:
        return "error"
    return f"{r['labeled_frames']} ({_pct(r['labeled_frames_fraction'])} %)"


def table_rows(results: list[dict], *, show_variant: bool) -> tuple[list[str], list[list[str]]]:
    head = (["trial"] + (["input"] if show_variant else []) + ["frames", "markers"]
            + [f"{tag}: {col}" for _, tag in METHODS
               for col in ("labeled frames", "correct %", "false % (unlab.)", "s")])
    rows = []
    totals = {v: {"frames": 0, **{m: 0 for m, _ in METHODS}} for v in ("recorded", "fragmented")}
    for e in results:
        r0 = next((e["methods"].get(m) for m, _ in METHODS if e["methods"].get(m)), None)
        markers = f"{r0['n_truth_markers']}/{r0['n_model_markers']}" if r0 else "-"
        row = [e["trial"]] + ([e["variant"]] if show_variant else []) + [str(e["n_frames"]), markers]
        tot = totals[e["variant"]]
        tot["frames"] += e["n_frames"]
        for m, _ in METHODS:
            r = e["methods"].get(m)
            if r is None:
                row += [f"error: {e['errors'].get(m, '?')}", "-", "-", "-"]
                continue
            tot[m] += r["labeled_frames"]
            row += [_frames(r), _pct(r["correct_fraction"]),
                    f"{_pct(r['false_fraction'])} ({_pct(r['false_on_unlabeled_fraction'])})",
                    f"{r['seconds_end_to_end']:.1f}"]
        rows.append(row)
    for v, tot in totals.items():
        if not tot["frames"]:
            continue
        row = ["all"] + ([v] if show_variant else []) + [str(tot["frames"]), ""]
        for m, _ in METHODS:
            row += [f"{tot[m]} ({_pct(tot[m] / tot['frames'])} %)", "", "", ""]
        rows.append(row)
    return head, rows


def format_text(head: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(head[i]), *(len(r[i]) for r in rows)) for i in range(len(head))]
    line = lambda cells: "  ".join(  # noqa: E731
        c.ljust(w) if i == 0 or (len(head) > 1 and head[i] == "input") else c.rjust(w)
        for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(r) for r in rows])


def format_markdown(head: list[str], rows: list[list[str]]) -> str:
    align = ["---" if h in ("trial", "input") else "---:" for h in head]
    out = ["| " + " | ".join(head) + " |", "| " + " | ".join(align) + " |"]
    out += ["| " + " | ".join(c if c else " " for c in r) + " |" for r in rows]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", help="comma-separated trial names (default: all 8)")
    ap.add_argument("--fragmented", action="store_true",
                    help="also label a fragmented copy of every trial (extra rows)")
    ap.add_argument("--builtin", action="store_true",
                    help="built-in cmu41 template for the CMU trials instead of the model built "
                         "from cmu_02_05")
    ap.add_argument("--markdown", action="store_true", help="print a Markdown table")
    ap.add_argument("--json", metavar="OUT.json", help="also write the results (per marker) as JSON")
    ap.add_argument("--seed", type=int, default=0, help="shuffle/fragmentation seed (default 0)")
    ap.add_argument("--keep", metavar="DIR", help="write the temporary files to DIR and keep them")
    args = ap.parse_args(argv)
    trials = _common.select_trials(args.trials)
    variants = ["recorded"] + (["fragmented"] if args.fragmented else [])
    _common.quiet_engine_warnings()

    from kdlabel.replay.c3dio import read_c3d

    with _common.work_dir(args.keep, prefix="kdlabel-bench-table1-") as work:
        models = _common.prepare_models(work, {t.model for t in trials}, builtin=args.builtin)
        env = _common.environment()
        results = []
        jobs = [(t, v) for t in trials for v in variants]
        for i, (tr, variant) in enumerate(jobs, 1):
            truth_path = str(_common.shared_file(tr.file))
            entry = {"trial": tr.name, "variant": variant, "model": models[tr.model]["how"],
                     "methods": {}, "errors": {}, "n_frames": 0}
            try:
                trial = read_c3d(truth_path)
                entry["n_frames"] = trial.n_frames
                copy_path = os.path.join(work, f"{tr.name}_{variant}_unlabeled.c3d")
                info = _common.write_unlabeled_copy(
                    trial, copy_path, rng=_common.trial_rng(args.seed, tr.name, variant),
                    fragmented=variant == "fragmented",
                    truth_out_path=os.path.join(work, f"{tr.name}_{variant}_truth.c3d"))
                entry["n_columns"] = info["n_columns"]
                truth_path = info["truth_path"]
                del trial
            except Exception as exc:  # noqa: BLE001
                entry["errors"] = {m: f"{type(exc).__name__}: {exc}" for m, _ in METHODS}
                results.append(entry)
                continue
            for method, tag in METHODS:
                t = time.perf_counter()
                try:
                    entry["methods"][method] = evaluate_one(
                        copy_path, truth_path, os.path.join(work, f"{tr.name}_{variant}_{tag}.c3d"),
                        model_spec=models[tr.model]["spec"], method=method)
                except Exception as exc:  # noqa: BLE001 - a benchmark reports and goes on
                    entry["errors"][method] = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
                print(f"  [{i}/{len(jobs)}] {tr.name} {variant} {method}: "
                      f"{time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True)
            results.append(entry)

        head, rows = table_rows(results, show_variant=args.fragmented)
        cmu_how = models.get("cmu", {}).get("how")
        print(f"# Table 1 on the shared trials: labels stripped, columns shuffled"
              f"{' (and fragmented 0.5-3 s, gaps <= 0.2 s)' if args.fragmented else ''}; "
              f"models: " + "; ".join(f"{k}: {m['how']}" for k, m in models.items()))
        print("# labeled frames = fully-correct frames; correct % / false % of truth marker-frames; "
              "(unlab.) = false on points the truth file leaves unlabeled or not in the set; "
              "markers = truth markers / model markers; s = label_file end to end"
              + ("" if cmu_how is None or args.builtin else
                 "; cmu_02_05 is labeled with the model built from itself"))
        print(format_markdown(head, rows) if args.markdown else format_text(head, rows))
        errors = [(e["trial"], e["variant"], m, msg) for e in results for m, msg in e["errors"].items()]
        for trial, variant, m, msg in errors:
            print(f"# ERROR {trial} {variant} {m}: {msg}")
        if args.json:
            _common.write_json(args.json, {
                "benchmark": "table1", "seed": args.seed, "builtin": args.builtin,
                "environment": env, "models": models, "results": results})
            print(f"# wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
