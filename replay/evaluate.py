"""Accuracy of a labeled trial against a ground-truth labeled trial.

The comparison itself is :func:`compare_labels`, a pure function on aligned
arrays; :func:`evaluate_files` reads two C3D files (``kdlabel label``
output and a truth file), matches their markers by name and calls it.

Definitions, per marker ``k`` and frame ``f`` (a *marker-frame*):

* **correct**: both OUT and TRUTH have the marker and OUT's position equals
  TRUTH's within ``tolerance_mm`` (OUT copies input coordinates, so a
  correct label reproduces the truth position to float32 precision);
* **missed**: TRUTH has the marker but OUT does not, or OUT has it at
  another position;
* **false**: OUT has the marker but TRUTH does not, or TRUTH has it at
  another position.

So ``correct + missed`` is the number of truth marker-frames, and a wrong
label counts once as missed and once as false. A frame is **fully
correct** (the paper's "labeled frame") when no marker is missed or false
in it.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

import numpy as np

from kdlabel.engine._util import missing_points
from kdlabel.engine.markersets import MarkerSet

__all__ = [
    "DEFAULT_TOLERANCE_MM",
    "EvalResult",
    "EvaluationError",
    "combine_results",
    "compare_labels",
    "evaluate_files",
    "format_eval_table",
]

logger = logging.getLogger(__name__)

#: Default position tolerance of a correct label, mm.
DEFAULT_TOLERANCE_MM = 0.5


class EvaluationError(Exception):
    """Two trials cannot be compared (one-line message naming the files)."""


def _fraction(num: int | float, den: int | float) -> float:
    return float(num) / float(den) if den else float("nan")


@dataclass(frozen=True, eq=False)
class EvalResult:
    """Per-marker and overall accuracy of labels against ground truth.

    Attributes
    ----------
    markers : tuple of str, length n_markers
        Evaluated markers.
    n_truth, n_correct, n_missed, n_false : ndarray of shape (n_markers,), int
        Marker-frame counts per marker (see the module docstring).
    frame_fully_correct : ndarray of shape (n_frames,), bool
        Frames in which no marker is missed or false.
    frame_has_truth : ndarray of shape (n_frames,), bool
        Frames in which the truth has at least one evaluated marker.
    tolerance_mm : float
        Position tolerance of a correct label.
    info : dict
        Where the arrays came from (files, matched names, ignored names).
    """

    markers: tuple[str, ...]
    n_truth: np.ndarray
    n_correct: np.ndarray
    n_missed: np.ndarray
    n_false: np.ndarray
    frame_fully_correct: np.ndarray
    frame_has_truth: np.ndarray
    tolerance_mm: float = DEFAULT_TOLERANCE_MM
    info: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.frame_fully_correct.shape[0])

    @property
    def total_truth(self) -> int:
        return int(self.n_truth.sum())

    @property
    def total_correct(self) -> int:
        return int(self.n_correct.sum())

    @property
    def total_missed(self) -> int:
        return int(self.n_missed.sum())

    @property
    def total_false(self) -> int:
        return int(self.n_false.sum())

    @property
    def correct_fraction(self) -> float:
        """Correct marker-frames / truth marker-frames (NaN when truth is empty)."""
        return _fraction(self.total_correct, self.total_truth)

    @property
    def missed_fraction(self) -> float:
        """Missed marker-frames / truth marker-frames."""
        return _fraction(self.total_missed, self.total_truth)

    @property
    def false_fraction(self) -> float:
        """False marker-frames / truth marker-frames."""
        return _fraction(self.total_false, self.total_truth)

    @property
    def n_fully_correct_frames(self) -> int:
        return int(self.frame_fully_correct.sum())

    @property
    def fully_correct_fraction(self) -> float:
        """Fully-correct frames / all frames."""
        return _fraction(self.n_fully_correct_frames, self.n_frames)

    def to_dict(self) -> dict:
        """JSON-ready summary: overall counts and fractions, then one entry per marker."""
        def num(x: float) -> float | None:
            return None if not np.isfinite(x) else round(float(x), 6)

        return {
            "tolerance_mm": float(self.tolerance_mm),
            "n_frames": self.n_frames,
            "overall": {
                "truth": self.total_truth,
                "correct": self.total_correct,
                "missed": self.total_missed,
                "false": self.total_false,
                "correct_fraction": num(self.correct_fraction),
                "missed_fraction": num(self.missed_fraction),
                "false_fraction": num(self.false_fraction),
                "fully_correct_frames": self.n_fully_correct_frames,
                "fully_correct_fraction": num(self.fully_correct_fraction),
            },
            "markers": {
                name: {
                    "truth": int(self.n_truth[k]),
                    "correct": int(self.n_correct[k]),
                    "missed": int(self.n_missed[k]),
                    "false": int(self.n_false[k]),
                    "correct_fraction": num(_fraction(self.n_correct[k], self.n_truth[k])),
                }
                for k, name in enumerate(self.markers)
            },
            "info": self.info,
        }


def combine_results(results, *, info: dict | None = None) -> EvalResult:
    """One result over several files: counts summed per marker (markers in order of first
    appearance), frames concatenated.

    Raises
    ------
    EvaluationError
        With no results, or results scored at different tolerances.
    """
    results = list(results)
    if not results:
        raise EvaluationError("combine_results: expected at least one result, got none")
    tols = {float(r.tolerance_mm) for r in results}
    if len(tols) > 1:
        raise EvaluationError(f"combine_results: expected one tolerance, got {sorted(tols)}")
    markers: list[str] = []
    for r in results:
        markers += [m for m in r.markers if m not in markers]
    index = {m: k for k, m in enumerate(markers)}
    counts = {name: np.zeros(len(markers), dtype=np.int64)
              for name in ("n_truth", "n_correct", "n_missed", "n_false")}
    for r in results:
        at = np.array([index[m] for m in r.markers], dtype=np.int64)
        for name, total in counts.items():
            np.add.at(total, at, np.asarray(getattr(r, name), dtype=np.int64))
    return EvalResult(
        markers=tuple(markers), **counts,
        frame_fully_correct=np.concatenate([r.frame_fully_correct for r in results]),
        frame_has_truth=np.concatenate([r.frame_has_truth for r in results]),
        tolerance_mm=tols.pop(), info=dict(info or {}),
    )


def compare_labels(
    out_mm: np.ndarray,
    truth_mm: np.ndarray,
    *,
    markers: tuple[str, ...] | list[str],
    tolerance_mm: float = DEFAULT_TOLERANCE_MM,
    info: dict | None = None,
) -> EvalResult:
    """Count correct, missed and false marker-frames of aligned label arrays.

    Parameters
    ----------
    out_mm : array-like of shape (n_frames, n_markers, 3)
        Labeled positions to evaluate, mm; NaN = the marker is not labeled
        at that frame.
    truth_mm : array-like of shape (n_frames, n_markers, 3)
        Ground-truth positions of the same markers, mm; NaN = absent.
    markers : sequence of str, length n_markers
        Marker names (for the result).
    tolerance_mm : float, default 0.5
        Largest distance between OUT and TRUTH of a correct label, mm.
    info : dict, optional
        Stored in the result.

    Returns
    -------
    EvalResult

    Raises
    ------
    EvaluationError
        On mismatched shapes or a negative or non-finite tolerance.
    """
    out = np.asarray(out_mm, dtype=np.float64)
    truth = np.asarray(truth_mm, dtype=np.float64)
    markers = tuple(markers)
    if out.ndim != 3 or out.shape[2] != 3 or out.shape != truth.shape:
        raise EvaluationError(
            f"labels and truth must have the same shape (n_frames, n_markers, 3), got "
            f"{out.shape} and {truth.shape}"
        )
    if out.shape[1] != len(markers):
        raise EvaluationError(
            f"expected {out.shape[1]} marker names for {out.shape[1]} markers, got {len(markers)}"
        )
    if not (np.isfinite(tolerance_mm) and tolerance_mm >= 0):
        raise EvaluationError(f"tolerance_mm: expected a finite value >= 0, got {tolerance_mm!r}")
    has_out = ~missing_points(out)
    has_truth = ~missing_points(truth)
    both = has_out & has_truth
    dist = np.full(has_out.shape, np.inf)
    dist[both] = np.linalg.norm(out[both] - truth[both], axis=1)
    correct = both & (dist <= tolerance_mm)
    missed = has_truth & ~correct
    false = has_out & ~correct
    fully = ~(missed | false).any(axis=1)
    return EvalResult(
        markers=markers,
        n_truth=has_truth.sum(axis=0).astype(np.int64),
        n_correct=correct.sum(axis=0).astype(np.int64),
        n_missed=missed.sum(axis=0).astype(np.int64),
        n_false=false.sum(axis=0).astype(np.int64),
        frame_fully_correct=fully,
        frame_has_truth=has_truth.any(axis=1),
        tolerance_mm=float(tolerance_mm),
        info=dict(info or {}),
    )


def _is_unlabeled_name(name: str) -> bool:
    return not name or name.startswith("*")


def _columns_by_name(trial, key_of, prefix_of=None, *, whole=False) -> tuple[dict[str, list[int]], list[str]]:
    """Columns per marker key (``key_of(name) -> key or None``), in column order; with
    ``prefix_of(subject prefix) -> prefix or None``, keys are ``prefix + key`` (None: the
    point is ignored), or with *whole* ``key_of(prefix + name)``."""
    found: dict[str, list[int]] = {}
    ignored: list[str] = []
    for j, name in enumerate(trial.names):
        if trial.is_model_output[j] or _is_unlabeled_name(name):
            continue
        prefix = "" if prefix_of is None else prefix_of(trial.prefixes[j])
        if prefix is None:
            key = None
        elif whole:
            key = key_of(prefix + name)
        else:
            key = key_of(name)
            key = None if key is None else prefix + key
        if key is None:
            ignored.append(trial.labels[j])
            continue
        found.setdefault(key, []).append(j)
    return found, ignored


def _merge_columns(points: np.ndarray, cols: list[int]) -> np.ndarray:
    """(n_frames, 3): the first column, its gaps filled from the next ones."""
    merged = points[:, cols[0]].copy()
    for j in cols[1:]:
        gap = np.isnan(merged[:, 0])
        merged[gap] = points[gap, j]
    return merged


def evaluate_files(
    out_path: str | os.PathLike,
    *,
    truth_path: str | os.PathLike,
    marker_set: MarkerSet | None = None,
    tolerance_mm: float = DEFAULT_TOLERANCE_MM,
) -> EvalResult:
    """Compare a labeled C3D file with a ground-truth labeled C3D file.

    Parameters
    ----------
    out_path : str or path-like
        The labels to evaluate (e.g. ``kdlabel label`` output). Its labeled
        points (not ``*k``, not declared model outputs) are the evaluated
        markers.
    truth_path : str or path-like
        Ground truth; labels may carry subject prefixes. Its points that do
        not match an evaluated marker are ignored (listed in ``info``).
    marker_set : MarkerSet, optional
        Match names through :meth:`MarkerSet.canonical` (case, prefixes,
        aliases); OUT markers outside the set are not evaluated. Without
        it, names match exactly after stripping prefixes, else
        case-insensitively. When OUT's labels carry several subject
        prefixes (several subjects labeled together), the prefix is part of
        the name: ``Alice:LFHD`` is compared with the truth's point of that
        subject (prefix case ignored).
    tolerance_mm : float, default 0.5
        See :func:`compare_labels`.

    Returns
    -------
    EvalResult

    Raises
    ------
    kdlabel.replay.c3dio.C3DError
        When a file cannot be read.
    EvaluationError
        When the files have different rates, no common frames, or no marker
        in common.

    Notes
    -----
    Frames are aligned by their absolute index (``first_frame`` + row);
    only frames present in both files are compared. Positions are compared
    in mm (each file's own units). A marker name given to several points of
    one file is merged (first point, gaps filled from the others).
    """
    from .c3dio import read_c3d

    out_str, truth_str = os.fspath(out_path), os.fspath(truth_path)
    out = read_c3d(out_str)
    truth = read_c3d(truth_str)
    if abs(out.rate_hz - truth.rate_hz) > 1e-6 * max(out.rate_hz, truth.rate_hz):
        raise EvaluationError(
            f"{out_str}: point rate {out.rate_hz:g} Hz differs from the truth file "
            f"{truth_str} ({truth.rate_hz:g} Hz)"
        )
    start = max(out.first_frame, truth.first_frame)
    stop = min(out.first_frame + out.n_frames, truth.first_frame + truth.n_frames)
    if stop <= start:
        raise EvaluationError(
            f"{out_str}: no frame in common with the truth file {truth_str} (frames "
            f"{out.first_frame}-{out.first_frame + out.n_frames - 1} vs "
            f"{truth.first_frame}-{truth.first_frame + truth.n_frames - 1})"
        )
    if (out.first_frame, out.n_frames) != (truth.first_frame, truth.n_frames):
        logger.warning(
            "%s and %s cover different frames (%d-%d vs %d-%d); comparing the %d frames in "
            "common (a recording of kdlabel listen keeps the file's frame numbers when the "
            "file is replayed with --c3d-frames)",
            out_str, truth_str, out.first_frame, out.first_frame + out.n_frames - 1,
            truth.first_frame, truth.first_frame + truth.n_frames - 1, stop - start,
        )
    o_rows = slice(start - out.first_frame, stop - out.first_frame)
    t_rows = slice(start - truth.first_frame, stop - truth.first_frame)

    # Several subjects in OUT (``kdlabel label -m A=... -m B=...``): a marker is its subject's,
    # and the truth's points are matched by subject prefix too (case ignored).
    subjects = list(dict.fromkeys(
        out.prefixes[j] for j, name in enumerate(out.names)
        if not out.is_model_output[j] and not _is_unlabeled_name(name)))
    by_subject = len(subjects) > 1
    own = (lambda p: p) if by_subject else None
    to_out = {p.lower(): p for p in reversed(subjects)}
    theirs = (lambda p: to_out.get(p.lower())) if by_subject else None
    if marker_set is not None:
        out_cols, out_ignored = _columns_by_name(out, marker_set.canonical, own)
        order = [p + m for p in (subjects if by_subject else [""]) for m in marker_set.markers
                 if p + m in out_cols]
        truth_cols, truth_ignored = _columns_by_name(truth, marker_set.canonical, theirs)
    else:
        out_cols, out_ignored = _columns_by_name(out, lambda n: n, own)
        order = list(out_cols)
        exact = set(order)
        upper = {m.upper(): m for m in reversed(order)}

        def truth_key(name: str) -> str | None:
            if name in exact:
                return name
            return upper.get(name.upper())

        # With subjects, the prefix is part of the key: prefix + name matched as a whole.
        truth_cols, truth_ignored = _columns_by_name(truth, truth_key, theirs, whole=True)
    if not order:
        raise EvaluationError(
            f"{out_str}: no labeled marker to evaluate"
            + (f" from marker set {marker_set.name!r}" if marker_set is not None else "")
            + f" (labels: {', '.join(out.labels[:8])}{' ...' if out.n_points > 8 else ''})"
        )
    common = [m for m in order if m in truth_cols]
    if not common:
        raise EvaluationError(
            f"{truth_str}: no marker in common with {out_str} (evaluated markers: "
            f"{', '.join(order[:8])}{' ...' if len(order) > 8 else ''})"
        )
    n = stop - start
    out_arr = np.full((n, len(order), 3), np.nan)
    truth_arr = np.full((n, len(order), 3), np.nan)
    out_pts = out.points_mm[o_rows]
    truth_pts = truth.points_mm[t_rows]
    for k, name in enumerate(order):
        out_arr[:, k] = _merge_columns(out_pts, out_cols[name])
        if name in truth_cols:
            truth_arr[:, k] = _merge_columns(truth_pts, truth_cols[name])
    absent = [m for m in order if m not in truth_cols]
    if absent:
        logger.info("%s has no point for %d evaluated markers (%s): their labels count as false",
                    truth_str, len(absent), ", ".join(absent))
    info = {
        "output": out_str,
        "truth": truth_str,
        "marker_set": marker_set.name if marker_set is not None else None,
        "frames": [int(start), int(stop - 1)],
        "markers_absent_from_truth": absent,
        "output_labels_ignored": out_ignored,
        "truth_labels_ignored": truth_ignored,
        "duplicate_labels": {
            "output": [m for m, c in out_cols.items() if len(c) > 1],
            "truth": [m for m, c in truth_cols.items() if len(c) > 1],
        },
    }
    return compare_labels(out_arr, truth_arr, markers=order, tolerance_mm=tolerance_mm, info=info)


def format_eval_table(result: EvalResult) -> str:
    """The per-marker table and the overall lines of a result, as plain text."""
    def pct(x: float) -> str:
        return "   n/a" if not np.isfinite(x) else f"{100.0 * x:6.2f}"

    width = max([len("overall")] + [len(m) for m in result.markers])
    head = f"{'marker':<{width}}  {'truth':>7}  {'correct':>7}  {'missed':>7}  {'false':>7}  {'correct%':>8}"
    lines = [head, "-" * len(head)]
    for k, name in enumerate(result.markers):
        lines.append(
            f"{name:<{width}}  {result.n_truth[k]:>7d}  {result.n_correct[k]:>7d}  "
            f"{result.n_missed[k]:>7d}  {result.n_false[k]:>7d}  "
            f"{pct(_fraction(result.n_correct[k], result.n_truth[k])):>8}"
        )
    lines.append("-" * len(head))
    lines.append(
        f"{'overall':<{width}}  {result.total_truth:>7d}  {result.total_correct:>7d}  "
        f"{result.total_missed:>7d}  {result.total_false:>7d}  {pct(result.correct_fraction):>8}"
    )
    lines.append("")
    lines.append(
        f"marker-frames: {pct(result.correct_fraction).strip()} % correct, "
        f"{pct(result.missed_fraction).strip()} % missed, "
        f"{pct(result.false_fraction).strip()} % false (of {result.total_truth} truth "
        f"marker-frames; tolerance {result.tolerance_mm:g} mm)"
    )
    lines.append(
        f"fully-correct frames: {result.n_fully_correct_frames} / {result.n_frames} "
        f"({pct(result.fully_correct_fraction).strip()} %)"
    )
    return "\n".join(lines)
