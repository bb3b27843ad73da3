"""Offline jobs on C3D files: build a model, label a trial, run the demo.

These are the functions behind ``kdlabel model build``, ``kdlabel label``
and ``kdlabel demo``; they print nothing (the CLI does) and raise
:class:`OfflineError`, :class:`~kdlabel.replay.modelio.ModelError`,
:class:`~kdlabel.replay.c3dio.C3DError` or
:class:`~kdlabel.engine.labeler.LabelingError` with one-line messages.

``label_file`` writes, for an input trial IN, a file OUT with

* one point per model marker, in model order, named as the marker set
  names it, carrying at every frame the coordinates of the input point the
  labeler assigned to it (copied unchanged from IN, file units; fragments of
  one marker merged), its residual, NaN where the marker was not found;
* then the points it could not identify, ``*0``, ``*1``, ...: every input
  point whose samples were not all used by a label, carrying only its
  unused samples;

and everything else of IN (frames, first frame, rate, units, analogs, other
parameter groups) unchanged.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kdlabel.engine._util import missing_points
from kdlabel.engine.labeler import (METHODS, LabelingError, LabelResult, computed_columns,
                                    label_subjects, label_trial)
from kdlabel.engine.builtin import builtin_template
from kdlabel.engine.markersets import BUILTIN_MARKER_SETS, MarkerSet
from kdlabel.engine.template import Template, TemplateError, build_template, find_swapped_labels

from .c3dio import C3DTrial, read_c3d, write_c3d
from .evaluate import EvalResult, _merge_columns, compare_labels
from .modelio import ModelError, load_marker_set, load_model, save_model, write_json_atomic
from .progress import StageProgress

__all__ = [
    "DemoTrial",
    "LABEL_STAGES",
    "ModelBuild",
    "OfflineError",
    "SUBJECT_NAME",
    "build_model",
    "default_subject_names",
    "label_file",
    "labeled_output",
    "load_subjects",
    "low_confidence_spans",
    "run_demo",
]

logger = logging.getLogger(__name__)

#: Progress stages of :func:`label_file`.
LABEL_STAGES = ("read", "model", "label", "write")

#: Fewest root-segment markers a trial needs to build a model from it.
MIN_ROOT_MARKERS = 3


class OfflineError(Exception):
    """An offline job cannot run on its input (one-line message naming the file)."""


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def _list(names, limit: int = 12) -> str:
    names = list(names)
    if not names:
        return "none"
    more = f" ... (+{len(names) - limit})" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _check_folder(path: str, what: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise OfflineError(f"{path}: cannot write the {what} (no folder {folder})")


# --------------------------------------------------------------------------
# model build
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ModelBuild:
    """What :func:`build_model` did.

    Attributes
    ----------
    template : Template
        The model that was saved.
    path : str
        Where it was saved.
    trial : str
        The labeled trial it was built from.
    n_frames : int
        Frames of the trial.
    columns : dict of str to list of str
        Marker -> the trial's point labels used for it (several when a
        marker is labeled more than once; their samples are merged).
    markers_missing : tuple of str
        Marker-set markers the trial has no point for.
    labels_ignored : tuple of str
        Trial labels that are not markers of the set (model outputs
        excluded), or belong to another subject prefix.
    swapped : tuple of (str, str)
        Marker pairs whose labels looked swapped in the trial and were
        swapped back in the model.
    """

    template: Template
    path: str
    trial: str
    n_frames: int
    columns: dict
    markers_missing: tuple[str, ...]
    labels_ignored: tuple[str, ...] = ()
    swapped: tuple = ()

    @property
    def markers_found(self) -> tuple[str, ...]:
        return tuple(m for m in self.template.markers if m in self.columns)

    def to_dict(self) -> dict:
        return {
            "model": self.path,
            "trial": self.trial,
            "marker_set": self.template.marker_set.name,
            "swapped": [list(p) for p in self.swapped],
            "n_frames": self.n_frames,
            "markers_found": list(self.markers_found),
            "markers_missing": list(self.markers_missing),
            "markers_without_geometry": [
                m for m, ok in zip(self.template.markers, self.template.present) if not ok
            ],
            "labels_ignored": list(self.labels_ignored),
        }


def _marker_columns(trial: C3DTrial, ms: MarkerSet, subject: str | None = None
                    ) -> tuple[dict[str, list[int]], list[str], list[int]]:
    """Columns of the trial per marker of ``ms`` (one subject prefix: *subject*'s, else the one
    with most markers), the ignored labels, and the columns of the other subjects' markers."""
    by_prefix: dict[str, dict[str, list[int]]] = {}
    ignored: list[str] = []
    for j, name in enumerate(trial.names):
        if trial.is_model_output[j]:
            continue
        canonical = ms.canonical(name) if name else None
        if canonical is None:
            if name and not name.startswith("*"):  # '*12': an unlabeled point, not a label
                ignored.append(trial.labels[j])
            continue
        by_prefix.setdefault(trial.prefixes[j], {}).setdefault(canonical, []).append(j)
    if not by_prefix:
        if subject is not None:
            raise OfflineError(f"{trial.path}: no {ms.name} marker labeled for subject {subject!r}")
        return {}, ignored, []
    if subject is not None:
        named = {p.rstrip(":").lower(): p for p in by_prefix}
        if subject.lower() not in named:
            raise OfflineError(
                f"{trial.path}: no subject {subject!r} (subjects with {ms.name} markers: "
                f"{', '.join(repr(p.rstrip(':')) if p else '(no prefix)' for p in by_prefix)})")
        prefix = named[subject.lower()]
    else:
        prefix = max(by_prefix, key=lambda p: (len(by_prefix[p]), -list(by_prefix).index(p)))
    others = [j for p, cols in by_prefix.items() if p != prefix for js in cols.values() for j in js]
    if len(by_prefix) > 1 and subject is None:
        others = [p or "(no prefix)" for p in by_prefix if p != prefix]
        logger.warning(
            "%s: labels of several subjects; using %r (%d markers), ignoring %s",
            trial.path, prefix or "(no prefix)", len(by_prefix[prefix]), ", ".join(others),
        )
    for p in by_prefix:
        if p != prefix:
            ignored += [trial.labels[j] for cols in by_prefix[p].values() for j in cols]
    return by_prefix[prefix], ignored, others


