"""The ``kdlabel`` command: one console script, one sub-command per job.

::

    kdlabel model build TRIAL.c3d --marker-set cmu41|pig|SET.toml -o model.json
    kdlabel model show MODEL
    kdlabel label IN.c3d -m MODEL -o OUT.c3d [--method ...] [--report r.json]
    kdlabel label A.c3d B.c3d ... -m MODEL -o FOLDER [--jobs N] [--skip-existing]
    kdlabel eval OUT.c3d --truth TRUTH.c3d [-m MODEL] [--json]
    kdlabel eval OUT_FOLDER/*.c3d --truth TRUTH_FOLDER [-m MODEL] [--json]
    kdlabel demo [--seed N] [--marker-set cmu41|pig]
    kdlabel daemon ...     (kdlabel.daemon.daemon_cli)
    kdlabel replay ...     (kdlabel.replay.stream)
    kdlabel listen ...     (kdlabel.replay.listen)

Global flags ``-v``/``--verbose`` (INFO log messages) and ``--debug``
(DEBUG messages, numpy warnings, tracebacks) may come before or after the
sub-command. This module is the only place that configures logging
handlers.

Exit status: 0 on success; 2 for a usage or input error (unreadable or
truncated file, unknown model or marker set, a trial the labeler cannot
label ...), reported as one line on stderr; 1 for an unexpected internal
error (one line, and a traceback with ``--debug``).

Heavy modules (numpy, the engine, ZeroMQ) are imported only by the
sub-command that needs them, so ``kdlabel --help`` and ``--version`` are
fast, and a sub-command whose module is missing or broken says so without
breaking the others.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = ["build_parser", "main", "run_offline_demo"]

logger = logging.getLogger(__name__)

PROG = "kdlabel"

#: Sub-commands implemented in other modules: name -> (module, help).
#: The module provides ``add_arguments(parser)`` and ``run(args) -> int``.
DELEGATED_COMMANDS: dict[str, tuple[str, str]] = {
    "daemon": ("kdlabel.daemon.daemon_cli",
               "run the real-time labeling daemon (ZeroMQ in, labels out)"),
    "replay": ("kdlabel.replay.stream",
               "stream a C3D file (or a synthetic subject) to the daemon as live frames"),
    "listen": ("kdlabel.replay.listen",
               "subscribe to the daemon's labels and status, print or record them"),
}

#: Labeling methods (``kdlabel.engine.labeler.METHODS``; repeated here so
#: that building the parser does not import the engine).
METHODS: tuple[str, ...] = ("local-kdtree", "similarity-kdtree")

#: (module, class name) of the errors reported as usage/input errors (exit 2).
_INPUT_ERRORS: tuple[tuple[str, str], ...] = (
    ("kdlabel.replay.c3dio", "C3DError"),
    ("kdlabel.replay.modelio", "ModelError"),
    ("kdlabel.replay.offline", "OfflineError"),
    ("kdlabel.replay.evaluate", "EvaluationError"),
    ("kdlabel.engine.labeler", "LabelingError"),
    ("kdlabel.engine.markersets", "MarkerSetError"),
    ("kdlabel.engine.template", "TemplateError"),
)


# --------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------


def _version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version
    except ImportError:  # pragma: no cover - Python < 3.8
        return "unknown"
    try:
        return version("kdlabel")
    except PackageNotFoundError:
        engine = sys.modules.get("kdlabel.engine")
        return str(getattr(engine, "__version__", "unknown (not installed)"))


def _one_line(text: object) -> str:
    return " ".join(str(text).split()) or "no message"


def _error(message: object, *, prog: str = PROG) -> None:
    sys.stderr.write(f"{prog}: error: {_one_line(message)}\n")
    sys.stderr.flush()


def _is_input_error(exc: BaseException) -> bool:
    if isinstance(exc, OSError):  # file system: missing folder, permissions, disk full
        return True
    for module_name, class_name in _INPUT_ERRORS:
        module = sys.modules.get(module_name)  # not imported: exc cannot be one of its classes
        cls = getattr(module, class_name, None) if module is not None else None
        if isinstance(cls, type) and isinstance(exc, cls):
            return True
    return False


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


class _Formatter(logging.Formatter):
    """``kdlabel: warning: message`` (or timestamps and logger names with --debug)."""

    def __init__(self, *, detailed: bool) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s" if detailed else None)
        self.detailed = detailed

    def format(self, record: logging.LogRecord) -> str:
        if self.detailed:
            return super().format(record)
        return f"{PROG}: {record.levelname.lower()}: {record.getMessage()}"


@contextlib.contextmanager
def _logging_configured(*, verbose: bool, debug: bool) -> Iterator[None]:
    """A stderr handler on the ``kdlabel`` logger for one command, removed afterwards."""
    kd_logger = logging.getLogger("kdlabel")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter(detailed=debug))
    old_level = kd_logger.level
    kd_logger.addHandler(handler)
    kd_logger.setLevel(logging.DEBUG if debug else logging.INFO if verbose else logging.WARNING)
    try:
        with warnings.catch_warnings():
            if not (debug or verbose):
                # numpy's "Mean of empty slice" & co. from the engine: noise for users.
                warnings.simplefilter("ignore", RuntimeWarning)
            yield
    finally:
        kd_logger.removeHandler(handler)
        kd_logger.setLevel(old_level)


# --------------------------------------------------------------------------
# model build / model show
# --------------------------------------------------------------------------


def _cmd_model_build(args: argparse.Namespace) -> int:
    from kdlabel.replay.offline import build_model

    built = build_model(args.trial, marker_set_spec=args.marker_set, out_path=args.output,
                        subject=args.subject)
    template = built.template
    n_geometry = int(template.present.sum())
    out = sys.stdout
    out.write(
        f"{built.path}: {template.marker_set.name} model from {built.trial}"
        + (f", subject {args.subject}" if args.subject else "") + " "
        f"({built.n_frames} frames), {len(built.markers_found)} of "
        f"{template.marker_set.n_markers} markers found, {n_geometry} with geometry\n"
    )
    if built.markers_missing:
        out.write(f"  markers not in the trial: {', '.join(built.markers_missing)}\n")
    no_geometry = [m for m, ok in zip(template.markers, template.present)
                   if not ok and m not in built.markers_missing]
    if no_geometry:
        out.write(f"  markers seen too rarely for geometry: {', '.join(no_geometry)}\n")
    merged = [m for m, labels in built.columns.items() if len(labels) > 1]
    if merged:
        out.write(f"  markers labeled on several points (merged): {', '.join(merged)}\n")
    return 0


def _model_summary(spec: str) -> dict:
    from kdlabel.replay.modelio import load_model

    template = load_model(spec)
    ms = template.marker_set
    present = dict(zip(ms.markers, (bool(p) for p in template.present)))
    return {
        "model": spec,
        "source": template.source,
        "n_frames": int(template.n_frames),
        "marker_set": ms.to_dict(),
        "present": present,
        "segments": [
            {"name": seg.name, "parent": seg.parent, "markers": list(seg.markers),
             "shared": list(seg.shared),
             "rigidity_mm": round(float(template.segments[seg.name].rigidity_mm), 3)}
            for seg in ms.segments
        ],
    }


def _cmd_model_show(args: argparse.Namespace) -> int:
    summary = _model_summary(args.model)
    if args.json:
        import json

        sys.stdout.write(json.dumps(summary, indent=1) + "\n")
        return 0
    head = summary["marker_set"]["marker_set"]
    present = summary["present"]
    n_present = sum(present.values())
    lines = [
        f"model: {summary['model']} (source {summary['source'] or '?'}, "
        f"{summary['n_frames']} frames)",
        f"marker set: {head['name']}" + (f" - {head['description']}" if head["description"] else ""),
        f"markers: {len(present)} ({n_present} with geometry; '?' = none)",
    ]
    if head["variable"]:
        lines.append(f"variable placement: {' '.join(head['variable'])}")
    aliases = summary["marker_set"]["aliases"]
    if aliases:
        lines.append("aliases: " + " ".join(f"{a}={m}" for a, m in aliases.items()))
    lines.append("segments (propagation order):")
    width = max(len(s["name"]) for s in summary["segments"])
    pwidth = max(len(s["parent"] or "") for s in summary["segments"]) + 3
    for seg in summary["segments"]:
        parent = f"<- {seg['parent']}" if seg["parent"] else "root"
        names = " ".join(m + ("" if present[m] else "?") for m in seg["markers"])
        lines.append(f"  {seg['name']:<{width}}  {parent:<{pwidth}}  {names}"
                     f"   (rigid to {seg['rigidity_mm']:.1f} mm)")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0


# --------------------------------------------------------------------------
# label / eval
# --------------------------------------------------------------------------


#: ``kdlabel label`` asks whether the model fits the trial when more than this share of its
#: labels are under 0.5 confidence (trials of the model's marker set: 1.4-5.5 %; of another
#: set, 14-53 %, measured on the shared files), or more than this share of the model's
#: markers are never labeled.
_UNSURE_SHARE = 0.15
_NEVER_SHARE = 0.25


def _label_lines(report: dict, report_path: str | None) -> list[str]:
    """The summary of one labeled file, as ``kdlabel label`` prints it."""
    markers = report["markers"]
    n_markers = len(markers)
    n_frames = report["n_frames"]
    labeled = report["n_labeled_marker_frames"]
    share = 100.0 * labeled / (n_frames * n_markers) if n_frames and n_markers else 0.0
    lines = [
        f"{report['output']}: {report['n_markers_found']} of {n_markers} {report['marker_set']} "
        f"markers labeled ({share:.1f} % of marker-frames), "
        f"{report['n_unidentified_points']} unidentified points"
    ]
    never = [m["name"] for m in markers if m["frames_labeled"] == 0]
    if never:
        lines.append(f"  never labeled: {', '.join(never)}")
    low = [f"{m['name']} {m['confidence']:.2f}" for m in markers
           if m["frames_labeled"] > 0 and m["confidence"] < 0.5]
    if low:
        lines.append(f"  low confidence: {', '.join(low)}")
    n_dropped = report.get("n_labels_below_min_confidence", 0)
    if n_dropped:
        lines.append(f"  left out under {report['min_confidence']:g} confidence: {n_dropped} labels")
    n_low = sum(m.get("frames_low_confidence", 0) for m in markers)
    if n_low:
        lines.append(f"  labels under 0.5 confidence: {n_low} of {labeled + n_dropped} marker-frames"
                     + (" (frame spans per marker in the report)" if report_path else ""))
    unsure = n_low > _UNSURE_SHARE * (labeled + n_dropped)
    if unsure or len(never) > _NEVER_SHARE * n_markers:
        lines.append(f"  check: {'many labels are unsure' if unsure else 'many markers were not found'}"
                     f"; is {report['model']} this trial's marker set?")
    timings = report["timings_s"]
    stages = ", ".join(f"{k} {v:.2f} s" for k, v in timings.items() if k != "total")
    fps = report["fps"]
    lines.append(
        f"  time: {stages}; total {timings['total']:.2f} s"
        + (f" ({fps:.0f} frames/s labeling)" if fps else "")
    )
    if report_path:
        lines.append(f"  report: {report_path}")
    return lines


def _model_spec(values: list[str]):
    """``label_file``'s model spec from the ``-m`` values: one model as given (labels without
    prefix), else one ``(NAME, MODEL)`` per subject (``NAME=MODEL``, or the model's name)."""
    from kdlabel.replay.offline import SUBJECT_NAME, default_subject_names

    def split(value: str):
        name, sep, model = value.partition("=")
        if sep and model and SUBJECT_NAME.fullmatch(name) and not os.path.exists(value):
            return name, model
        return None, value

    pairs = [split(v) for v in values]
    if len(pairs) == 1 and pairs[0][0] is None:
        return pairs[0][1]
    defaults = default_subject_names([m for _, m in pairs])
    return [(name if name is not None else d, m) for (name, m), d in zip(pairs, defaults)]


def _model_text(spec) -> str:
    return spec if isinstance(spec, str) else " + ".join(f"{n}={m}" for n, m in spec)


def _is_batch(args: argparse.Namespace) -> bool:
    """Several inputs, or an output that names a folder: label into a folder."""
    out = args.output
    return (len(args.input) > 1 or os.path.isdir(out)
            or out.endswith(("/", os.sep)) or (os.altsep is not None and out.endswith(os.altsep)))


def _cmd_label(args: argparse.Namespace) -> int:
    from kdlabel.replay.batch import expand_inputs
    from kdlabel.replay.offline import LABEL_STAGES, label_file
    from kdlabel.replay.progress import StageProgress

    inputs = expand_inputs(args.input)
    batch = _is_batch(args) or inputs != list(args.input)  # a folder or a pattern given
    args.input = inputs
    if batch:
        return _cmd_label_batch(args)
    if args.jobs != 1:
        logger.info("--jobs %d: one input, labeled in this process", args.jobs)
    (in_path,) = args.input
    if args.skip_existing and os.path.exists(args.output):
        sys.stdout.write(f"{args.output}: exists, skipped (--skip-existing)\n")
        return 0
    title = f"labeling {in_path}"
    with StageProgress(LABEL_STAGES, title=title, stream=sys.stderr,
                       enabled=args.progress) as bar:
        report = label_file(in_path, model_spec=_model_spec(args.model), out_path=args.output,
                            method=args.method, report_path=args.report, progress=bar,
                            min_confidence=args.min_confidence)
    sys.stdout.write("\n".join(_label_lines(report, args.report)) + "\n")
    return 0


def _cmd_label_batch(args: argparse.Namespace) -> int:
    import time

    from kdlabel.replay.batch import label_files, plan_batch
    from kdlabel.replay.offline import LABEL_STAGES
    from kdlabel.replay.progress import StageProgress

    t0 = time.perf_counter()
    plans = plan_batch(args.input, args.output, report_folder=args.report)
    index = {p.input: k for k, p in enumerate(plans)}
    n = len(plans)

    def progress(plan):
        return StageProgress(LABEL_STAGES, title=f"[{index[plan.input] + 1}/{n}] labeling {plan.input}",
                             stream=sys.stderr, enabled=args.progress)

    def done(outcome):
        if outcome.skipped:
            sys.stdout.write(f"{outcome.output}: exists, skipped (--skip-existing)\n")
        elif outcome.ok:
            sys.stdout.write("\n".join(_label_lines(outcome.report, plans[index[outcome.input]].report))
                             + "\n")
        else:
            _error(outcome.error)
        sys.stdout.flush()

    spec = _model_spec(args.model)
    outcomes = label_files(plans, model_spec=spec, method=args.method,
                           min_confidence=args.min_confidence, jobs=args.jobs,
                           skip_existing=args.skip_existing, on_done=done,
                           progress_factory=progress if args.jobs == 1 else None)
    failed = [o for o in outcomes if not o.ok]
    skipped = sum(o.skipped for o in outcomes)
    n_ok = n - len(failed) - skipped
    text = f"labeled {n_ok} of {n} files"
    if skipped:
        text += f", {skipped} skipped"
    if failed:
        text += f", {len(failed)} failed ({', '.join(os.path.basename(o.input) for o in failed)})"
    text += f" in {time.perf_counter() - t0:.1f} s"
    if args.report:
        from kdlabel.replay.batch import SUMMARY_NAME, batch_summary
        from kdlabel.replay.modelio import write_json_atomic

        summary = os.path.join(args.report, SUMMARY_NAME)
        write_json_atomic(summary, batch_summary(outcomes, plans, model=_model_text(spec), method=args.method,
                                                 min_confidence=args.min_confidence),
                          what="run summary")
        text += f"; summary: {summary}"
    sys.stdout.write(text + "\n")
    if any(o.internal for o in failed):
        return 1
    return 2 if failed else 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from kdlabel.replay.batch import expand_inputs
    from kdlabel.replay.evaluate import evaluate_files, format_eval_table

    marker_set = None
    if args.model is not None:
        from kdlabel.replay.modelio import load_marker_set

        marker_set = load_marker_set(args.model)
    outputs = expand_inputs(args.output)
    many = len(outputs) > 1 or outputs != list(args.output) or os.path.isdir(args.truth)
    args.output = outputs
    if many:
        return _cmd_eval_many(args, marker_set)
    (out_path,) = args.output
    result = evaluate_files(out_path, truth_path=args.truth, marker_set=marker_set,
                            tolerance_mm=args.tolerance_mm)
    if args.json:
        import json

        sys.stdout.write(json.dumps(result.to_dict(), indent=1, allow_nan=False) + "\n")
    else:
        sys.stdout.write(f"{out_path} against {args.truth}\n")
        sys.stdout.write(format_eval_table(result) + "\n")
    return 0


def _cmd_eval_many(args: argparse.Namespace, marker_set) -> int:
    """Several labeled files, each against the file of the same name in the --truth folder."""
    from kdlabel.replay.batch import INPUT_ERRORS
    from kdlabel.replay.evaluate import combine_results, evaluate_files, format_eval_table

    if not os.path.isdir(args.truth):
        _error(f"{args.truth}: expected a folder of truth files for several labeled files, got "
               + ("a file" if os.path.exists(args.truth) else "nothing there"))
        return 2
    results, per_file, failed = [], {}, []
    for out_path in args.output:
        truth = os.path.join(args.truth, os.path.basename(out_path))
        try:
            result = evaluate_files(out_path, truth_path=truth, marker_set=marker_set,
                                    tolerance_mm=args.tolerance_mm)
        except INPUT_ERRORS as exc:
            _error(exc if out_path in str(exc) or truth in str(exc) else f"{out_path}: {exc}")
            failed.append(out_path)
            continue
        results.append(result)
        per_file[out_path] = result
        if not args.json:
            sys.stdout.write(
                f"{out_path}: {100 * result.correct_fraction:.2f} % correct, "
                f"{100 * result.missed_fraction:.2f} % missed, {100 * result.false_fraction:.2f} % false, "
                f"{result.n_fully_correct_frames} of {result.n_frames} frames fully correct\n")
    if results:
        total = combine_results(results, info={"files": list(per_file), "truth": args.truth})
        if args.json:
            import json

            doc = {"files": {k: r.to_dict() for k, r in per_file.items()}, "total": total.to_dict(),
                   "failed": failed}
            sys.stdout.write(json.dumps(doc, indent=1, allow_nan=False) + "\n")
        else:
            sys.stdout.write(f"\n{len(results)} files against {args.truth}"
                             + (f" ({len(failed)} could not be scored)" if failed else "") + "\n")
            sys.stdout.write(format_eval_table(total) + "\n")
    return 2 if failed else 0


# --------------------------------------------------------------------------
# demo
# --------------------------------------------------------------------------


def _pct(x: float) -> str:
    return "n/a" if x != x else f"{100.0 * x:.2f} %"


def run_offline_demo(args: argparse.Namespace) -> int:
    """The offline part of ``kdlabel demo``: label synthetic trials, print accuracy and time.

    Parameters
    ----------
    args : argparse.Namespace
        From the ``demo`` sub-parser (``marker_set``, ``motion``, ``seed``,
        ``duration_s``, ``rate_hz``, ``noise_mm``, ``soft_tissue_mm``,
        ``ghosts``, ``method``, ``save_dir``).

    Returns
    -------
    exit_status : int
        0.
    """
    import time

    from kdlabel.replay.modelio import load_model
    from kdlabel.replay.offline import run_demo

    out = sys.stdout
    t = time.perf_counter()
    template = load_model(args.marker_set)
    model_s = time.perf_counter() - t
    motions = tuple(args.motion or ("walk", "rom"))
    out.write(
        f"kdlabel demo: built-in {args.marker_set} model (generic synthetic subject, "
        f"{model_s:.2f} s to build) labels a different synthetic subject (seed {args.seed}); "
        f"noise {args.noise_mm:g} mm, soft tissue {args.soft_tissue_mm:g} mm, labels hidden "
        f"(fragmented, shuffled, {args.ghosts} ghosts), method {args.method}\n"
    )
    out.flush()
    trials = run_demo(marker_set=args.marker_set, motions=motions, duration_s=args.duration_s,
                      rate_hz=args.rate_hz, seed=args.seed, noise_mm=args.noise_mm,
                      soft_tissue_mm=args.soft_tissue_mm, ghosts=args.ghosts,
                      method=args.method, save_dir=args.save_dir, template=template)
    totals = {"truth": 0, "correct": 0, "missed": 0, "false": 0, "frames": 0, "full": 0,
              "label_s": 0.0}
    for i, trial in enumerate(trials):
        ev = trial.evaluation
        if i == 0:
            out.write(f"subject: {trial.info['height_m']:.2f} m tall, facing "
                      f"{trial.info['heading_deg']:.0f} deg\n")
        out.write(
            f"\n{trial.motion}: {trial.n_frames} frames at {trial.rate_hz:g} Hz "
            f"({trial.n_frames / trial.rate_hz:.1f} s), {trial.n_columns} unlabeled point columns\n"
            f"  marker-frames: {_pct(ev.correct_fraction)} correct, {_pct(ev.false_fraction)} "
            f"false, {_pct(ev.missed_fraction)} missed (of {ev.total_truth})\n"
            f"  fully-correct frames: {ev.n_fully_correct_frames} / {ev.n_frames} "
            f"({_pct(ev.fully_correct_fraction)})\n"
        )
        stages = ", ".join(f"{k} {v:.2f} s" for k, v in trial.timings_s.items())
        out.write(f"  time: {stages}\n  labeling: {trial.label_s:.2f} s, "
                  f"{trial.fps:.0f} frames/s\n")
        totals["truth"] += ev.total_truth
        totals["correct"] += ev.total_correct
        totals["missed"] += ev.total_missed
        totals["false"] += ev.total_false
        totals["frames"] += ev.n_frames
        totals["full"] += ev.n_fully_correct_frames
        totals["label_s"] += trial.label_s
        out.flush()
    if len(trials) > 1 and totals["truth"]:
        n = totals["truth"]
        out.write(
            f"\nall: {_pct(totals['correct'] / n)} correct, {_pct(totals['false'] / n)} false, "
            f"{_pct(totals['missed'] / n)} missed; fully-correct frames {totals['full']} / "
            f"{totals['frames']} ({_pct(totals['full'] / max(totals['frames'], 1))}); "
            f"{totals['frames'] / max(totals['label_s'], 1e-9):.0f} frames/s\n"
        )
    if args.save_dir:
        out.write(f"\ninputs and truths written to {args.save_dir}: try "
                  f"kdlabel label {args.save_dir}/demo_{motions[0]}_unlabeled.c3d -m "
                  f"{args.marker_set} -o out.c3d, then kdlabel eval out.c3d --truth "
                  f"{args.save_dir}/demo_{motions[0]}_truth.c3d\n")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    """``kdlabel demo``: the offline part, then the live part (daemon + replay + listen).

    ``--offline-only`` / ``--live-only`` run one of them.  The live part runs
    :func:`kdlabel.replay.demo_live.run_live_demo` (one process, loopback
    ports, a temporary state directory) and prints a line per second and a
    summary; it fails (exit 1, one line on stderr) when the calibration never
    completes, a frame is not answered exactly once, or the daemon dropped
    frames.
    """
    status = 0
    if not args.live_only:
        status = run_offline_demo(args)
        if status != 0 or args.offline_only:
            return status
    import asyncio

    from kdlabel.replay.demo_live import run_live_demo

    result = asyncio.run(run_live_demo(
        marker_set=args.marker_set, seed=args.seed, rate_hz=args.rate_hz,
        noise_mm=args.noise_mm, soft_tissue_mm=args.soft_tissue_mm, speed=args.speed,
        max_rate=args.max_rate, labeling_s=args.live_duration_s,
        timeout_s=args.live_timeout_s, out=sys.stdout))
    if not result.ok:
        _error(f"live demo failed: {result.message}", prog=f"{PROG} demo")
        return 1
    return status


# --------------------------------------------------------------------------
# delegated sub-commands
# --------------------------------------------------------------------------


def _unavailable(name: str, module: str, exc: BaseException) -> Callable[[argparse.Namespace], int]:
    reason = f"{type(exc).__name__}: {_one_line(exc)}"

    def run(args: argparse.Namespace) -> int:
        _error(f"the '{name}' command is not available ({module}: {reason})",
               prog=f"{PROG} {name}")
        return 1

    return run


def _setup_delegated(sub: argparse.ArgumentParser, name: str) -> None:
    """Import the module of a delegated command and let it add its flags to ``sub``."""
    module_name = DELEGATED_COMMANDS[name][0]
    try:
        module = importlib.import_module(module_name)
        add_arguments, run = module.add_arguments, module.run
    except Exception as exc:  # missing, half-written or broken module: only this command fails
        sub.description = f"(not available: {type(exc).__name__}: {_one_line(exc)})"
        sub.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        sub.set_defaults(_kd_handler=_unavailable(name, module_name, exc), _kd_unavailable=True)
        return
    add_arguments(sub)
    sub.set_defaults(_kd_handler=run, _kd_delegated=name)


# --------------------------------------------------------------------------
# parser
# --------------------------------------------------------------------------


def _common_flags(*, top: bool) -> argparse.ArgumentParser:
    """``-v`` and ``--debug``: default False on the top parser, not set on sub-parsers."""
    parser = argparse.ArgumentParser(add_help=False)
    default: Any = False if top else argparse.SUPPRESS
    group = parser.add_argument_group("global options")
    group.add_argument("-v", "--verbose", dest="_kd_verbose", action="store_true",
                       default=default, help="show informational log messages")
    group.add_argument("--debug", dest="_kd_debug", action="store_true", default=default,
                       help="show debug messages, numpy warnings and tracebacks")
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    """The sub-command named in ``argv`` (the first argument that is not a flag)."""
    for arg in argv:
        if arg == "--":
            return None
        if not arg.startswith("-"):
            return arg
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``kdlabel`` argument parser.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments about to be parsed: the delegated sub-command they
        name (``daemon``, ``replay``, ``listen``) gets its flags from its
        module; the other delegated commands stay placeholders (their
        modules are not imported). None imports none of them.

    Returns
    -------
    argparse.ArgumentParser
    """
    from kdlabel.replay._argtypes import int_at_least, unit_interval  # argparse and math only

    common = _common_flags(top=False)
    parser = argparse.ArgumentParser(
        prog=PROG,
        parents=[_common_flags(top=True)],
        description="Label optical motion-capture markers: offline on C3D files, or in real "
        "time as a daemon (local k-d trees, Huang & Xia).",
        epilog=f"Run '{PROG} COMMAND --help' for the options of a command. "
        f"Start with '{PROG} demo'.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {_version()}")
    commands = parser.add_subparsers(dest="_kd_command", metavar="COMMAND", title="commands")

    # model
    model = commands.add_parser("model", parents=[common], help="build or inspect a marker model",
                                description="Build a marker model from a labeled trial, or "
                                "show a model.")
    model.set_defaults(_kd_handler=None, _kd_parser=model)
    model_cmds = model.add_subparsers(dest="_kd_model_command", metavar="ACTION", title="actions")
    build = model_cmds.add_parser(
        "build", parents=[common], help="build a model from a labeled C3D trial",
        description="Build a model (JSON) from a labeled C3D trial of any subject: markers are "
        "found by name (case, subject prefixes and aliases ignored), model outputs ignored.")
    build.add_argument("trial", metavar="TRIAL.c3d", help="labeled C3D trial")
    build.add_argument("-s", "--marker-set", required=True, metavar="SET",
                       help="marker set: a built-in name (cmu41, pig) or a TOML file "
                       "(see examples/markersets/)")
    build.add_argument("-o", "--output", required=True, metavar="MODEL.json",
                       help="model file to write")
    build.add_argument("--subject", metavar="NAME",
                       help="in a trial of several subjects, the one to build the model from (its "
                       "label prefix, NAME:LFHD; default: the one with the most markers)")
    build.set_defaults(_kd_handler=_cmd_model_build)
    show = model_cmds.add_parser(
        "show", parents=[common], help="show a model's marker set, segments and markers",
        description="Show a model: its marker set, segments (propagation order) and which "
        "markers it has geometry for.")
    show.add_argument("model", metavar="MODEL", help="built-in name (cmu41, pig) or model JSON")
    show.add_argument("--json", action="store_true", help="print JSON")
    show.set_defaults(_kd_handler=_cmd_model_show)

    # label
    label = commands.add_parser(
        "label", parents=[common], help="label a C3D trial",
        description="Label the points of a C3D trial (its labels are ignored) and write a C3D "
        "file with one point per model marker, then the unidentified points *0, *1, ...; "
        "frames, rate, units and analogs as in the input.")
    label.add_argument("input", metavar="IN.c3d", nargs="+",
                       help="trial(s) to label, or folders of them (their *.c3d), or patterns "
                       "such as 'session/*.c3d'; several go into the folder -o names, each "
                       "under its own file name")
    label.add_argument("-m", "--model", required=True, metavar="MODEL", action="append",
                       help="built-in model (cmu41, pig) or model JSON from 'model build'; "
                       "several people captured together: one -m NAME=MODEL each (labels "
                       "NAME:LFHD ..., labeled in that order, each model taking the body it "
                       "fits best among the points left)")
    label.add_argument("-o", "--output", required=True, metavar="OUT.c3d",
                       help="labeled C3D file to write; with several inputs (or a name ending "
                       "in /, or an existing folder) the folder to write them into, created "
                       "if needed")
    label.add_argument("--method", choices=METHODS, default="local-kdtree",
                       help="labeling method (default: local-kdtree; similarity-kdtree is the "
                       "per-frame baseline)")
    label.add_argument("--report", metavar="REPORT.json",
                       help="also write a JSON report (confidence, segments, timings); when "
                       "labeling into a folder, the folder for one NAME.json per input")
    label.add_argument("--min-confidence", type=unit_interval, default=0.0, metavar="C",
                       help="leave labels under this confidence out (their points are written as "
                       "unidentified): fewer false labels, more missed ones (default: 0, keep all)")
    label.add_argument("-j", "--jobs", type=int_at_least(1), default=1, metavar="N",
                       help="label that many files at once, in worker processes (default: 1)")
    label.add_argument("--skip-existing", action="store_true",
                       help="leave inputs whose output file exists alone (resume a run; "
                       "outputs are written atomically, so none is partial)")
    label.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                       help="progress bar on stderr (default: when stderr is a terminal)")
    label.set_defaults(_kd_handler=_cmd_label)

    # eval
    ev = commands.add_parser(
        "eval", parents=[common], help="score a labeled C3D file against ground truth",
        description="Compare a labeled C3D file with a ground-truth labeled file: per marker "
        "and overall correct, missed and false marker-frames, and fully-correct frames.")
    ev.add_argument("output", metavar="OUT.c3d", nargs="+",
                    help="labeled file(s) to score, or folders of them; several are scored "
                    "against the files of the same names in the --truth folder, and summed")
    ev.add_argument("--truth", required=True, metavar="TRUTH.c3d",
                    help="ground-truth file, or a folder of them (matched by file name)")
    ev.add_argument("-m", "--model", metavar="MODEL",
                    help="match names through this model's marker set (built-in name, model "
                    "JSON or marker-set TOML): case, prefixes and aliases ignored")
    ev.add_argument("--tolerance-mm", type=_non_negative_float, default=0.5, metavar="MM",
                    help="largest position difference of a correct label (default: 0.5)")
    ev.add_argument("--json", action="store_true", help="print JSON")
    ev.set_defaults(_kd_handler=_cmd_eval)

    # demo
    demo = commands.add_parser(
        "demo", parents=[common], help="label synthetic data with a built-in model (no files)",
        description="Generate synthetic trials of a varied subject, hide their labels "
        "(fragments, shuffled columns, ghosts), label them with the built-in model and print "
        "accuracy and time per stage; then (live part) run the daemon, stream the subject to "
        "it in real time and print its state, calibration, counters, accuracy and latency "
        "once per second and a summary. --duration-s, --rate-hz and --ghosts shape the "
        "offline trials; the live stream uses --rate-hz, --noise-mm and --soft-tissue-mm.")
    demo.add_argument("--marker-set", choices=("cmu41", "pig"), default="cmu41",
                      help="built-in marker set and model (default: cmu41)")
    demo.add_argument("--motion", action="append",
                      choices=("static", "walk", "rom", "squat", "jump"),
                      help="synthetic motion, repeatable (default: walk and rom)")
    demo.add_argument("--seed", type=int_at_least(0), default=1,
                      help="subject and randomness seed (default: 1)")
    demo.add_argument("--duration-s", type=_positive_float, default=8.0, metavar="S",
                      help="length of every trial, seconds (default: 8)")
    demo.add_argument("--rate-hz", type=_positive_float, default=120.0, metavar="HZ",
                      help="frame rate (default: 120)")
    demo.add_argument("--noise-mm", type=_non_negative_float, default=0.5, metavar="MM",
                      help="measurement noise std per coordinate (default: 0.5)")
    demo.add_argument("--soft-tissue-mm", type=_non_negative_float, default=2.0, metavar="MM",
                      help="soft-tissue wobble RMS (default: 2)")
    demo.add_argument("--ghosts", type=int_at_least(0), default=3,
                      help="ghost tracks per trial (default: 3)")
    demo.add_argument("--method", choices=METHODS, default="local-kdtree",
                      help="labeling method (default: local-kdtree)")
    demo.add_argument("--save-dir", metavar="DIR",
                      help="also write the unlabeled inputs and their truths as C3D files there")
    parts = demo.add_mutually_exclusive_group()
    parts.add_argument("--offline-only", action="store_true",
                       help="run only the offline part (no daemon)")
    parts.add_argument("--live-only", action="store_true",
                       help="run only the live part: daemon, publisher and listener in this "
                       "process on loopback ports")
    live = demo.add_argument_group("live part")
    live.add_argument("--live-duration-s", type=_positive_float, default=10.0, metavar="S",
                      help="seconds of stream to label after the calibration before stopping "
                      "(default: 10)")
    live.add_argument("--live-timeout-s", type=_positive_float, default=60.0, metavar="S",
                      help="give up (exit 1) when the daemon has not calibrated after this many "
                      "wall-clock seconds of stream (default: 60)")
    pace = live.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=_positive_float, default=1.0, metavar="F",
                      help="stream at real time times F (default: 1)")
    pace.add_argument("--max-rate", action="store_true",
                      help="stream in real time until the daemon has calibrated (calibration "
                      "is wall-clock work), then as fast as it takes the frames")
    demo.set_defaults(_kd_handler=_cmd_demo)

    # delegated: daemon, replay, listen
    wanted = _command_of(argv) if argv is not None else None
    for name, (module_name, help_text) in DELEGATED_COMMANDS.items():
        sub = commands.add_parser(name, parents=[common], conflict_handler="resolve",
                                  help=help_text, description=help_text)
        if name == wanted:
            _setup_delegated(sub, name)
        else:
            sub.set_defaults(_kd_handler=None)
    return parser


# --------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------


def _run_delegated(args: argparse.Namespace, *, verbose: bool, debug: bool) -> int:
    name = getattr(args, "_kd_delegated", None)
    handler = args._kd_handler
    if name == "daemon":
        # The daemon configures its own logging (journald prefixes, --log-level).
        if getattr(args, "log_level", None) is None and (debug or verbose):
            args.log_level = "DEBUG" if debug else "INFO"
        return int(handler(args))
    with _logging_configured(verbose=verbose, debug=debug):
        return int(handler(args))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``kdlabel`` console script.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name (default: ``sys.argv[1:]``).

    Returns
    -------
    exit_status : int
        0 on success, 2 for usage and input errors, 1 for internal errors,
        130 when interrupted.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser(argv)
    except Exception as exc:  # a broken engine install: say so in one line
        _error(f"cannot start: {type(exc).__name__}: {_one_line(exc)}")
        return 1
    try:
        args, extra = parser.parse_known_args(argv)
        if extra and not getattr(args, "_kd_unavailable", False):
            parser.parse_args(argv)  # prints the usage error and exits 2
    except SystemExit as exc:  # --help / --version (0) or a usage error (2), already printed
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    debug = bool(getattr(args, "_kd_debug", False))
    verbose = bool(getattr(args, "_kd_verbose", False))
    handler = getattr(args, "_kd_handler", None)
    if args._kd_command is None:
        parser.print_help(sys.stderr)
        return 2
    if handler is None:
        sub = getattr(args, "_kd_parser", None)
        if sub is not None:  # 'kdlabel model' without an action
            sub.print_usage(sys.stderr)
            _error("expected an action: build or show", prog=f"{PROG} {args._kd_command}")
            return 2
        _error(f"internal error: no handler for {args._kd_command!r}")
        return 1
    try:
        if getattr(args, "_kd_delegated", None):
            return _run_delegated(args, verbose=verbose, debug=debug)
        with _logging_configured(verbose=verbose, debug=debug):
            return int(handler(args))
    except KeyboardInterrupt:
        sys.stderr.write(f"{PROG}: interrupted\n")
        return 130
    except BrokenPipeError:  # e.g. 'kdlabel eval ... | head': stop quietly
        with contextlib.suppress(Exception):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes at exit
        return 1
    except Exception as exc:
        if _is_input_error(exc):
            if debug:
                import traceback

                traceback.print_exception(exc, file=sys.stderr)
            _error(exc)
            return 2
        if debug:
            import traceback

            traceback.print_exception(exc, file=sys.stderr)
        hint = "" if debug else " (run with --debug for a traceback)"
        _error(f"internal error: {type(exc).__name__}: {_one_line(exc)}{hint}")
        return 1


if __name__ == "__main__":
    sys.exit(main())
