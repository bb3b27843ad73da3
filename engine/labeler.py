"""Offline labeling of a whole trial: the paper's pipeline end to end, on real data.

Stages (each timed):

1. **prepare** — coincident duplicates removed, point columns cut into
   fragments, fragments stitched into tracks without labels
   (:mod:`kdlabel.engine.fragments`);
2. **calibration statistics** — over a calibration window, the std of every
   pairwise track distance (:mod:`kdlabel.engine.stats`);
3. **clustering** — hierarchical NJW spectral clustering into rigid groups
   (:mod:`kdlabel.engine.spectral`);
4. **matching** — articulated matching of the tracks against the template
   with local k-d trees (:mod:`kdlabel.engine.matching`);
5. **labeling** — a subject model learned from the matched tracks labels
   every fragment of the trial, including fragments outside the window,
   and rejects fragments that do not fit (:mod:`kdlabel.engine.subject`).

The baseline of the paper's Table 1 (the similarity k-d tree of Li, Meng &
Holstein 2005: one whole-body tree per frame, rotation about the vertical
only) is available as ``method="similarity-kdtree"``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ._util import missing_points, quiet_nan, take_points

from .fragments import (Fragments, body_labels, computed_tracks, find_fragments, remove_duplicates,
                        stitch_fragments, tracks_points)
from .kdtree import similarity_kdtree_match
from .matching import ArticulatedMatch, MatchOptions, match_articulated
from .spectral import hierarchical_rigid_clusters
from .stats import distance_std
from .subject import SubjectModel
from .template import Template, vertical_axis

__all__ = ["LabelingError", "LabelOptions", "LabelResult", "label_trial", "label_subjects", "METHODS",
           "Calibration", "calibrate", "computed_columns"]

log = logging.getLogger(__name__)

METHODS = ("local-kdtree", "similarity-kdtree")


class LabelingError(ValueError):
    """The trial cannot be labeled (too few points, nothing matches the template)."""


@dataclass(frozen=True)
class LabelOptions:
    """Tunables of :func:`label_trial`.

    Attributes
    ----------
    window_s : float
        Longest calibration window.
    min_coverage : float
        A track takes part in calibration when present in at least this
        fraction of the window. A marker that falls off (or is put on) during
        the trial is seen in part of it; left out, it is an absent marker to
        the matching, whose label then often lands on a neighbour (half the
        window before: on four CMU trials with one marker seen in the first
        30 %, the last 40 %, or the first and last 20 % only, 100 and 99 of
        144 cases met the accuracy targets on two fragmentation seeds; 142
        and 140 with a quarter and pieces joined, see *merge_pieces*).
    n_samples : int
        Window frames sampled for matching.
    max_stat_frames : int
        Frames used (evenly spaced) for the distance statistics.
    rigid_tol_mm : float
        Clustering: a cluster is rigid when its largest distance std is at most this.
    max_gap_s : float
        Stitching: longest gap bridged without labels.
    gate_floor_mm, gate_cap_mm : float
        A fragment takes a label when its median distance to the subject
        model's prediction is within ``clip(3 * err + 6, floor, cap)``.
    reject_mm : float
        A fragment labeled at calibration whose median residual exceeds
        this is unlabeled again.
    partner_std_mm, min_partners : float, int
        A track takes part in calibration only if at least *min_partners*
        other tracks keep their distance to it within this std (its segment
        mates); ghosts and non-marker points do not.
    computed_std_mm : float or None
        Groups of tracks rigid with each other to better than this (distance
        std) are model outputs, not markers, and are ignored, as are points
        far from the body (see :func:`computed_tracks`; None: keep all).
        Measured markers never stay that rigid; synthetic data without noise
        does, so give it noise or set None.
    min_fraction : float
        Fewest fraction of the marker set that must be found, else
        :class:`LabelingError`.
    object_std_mm, object_reach_mm : float
        Calibration tracks that keep their distance within this std and stay
        within this reach of each other are on one body; when the window holds
        several such bodies of at least *min_fraction* of the marker set each
        (two subjects, apart and moving on their own), the template is matched
        on each and labels the one it fits best (see
        :func:`~kdlabel.engine.fragments.body_labels`).
    body_scale_weight : float
        Choosing among those bodies with a template built from a subject's own
        trial (not a built-in generic one), a body matched at scale s costs
        ``body_scale_weight * (ln(s) / 0.1) ** 2`` more: the subject's own
        template fits its own body near scale 1 (0.93-1.08 measured on
        synthetic subjects 1.6 and 1.9 m tall) and the other's at 0.78 or 1.27.
    max_iter : int
        Rounds of fragment assignment.
    model_frames : int
        Frames (evenly spaced over those labeled) the subject model is fitted
        on (see :meth:`SubjectModel.fit`'s ``max_frames``).
    assign_fragments : bool
        After calibration, label the fragments the calibration did not see
        (from a subject model fitted on the labeled tracks).  False labels
        the calibration's tracks only, with their matching confidence, and
        skips the subject model (what a live calibration window needs: about
        a third faster).
    assign_segments, segment_min_frames, segment_rigid_mm, segment_abs_mm, segment_sigmas : bool, int, float, float, float
        After the fragment assignment, label whole segments that reappear
        unlabeled (see :func:`_assign_segments`): fragments seen together for
        *segment_min_frames* frames whose distances to each other and to
        the labeled markers rigid with them (distance std within
        *segment_rigid_mm*) match the subject's within *segment_abs_mm* +
        *segment_sigmas* learned stds.
    late_tracks, late_min_frames, late_std_mm, late_abs_mm, late_rel : bool, int, float, float, float
        After matching, give markers the calibration left out the tracks too
        short to take part in it that keep the template's distances to the
        marker's labeled segment mates (seen with them in *late_min_frames*
        frames, distance std within *late_std_mm*, mean within
        max(*late_abs_mm*, *late_rel* of the distance), half of it for
        variable markers); see :func:`_late_tracks`.
    merge_pieces, min_piece_coverage : bool, float
        Tracks that are pieces of one marker (seen apart in time, rigid with the same
        partners at the same distances), each seen in at least *min_piece_coverage* of the
        window, take part in the calibration as one track when together they cover
        *min_coverage*; see :func:`_pieces_of_one_marker`.
    match : MatchOptions
    """

    window_s: float = 10.0
    min_coverage: float = 0.25
    n_samples: int = 12
    max_stat_frames: int = 300
    rigid_tol_mm: float = 12.0
    max_gap_s: float = 0.5
    gate_floor_mm: float = 12.0
    gate_cap_mm: float = 35.0
    reject_mm: float = 40.0
    computed_std_mm: float | None = 0.04
    partner_std_mm: float = 20.0
    min_partners: int = 2
    min_fraction: float = 0.3
    object_std_mm: float = 100.0
    object_reach_mm: float = 600.0
    body_scale_weight: float = 20.0
    max_iter: int = 4
    model_frames: int = 200
    assign_fragments: bool = True
    assign_segments: bool = True
    segment_min_frames: int = 10
    segment_rigid_mm: float = 12.0
    segment_abs_mm: float = 10.0
    segment_sigmas: float = 4.0
    late_tracks: bool = True
    merge_pieces: bool = True
    min_piece_coverage: float = 0.1
    late_min_frames: int = 20
    late_std_mm: float = 10.0
    late_abs_mm: float = 25.0
    late_rel: float = 0.2
    match: MatchOptions = field(default_factory=MatchOptions)


@dataclass
class Calibration:
    """What calibration learned (window, clusters, matched tracks, subject model)."""

    window: tuple
    track_ids: np.ndarray            # calibration tracks (indices into all tracks)
    clusters: np.ndarray             # rigid cluster per calibration track
    part: np.ndarray                 # first-split part per calibration track
    match: ArticulatedMatch
    track_marker: np.ndarray         # (n_tracks,) marker per track (all tracks), -1
    track_confidence: np.ndarray     # (n_tracks,)


@dataclass
class LabelResult:
    """Labels of a whole trial.

    Attributes
    ----------
    markers : tuple of str
        Model markers, in output order.
    assignment : ndarray of shape (n_frames, n_markers) int
        Input column of every marker in every frame, -1 where not seen.
    confidence : ndarray of shape (n_frames, n_markers) float32
        In [0, 1]; 0 where not seen.
    method : str
    segments : list of dict
        Per segment: name, markers found, score, margin.
    timings_s : dict of str to float
        Seconds per stage.
    info : dict
        Counts (fragments, tracks, duplicates removed, ...) and the window.
    """

    markers: tuple
    assignment: np.ndarray
    confidence: np.ndarray
    method: str
    segments: list = field(default_factory=list)
    timings_s: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    @property
    def marker_confidence(self) -> np.ndarray:
        """(n_markers,) mean confidence over the frames where each marker was labeled (0 if never)."""
        seen = self.assignment >= 0
        with np.errstate(invalid="ignore"):
            c = np.where(seen, self.confidence, 0).sum(0) / seen.sum(0)
        return np.nan_to_num(c)

    def labeled_columns(self) -> np.ndarray:
        """(n_frames, n_columns) bool of input samples that received a label — needs n_columns in info."""
        n_cols = int(self.info["n_columns"])
        out = np.zeros((self.assignment.shape[0], n_cols), dtype=bool)
        f, k = np.nonzero(self.assignment >= 0)
        out[f, self.assignment[f, k]] = True
        return out


def computed_columns(points_mm: np.ndarray, options: LabelOptions | None = None, *,
                     far_from_body: bool = True, exact_pairs: bool = True) -> np.ndarray:
    """The columns the labeler takes for model outputs, not markers (:func:`computed_tracks`
    with the labeler's settings).

    Parameters
    ----------
    points_mm : ndarray of shape (n_frames, n_columns, 3)
        NaN = missing.
    options : LabelOptions, optional
        Its ``computed_std_mm`` (None: no column is flagged).
    far_from_body : bool, default=True
        Also flag points far from the body (non-positions stored as points); False keeps
        only the exactness rules (a measured point far away is still a measured point).
    exact_pairs : bool, default=True
        Also apply the rules that rest on a pair's exactness alone (see
        :func:`computed_tracks`).

    Returns
    -------
    ndarray of shape (n_columns,) bool
    """
    o = options or LabelOptions()
    if not o.computed_std_mm:
        return np.zeros(np.shape(points_mm)[1], dtype=bool)
    return computed_tracks(points_mm, std_mm=o.computed_std_mm, max_samples=300, min_count=25,
                           exact_pairs=exact_pairs, **({} if far_from_body else {"body_radius_mm": np.inf}))


def _validate_points(points_mm, rate_hz):
    p = np.asarray(points_mm, dtype=float)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise LabelingError(f"points: expected shape (n_frames, n_points, 3), got {np.shape(points_mm)}")
    if p.shape[0] == 0 or p.shape[1] == 0:
        raise LabelingError(f"points: the trial has no data ({p.shape[0]} frames, {p.shape[1]} points)")
    if not np.isfinite(rate_hz) or rate_hz <= 0:
        raise LabelingError(f"rate_hz: expected a positive frame rate, got {rate_hz!r}")
    finite = np.isfinite(p)
    p = np.where(finite, p, np.nan)                 # a copy: the labeler's own
    if not finite.any():
        raise LabelingError("points: every sample is missing")
    return p


def choose_window(present: np.ndarray, *, length: int) -> tuple[int, int]:
    """Calibration window with the most tracks present most of the time.

    Parameters
    ----------
    present : ndarray of shape (n_frames, n_tracks) bool
    length : int

    Returns
    -------
    (start, stop)
    """
    n = present.shape[0]
    if n <= length:
        return 0, n
    cum = np.vstack([np.zeros((1, present.shape[1])), np.cumsum(present, axis=0)])
    starts = np.unique(np.linspace(0, n - length, 21).round().astype(int))
    cover = (cum[starts + length] - cum[starts]) / length
    score = (cover ** 2).sum(1)
    s = int(starts[np.argmax(score)])
    return s, s + length


def _late_tracks(track_pts, tm, tc, template: Template, scale: float, o: LabelOptions) -> None:
    """Label, in place, markers the calibration left out with tracks too short to take part in it.

    A marker whose trajectory the trial cuts into pieces that, even joined
    (:func:`_pieces_of_one_marker`), cover less than ``min_coverage`` of the
    window has no calibration track. A track still unlabeled is that marker when it keeps
    the template's distances (at the subject's scale) to at least two
    labeled markers of one of the marker's segments, rigidly (distance std
    within ``late_std_mm``), and no other track that overlaps it in time
    (by more than a few frames) does: the pieces of one marker never
    overlap, so all of them are taken.

    A track that keeps a labeled marker's own distances to that marker's segment mates (within
    ``late_std_mm``, as that marker's track does), and never overlaps its track in time, is a
    later piece of that marker and is not taken (the heel seen again after a gap fits an absent
    ankle at the loose tolerance a variable mate gives).
    """
    ms = template.marker_set
    present = ~np.isnan(track_pts[..., 0])
    marker_track = {int(m): int(j) for j, m in enumerate(tm) if m >= 0}
    variable = set(ms.variable)

    def distances(c, tr):
        # (frames, len(tr)) distances of track c to tracks tr where all are seen, or None when
        # that is fewer than late_min_frames frames.
        both = present[:, c] & present[:, tr].all(axis=1)
        if both.sum() < o.late_min_frames:
            return None
        return np.linalg.norm(track_pts[both][:, tr] - track_pts[both][:, [c]], axis=-1)

    def piece_of_labeled(c, k):
        for m2, j2 in marker_track.items():
            if m2 == k or (present[:, c] & present[:, j2]).sum() > 5:
                continue
            for seg in ms.segments:
                idx = list(ms.segment_indices(seg.name))
                if m2 not in idx:
                    continue
                mates = [m for m in idx if m not in (m2, k) and m in marker_track]
                if len(mates) < 2:
                    continue
                tr = [marker_track[m] for m in mates]
                dc, dj = distances(c, tr), distances(j2, tr)
                if (dc is not None and dj is not None
                        and (np.abs(dc.mean(axis=0) - dj.mean(axis=0)) <= o.late_std_mm).all()):
                    return True
        return False
    for k in range(ms.n_markers):
        if k in marker_track or not template.present[k]:
            continue
        unl = np.flatnonzero((tm < 0) & (present.sum(0) >= o.late_min_frames))
        if unl.size == 0:
            break
        found = None
        for seg in ms.segments:
            idx = list(ms.segment_indices(seg.name))
            if k not in idx:
                continue
            mates = [m for m in idx if m != k and m in marker_track and template.present[m]]
            if len(mates) < 2:
                continue
            tr = [marker_track[m] for m in mates]
            dt = template.dist_mean_mm[k, mates] * scale
            loose = ms.markers[k] in variable or any(ms.markers[m] in variable for m in mates)
            tol = np.maximum(o.late_abs_mm, (0.5 if loose else o.late_rel) * dt)
            ok = []
            for c in unl:
                d = distances(c, tr)
                if d is None:
                    continue
                if ((d.std(axis=0) <= o.late_std_mm).all() and (np.abs(d.mean(axis=0) - dt) <= tol).all()
                        and not piece_of_labeled(int(c), k)):
                    ok.append(int(c))
            if not ok:
                continue
            span = present[:, ok]
            both_seen = (span.sum(axis=1) > 1).sum()
            if both_seen > max(5, 0.05 * span.sum(axis=0).min()):
                continue                      # two fitting tracks at once: ambiguous
            # (A few common frames: a stitch took a stray piece; the fragment assignment
            # unlabels what strays from the marker's prediction.)
            found = ok
            break
        if found:
            for c in found:
                tm[c], tc[c] = k, 0.5
            marker_track[k] = found[0]
    _late_pieces(track_pts, tm, tc, template, o, present, distances)


def _late_pieces(track_pts, tm, tc, template: Template, o: LabelOptions, present, distances) -> None:
    """Label, in place, the unlabeled tracks that are another piece of one labeled marker.

    A marker cut in two by a long gap has two tracks that may both take part in the
    calibration (each seen in a good part of the window); :func:`_pieces_of_one_marker`
    joins them when both are rigid with two same partners, and the matching labels one
    otherwise. The other keeps that marker's own distances to the segment mates the marker's
    track is rigid with (distance std, and the difference of the mean distances, within
    ``late_std_mm``; two such mates, or one when every template marker is labeled) and never
    overlaps any track of that marker in time by more than a few frames: it is that marker,
    when it is so for one marker only. (The subject model's prediction, which labels later
    fragments, can be far off where the marker was never seen with its partners: 49 mm for a
    knee seen only in the second half of a range-of-motion trial.)
    """
    ms = template.marker_set
    tracks_of: dict = {}
    for j, m in enumerate(tm):
        if m >= 0:
            tracks_of.setdefault(int(m), []).append(j)
    # With every marker labeled, an unlabeled track is a ghost or a piece of a labeled marker:
    # one mate the marker is rigid with then tells (a wand such as UPA is rigid with its
    # segment's elbow only); else two.
    n_rigid = 1 if all(m in tracks_of for m in np.flatnonzero(template.present)) else 2
    tol = o.late_std_mm
    unl = np.flatnonzero((tm < 0) & (present.sum(0) >= o.late_min_frames))
    for c in unl:
        hits = []
        for m2, js in tracks_of.items():
            if any((present[:, c] & present[:, j2]).sum() > 5 for j2 in js):
                continue
            j2 = js[0]
            for seg in ms.segments:
                idx = list(ms.segment_indices(seg.name))
                if m2 not in idx:
                    continue
                mates = [m for m in idx if m != m2 and m in tracks_of]
                if len(mates) < 2:
                    continue
                tr = [tracks_of[m][0] for m in mates]
                dc, dj = distances(int(c), tr), distances(j2, tr)
                if dc is None or dj is None:
                    continue
                rigid = dj.std(axis=0) <= tol
                if (rigid.sum() >= n_rigid and (dc.std(axis=0)[rigid] <= tol).all()
                        and (np.abs(dc.mean(axis=0) - dj.mean(axis=0))[rigid] <= tol).all()):
                    hits.append(m2)
                    break
        if len(hits) == 1:
            tm[c], tc[c] = hits[0], 0.5
            tracks_of[hits[0]].append(int(c))


def _pieces_of_one_marker(present_w, std, mean, count, o: LabelOptions) -> dict:
    """Calibration tracks that are pieces of one marker: {head: [other pieces]} (local indices).

    Two tracks are pieces of one marker when they are seen together in at most a few frames
    and both move rigidly (distance std within ``late_std_mm``, seen together in 5 sampled
    frames or more) with at least two same partner tracks, at the same mean distances
    (within ``late_std_mm``) from the three nearest of them. The pairs of least difference
    are joined first; a piece joins a group only when it overlaps none of its pieces.

    Parameters
    ----------
    present_w : ndarray of shape (n_frames, n_tracks) bool
    std, mean, count : ndarray of shape (n_tracks, n_tracks)
        Distance statistics of the tracks over the window (see ``distance_std``).
    """
    n = std.shape[0]
    if n < 4:
        return {}
    pw = present_w.astype(np.int32)
    overlap = pw.T @ pw                                     # frames seen together
    tol = o.late_std_mm
    with np.errstate(invalid="ignore"):
        rigid = (std <= tol) & (count >= 5)
    np.fill_diagonal(rigid, False)
    cand = []
    for i in range(n):
        if rigid[i].sum() < 2:
            continue
        for j in np.flatnonzero(overlap[i, i + 1:] <= 5) + i + 1:
            both = rigid[i] & rigid[j]
            both[[i, j]] = False
            if both.sum() < 2:
                continue
            # The nearest partners: over a short piece in which the subject hardly moves, far
            # tracks look rigid too, and their distances change between the pieces.
            near = np.flatnonzero(both)
            near = near[np.argsort(mean[i, near] + mean[j, near])[:3]]
            diff = float(np.abs(mean[i, near] - mean[j, near]).max())
            if diff <= tol:
                cand.append((diff, i, int(j)))
    if not cand:
        return {}
    group = {i: [i] for i in range(n)}
    for _, i, j in sorted(cand):
        gi, gj = group[i], group[j]
        if gi is gj or any(overlap[a, b] > 5 for a in gi for b in gj):
            continue
        gi.extend(gj)
        for b in gj:
            group[b] = gi
    out = {}
    for g in {id(g): g for g in group.values()}.values():
        if len(g) > 1:
            g = sorted(g, key=lambda a: -pw[:, a].sum())
            out[g[0]] = g[1:]
    return out


def _sample_frames(present_w, n_samples):
    """Frames of the window with the most tracks present, spread evenly."""
    n = present_w.shape[0]
    if n <= n_samples:
        return np.arange(n)
    bins = np.array_split(np.arange(n), n_samples)
    counts = present_w.sum(1)
    return np.array([b[np.argmax(counts[b])] for b in bins])


def calibrate(track_pts: np.ndarray, template: Template, *, rate_hz: float, options: LabelOptions,
              timings: dict, split_bodies: bool = True) -> Calibration:
    """Cluster and match tracks over a calibration window.

    Parameters
    ----------
    track_pts : ndarray of shape (n_frames, n_tracks, 3)
        Stitched tracks, NaN = missing.
    split_bodies : bool, default True
        Look for several bodies (people) among the window's tracks (see
        :attr:`LabelOptions.object_std_mm`) and calibrate on the one the
        template fits best.
    """
    o = options
    n_frames, n_tracks = track_pts.shape[:2]
    present = ~np.isnan(track_pts[..., 0])
    w0, w1 = choose_window(present, length=max(int(round(o.window_s * rate_hz)), 2))
    cover = present[w0:w1].mean(0)
    # Shorter tracks are looked at too when they may be pieces of one marker (see below).
    lo = min(o.min_coverage, o.min_piece_coverage) if o.merge_pieces else o.min_coverage
    ids = np.flatnonzero((cover >= lo) & (present[w0:w1].sum(0) >= 5))
    if ids.size >= 3:
        # A marker moves rigidly with at least its segment mates; points that move rigidly with
        # nothing (ghosts, angles or forces stored as points) take no part in calibration.
        std0, _, _ = distance_std(track_pts[w0:w1, ids], max_samples=min(o.max_stat_frames, 100))
        np.fill_diagonal(std0, np.inf)
        n_partners = (np.where(np.isnan(std0), np.inf, std0) <= o.partner_std_mm).sum(1)
        ids = ids[n_partners >= o.min_partners]
    t = time.perf_counter()
    win = track_pts[w0:w1, ids]
    head_of = {}
    if ids.size >= 3:
        std, mean, count = distance_std(win, max_samples=o.max_stat_frames)
        pieces = _pieces_of_one_marker(~np.isnan(win[..., 0]), std, mean, count, o) if o.merge_pieces else {}
        if pieces:
            # Pieces of one marker (a long gap between them) take part as one track: as two
            # tracks of one marker, the second is a ready point for a neighbour's label.
            win = win.copy()
            for head, rest in pieces.items():
                for j in rest:
                    miss = np.isnan(win[:, head, 0])
                    win[miss, head] = win[miss, j]
            dropped = [j for rest in pieces.values() for j in rest]
            head_of = {int(ids[j]): int(ids[h]) for h, rest in pieces.items() for j in rest}
            keep = np.setdiff1d(np.arange(ids.size), dropped)
            ids, win = ids[keep], win[:, keep]
        # Tracks (with their other pieces) seen in under min_coverage of the window are left to
        # the later stages.
        short = (~np.isnan(win[..., 0])).mean(axis=0) < o.min_coverage
        if short.any():
            gone = set(ids[short].tolist())
            head_of = {j: h for j, h in head_of.items() if h not in gone}
            ids, win = ids[~short], win[:, ~short]
        if pieces:
            std, mean, _ = distance_std(win, max_samples=o.max_stat_frames)
        elif short.any():
            # Pairs of the tracks left: their statistics are the same sampled frames'.
            std, mean = std[np.ix_(~short, ~short)], mean[np.ix_(~short, ~short)]
    if ids.size < 3:
        raise LabelingError(f"calibration window frames {w0}-{w1}: only {ids.size} tracks are present "
                            f"long enough (need at least 3)")
    timings["calibration"] = time.perf_counter() - t
    if split_bodies:
        objects = body_labels(std, mean, std_mm=o.object_std_mm, reach_mm=o.object_reach_mm)
        need = max(3, int(np.ceil(o.min_fraction * template.present.sum())))
        big = np.flatnonzero(np.bincount(objects) >= need)
        if big.size >= 2:
            on_big = np.isin(objects, big)
            return _calibrate_bodies(track_pts, template, ids[on_big], objects[on_big], rate_hz=rate_hz,
                                     options=o, timings=timings, window=(w0, w1))
    clusters, match = _cluster_and_match(template, win, std, mean, o, timings)
    tm = np.full(n_tracks, -1)
    tc = np.zeros(n_tracks)
    tm[ids] = match.track_marker
    tc[ids] = match.track_confidence
    for j, h in head_of.items():
        tm[j], tc[j] = tm[h], tc[h]
    if o.late_tracks:
        _late_tracks(track_pts, tm, tc, template, match.scale, o)
    return Calibration(window=(w0, w1), track_ids=ids, clusters=clusters.labels, part=clusters.part,
                       match=match, track_marker=tm, track_confidence=tc)


def _calibrate_bodies(track_pts, template: Template, body_tracks, body_of, *, rate_hz, options: LabelOptions,
                      timings: dict, window) -> Calibration:
    """:func:`calibrate` on each of several bodies (people) found in a first window, the one
    the template fits best kept.

    body_tracks, body_of: the tracks of the bodies big enough to be the subject, and which
    body each is on. Every body is calibrated anew on the tracks that are not the other
    bodies' (its own, stray ones, and those too short for the first window), with a window of
    its own: people need not be in the capture volume at the same times. A template of the
    subject's own (not a built-in generic one) also says how big the subject is: another
    person's body fits it only at another scale (a walk can score worse than a range of motion
    of someone a fifth smaller, at scale 0.78): see :attr:`LabelOptions.body_scale_weight`.
    """
    o = options
    n_tracks = track_pts.shape[1]
    bodies = np.unique(body_of)
    log.info("calibration window frames %d-%d: %d independently moving bodies of %s tracks; the template "
             "is matched on each", window[0], window[1], bodies.size,
             ", ".join(str(int((body_of == b).sum())) for b in bodies))
    own_size = not template.source.startswith("builtin:")
    best, failures = None, []
    for b in bodies:
        keep = np.setdiff1d(np.arange(n_tracks), body_tracks[body_of != b])
        t_b: dict = {}
        try:
            cal = calibrate(track_pts[:, keep], template, rate_hz=rate_hz, options=o, timings=t_b,
                            split_bodies=False)
        except LabelingError as exc:
            failures.append(str(exc))
            continue
        finally:
            for k, v in t_b.items():
                timings[k] = timings.get(k, 0.0) + v
        cost = cal.match.score
        if own_size:
            cost += o.body_scale_weight * (np.log(max(cal.match.scale, 1e-6)) / 0.1) ** 2
        log.debug("body of %d tracks: score %.2f at scale %.3f, cost %.2f", int((body_of == b).sum()),
                  cal.match.score, cal.match.scale, cost)
        if best is None or cost < best[0]:
            best = (cost, keep, cal)
    if best is None:
        raise LabelingError(f"none of the {bodies.size} bodies could be calibrated: {failures[0]}")
    _, keep, cal = best
    tm = np.full(n_tracks, -1)
    tc = np.zeros(n_tracks)
    tm[keep], tc[keep] = cal.track_marker, cal.track_confidence
    return Calibration(window=cal.window, track_ids=keep[cal.track_ids], clusters=cal.clusters, part=cal.part,
                       match=cal.match, track_marker=tm, track_confidence=tc)


def _cluster_and_match(template: Template, win, std, mean, o: LabelOptions, timings: dict):
    """Rigid clusters and the articulated match of calibration tracks (the window's points
    (n_frames, n, 3) and their distance statistics)."""
    t = time.perf_counter()
    clusters = hierarchical_rigid_clusters(std, rigid_tol_mm=o.rigid_tol_mm)
    timings["clustering"] = timings.get("clustering", 0.0) + time.perf_counter() - t
    t = time.perf_counter()
    present_w = ~np.isnan(win[..., 0])
    rows = _sample_frames(present_w, o.n_samples)
    match = match_articulated(template, win[rows], std, mean, options=o.match, cluster_labels=clusters.labels,
                              coverage=present_w.mean(axis=0))
    timings["matching"] = timings.get("matching", 0.0) + time.perf_counter() - t
    return clusters, match


def _template_fallback(template: Template, scale: float):
    """Predictor for a marker the subject data does not cover: its template segment, scaled."""
    ms = template.marker_set

    def fb(k, candidates):
        name = ms.markers[k]
        cand = set(int(c) for c in candidates)
        best = None
        for seg in ms.segments:
            if name not in seg.markers:
                continue
            sm = template.segments[seg.name]
            idx = list(ms.segment_indices(seg.name))
            others = [(a, m) for a, m in enumerate(idx) if m != k and m in cand and sm.present[a]]
            if not sm.present[idx.index(k)] or len(others) < 3:
                continue
            if best is None or len(others) > len(best[0]):
                best = ([m for _, m in others], np.vstack([sm.shape_mm[idx.index(k)]] +
                                                          [sm.shape_mm[a] for a, _ in others]) * scale)
        return best
    return fb


class _Samples:
    """Every sample of every fragment, grouped by fragment (for per-fragment reductions)."""

    def __init__(self, points, frags: Fragments):
        # Column-major order is fragment order, then frame order: fragments are numbered
        # column by column, in time order within a column (see find_fragments).
        c, f = np.nonzero(frags.id_map.T >= 0)
        # (find_fragments' id_map is column-major: its transpose is contiguous.)
        self.f, self.c = f, c
        self.fid = np.take(frags.id_map.T, c * frags.id_map.shape[0] + f).astype(np.int64)
        self.x = take_points(points, f, c)
        self.start = np.searchsorted(self.fid, np.arange(frags.n))
        self.count = np.diff(np.append(self.start, self.fid.size))

    def reduce_sum(self, values, mask):
        """Per-fragment sums over the samples selected by mask (values (N, ...))."""
        v = np.where(mask, values, 0)
        out = np.add.reduceat(v, self.start[self.count > 0], axis=0)
        full = np.zeros((self.start.size,) + v.shape[1:], dtype=out.dtype)
        full[self.count > 0] = out
        return full


def _assign_fragments(points, frags: Fragments, frag_label, frag_conf, model: SubjectModel, n_markers,
                      options: LabelOptions, samples: _Samples | None = None, last: dict | None = None,
                      start=None, keep=None):
    """Rounds of: predict every marker from the labeled ones, give unlabeled fragments the label they fit.

    A labeled fragment whose samples stray far from its prediction is
    unlabeled again; an unlabeled fragment takes the marker whose prediction
    it follows (robust mean distance within the marker's gate), unless
    that marker is already seen in any of its frames, or a second marker is
    predicted about as close (ambiguous).

    ``last``, when given, receives the last prediction made and the
    assignment, labeled points and model it was made from (``"assign"``,
    ``"lab"``, ``"pred"``, ``"model"``), for :func:`_sample_confidence` to
    reuse. ``start``: the caller's ``(assign, lab, pred)`` of these very labels
    (``_assignment`` and ``_gather`` of them, ``model.predict(lab)``), used for the
    first round. ``keep``: (n_fragments,) bool, fragments never unlabeled here (those
    :func:`_assign_segments` labeled: their segment mates vouch for them where the
    subject model's partners, rigid with them while the subject stood still, may not).
    """
    o = options
    n_frames = points.shape[0]
    sm = samples or _Samples(points, frags)
    gate = np.clip(3.0 * np.nan_to_num(model.err_mm, nan=10.0) + 6.0, o.gate_floor_mm, o.gate_cap_mm)
    err = np.where(np.isfinite(model.err_mm), model.err_mm, 10.0)
    reject = np.maximum(o.reject_mm, 4 * err + 20)
    cap = 3 * gate
    need = np.maximum(1, np.maximum(np.minimum(3, frags.length), (0.3 * frags.length).astype(int)))
    lab_prev = pred = None
    for it in range(o.max_iter):
        if it == 0 and start is not None:
            assign, lab_now, pred = start
        else:
            assign = _assignment(frags, frag_label, frag_conf, n_frames, n_markers)
            lab_now = _gather(points, assign)
            # Only predictions whose partners changed since the last round are made again.
            pred = model.predict(lab_now) if pred is None else model.predict_update(lab_now, lab_prev, pred)
        lab_prev = lab_now
        if last is not None:
            last.update(assign=assign, lab=lab_now, pred=pred, model=model)
        changed = False
        lab_s = frag_label[sm.fid]
        is_lab = lab_s >= 0
        if is_lab.any():
            d = np.linalg.norm(sm.x - pred[sm.f, np.maximum(lab_s, 0)], axis=-1)
            ok = is_lab & np.isfinite(d)
            cnt = sm.reduce_sum(ok.astype(np.int64), ok)
            tot = sm.reduce_sum(np.minimum(np.nan_to_num(d, nan=0.0), 1e3), ok)
            with np.errstate(invalid="ignore", divide="ignore"):
                mean_d = tot / cnt
            bad = (frag_label >= 0) & (cnt >= 3) & (mean_d > reject[np.maximum(frag_label, 0)])
            if keep is not None:
                bad &= ~keep
            if bad.any():
                frag_label[bad] = -1
                frag_conf[bad] = 0.0
                changed = True
                assign = _assignment(frags, frag_label, frag_conf, n_frames, n_markers)
        uns = frag_label[sm.fid] < 0
        if not uns.any():
            break
        ui = np.flatnonzero(uns)
        d = np.linalg.norm(pred[sm.f[ui]] - sm.x[ui][:, None, :], axis=-1)      # (Nu, n_markers)
        valid = np.isfinite(d)
        dc = np.where(valid, np.minimum(d, cap[None]), 0.0)
        taken_s = assign[sm.f[ui]] >= 0                                           # (Nu, n_markers)
        # Per-fragment sums over the unlabeled samples (grouped by fragment, as all samples are).
        fu, su = np.unique(sm.fid[ui], return_index=True)
        tot = np.zeros((frags.n, n_markers))
        cnt = np.zeros((frags.n, n_markers), dtype=np.int64)
        conflict = np.zeros((frags.n, n_markers), dtype=bool)
        tot[fu] = np.add.reduceat(dc, su, axis=0)
        cnt[fu] = np.add.reduceat(valid.astype(np.int64), su, axis=0)
        conflict[fu] = np.logical_or.reduceat(taken_s, su, axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_d = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.inf)
        ok = (cnt >= need[:, None]) & (mean_d <= gate[None]) & ~conflict & (frag_label < 0)[:, None]
        cands = []
        for k in np.flatnonzero(ok.any(1)):
            row = np.where(ok[k], mean_d[k], np.inf)
            order = np.argsort(row)
            best = order[0]
            second = mean_d[k, order[1]] if n_markers > 1 else np.inf
            # Ambiguous when another marker is predicted about as close.
            if second - row[best] < 0.25 * gate[best] and second < gate[best]:
                continue
            cands.append((float(row[best]), int(k), int(best)))
        cands.sort()
        taken = assign >= 0
        for dmean, k, mk in cands:
            fr = slice(frags.start[k], frags.stop[k])
            if taken[fr, mk].any():
                continue
            frag_label[k] = mk
            frag_conf[k] = float(np.exp(-0.5 * (dmean / max(gate[mk] / 2, 1.0)) ** 2))
            taken[fr, mk] = True
            changed = True
        if not changed:
            break
    return frag_label, frag_conf


def _assign_segments(points, frags: Fragments, frag_label, frag_conf, template: Template,
                     options: LabelOptions) -> np.ndarray:
    """Label whole segments that reappear unlabeled; returns the fragments labeled
    ((n_fragments,) bool).

    A marker is predicted from labeled partners; when a whole segment is
    lost and comes back (a foot hidden behind the other leg), its markers are
    each other's partners and none can be predicted. Here unlabeled
    fragments seen together are matched to a segment's markers by the
    subject's own distances (learned from what is labeled): every pair of
    them, and each of them to the labeled markers of the neighbouring
    segments that stay rigid with it, within a few learned stds. A segment is
    labeled when one assignment of at least three of its markers fits and no
    other over overlapping frames fits as many (so a segment may come back
    more than once); two of its markers come back beside labeled ones (a
    sternum and clavicle, C7 and T10 seen) when most of those keep their
    distances to them.
    """
    o = options
    ms = template.marker_set
    n_frames = points.shape[0]
    n_markers = ms.n_markers
    done = np.zeros(frags.n, dtype=bool)
    unl0 = np.flatnonzero((frag_label < 0) & (frags.length >= o.segment_min_frames))
    if unl0.size < 2:
        return done
    assign = _assignment(frags, frag_label, frag_conf, n_frames, n_markers)
    lab = _gather(points, assign)
    rows = np.flatnonzero((assign >= 0).sum(axis=1) >= 3)
    if rows.size > 400:
        rows = rows[np.linspace(0, rows.size - 1, 400).round().astype(int)]
    sd, mean, _ = distance_std(lab[rows], min_count=o.segment_min_frames)
    rigid = np.where(np.isnan(sd), False, sd <= o.segment_rigid_mm)
    learned = (~np.isnan(lab[rows][..., 0])).sum(axis=0) >= o.segment_min_frames     # (n_markers,)
    pd, ps = _pair_distances(points, frags, unl0, o.segment_min_frames)
    for seg in ms.segments:
        idx = [m for m in ms.segment_indices(seg.name) if learned[m]]
        if len(idx) < 3:
            continue
        left = np.flatnonzero(frag_label[unl0] < 0)          # still unlabeled, into unl0
        if left.size < 2:
            break
        got = _fit_segment(points, frags, unl0[left], pd[np.ix_(left, left)], ps[np.ix_(left, left)], idx,
                           assign, lab, mean, sd, rigid, ms, o)
        for m, k in got:
            fr = slice(frags.start[k], frags.stop[k])
            if (assign[fr, m] >= 0).any():
                continue
            frag_label[k], frag_conf[k] = m, 0.5
            assign[fr, m] = frags.column[k]
            done[k] = True
        lab = _gather(points, assign)
    return done


def _pair_distances(points, frags: Fragments, ks, min_frames):
    """Mean and std of the distance of every pair of fragments ks over their common frames
    (NaN / inf where they share fewer than min_frames): distance_std of the fragments as tracks."""
    x = np.full((points.shape[0], ks.size, 3), np.nan)
    for a, k in enumerate(ks):
        x[frags.start[k]:frags.stop[k], a] = points[frags.start[k]:frags.stop[k], frags.column[k]]
    sd, mean, cnt = distance_std(x, min_count=min_frames)
    enough = cnt >= min_frames
    np.fill_diagonal(enough, False)
    return np.where(enough, mean, np.nan), np.where(enough, sd, np.inf)


def _fit_segment(points, frags, unl, pd, ps, idx, assign, lab, mean, sd, rigid, ms, o):
    """The unique assignments of >= 3 of a segment's markers to fragments, or of two that a
    labeled marker of the segment confirms (see _assign_segments), as (marker, fragment) pairs.

    pd, ps : (len(unl), len(unl)) pair distances of the candidate fragments (_pair_distances)."""
    def tol(a, b):
        return o.segment_abs_mm + o.segment_sigmas * sd[a, b]

    start, stop = frags.start[unl], frags.stop[unl]
    u = unl.size
    in_seg = set(idx)
    # Which fragment may be which marker: the marker is not labeled in its frames, and it keeps
    # its distances to the labeled markers of other segments it is rigid with (at least one such
    # anchor), or (mate[i, c]) to the labeled markers of the segment itself.
    fit = np.zeros((len(idx), u), dtype=bool)
    mate = np.zeros((len(idx), u), dtype=bool)
    for i, m in enumerate(idx):
        anchors = np.flatnonzero(rigid[m])
        for c in range(u):
            fr = slice(start[c], stop[c])
            if (assign[fr, m] >= 0).any():
                continue
            x = points[fr, frags.column[unl[c]]]
            n_ok, n_bad = [0, 0], [0, 0]                  # [other anchors, segment mates]
            for a in anchors:
                seen = ~np.isnan(lab[fr, a, 0])
                if seen.sum() < o.segment_min_frames:
                    continue
                d = np.linalg.norm(x[seen] - lab[fr, a][seen], axis=-1)
                own = int(int(a) in in_seg)
                if (abs(float(d.mean()) - mean[m, a]) <= tol(m, a)
                        and float(d.std()) <= max(o.segment_rigid_mm, 2.0 * sd[m, a])):
                    n_ok[own] += 1
                else:
                    n_bad[own] += 1
            # Most anchors agree (a marker rigid with another over the labeled frames may not be
            # over these). The segment's own labeled markers, by a strict majority: in a trial
            # that stands still while the subject model learns, everything looks rigid with
            # everything (vicon53_squat: the sternum's fragment kept T10's distance for the
            # clavicle's, not C7's).
            fit[i, c] = n_ok[0] >= 1 and n_ok[0] >= n_bad[0]
            mate[i, c] = n_ok[1] > n_bad[1]
    use = fit | mate
    found = []

    def ok_pair(i, c, i2, c2):
        m, m2 = idx[i], idx[i2]
        if not np.isfinite(pd[c, c2]) or not np.isfinite(mean[m, m2]):
            return False
        return abs(pd[c, c2] - mean[m, m2]) <= tol(m, m2) and ps[c, c2] <= o.segment_rigid_mm

    def rec(i, chosen):
        if len(found) > 50:
            return
        if i == len(idx):
            k = [(i2, c) for i2, c in enumerate(chosen) if c >= 0]
            # Three fragments, or two that the labeled markers of the segment confirm (a sternum
            # and clavicle back together while C7 and T10 stayed labeled).
            if ((len(k) >= 3 and all(fit[i2, c] for i2, c in k))
                    or (len(k) == 2 and all(mate[i2, c] for i2, c in k))):
                found.append(tuple(chosen))
            return
        for c in np.flatnonzero(use[i]):
            if c in chosen:
                continue
            if all(ok_pair(i, c, i2, c2) for i2, c2 in enumerate(chosen) if c2 >= 0):
                rec(i + 1, chosen + [int(c)])
        rec(i + 1, chosen + [-1])

    rec(0, [])
    # The segment may come back more than once (at the start and at the end of a trial): an
    # assignment is kept when no other one over overlapping frames assigns as many fragments.
    size = [sum(c >= 0 for c in f) for f in found]
    span = [(min(start[c] for c in f if c >= 0), max(stop[c] for c in f if c >= 0)) for f in found]
    out = []
    for a, f in enumerate(found):
        rivals = [b for b in range(len(found)) if b != a and span[b][0] < span[a][1] and span[a][0] < span[b][1]]
        if all(size[b] < size[a] for b in rivals):
            out += [(idx[i], int(unl[c])) for i, c in enumerate(f) if c >= 0]
    return out


def _assignment(frags: Fragments, frag_label, frag_conf, n_frames, n_markers):
    """(n_frames, n_markers) column per marker from fragment labels; overlaps keep the most confident."""
    assign = np.full((n_frames, n_markers), -1, dtype=np.int64)
    best = np.full((n_frames, n_markers), -1.0)
    for k in np.flatnonzero(frag_label >= 0):
        fr = slice(frags.start[k], frags.stop[k])
        mk = frag_label[k]
        better = frag_conf[k] > best[fr, mk]
        assign[fr, mk] = np.where(better, frags.column[k], assign[fr, mk])
        best[fr, mk] = np.where(better, frag_conf[k], best[fr, mk])
    return assign


def _gather(points, assign):
    """(n_frames, n_markers, 3) positions of the assigned columns, NaN where none."""
    lin = np.flatnonzero(assign >= 0)
    out = np.full(assign.shape + (3,), np.nan)
    out.reshape(-1, 3)[lin] = take_points(points, lin // assign.shape[1], assign.ravel()[lin])
    return out


def _sample_confidence(points, assign, frag_conf, frags, model: SubjectModel, options: LabelOptions,
                       last: dict | None = None):
    """Per-sample confidence: fragment confidence, lowered where the sample strays from its prediction.

    ``last``: a prediction :func:`_assign_fragments` made, used when it was made by this
    model from this very assignment (the prediction is a function of the two)."""
    if last and last.get("model") is model and np.array_equal(last["assign"], assign):
        lab, pred = last["lab"], last["pred"]
    else:
        lab = _gather(points, assign)
        pred = model.predict(lab)
    d = np.linalg.norm(lab - pred, axis=-1)
    gate = np.clip(3.0 * np.nan_to_num(model.err_mm, nan=10.0) + 6.0, options.gate_floor_mm, options.gate_cap_mm)
    local = np.exp(-0.5 * (d / np.maximum(gate / 2, 1.0)) ** 2)
    f, k = np.nonzero(assign >= 0)
    fc = np.zeros(assign.shape)
    fid = frags.id_map[f, assign[f, k]]
    fc[f, k] = frag_conf[fid]
    conf = np.where(np.isfinite(local), np.sqrt(fc * local), fc)
    return np.where(assign >= 0, np.clip(conf, 0, 1), 0).astype(np.float32)


@quiet_nan
def label_trial(points_mm: np.ndarray, template: Template, *, rate_hz: float, method: str = "local-kdtree",
                options: LabelOptions | None = None) -> LabelResult:
    """Label every frame of a trial.

    Parameters
    ----------
    points_mm : ndarray of shape (n_frames, n_points, 3)
        Unlabeled point columns in mm, NaN = missing (any order; columns may
        be fragments; extra points such as ghosts or model outputs may be
        mixed in).
    template : Template
    rate_hz : float
    method : {"local-kdtree", "similarity-kdtree"}
    options : LabelOptions, optional

    Returns
    -------
    LabelResult

    Raises
    ------
    LabelingError
        When the input is empty or too little of the marker set is found.
    """
    if method not in METHODS:
        raise LabelingError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    o = options or LabelOptions()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    p = _validate_points(points_mm, rate_hz)
    if method == "similarity-kdtree":
        return _label_similarity(p, template, timings, t0)
    n_frames, n_cols = p.shape[:2]
    n_markers = template.marker_set.n_markers
    p, n_dup = remove_duplicates(p, copy=False)     # p is _validate_points' copy
    # Model outputs take no part in calibration and never take a label. Detected on the
    # input columns, before stitching could blend a computed point into a marker's track.
    computed = computed_columns(p, o)
    if computed.any():
        # Computed points come beside a trial's markers, not instead of them: flags that leave
        # under three fifths of the template's markers in most frames of a trial that has about
        # as many points as the template has markers (no room for computed points beside
        # them) took markers for computed points (a subject standing still, cut into short
        # fragments, keeps its markers' distances as exactly as a model keeps its points').
        # Only the points far from the body and the axis ends are left out then. (A trial
        # with many computed points and a quarter of its markers absent is left alone: taken
        # back, its computed points took the absent markers' labels.)
        seen = ~missing_points(p)
        n_t = int(template.present.sum())
        left, total = np.median((seen & ~computed[None]).sum(1)), np.median(seen.sum(1))
        if left < 0.6 * n_t and 0.8 * n_t <= total <= 1.25 * n_t:
            computed = computed_columns(p, o, exact_pairs=False)
    if computed.any():
        p[:, computed] = np.nan                      # p is the labeler's own copy
    max_jump = 250.0 * 120.0 / rate_hz
    frags = find_fragments(p, max_jump_mm=max_jump)
    track = stitch_fragments(p, frags, rate_hz=rate_hz, max_gap_s=o.max_gap_s)
    tpts, tmap = tracks_points(p, frags, track)
    timings["prepare"] = time.perf_counter() - t0

    cal = calibrate(tpts, template, rate_hz=rate_hz, options=o, timings=timings)
    t = time.perf_counter()
    n_found = int((cal.track_marker >= 0).sum())
    if n_found < max(3, int(np.ceil(o.min_fraction * template.present.sum()))):
        raise LabelingError(
            f"only {n_found} of the {n_markers} {template.marker_set.name} markers could be identified "
            f"(need at least {max(3, int(np.ceil(o.min_fraction * template.present.sum())))}): the trial "
            f"lacks most markers of this marker set, or does not move enough to tell its segments apart")
    # Seed every fragment of a matched track with its label.
    frag_label = np.where(cal.track_marker[track] >= 0, cal.track_marker[track], -1)
    frag_conf = np.where(frag_label >= 0, cal.track_confidence[track], 0.0)
    assign = _assignment(frags, frag_label, frag_conf, n_frames, n_markers)
    if not o.assign_fragments:
        conf = np.zeros(assign.shape, dtype=np.float32)
        f, k = np.nonzero(assign >= 0)
        conf[f, k] = frag_conf[frags.id_map[f, assign[f, k]]]
        timings["labeling"] = time.perf_counter() - t
        return _result(template, cal, assign, conf, method, timings, n_frames, n_cols, frags, tpts, n_dup,
                       computed)
    fb = _template_fallback(template, cal.match.scale)
    smp = _Samples(p, frags)
    last: dict = {}

    def refit_and_assign(assign, frag_label, frag_conf, keep=None):
        # The model's prediction of the labels it is fit on is the first round's.
        lab = _gather(p, assign)
        model, pred = SubjectModel.fit_predict(lab, fallback=fb, max_frames=o.model_frames)
        return (model,) + _assign_fragments(p, frags, frag_label, frag_conf, model, n_markers, o, smp, last,
                                            start=(assign, lab, pred), keep=keep)

    before = set(np.unique(frag_label[frag_label >= 0]).tolist())
    model, frag_label, frag_conf = refit_and_assign(assign, frag_label, frag_conf)
    if set(np.unique(frag_label[frag_label >= 0]).tolist()) - before:
        # Markers first seen outside the calibration: refit on everything labeled, one more pass.
        model, frag_label, frag_conf = refit_and_assign(
            _assignment(frags, frag_label, frag_conf, n_frames, n_markers), frag_label, frag_conf)
    found = (_assign_segments(p, frags, frag_label, frag_conf, template, o) if o.assign_segments
             else np.zeros(frags.n, dtype=bool))
    if found.any():
        # Whole segments found again: the subject model follows them from there.
        model, frag_label, frag_conf = refit_and_assign(
            _assignment(frags, frag_label, frag_conf, n_frames, n_markers), frag_label, frag_conf, keep=found)
    assign = _assignment(frags, frag_label, frag_conf, n_frames, n_markers)
    conf = _sample_confidence(p, assign, frag_conf, frags, model, o, last)
    timings["labeling"] = time.perf_counter() - t
    return _result(template, cal, assign, conf, method, timings, n_frames, n_cols, frags, tpts, n_dup, computed)


def label_subjects(points_mm: np.ndarray, templates, *, rate_hz: float, method: str = "local-kdtree",
                   options: LabelOptions | None = None) -> list[LabelResult]:
    """Label several subjects captured together, one template each.

    The subjects are labeled one after the other: each template labels the body it fits
    best (see :attr:`LabelOptions.object_std_mm`) among the points the templates before it
    left unlabeled. Give subject-specific templates (each built from that person's own
    static trial) to have each person labeled by their own; with one template for all,
    the order in which the bodies are found is the order of the results.

    Parameters
    ----------
    points_mm : ndarray of shape (n_frames, n_points, 3)
        Unlabeled point columns in mm, NaN = missing (as for :func:`label_trial`).
    templates : sequence of Template
        One per subject, in labeling order.
    rate_hz : float
    method : {"local-kdtree", "similarity-kdtree"}
    options : LabelOptions, optional

    Returns
    -------
    list of LabelResult
        One per template; assignments index the columns of *points_mm*, and no input
        sample is given to two subjects.

    Raises
    ------
    LabelingError
        When a subject cannot be labeled (the message says which, counting from 1).
    """
    templates = list(templates)
    if not templates:
        raise LabelingError("templates: expected at least one template, got none")
    p = points_mm                        # label_trial copies its input; ours only for a next subject
    results = []
    for k, template in enumerate(templates):
        if k and not (~np.isnan(p)).any():
            raise LabelingError(f"subject {k + 1} of {len(templates)} ({template.marker_set.name}): no point "
                                f"is left that the subjects before it did not take")
        try:
            res = label_trial(p, template, rate_hz=rate_hz, method=method, options=options)
        except LabelingError as exc:
            if len(templates) == 1:
                raise
            raise LabelingError(f"subject {k + 1} of {len(templates)} ({template.marker_set.name}): "
                                f"{exc}") from None
        results.append(res)
        if k + 1 < len(templates):
            if k == 0:
                p = np.array(points_mm, dtype=float, copy=True)
            f, m = np.nonzero(res.assignment >= 0)
            p[f, res.assignment[f, m]] = np.nan          # taken: not a point for the next subject
    return results


def _result(template, cal, assign, conf, method, timings, n_frames, n_cols, frags, tpts, n_dup,
            computed) -> LabelResult:
    ms = template.marker_set
    segs = [{"name": s.name, "markers": [ms.markers[m] for m in sorted(s.tracks)], "score": round(s.score, 3),
             "margin": (round(s.margin, 3) if np.isfinite(s.margin) else None)} for s in cal.match.segments]
    info = {"n_frames": n_frames, "n_columns": n_cols, "n_fragments": frags.n, "n_tracks": int(tpts.shape[1]),
            "n_duplicates_removed": n_dup, "n_computed_tracks": int(computed.sum()), "window": list(cal.window), "n_calibration_tracks": int(cal.track_ids.size),
            "n_clusters": int(cal.clusters.max() + 1) if cal.clusters.size else 0, "scale": cal.match.scale,
            "clusters": [[int(j) for j in cal.track_ids[cal.clusters == c]] for c in
                         range(int(cal.clusters.max()) + 1)] if cal.clusters.size else []}
    return LabelResult(markers=ms.markers, assignment=assign, confidence=conf, method=method,
                       segments=segs, timings_s=timings, info=info)


def _label_similarity(p, template: Template, timings, t0) -> LabelResult:
    """Per-frame whole-body similarity k-d tree (Li, Meng & Holstein 2005)."""
    n_frames, n_cols = p.shape[:2]
    ms = template.marker_set
    ok = template.present
    tmpl = template.body_mean_mm[ok]
    up_t = template.up_root
    # Put the template upright: its vertical along the acquired data's vertical axis.
    ax = vertical_axis(p)
    up = np.zeros(3)
    up[ax] = 1.0
    from .kdtree import rotation_onto
    tmpl = tmpl @ rotation_onto(up_t, up).T
    tmpl_idx = np.flatnonzero(ok)
    assign = np.full((n_frames, ms.n_markers), -1, dtype=np.int64)
    timings["prepare"] = time.perf_counter() - t0
    t = time.perf_counter()
    for f in range(n_frames):
        cols = np.flatnonzero(~np.isnan(p[f, :, 0]))
        if cols.size == 0:
            continue
        lab = similarity_kdtree_match(tmpl, p[f, cols], up=up)
        hit = lab >= 0
        assign[f, tmpl_idx[lab[hit]]] = cols[hit]
    timings["labeling"] = time.perf_counter() - t
    conf = (assign >= 0).astype(np.float32)
    info = {"n_frames": n_frames, "n_columns": n_cols}
    return LabelResult(markers=ms.markers, assignment=assign, confidence=conf, method="similarity-kdtree",
                       timings_s=timings, info=info)