def _merged(points: np.ndarray, cols: list[int]) -> np.ndarray:
    """(n_frames, 3) of the column with most samples, gaps filled from the others."""
    counts = [int((~np.isnan(points[:, j, 0])).sum()) for j in cols]
    order = [cols[i] for i in np.argsort(counts, kind="stable")[::-1]]
    return _merge_columns(points, order)


def _extra_points(trial: C3DTrial, cols: dict[str, list[int]], points: np.ndarray,
                  others: list[int] = ()) -> np.ndarray | None:
    """(n_frames, k, 3) mm: the trial's points that are neither the model's markers nor model outputs.

    Unlabeled extra markers (a medial knee marker, a foot model's set) are
    kept for the template (:attr:`~kdlabel.engine.template.SegmentModel.extras_mm`);
    points the file does not declare as model outputs but that are computed
    (exactly rigid with markers: joint centres, segment axes) are left out,
    as the labeler leaves them out of its input.
    """
    taken = {j for js in cols.values() for j in js} | set(others)   # other subjects' markers are theirs
    cand = [j for j in range(len(trial.names)) if j not in taken and not trial.is_model_output[j]]
    if not cand:
        return None
    both = np.concatenate([points, trial.points_mm[:, cand]], axis=1)
    computed = computed_columns(both)[points.shape[1]:]
    keep = [j for j, c in zip(cand, computed) if not c]
    logger.debug("%s: %d extra points for the template (%d computed left out)", trial.path, len(keep),
                 len(cand) - len(keep))
    return trial.points_mm[:, keep] if keep else None


