"""Labeling many C3D files in one run (an archive of unlabeled trials).

``kdlabel label A.c3d B.c3d ... -m MODEL -o OUT_FOLDER`` labels every input
with one model, loaded once, and writes ``OUT_FOLDER/<input file name>``
(and, with ``--report FOLDER``, ``FOLDER/<input stem>.json``, and the run's
summary ``FOLDER/_kdlabel_batch.json``: :func:`batch_summary`). One file that
cannot be labeled (unreadable, truncated, lacking most markers) is reported
in one line and does not stop the others. Outputs are written atomically
(a temporary file renamed into place), so a run that is interrupted leaves
no partial file, and ``skip_existing`` resumes it.

With ``jobs`` > 1 the files are labeled in that many worker processes (the
labeler is single-threaded numpy: on an archive, processes scale with the
cores). The workers ignore SIGINT; on ``KeyboardInterrupt`` the parent
starts no other file, lets those being labeled finish (and reports them),
then raises it again.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import glob
import logging
import os
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from kdlabel.engine.labeler import LabelingError
from kdlabel.engine.markersets import MarkerSetError
from kdlabel.engine.template import Template, TemplateError

from .c3dio import C3DError, _one_line
from .modelio import ModelError
from . import offline
from .offline import OfflineError

__all__ = ["BatchPlan", "FileOutcome", "INPUT_ERRORS", "SUMMARY_NAME", "batch_summary", "expand_inputs",
           "label_files", "plan_batch"]

logger = logging.getLogger(__name__)

#: Errors that mean "this input (or the file system) is the problem", not a bug.
INPUT_ERRORS: tuple[type[BaseException], ...] = (
    C3DError, ModelError, OfflineError, LabelingError, MarkerSetError, TemplateError, OSError,
)


@dataclass(frozen=True)
class BatchPlan:
    """Where one input's labeled file (and report) go."""

    input: str
    output: str
    report: str | None


@dataclass(frozen=True)
class FileOutcome:
    """What happened to one input.

    Attributes
    ----------
    input, output : str
    report : dict or None
        :func:`~kdlabel.replay.offline.label_file`'s report; None when the
        file failed or was skipped.
    error : str or None
        One-line message (it names the file) when the file failed.
    internal : bool
        The failure is an unexpected error (a bug), not a bad input.
    skipped : bool
        The output existed and ``skip_existing`` was set.
    seconds : float
        Wall time spent on this file.
    """

    input: str
    output: str
    report: dict | None = None
    error: str | None = None
    internal: bool = False
    skipped: bool = False
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None


def expand_inputs(paths: Sequence[str | os.PathLike]) -> list[str]:
    """The C3D files that *paths* name: a folder stands for the ``.c3d`` files in it (any
    case, not recursive, sorted), a pattern with ``*``, ``?`` or ``[`` that names no file for
    the files it matches (sorted; a shell that does not expand patterns, as on Windows, passes
    them on as they are); any other path for itself.

    Raises
    ------
    OfflineError
        A folder without ``.c3d`` files, or a pattern that matches nothing.
    """
    out: list[str] = []
    for p in map(os.fspath, paths):
        if os.path.isdir(p):
            found = sorted(os.path.join(p, n) for n in os.listdir(p)
                           if n.lower().endswith(".c3d") and os.path.isfile(os.path.join(p, n)))
            if not found:
                raise OfflineError(f"{p}: expected C3D files in the folder, found no *.c3d")
            out += found
        elif any(c in p for c in "*?[") and not os.path.exists(p):
            found = sorted(f for f in glob.glob(p) if os.path.isfile(f))
            if not found:
                raise OfflineError(f"{p}: no file matches the pattern")
            out += found
        else:
            out.append(p)
    return out