def build_model(
    trial_path: str | os.PathLike,
    *,
    marker_set_spec: str | MarkerSet,
    out_path: str | os.PathLike,
    fix_swaps: bool = True,
    subject: str | None = None,
) -> ModelBuild:
    """Build a model from a labeled C3D trial and save it as JSON.

    Parameters
    ----------
    trial_path : str or path-like
        A labeled C3D trial of any subject. Points are matched to markers
        by name through :meth:`MarkerSet.canonical` (case, subject prefix,
        aliases); declared model outputs are ignored; a marker labeled on
        several points is merged. With several subject prefixes, *subject*'s
        is used, else the one with the most markers.
    marker_set_spec : str or MarkerSet
        Built-in name, marker-set TOML file (see
        :func:`~kdlabel.replay.modelio.load_marker_set`), or a MarkerSet.
    out_path : str or path-like
        Model JSON to write (atomically).
    fix_swaps : bool
        For a built-in marker set, check the trial's labels for left/right
        inconsistent pairs (:func:`~kdlabel.engine.template.find_swapped_labels`
        against the built-in template) and swap them back, with a warning.
    subject : str, optional
        The subject prefix (``Alice`` for ``Alice:LFHD``, case ignored) whose
        markers the model is built from, in a trial of several subjects; the
        other subjects' markers are not taken for extra markers.

    Returns
    -------
    ModelBuild

    Raises
    ------
    OfflineError
        When the trial has fewer than 3 markers of the root segment, or its
        geometry cannot give a template, or has no *subject*.
    kdlabel.replay.c3dio.C3DError
        When the trial cannot be read.
    ModelError
        When the marker set cannot be loaded or the model cannot be written.
    """
    trial_str, out_str = os.fspath(trial_path), os.fspath(out_path)
    ms = marker_set_spec if isinstance(marker_set_spec, MarkerSet) else load_marker_set(
        marker_set_spec
    )
    _check_folder(out_str, "model")
    trial = read_c3d(trial_str)
    cols, ignored, others = _marker_columns(trial, ms, subject)
    root = ms.root
    root_found = [m for m in root.markers if m in cols]
    if len(root_found) < min(MIN_ROOT_MARKERS, len(root.markers)):
        found = [m for m in ms.markers if m in cols]
        raise OfflineError(
            f"{trial_str}: has {len(root_found)} of the {len(root.markers)} markers of the root "
            f"segment {root.name!r} of marker set {ms.name!r} (need {MIN_ROOT_MARKERS}: "
            f"{', '.join(root.markers)}); markers found: {_list(found)}"
        )
    points = np.full((trial.n_frames, ms.n_markers, 3), np.nan)
    for k, marker in enumerate(ms.markers):
        if marker in cols:
            points[:, k] = _merged(trial.points_mm, cols[marker])
    missing = tuple(m for m in ms.markers if m not in cols)
    if missing:
        logger.info("%s: no point for %d %s markers: %s", trial_str, len(missing), ms.name,
                       ", ".join(missing))
    extra = _extra_points(trial, cols, points, others)
    try:
        template = build_template(points, marker_set=ms, source=os.path.basename(trial_str),
                                  extra_points_mm=extra)
        swapped = []
        if fix_swaps and ms.name in BUILTIN_MARKER_SETS:
            # Labeled trials carry labeling mistakes; a left/right-inconsistent pair is fixed
            # (and reported) rather than taught to the labeler.
            swapped = find_swapped_labels(template, reference=builtin_template(ms.name))
            for a, b in swapped:
                ia, ib = ms.index(a), ms.index(b)
                points[:, [ia, ib]] = points[:, [ib, ia]]
                logger.warning("%s: %s and %s look swapped (their left/right mirror and anatomy disagree); "
                               "swapping them in the model", trial_str, a, b)
            if swapped:
                template = build_template(points, marker_set=ms, source=os.path.basename(trial_str),
                                          extra_points_mm=extra)
    except TemplateError as exc:
        raise OfflineError(f"{trial_str}: cannot build a {ms.name} model ({_one_line(exc)})") from exc
    save_model(template, out_str)
    return ModelBuild(
        template=template,
        path=out_str,
        trial=trial_str,
        n_frames=trial.n_frames,
        columns={m: [trial.labels[j] for j in cols[m]] for m in ms.markers if m in cols},
        markers_missing=missing,
        labels_ignored=tuple(ignored),
        swapped=tuple(swapped),
    )


# --------------------------------------------------------------------------
# labeling a file
# --------------------------------------------------------------------------


def labeled_output(
    raw_points: np.ndarray,
    residuals: np.ndarray,
    assignment: np.ndarray,
    *,
    usable: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points of a labeled output file from input points and a label assignment.

    Parameters
    ----------
    raw_points : ndarray of shape (n_frames, n_columns, 3)
        Input points (any units; NaN = missing).
    residuals : ndarray of shape (n_frames, n_columns)
        Input residuals.
    assignment : ndarray of shape (n_frames, n_markers), int
        Input column of every marker at every frame, -1 = not found.
    usable : ndarray of shape (n_columns,), bool, optional
        Columns that may become unidentified points (default: all); e.g.
        False for declared model outputs.

    Returns
    -------
    points : ndarray of shape (n_frames, n_markers + n_unidentified, 3)
        Marker points, then one point per input column with samples that
        no marker took (only those samples).
    residuals : ndarray of shape (n_frames, n_markers + n_unidentified)
        Residuals of the same samples, -1 where missing.
    unidentified_columns : ndarray of shape (n_unidentified,), int
        Input column of every unidentified point.
    """
    raw = np.asarray(raw_points, dtype=np.float64)
    res = np.asarray(residuals, dtype=np.float64)
    assign = np.asarray(assignment)
    n_frames, n_cols = raw.shape[:2]
    n_markers = assign.shape[1]
    # Flat indices and np.take: several times faster than fancy indexing on these shapes.
    lin = np.flatnonzero(assign >= 0)
    src = lin // max(n_markers, 1) * n_cols + assign.ravel()[lin]             # input sample
    marker_pts = np.full((n_frames, n_markers, 3), np.nan)
    marker_res = np.full((n_frames, n_markers), -1.0)
    marker_pts.reshape(-1, 3)[lin] = np.take(np.ascontiguousarray(raw).reshape(-1, 3), src, axis=0)
    marker_res.reshape(-1)[lin] = np.take(res, src)
    used = np.zeros((n_frames, n_cols), dtype=bool)
    used.reshape(-1)[src] = True
    present = ~missing_points(raw)
    unused = present & ~used
    if usable is not None:
        unused &= np.asarray(usable, dtype=bool)[None, :]
    extra = np.flatnonzero(unused.any(axis=0))
    extra_pts = np.where(unused[:, extra, None], raw[:, extra], np.nan)
    extra_res = np.where(unused[:, extra], res[:, extra], -1.0)
    return (
        np.concatenate([marker_pts, extra_pts], axis=1),
        np.concatenate([marker_res, extra_res], axis=1),
        extra,
    )


class _NoProgress:
    """Stand-in for :class:`StageProgress` when no progress is shown."""

    def stage(self, name: str) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext()


#: Labels under this confidence are listed in the report for review.
LOW_CONFIDENCE = 0.5
#: Low-confidence runs this close (seconds) are reported as one span.
LOW_CONFIDENCE_MERGE_S = 0.1


def low_confidence_spans(low: np.ndarray, *, merge_gap: int = 1) -> list[list[int]]:
    """Runs of True in *low* as ``[first, last]`` frame indices (inclusive).

    Parameters
    ----------
    low : ndarray of shape (n_frames,) bool
    merge_gap : int, default 1
        Runs separated by at most this many frames are one span.
    """
    low = np.asarray(low, dtype=bool)
    if low.ndim != 1:
        raise ValueError(f"low: expected shape (n_frames,), got {low.shape}")
    edges = np.diff(np.concatenate(([0], low.view(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    if starts.size == 0:
        return []
    keep = np.concatenate(([True], starts[1:] - ends[:-1] - 1 > merge_gap))
    first = starts[keep]
    last = np.concatenate((ends[:-1][keep[1:]], ends[-1:]))
    return [[int(a), int(b)] for a, b in zip(first, last)]


#: A subject's name: what its labels are prefixed with (``NAME:LFHD``), as Vicon names them.
SUBJECT_NAME = re.compile(r"[A-Za-z0-9_.-]+")


def load_subjects(model_spec) -> list[tuple[str | None, Template, str]]:
    """The subjects a :func:`label_file` model spec names, their models loaded.

    Parameters
    ----------
    model_spec : str, Template, or sequence of (str or None, str or Template)
        One model (built-in name, model JSON or Template: one subject, labels
        without prefix), or one ``(name, model)`` per subject captured
        together: labels ``NAME:MARKER``, subjects labeled in this order
        (``name`` None: no prefix; only for a single subject).

    Returns
    -------
    list of (name or None, Template, model name)

    Raises
    ------
    OfflineError
        On an empty list, an invalid or repeated name, or a subject without
        a name beside others.
    ModelError
        When a model cannot be loaded.
    """
    def one(spec) -> tuple[Template, str]:
        if isinstance(spec, Template):
            return spec, spec.source or "<template>"
        return load_model(spec), os.fspath(spec)

    return [(name, *one(spec)) for name, spec in _subject_specs(model_spec)]


def _subject_specs(model_spec) -> list[tuple[str | None, object]]:
    """(name or None, model) per subject of a model spec, names checked (nothing loaded)."""
    if isinstance(model_spec, (str, os.PathLike, Template)):
        return [(None, model_spec)]
    items = list(model_spec)
    if not items:
        raise OfflineError("model: expected at least one subject, got none")
    seen = set()
    for name, spec in items:
        if name is None and len(items) > 1:
            raise OfflineError(f"model {spec}: every subject needs a name when several are labeled "
                               f"(NAME=MODEL)")
        if name is not None and not SUBJECT_NAME.fullmatch(name):
            raise OfflineError(f"subject name {name!r}: expected letters, digits, '_', '.' or '-'")
        if name is not None and name.lower() in seen:
            raise OfflineError(f"subject name {name!r}: given twice")
        seen.add(None if name is None else name.lower())
    return items


def default_subject_names(specs) -> list[str]:
    """Names for subjects given without one: the model's file stem (or built-in name),
    numbered from 1 when several share it (``cmu41_1``, ``cmu41_2``)."""
    stems = [Path(os.fspath(s)).stem if isinstance(s, (str, os.PathLike)) else "subject" for s in specs]
    return [f"{st}_{stems[:k].count(st) + 1}" if stems.count(st) > 1 else st for k, st in enumerate(stems)]


def label_file(
    in_path: str | os.PathLike,
    *,
    model_spec: str | Template,
    out_path: str | os.PathLike,
    method: str = "local-kdtree",
    report_path: str | os.PathLike | None = None,
    progress: StageProgress | None = None,
    min_confidence: float = 0.0,
) -> dict:
    """Label a C3D trial and write the labeled C3D file (and optionally a JSON report).

    Parameters
    ----------
    in_path : str or path-like
        Input trial. Its labels are not used; declared model outputs
        (``POINT:ANGLES`` ... entries: angles, forces, not positions) are
        left out of labeling and of the output.
    model_spec : str, Template, or sequence of (name, model)
        Built-in model name, model JSON file, or a loaded Template; or one
        ``(name, model)`` per subject captured together (see
        :func:`load_subjects`): every subject's markers are written, in
        that order, as ``NAME:MARKER``, then the unidentified points.
    out_path : str or path-like
        Labeled C3D file to write (see the module docstring); must differ
        from ``in_path``.
    method : {"local-kdtree", "similarity-kdtree"}, default "local-kdtree"
    report_path : str or path-like, optional
        Also write the report as JSON there.
    progress : StageProgress, optional
        Advanced through :data:`LABEL_STAGES`.
    min_confidence : float, default 0.0
        Labels under this confidence are not written: their samples go to
        the unidentified points instead (fewer false labels for more
        missed ones; see the README's Confidence paragraph).

    Returns
    -------
    report : dict
        JSON-ready: ``input``, ``output``, ``model``, ``method``,
        ``marker_set``, ``n_frames``, ``rate_hz``, ``markers`` (per marker:
        ``name``, ``confidence`` (mean over its labeled frames),
        ``frames_labeled``, ``fraction_labeled`` (as written),
        ``frames_below_min_confidence`` (not written),
        ``frames_low_confidence`` (labeled under :data:`LOW_CONFIDENCE`,
        written or not) and ``low_confidence_spans``,
        ``[first, last]`` frame indices into the file, 0 = its first frame,
        runs closer than :data:`LOW_CONFIDENCE_MERGE_S` joined: where to
        look when checking the labels),
        ``n_markers_found``, ``segments``, ``timings_s`` (read, model, the
        labeler's stages, write (with freeing ezc3d's copy of the input),
        total), ``fps`` (frames per second of
        labeling), ``fps_end_to_end``, ``n_unidentified_points``,
        ``min_confidence``, ``n_labels_below_min_confidence``, ``info``;
        ``subjects`` (per subject: ``name``, ``model``, ``marker_set``,
        ``n_markers_found``, ``info``). With several subjects, ``model`` and
        ``marker_set`` join theirs with ``+``, marker names carry the
        subject prefix and every segment its ``subject``.

    Raises
    ------
    OfflineError
        On an invalid method, an output that would overwrite the input, or
        a missing output folder.
    kdlabel.replay.c3dio.C3DError
        When the input cannot be read or the output cannot be written.
    ModelError
        When the model cannot be loaded.
    kdlabel.engine.labeler.LabelingError
        When the trial cannot be labeled (e.g. it lacks most markers).
    """
    in_str, out_str = os.fspath(in_path), os.fspath(out_path)
    report_str = os.fspath(report_path) if report_path is not None else None
    if method not in METHODS:
        raise OfflineError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if not 0.0 <= min_confidence <= 1.0:
        raise OfflineError(f"min_confidence: expected a number in [0, 1], got {min_confidence!r}")
    _subject_specs(model_spec)                     # names checked before anything is read
    if os.path.exists(out_str) and os.path.exists(in_str) and os.path.samefile(in_str, out_str):
        raise OfflineError(f"{out_str}: the output would overwrite the input file")
    _check_folder(out_str, "labeled C3D file")
    if report_str is not None:
        _check_folder(report_str, "report")
    bar = progress if progress is not None else _NoProgress()
    timings: dict[str, float] = {}
    t_start = time.perf_counter()

    with bar.stage("read"):
        t = time.perf_counter()
        trial = read_c3d(in_str)
        timings["read"] = time.perf_counter() - t
    with bar.stage("model"):
        t = time.perf_counter()
        subjects = load_subjects(model_spec)
        timings["model"] = time.perf_counter() - t
    model_name = " + ".join(name for _, _, name in subjects)
    prefixes = ["" if name is None else f"{name}:" for name, _, _ in subjects]
    markers = [p + m for p, (_, tmpl, _) in zip(prefixes, subjects) for m in tmpl.marker_set.markers]

    usable = ~trial.is_model_output
    points_mm = trial.points_mm
    if not usable.all():
        points_mm = points_mm.copy()
        points_mm[:, ~usable] = np.nan
        logger.info("%s: %d declared model outputs (angles, forces, ...) left out", in_str,
                    int((~usable).sum()))
    with bar.stage("label"):
        t = time.perf_counter()
        results: list[LabelResult] = label_subjects(points_mm, [tmpl for _, tmpl, _ in subjects],
                                                    rate_hz=trial.rate_hz, method=method)
        label_s = time.perf_counter() - t
    for result in results:
        for stage, seconds in result.timings_s.items():
            timings[stage] = timings.get(stage, 0.0) + float(seconds)

    assign = np.concatenate([np.asarray(r.assignment) for r in results], axis=1)
    if assign.shape != (trial.n_frames, len(markers)) or (
        assign.size and (assign.max() >= trial.n_points or assign.min() < -1)
    ):
        raise LabelingError(
            f"{in_str}: the labeler returned an assignment of shape {assign.shape} with columns "
            f"outside 0..{trial.n_points - 1} (expected ({trial.n_frames}, {len(markers)}))"
        )
    conf = np.concatenate([np.asarray(r.confidence) for r in results], axis=1)
    low = (assign >= 0) & (conf < LOW_CONFIDENCE)
    dropped = (assign >= 0) & (conf < min_confidence)
    if dropped.any():
        assign = np.where(dropped, -1, assign)
    points, residuals, extra_cols = labeled_output(
        trial.raw_points, trial.residuals, assign, usable=usable
    )
    labels = markers + [f"*{i}" for i in range(extra_cols.size)]
    descriptions = [""] * len(markers) + [
        f"unidentified samples of input point {int(j) + 1}" for j in extra_cols
    ]
    with bar.stage("write"):
        t = time.perf_counter()
        write_c3d(out_str, source=trial, labels=labels, raw_points=points, residuals=residuals,
                  descriptions=descriptions)
        # The last use of ezc3d's copy of the input: freeing it is part of the I/O.
        trial.release()
        timings["write"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_start

    seen = assign >= 0
    frames_labeled = seen.sum(axis=0)
    confidence = np.concatenate([r.marker_confidence for r in results])
    n_found = [int((r.assignment >= 0).any(axis=0).sum()) for r in results]
    merge_gap = max(1, int(round(LOW_CONFIDENCE_MERGE_S * trial.rate_hz)))
    n = trial.n_frames
    report = {
        "input": in_str,
        "output": out_str,
        "model": model_name,
        "model_source": " + ".join(tmpl.source for _, tmpl, _ in subjects),
        "method": method,
        "marker_set": " + ".join(tmpl.marker_set.name for _, tmpl, _ in subjects),
        "n_frames": n,
        "first_frame": trial.first_frame,
        "rate_hz": trial.rate_hz,
        "units": trial.units,
        "n_input_points": trial.n_points,
        "n_model_outputs_ignored": int((~usable).sum()),
        "markers": [
            {
                "name": name,
                "confidence": round(float(confidence[k]), 4),
                "frames_labeled": int(frames_labeled[k]),
                "fraction_labeled": round(float(frames_labeled[k]) / n, 4) if n else 0.0,
                "frames_low_confidence": int(low[:, k].sum()),
                "frames_below_min_confidence": int(dropped[:, k].sum()),
                "low_confidence_spans": low_confidence_spans(low[:, k], merge_gap=merge_gap),
            }
            for k, name in enumerate(markers)
        ],
        "n_markers_found": int((frames_labeled > 0).sum()),
        "n_labeled_marker_frames": int(seen.sum()),
        "min_confidence": float(min_confidence),
        "n_labels_below_min_confidence": int(dropped.sum()),
        "segments": [seg if name is None else {**seg, "subject": name}
                     for (name, _, _), r in zip(subjects, results) for seg in r.segments],
        "timings_s": {k: round(v, 4) for k, v in timings.items()},
        "fps": round(n / label_s, 1) if label_s > 0 else None,
        "fps_end_to_end": round(n / timings["total"], 1) if timings["total"] > 0 else None,
        "n_unidentified_points": int(extra_cols.size),
        "info": dict(results[0].info) if len(results) == 1 else {"n_subjects": len(results)},
        "subjects": [
            {"name": name, "model": mname, "marker_set": tmpl.marker_set.name, "n_markers_found": nf,
             "info": dict(r.info)}
            for (name, tmpl, mname), r, nf in zip(subjects, results, n_found)
        ],
    }
    if report_str is not None:
        try:
            write_json_atomic(report_str, report, what="report")
        except ModelError as exc:
            raise OfflineError(str(exc)) from exc
    return report


# --------------------------------------------------------------------------
# demo (no user files)
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DemoTrial:
    """One synthetic trial of :func:`run_demo`, labeled and evaluated.

    Attributes
    ----------
    motion : str
    n_frames : int
    rate_hz : float
    n_columns : int
        Unlabeled point columns given to the labeler (fragments and ghosts).
    evaluation : EvalResult
    timings_s : dict of str to float
        generate, perturb, the labeler's stages, evaluate.
    label_s : float
        Wall time of labeling.
    info : dict
        Subject height, seeds, the labeler's info.
    """

    motion: str
    n_frames: int
    rate_hz: float
    n_columns: int
    evaluation: EvalResult
    timings_s: dict = field(default_factory=dict)
    label_s: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def fps(self) -> float:
        """Frames labeled per second of labeling wall time."""
        return self.n_frames / self.label_s if self.label_s > 0 else float("inf")


def _truth_points(points_mm: np.ndarray, truth: np.ndarray, n_markers: int) -> np.ndarray:
    """(n_frames, n_markers, 3): every marker's samples as visible in the unlabeled columns."""
    out = np.full((points_mm.shape[0], n_markers, 3), np.nan)
    for j in np.flatnonzero(truth >= 0):
        ok = ~np.isnan(points_mm[:, j, 0])
        out[ok, truth[j]] = points_mm[ok, j]
    return out


def run_demo(
    *,
    marker_set: str = "cmu41",
    motions: tuple[str, ...] = ("walk", "rom"),
    duration_s: float = 8.0,
    rate_hz: float = 120.0,
    seed: int = 1,
    noise_mm: float = 0.5,
    soft_tissue_mm: float = 2.0,
    ghosts: int = 3,
    method: str = "local-kdtree",
    save_dir: str | os.PathLike | None = None,
    template: Template | None = None,
) -> list[DemoTrial]:
    """Label synthetic trials of a varied subject with a built-in model and score them.

    For every motion: generate a trial of a subject drawn from ``seed``
    (anthropometry and marker placement differ from the built-in
    template's generic subject; height 1.55-1.95 m), hide its labels
    (fragmented, shuffled columns, ``ghosts`` ghost tracks), label it with
    the built-in model of ``marker_set`` and compare with the truth.

    Parameters
    ----------
    marker_set : {"cmu41", "pig"}, default "cmu41"
    motions : tuple of str, default ("walk", "rom")
        Synthetic motions (see :func:`kdlabel.engine.synthetic.generate_trial`).
    duration_s, rate_hz : float
        Length (s) and frame rate (Hz) of every trial.
    seed : int, default 1
        Subject, motion, noise and perturbation seed.
    noise_mm, soft_tissue_mm : float
        Measurement noise (std per coordinate) and soft-tissue wobble (RMS), mm.
    ghosts : int, default 3
        Ghost tracks added to every trial.
    method : {"local-kdtree", "similarity-kdtree"}
    save_dir : str or path-like, optional
        Also write ``demo_<motion>_unlabeled.c3d`` (the labeler's input) and
        ``demo_<motion>_truth.c3d`` (the hidden labels) there, to try
        ``kdlabel label`` and ``kdlabel eval`` on them.
    template : Template, optional
        Use this model instead of the built-in one of ``marker_set``.

    Returns
    -------
    list of DemoTrial
        One per motion.

    Raises
    ------
    OfflineError
        For an unknown marker set, method or motion, or invalid numbers.
    kdlabel.engine.labeler.LabelingError
        When a trial cannot be labeled.
    """
    from kdlabel.engine.perturb import make_unlabeled
    from kdlabel.engine.synthetic import generate_trial

    if method not in METHODS:
        raise OfflineError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if template is None:
        try:
            template = load_model(marker_set)
        except ModelError as exc:
            raise OfflineError(f"demo: {exc}") from exc
    if save_dir is not None and not os.path.isdir(save_dir):
        raise OfflineError(f"{os.fspath(save_dir)}: no such folder (demo --save-dir)")
    ms = template.marker_set
    rng = np.random.default_rng([int(seed), 7])
    height_m = float(np.round(rng.uniform(1.55, 1.95), 3))
    heading_deg = float(np.round(rng.uniform(0.0, 360.0), 1))
    trials = []
    for i, motion in enumerate(motions):
        timings: dict[str, float] = {}
        t = time.perf_counter()
        try:
            syn = generate_trial(marker_set=marker_set, motion=motion, duration_s=duration_s,
                                 rate_hz=rate_hz, height_m=height_m, seed=int(seed),
                                 subject_variation=True, noise_mm=noise_mm,
                                 soft_tissue_mm=soft_tissue_mm, heading_deg=heading_deg)
            timings["generate"] = time.perf_counter() - t
            if tuple(syn.labels) != ms.markers:
                raise OfflineError(
                    f"demo: the synthetic {marker_set} markers do not match model {ms.name!r}"
                )
            t = time.perf_counter()
            pert = make_unlabeled(syn.points_mm, rate_hz=rate_hz, seed=int(seed) * 1000 + i,
                                  fragment=True, ghosts=int(ghosts), shuffle=True)
            timings["perturb"] = time.perf_counter() - t
        except (ValueError, TypeError) as exc:
            raise OfflineError(f"demo: {_one_line(exc)}") from exc
        if save_dir is not None:
            from .c3dio import write_new_c3d

            base = Path(save_dir) / f"demo_{motion}"
            write_new_c3d(f"{base}_unlabeled.c3d", labels=[f"*{j}" for j in range(pert.points_mm.shape[1])],
                          points_mm=pert.points_mm, rate_hz=rate_hz)
            write_new_c3d(f"{base}_truth.c3d", labels=list(ms.markers),
                          points_mm=_truth_points(pert.points_mm, pert.truth, ms.n_markers),
                          rate_hz=rate_hz)
        t = time.perf_counter()
        result = label_trial(pert.points_mm, template, rate_hz=rate_hz, method=method)
        label_s = time.perf_counter() - t
        timings.update({k: float(v) for k, v in result.timings_s.items()})
        t = time.perf_counter()
        assign = result.assignment
        f, k = np.nonzero(assign >= 0)
        out = np.full((assign.shape[0], ms.n_markers, 3), np.nan)
        out[f, k] = pert.points_mm[f, assign[f, k]]
        truth = _truth_points(pert.points_mm, pert.truth, ms.n_markers)
        evaluation = compare_labels(out, truth, markers=ms.markers)
        timings["evaluate"] = time.perf_counter() - t
        trials.append(DemoTrial(
            motion=motion, n_frames=int(assign.shape[0]), rate_hz=float(rate_hz),
            n_columns=int(pert.points_mm.shape[1]), evaluation=evaluation, timings_s=timings,
            label_s=label_s,
            info={"height_m": height_m, "heading_deg": heading_deg, "seed": int(seed),
                  "n_ghosts": int(ghosts), "labeler": dict(result.info)},
        ))
    return trials