def plan_batch(
    inputs: Sequence[str | os.PathLike],
    out_folder: str | os.PathLike,
    *,
    report_folder: str | os.PathLike | None = None,
) -> list[BatchPlan]:
    """Output (and report) path of every input, checked before anything is labeled.

    Raises
    ------
    OfflineError
        No inputs; an input given twice; two inputs with the same file name
        (they would write the same output); an output that would be one of
        the inputs; an output or report folder that is a file.
    """
    ins = [os.fspath(p) for p in inputs]
    if not ins:
        raise OfflineError("inputs: expected at least one C3D file, got none")
    out_dir = os.fspath(out_folder)
    rep_dir = os.fspath(report_folder) if report_folder is not None else None
    for folder, what in ((out_dir, "output"), (rep_dir, "report")):
        if folder is not None and os.path.exists(folder) and not os.path.isdir(folder):
            raise OfflineError(f"{folder}: expected a folder for the {what}s of several inputs, "
                               "got a file")
    seen: dict[str, str] = {}
    by_name: dict[str, str] = {}
    for p in ins:
        key = os.path.normcase(os.path.abspath(p))
        if key in seen:
            raise OfflineError(f"{p}: given twice as input")
        seen[key] = p
        name = os.path.basename(p)
        if not name:
            raise OfflineError(f"{p}: expected a C3D file, got a folder name")
        if name in by_name:
            raise OfflineError(f"{by_name[name]} and {p}: both would be written to "
                               f"{os.path.join(out_dir, name)} (label them into different folders)")
        by_name[name] = p
    plans = []
    for p in ins:
        name = os.path.basename(p)
        out = os.path.join(out_dir, name)
        if os.path.normcase(os.path.abspath(out)) in seen:
            raise OfflineError(f"{out}: the output would overwrite an input (choose another "
                               "output folder)")
        report = None
        if rep_dir is not None:
            report = os.path.join(rep_dir, os.path.splitext(name)[0] + ".json")
            if os.path.basename(report) == SUMMARY_NAME:
                raise OfflineError(f"{p}: its report would overwrite the run's summary "
                                   f"{SUMMARY_NAME} (rename the file)")
        plans.append(BatchPlan(input=p, output=out, report=report))
    return plans


#: File name of the run's summary in the report folder (see :func:`batch_summary`).
SUMMARY_NAME = "_kdlabel_batch.json"


def batch_summary(outcomes: Sequence[FileOutcome], plans: Sequence[BatchPlan], *, model: str,
                  method: str, min_confidence: float = 0.0) -> dict:
    """JSON-ready summary of a run: one entry per input (status ``labeled``, ``skipped`` or
    ``failed``, the error, seconds, and for a labeled file its frames, markers found,
    share of marker-frames labeled and share of labels under 0.5 confidence), then counts."""
    files = []
    for o, plan in zip(outcomes, plans):
        status = "skipped" if o.skipped else "labeled" if o.ok else "failed"
        written = plan.report is not None and (status == "labeled" or os.path.exists(plan.report))
        entry = {"input": o.input, "output": o.output, "report": plan.report if written else None,
                 "status": status, "seconds": round(o.seconds, 3)}
        if o.error is not None:
            entry |= {"error": o.error, "internal": o.internal}
        if o.report is not None:
            r = o.report
            n_markers = len(r["markers"])
            cells = r["n_frames"] * n_markers
            labeled = r["n_labeled_marker_frames"]
            low = sum(m["frames_low_confidence"] for m in r["markers"])
            entry |= {"n_frames": r["n_frames"], "n_markers_found": r["n_markers_found"],
                      "n_markers": n_markers,
                      "fraction_labeled": round(labeled / cells, 4) if cells else 0.0,
                      "fraction_low_confidence": round(low / max(labeled + r["n_labels_below_min_confidence"], 1), 4)}
        files.append(entry)
    counts = {status: sum(f["status"] == status for f in files) for status in ("labeled", "skipped", "failed")}
    return {"model": model, "method": method, "min_confidence": float(min_confidence),
            "n_files": len(files), **{f"n_{k}": v for k, v in counts.items()}, "files": files}


# One model (or one per subject) per worker process, set by _init_worker.
_WORKER_MODEL: Template | list | None = None


def _init_worker(template: Template | list) -> None:
    """A worker process: the model, and SIGINT left to the parent (a Ctrl-C reaches the whole
    process group; the parent lets the files being labeled finish and starts no other)."""
    global _WORKER_MODEL
    _WORKER_MODEL = template
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _label_one(plan: BatchPlan, template: Template | list | None, method: str, min_confidence: float = 0.0,
               progress_factory: Callable | None = None) -> FileOutcome:
    model = template if template is not None else _WORKER_MODEL
    t = time.perf_counter()
    try:
        bar = progress_factory(plan) if progress_factory is not None else contextlib.nullcontext()
        with bar as progress:
            report = offline.label_file(plan.input, model_spec=model, out_path=plan.output,
                                        method=method, report_path=plan.report, progress=progress,
                                        min_confidence=min_confidence)
    except INPUT_ERRORS as exc:
        msg = _one_line(exc)
        if plan.input not in msg:
            msg = f"{plan.input}: {msg}"
        return FileOutcome(plan.input, plan.output, error=msg, seconds=time.perf_counter() - t)
    except Exception as exc:  # a bug: reported for this file, the others still run
        logger.debug("%s: internal error", plan.input, exc_info=True)
        return FileOutcome(plan.input, plan.output, internal=True,
                           error=f"{plan.input}: internal error: {type(exc).__name__}: {_one_line(exc)}",
                           seconds=time.perf_counter() - t)
    return FileOutcome(plan.input, plan.output, report=report, seconds=time.perf_counter() - t)


def label_files(
    plans: Sequence[BatchPlan],
    *,
    model_spec: str | Template,
    method: str = "local-kdtree",
    min_confidence: float = 0.0,
    jobs: int = 1,
    skip_existing: bool = False,
    on_done: Callable[[FileOutcome], None] | None = None,
    progress_factory: Callable | None = None,
) -> list[FileOutcome]:
    """Label every planned input with one model; failures are reported, not raised.

    Parameters
    ----------
    plans : sequence of BatchPlan
        From :func:`plan_batch`.
    model_spec : str, Template, or sequence of (name, model)
        Built-in model name or model JSON (loaded once), or a Template; or
        one ``(name, model)`` per subject (see
        :func:`~kdlabel.replay.offline.load_subjects`).
    method : str, default "local-kdtree"
    min_confidence : float, default 0.0
        As :func:`~kdlabel.replay.offline.label_file`'s.
    jobs : int, default 1
        Worker processes; 1 labels in this process, in input order.
    skip_existing : bool, default False
        Leave inputs whose output file exists alone (resume a run).
    on_done : callable, optional
        Called with each :class:`FileOutcome` as soon as it is known
        (completion order when ``jobs`` > 1).
    progress_factory : callable, optional
        ``plan -> StageProgress`` for each file (``jobs`` == 1 only).

    Returns
    -------
    list of FileOutcome
        In the order of *plans*.

    Raises
    ------
    OfflineError
        When ``jobs`` < 1 or the output or report folder cannot be created.
    ModelError
        When the model cannot be loaded (before any file is labeled).
    """
    if not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 1:
        raise OfflineError(f"jobs: expected an integer >= 1, got {jobs!r}")
    subjects = offline.load_subjects(model_spec)                  # loaded once, for every file
    if len(subjects) == 1 and subjects[0][0] is None:
        template = subjects[0][1]
    else:
        template = [(name, tmpl) for name, tmpl, _ in subjects]
    folders = {os.path.dirname(os.path.abspath(p.output)) for p in plans}
    folders |= {os.path.dirname(os.path.abspath(p.report)) for p in plans if p.report is not None}
    for folder in sorted(folders):
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as exc:
            raise OfflineError(f"{folder}: cannot create the folder ({_one_line(exc)})") from None
    outcomes: dict[int, FileOutcome] = {}
    todo = []
    for k, plan in enumerate(plans):
        if skip_existing and os.path.exists(plan.output):
            outcomes[k] = FileOutcome(plan.input, plan.output, skipped=True)
            if on_done is not None:
                on_done(outcomes[k])
        else:
            todo.append(k)
    n_workers = min(jobs, len(todo))
    if n_workers <= 1:
        for k in todo:
            outcomes[k] = _label_one(plans[k], template, method, min_confidence, progress_factory)
            if on_done is not None:
                on_done(outcomes[k])
    else:
        with concurrent.futures.ProcessPoolExecutor(max_workers=n_workers, initializer=_init_worker,
                                                    initargs=(template,)) as pool:
            # At most one file per worker in flight: on an interrupt, only those are finished.
            queue = list(reversed(todo))
            running: dict = {}

            def submit():
                while queue and len(running) < n_workers:
                    k = queue.pop()
                    running[pool.submit(_label_one, plans[k], None, method, min_confidence)] = k

            def collect(futures):
                for fut in futures:
                    k = running.pop(fut)
                    try:
                        outcomes[k] = fut.result()
                    except Exception as exc:  # the worker process died (killed, out of memory)
                        outcomes[k] = FileOutcome(
                            plans[k].input, plans[k].output, internal=True,
                            error=f"{plans[k].input}: the worker process failed: "
                                  f"{type(exc).__name__}: {_one_line(exc)}")
                    if on_done is not None:
                        on_done(outcomes[k])

            try:
                submit()
                while running:
                    done, _ = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
                    collect(done)
                    submit()
            except KeyboardInterrupt:
                # The workers ignore SIGINT (see _init_worker): the files being labeled are
                # finished and reported, none is started.
                logger.warning("interrupted: finishing the %d file(s) being labeled", len(running))
                queue.clear()
                collect(list(concurrent.futures.as_completed(running)))
                raise
    return [outcomes[k] for k in range(len(plans))]
