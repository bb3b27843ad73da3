"""Live labeling: one frame at a time, at camera rate, as the daemon needs it.

:class:`LiveLabeler` turns a stream of unordered point clouds into labeled
markers.  Its life has three states:

``calibrating``
    Frames are tracked (:class:`~kdlabel.engine.tracking.PointTracker`, or
    the source's own point ids) and buffered, one buffer column per track,
    for at least ``calibration_min_s`` once the subject moves enough (pairs
    of tracks whose distance varies), at most ``calibration_max_s`` (a
    sliding window).  The latest frames are labeled offline
    (:func:`~kdlabel.engine.labeler.label_trial`, generic template); two
    consecutive attempts must label the tracks they share identically
    (``calibration_agreement``), since the offline labeling of a short
    window occasionally takes a whole limb for another.  From the labeled
    frames the labeler learns the subject: a
    :class:`~kdlabel.engine.subject.SubjectModel`, a subject-specific
    :class:`~kdlabel.engine.template.Template`, and the per-frame predictor
    below.  By default this runs in a worker thread, so frames keep being
    answered (``calibrating``) meanwhile.
``labeling``
    Every track that carries a label keeps it.  Each marker has up to eight
    *partners* (the subject model's, then the markers whose distance to it
    varied least), with their calibrated distances and a common rigid frame.
    Every frame, each labeled marker's distances to its steadiest partners
    are checked; a marker whose misfit jumps above its own slow baseline for
    a few frames, and that its rigid prediction does not excuse, is a drift
    event (a swap, a ghost taken for it, a marker that fell off) and is
    unlabeled; every few frames each labeled marker is also checked against
    its rigid prediction, which repairs labels that slid onto another marker.
    Missing markers are predicted from their visible partners (one batched
    rigid fit), or from their own motion when they vanished in the last
    frame, and given to new or unlabeled points by optimal assignment within
    a gate; ghosts that fit no prediction stay unlabeled.  This is only done
    when something is missing and something is new.  Markers that no labeled
    partner can predict (a whole limb) are looked for, a few times a second,
    as segments among the unlabeled points.  The predictor keeps learning:
    it is refitted on a sample of the labeled frames a few times (each refit
    is a new calibration id, so that the daemon saves it).
``rematching``
    Some labels are being re-identified: after a drift event (the rest of
    the body keeps its labels), or when no labeled anchor is left (the
    stream looped, or the labeler was resumed from a saved
    :meth:`LiveLabeler.state_dict`).  Without anchors the subject is
    re-identified from scratch in a single frame against its own exact
    geometry: each rigid segment is looked for by its pairwise distances
    and shape, the labeling grown from one of them absorbs the other
    segments that agree with it, and only labels that verify are kept.

This module is pure computation (numpy/scipy and the engine); the only
concession to the daemon is the optional worker thread for calibration.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import threading
import time
import uuid
from collections import deque
from collections.abc import Mapping
from concurrent.futures import BrokenExecutor, Executor, Future
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from .labeler import LabelingError, LabelOptions, label_trial
from .stats import distance_std
from .subject import SubjectModel
from .rigid import apply_transform, fit_transform, procrustes_mean
from .template import Template, build_template
from .tracking import DEFAULT_RATE_HZ, PointTracker

__all__ = ["FrameLabels", "LiveLabeler", "LiveOptions", "STATE_FORMAT", "STATE_VERSION", "STATES"]

logger = logging.getLogger(__name__)

STATES = ("calibrating", "labeling", "rematching")
STATE_FORMAT = "kdlabel-live-calibration"
STATE_VERSION = 1


# ---------------------------------------------------------------------------
# public data
# ---------------------------------------------------------------------------


@dataclass
class FrameLabels:
    """Labels of one input frame.

    Attributes
    ----------
    positions_mm : ndarray of shape (n_markers, 3) float32
        Position of every marker (template order), NaN where not seen.
    index : ndarray of shape (n_markers,) int32
        Input row of every marker, -1 where none.
    confidence : ndarray of shape (n_markers,) float32
        In [0, 1]; 0 where not seen.
    state : str
        ``"calibrating"``, ``"labeling"`` or ``"rematching"``.
    n_unlabeled : int
        Valid input points that received no label.

    While calibrating, the three arrays are shared read-only constants
    (all NaN, -1 and 0).
    """

    positions_mm: np.ndarray
    index: np.ndarray
    confidence: np.ndarray
    state: str
    n_unlabeled: int


@dataclass(frozen=True)
class LiveOptions:
    """Tunables of :class:`LiveLabeler` (pass them as keyword arguments).

    Attributes
    ----------
    default_rate_hz : float
        Frame rate assumed until ``t_capture_ns`` tells the real one.
    max_buffer_frames : int
        Calibration frames kept at most; faster streams are decimated so
        that ``calibration_max_s`` fits.
    retry_s : float
        Stream time between two calibration attempts.
    min_marker_fraction : float
        A calibration must identify at least this fraction of the
        template's markers.
    calibration_agreement : int
        Consecutive calibration attempts (each on the latest
        ``calibration_min_s`` of the buffer, ``retry_s`` apart) that must
        label the tracks they share identically before the calibration is
        taken; 1 takes the first attempt (on the whole buffer).  Offline
        labeling of a short window occasionally mislabels a whole limb;
        two independent windows practically never do so the same way.
    motion_std_mm, motion_fraction : float
        Motion is sufficient when at least ``motion_fraction`` of the pairs
        of steadily tracked points have a distance std above
        ``motion_std_mm`` over the buffer.
    motion_check_s : float
        How often (stream time) motion is re-evaluated while calibrating.
    drift_frames : int
        Consecutive frames a marker must misfit before it is unlabeled.
    drift_factor : float
        A marker drifts when its residual jumps by more than
        ``drift_threshold_mm`` above its own slow baseline, or exceeds
        ``drift_threshold_mm`` plus twice its calibrated threshold: at least
        this times its 99th percentile residual over the calibration
        (between ``drift_threshold_mm`` and three times that).
    drift_baseline_s : float
        Time constant of the residual baseline.
    gate_floor_mm, gate_cap_mm : float
        Matching gate of a missing marker: ``3 * err + 6`` mm (``err``: its
        typical prediction error), clipped to these bounds.
    wide_factor, wide_cap_mm : float
        Wide gate: ``min(wide_factor * gate, wide_cap_mm)``.  Beyond its gate
        and within its wide gate, a point is taken for a missing marker (and
        a labeled marker keeps its point) only when it is the only point
        anywhere near the prediction: the nearest other point is at least
        twice as far, and at least a gate farther.
    wide_partner_tol, wide_partner_floor_mm : float
        ... and only when it keeps the marker's distance to its steadiest
        seen partner (a segment mate when one is seen) within
        ``wide_partner_tol`` times that distance's calibrated spread (2
        std), or ``wide_partner_floor_mm``, whichever is larger (a ghost
        beside a poorly predicted marker does not; a window that hardly
        moved a hand understates its spread, hence the floor).
    jump_mm : float
        With source ids: a labeled point whose position jumps by more than
        this from its constant-velocity prediction between two frames is
        unlabeled at once (the source swapped ids).
    continuity_gate_mm : float
        A marker seen in the previous frame and missing now is also
        predicted from its own last position and velocity (this relinks
        every marker at once after a tracker reset), within this gate.
    match_every_frames : int
        Unlabeled points that are not new are re-tried against missing
        markers every this many frames.
    verify_every_frames : int
        Every this many frames, every labeled marker is also checked against
        its rigid prediction (catching labels that slid onto another marker
        too slowly for the residual baseline).
    unverified_s : float
        A labeled marker that no labeled partner can check for this long,
        while at least three points are unlabeled, is unlabeled (its segment
        is then looked for among the unlabeled points).
    rematch_timeout_s : float
        How long markers dropped after a drift are reported as being
        re-matched (``rematching``) before they count as plainly missing.
    reid_interval_s : float
        Stream time between two re-identification attempts (doubling, up to
        16 times, while they keep failing).
    extend_interval_s : float
        While at least three markers are missing and at least three points
        are unlabeled, the missing markers' segments are looked for among
        the unlabeled points this often (backing off up to eight times
        longer while nothing is found).
    reid_min_points : int
        Fewest visible points for a re-identification attempt.
    reid_min_fraction : float
        A re-identification is kept when it labels (and verifies) at least
        this fraction of the visible points that could be markers.
    reid_timeout_s : float
        After this long without a successful re-identification while the
        subject is in view, the labeler calibrates afresh.
    max_drift_events : int
        Drift events kept (oldest dropped first).
    relabel_after_s : float
        When markers stay missing this long while points stay unlabeled (a
        limb the per-frame search cannot find, e.g. after a restart in an
        unusual pose), the last ``relabel_window_s`` seconds of tracks are
        labeled offline against the subject's own template in the
        background (as a calibration is); the tracks it labels take their
        labels when it agrees with the labels in use.  0 disables it.
    relabel_window_s : float
        Stream kept for that, seconds.
    refine : bool
        Keep learning the subject while labeling: a uniform sample of the
        labeled frames (calibration frames included) refits the per-frame
        predictor after ``refine_first_s`` seconds of labeling, then at
        doubling intervals, ``refine_count`` times in all (by default after
        5, 10, 20, 40 and 80 s).  A refit is a new calibration: it takes a
        new ``calibration_id`` (so that the daemon saves it).
    refine_first_s : float
        Labeled stream time before the first refit.
    refine_count : int
        Number of refits.
    refine_frames : int
        Labeled frames kept for refits (reservoir sample).
    tracker_gate_mm : float or None
        Gate of the internal tracker (None: its default).
    tracker_max_missing_frames : int
        Gap the internal tracker (and the source-id mapping) bridges.
    background : bool
        Run calibrations and refits in the background (the labeler's
        ``executor``, else a worker thread) or within ``push``.
    defer_checks : bool
        The periodic rigid check of every labeled marker (about 1 ms every
        ``verify_every_frames``), the rigid prediction that confirms a drift
        (0.2-0.6 ms) and the search for missing segments among unlabeled
        points (4-10 ms, see ``extend_interval_s``) run in :meth:`maintain`,
        which the caller calls after it has used the frame's labels (the
        daemon: after publishing); what they find applies from the next frame
        on (a confirmed drift keeps its label one frame longer).  A check left
        pending runs at the start of the next ``push``.
    prefit_below_hz : float
        With ``defer_checks``, at frame rates up to this, :meth:`maintain` also
        fits the partners of the markers missing in the frame just published,
        so that a marker reappearing in the next frame is matched without a
        rigid fit of its own on that frame's latency (at 120 Hz every frame
        runs cold, and that fit is most of the slowest frames). Above it the
        frames come too fast for the spare time, and run warm anyway.
    """

    default_rate_hz: float = DEFAULT_RATE_HZ
    max_buffer_frames: int = 1500
    retry_s: float = 1.5
    min_marker_fraction: float = 0.5
    calibration_agreement: int = 2
    motion_std_mm: float = 10.0
    motion_fraction: float = 0.4
    motion_check_s: float = 0.5
    drift_frames: int = 3
    drift_factor: float = 2.0
    drift_baseline_s: float = 1.0
    gate_floor_mm: float = 10.0
    gate_cap_mm: float = 30.0
    wide_factor: float = 3.0
    wide_cap_mm: float = 80.0
    wide_partner_tol: float = 2.0
    wide_partner_floor_mm: float = 10.0
    jump_mm: float = 50.0
    continuity_gate_mm: float = 30.0
    match_every_frames: int = 10
    verify_every_frames: int = 15
    rematch_timeout_s: float = 1.0
    unverified_s: float = 0.5
    reid_interval_s: float = 0.05
    extend_interval_s: float = 0.25
    relabel_after_s: float = 0.1
    relabel_window_s: float = 0.4
    reid_min_points: int = 6
    reid_min_fraction: float = 0.4
    reid_timeout_s: float = 30.0
    max_drift_events: int = 100
    refine: bool = True
    refine_first_s: float = 5.0
    refine_count: int = 5
    refine_frames: int = 600
    tracker_gate_mm: float | None = None
    tracker_max_missing_frames: int = 2
    background: bool = True
    defer_checks: bool = False
    prefit_below_hz: float = 400.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("background", "refine", "defer_checks"):
                if not isinstance(v, (bool, np.bool_)):
                    raise ValueError(f"{f.name}: expected a bool, got {v!r}")
                continue
            if f.name == "tracker_gate_mm" and v is None:
                continue
            if f.type == "int" or isinstance(f.default, int):
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                    raise ValueError(f"{f.name}: expected an integer >= 0, got {v!r}")
            else:
                if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not math.isfinite(v) \
                        or v < 0:
                    raise ValueError(f"{f.name}: expected a finite number >= 0, got {v!r}")
        for name in ("default_rate_hz", "max_buffer_frames", "drift_frames", "match_every_frames",
                     "verify_every_frames", "calibration_agreement"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: expected a positive value, got {getattr(self, name)!r}")
        for name in ("min_marker_fraction", "motion_fraction", "reid_min_fraction"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"{name}: expected a fraction in (0, 1], got {getattr(self, name)!r}")


# ---------------------------------------------------------------------------
# vectorised per-frame predictor
# ---------------------------------------------------------------------------


_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_EPS.setflags(write=False)
"""The Levi-Civita symbol: ``einsum("ijk,j,k->i", _EPS, a, b)`` is ``a x b``."""
_EYE9 = np.eye(3).reshape(9)
# Cofactors c00 c01 c02 c11 c12 c22 of a symmetric 3x3 matrix stored row-major (9,):
# c = m[i] * m[j] - m[k] * m[l]; the adjugate, row-major, from them.
_COF = np.array([[4, 5, 1, 0, 1, 0], [8, 2, 5, 8, 2, 4], [5, 1, 4, 2, 0, 1], [5, 8, 2, 2, 5, 1]])
_ADJ = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])


def _kabsch(src: np.ndarray, dst: np.ndarray, weight: np.ndarray):
    """Batched weighted rigid fits ``dst ≈ R (src - cs) + cd``.

    src, dst : (B, K, 3); weight : (B, K), 0 where a point is not to be used
    (dst may hold NaN there).  Returns R (B, 3, 3), cs (B, 3), cd (B, 3) and
    the number of points used (B,).

    Few numpy calls (this runs per frame, on small batches, where each call's
    overhead is most of the cost): the weighted centred cross-covariance, its
    SVD ``U S Vt``, and ``R = V diag(1, 1, d) Uᵀ`` with ``d = det(U Vt)``.
    """
    w = weight[..., None]
    used = weight > 0
    n = used.sum(axis=1)
    ws = np.maximum(weight.sum(axis=1), 1e-12)[:, None]
    dst0 = np.where(used[..., None], dst, 0.0)
    cs = (src * w).sum(axis=1) / ws
    cd = (dst0 * w).sum(axis=1) / ws
    # Rows with weight 0 add nothing: a is 0 there, b is finite.
    a = (src - cs[:, None]) * w
    b = dst0 - cd[:, None]
    h = np.swapaxes(a, 1, 2) @ b
    u, _, vt = np.linalg.svd(h)
    uvt = u @ vt
    r = np.swapaxes(uvt, 1, 2)                     # V Uᵀ
    flip = np.linalg.det(uvt) < 0
    if flip.any():
        # A reflection: negate the direction of the smallest singular value.
        r = r - 2.0 * vt[:, 2, :, None] * u[:, None, :, 2] * flip[:, None, None]
    return r, cs, cd, n


def _weighted_mean_shape(x: np.ndarray, weight: np.ndarray, *, n_iter: int = 4) -> np.ndarray:
    """Weighted generalised Procrustes mean of x (F, k, 3), NaN = missing; (k, 3), NaN if never seen."""
    seen = ~np.isnan(x[..., 0])
    ok = (seen & (weight[None] > 0)).sum(axis=1) >= 3
    x = x[ok]
    seen = seen[ok]
    k = x.shape[1]
    if x.shape[0] == 0:
        return np.full((k, 3), np.nan)
    ref = x[np.argmax(seen.sum(axis=1))].copy()
    for _ in range(n_iter):
        ref_ok = ~np.isnan(ref[:, 0])
        ref0 = np.where(ref_ok[:, None], ref, 0.0)
        w = np.where(seen & ref_ok[None], weight[None], 0.0)
        good = (w > 0).sum(axis=1) >= 3
        if not good.any():
            break
        # Align every frame onto the reference: ref ≈ R (x - cx) + cr.
        r, cx, cr, _ = _kabsch(np.where(seen[good, :, None], x[good], 0.0), np.broadcast_to(ref0, x[good].shape),
                               w[good])
        aligned = np.einsum("fij,fkj->fki", r, x[good] - cx[:, None]) + cr[:, None]
        with np.errstate(invalid="ignore"):
            cnt = seen[good].sum(axis=0)
            new = np.where(cnt[:, None] > 0, np.nansum(aligned, axis=0) / np.maximum(cnt, 1)[:, None], np.nan)
        ref = new
    return ref - np.nanmean(ref, axis=0)


_TEMPLATE_STD_MM = 5.0  # partner-distance std assumed for a marker placed from the template


def _template_prediction(template: Template, k: int, frames_mm: np.ndarray, seen: np.ndarray,
                         min_frames: int):
    """Partners and local shape of marker k from its template segment: the segment's other
    markers as the subject shows them (their mean shape over ``frames_mm``, (F, n_markers, 3)),
    k where the template puts it relative to them (similarity fit).  None without three
    such markers seen in ``min_frames`` frames together."""
    ms = template.marker_set
    name = ms.markers[k]
    best = None
    for seg in ms.segments:
        if name not in seg.markers:
            continue
        sm = template.segments[seg.name]
        idx = list(ms.segment_indices(seg.name))
        a_k = idx.index(k)
        if not sm.present[a_k]:
            continue
        others = [(a, j) for a, j in enumerate(idx) if j != k and sm.present[a] and seen[j] >= min_frames]
        if len(others) >= 3 and (best is None or len(others) > len(best[1])):
            best = (sm, others, a_k)
    if best is None:
        return None
    sm, others, a_k = best
    js = [j for _, j in others]
    sub = frames_mm[:, js]
    full = ~np.isnan(sub[..., 0]).any(axis=1)
    if full.sum() < min_frames:
        return None
    subject = procrustes_mean(sub[full])
    if np.isnan(subject).any():
        return None
    r, t, sc, _ = fit_transform(sm.shape_mm[[a for a, _ in others]], subject, scale=True, compute_rms=False)
    if not np.isfinite(sc):
        return None
    own = apply_transform(r, t, sc, sm.shape_mm[a_k][None])[0]
    return js, np.vstack([own, subject])


class _Predictor:
    """Every marker predicted from a few partners, batched over markers (and frames).

    For marker k: up to ``K`` partner markers (the subject model's rigid
    partners first, then the markers whose distance to k varied least over
    the calibration), their positions and k's in a common frame (a weighted
    Procrustes mean), a weight per partner (rigid partners dominate; loose
    ones only matter when the rigid ones are not seen), and the calibrated
    mean and std of each partner distance.  Padded partner slots point to
    row ``n_markers`` of the position arrays, which is all NaN.

    ``pos_ext`` arguments have shape (..., n_markers + 1, 3): the markers
    (NaN where not seen) plus that NaN row.
    """

    def __init__(self, partners, local_mm, weight, dist_mean_mm, dist_std_mm, err_mm, *,
                 pair_mean_mm=None, pair_std_mm=None, groups=()) -> None:
        m = len(partners)
        self.pair_mean_mm = (np.full((m, m), np.nan) if pair_mean_mm is None
                             else np.asarray(pair_mean_mm, dtype=float).reshape(m, m))
        self.pair_std_mm = (np.full((m, m), np.nan) if pair_std_mm is None
                            else np.asarray(pair_std_mm, dtype=float).reshape(m, m))
        self.groups = [(list(map(int, g)), np.asarray(s, dtype=float).reshape(-1, 3)) for g, s in groups]
        k_max = max([len(p) for p in partners] + [3])
        self.m = m
        self.partners = np.full((m, k_max), m, dtype=np.intp)
        self.real = np.zeros((m, k_max), dtype=bool)
        self.src = np.zeros((m, k_max, 3))
        self.own = np.zeros((m, 3))
        self.weight = np.zeros((m, k_max))
        self.mean_mm = np.zeros((m, k_max))
        self.std_mm = np.ones((m, k_max))
        for k in range(m):
            pk = np.asarray(partners[k], dtype=np.intp)
            n = pk.size
            if n < 3:
                continue
            loc = np.asarray(local_mm[k], dtype=float).reshape(-1, 3)
            self.partners[k, :n] = pk
            self.real[k, :n] = True
            self.src[k, :n] = loc[1:]
            self.own[k] = loc[0]
            self.weight[k, :n] = weight[k]
            self.mean_mm[k, :n] = dist_mean_mm[k]
            self.std_mm[k, :n] = dist_std_mm[k]
        self.can = self.real.sum(axis=1) >= 3
        self.err_mm = np.where(np.isfinite(err_mm), err_mm, 10.0)
        self.err_mm = np.where(self.can, self.err_mm, np.inf)
        # Verification only looks at the steadiest partners.
        self.rigid_mm = 3.0
        # A prediction carried on from the frame before (predict_moved) needs its partners to
        # fit a small rigid rotation to this (mm per partner).
        self.moved_tol_mm = 2.0
        self.std_mm = np.where(self.real, self.std_mm, np.inf)
        # Verification looks at (up to) the five steadiest partners; missing slots have a NaN mean.
        c = min(5, k_max)
        self.c_partners = self.partners[:, :c].copy()
        self.c_mean = np.where(self.real[:, :c], self.mean_mm[:, :c], np.nan)
        self.c_tol = np.where(self.real[:, :c], 2.0 * self.std_mm[:, :c], 0.0)
        self.n_can = int(self.can.sum())
        self.tol_mm = 2.0 * self.std_mm

    # -- building ------------------------------------------------------------

    @classmethod
    def fit(cls, points_mm: np.ndarray, model: SubjectModel, *, segments=(), max_partners: int = 8,
            max_std_mm: float = 40.0, min_frames: int = 10, max_frames: int = 400,
            shape_frames: int = 150, template: Template | None = None) -> "_Predictor":
        """Fit from labeled frames (F, n_markers, 3), NaN = missing.

        ``segments``: marker index tuples of the marker set's rigid segments;
        their subject-specific shapes anchor re-identification.  ``template``:
        a marker with too little data of its own (never seen during the
        calibration window) is predicted from its template segment, placed
        on the subject's own shape of the segment's other markers, so that it
        can be found when it shows up (a refit then learns it from data).
        """
        p = np.asarray(points_mm, dtype=float)
        m = p.shape[1]
        vis = ~np.isnan(p[..., 0])
        rows = np.flatnonzero(vis.sum(axis=1) >= 4)
        if rows.size > max_frames:
            rows = rows[np.linspace(0, rows.size - 1, max_frames).round().astype(int)]
        q = p[rows]
        sd, mu, cnt = distance_std(q, min_count=min_frames)
        sd = np.where(np.isnan(sd), np.inf, sd)
        np.fill_diagonal(sd, np.inf)
        seen = (~np.isnan(q[..., 0])).sum(axis=0)
        partners, local, weight, means, stds = [], [], [], [], []

        def none():
            partners.append([])
            local.append(np.zeros((0, 3)))
            weight.append([])
            means.append([])
            stds.append([])

        qs = q[np.unique(np.linspace(0, q.shape[0] - 1, min(q.shape[0], shape_frames)).round().astype(int))]

        def from_template(k) -> bool:
            fb = None if template is None else _template_prediction(template, k, qs, seen, min_frames)
            if fb is None:
                none()
                return False
            js, loc = fb
            partners.append(js)
            local.append(loc)
            weight.append(np.ones(len(js)))
            dist = np.linalg.norm(loc[1:] - loc[0], axis=1)
            means.append(dist)
            stds.append(np.full(len(js), _TEMPLATE_STD_MM))
            return True

        for k in range(m):
            if seen[k] < min_frames:
                from_template(k)
                continue
            first = [int(j) for j in model.primary_partners(k) if np.isfinite(sd[k, j])] if k < model.n_markers else []
            order = [int(j) for j in np.argsort(sd[k]) if np.isfinite(sd[k, j]) and sd[k, j] <= max_std_mm
                     and int(j) not in first]
            cand = (first + order)[:max_partners]
            cand = [cand[i] for i in np.argsort(sd[k, cand], kind="stable")]
            if len(cand) < 3:
                from_template(k)
                continue
            s = sd[k, cand]
            w = 1.0 / (s + 1.0) ** 2
            shape = _weighted_mean_shape(qs[:, [k] + cand], np.concatenate([[w.max()], w]), n_iter=3)
            keep = ~np.isnan(shape[1:, 0])
            if np.isnan(shape[0, 0]) or keep.sum() < 3:
                none()
                continue
            cand = [c for c, kp in zip(cand, keep) if kp]
            partners.append(cand)
            local.append(np.vstack([shape[:1], shape[1:][keep]]))
            weight.append(w[keep] / w[keep].max())
            means.append(mu[k, cand])
            stds.append(s[keep])
        groups = []
        for seg in segments:
            idx = [int(k) for k in seg if seen[k] >= min_frames]
            if len(idx) < 3:
                continue
            sub = qs[:, idx]
            full = ~np.isnan(sub[..., 0]).any(axis=1)
            if full.sum() < min_frames:
                continue
            groups.append((idx, procrustes_mean(sub[full])))
        pair_std = np.where(np.isfinite(sd), sd, np.nan)
        pair_mean = np.where(np.isfinite(sd), mu, np.nan)
        np.fill_diagonal(pair_std, 0.0)
        np.fill_diagonal(pair_mean, 0.0)
        pred = cls(partners, local, weight, means, stds, np.full(m, np.nan),
                   pair_mean_mm=pair_mean, pair_std_mm=pair_std, groups=groups)
        pred.err_mm = pred.calibration_error(q)
        return pred

    def calibration_error(self, points_mm: np.ndarray, *, max_frames: int = 150) -> np.ndarray:
        """(n_markers,) median prediction error over frames (F, n_markers, 3); inf if unpredictable."""
        f = points_mm.shape[0]
        m = self.m
        err = np.full(m, np.inf)
        if f == 0:
            return err
        rows = np.unique(np.linspace(0, f - 1, min(f, max_frames)).round().astype(int))
        ext = np.concatenate([points_mm[rows], np.full((rows.size, 1, 3), np.nan)], axis=1)
        pred = self.predict_frames(ext)
        e = np.linalg.norm(pred - points_mm[rows], axis=-1)
        okc = np.isfinite(e).sum(axis=0) >= 3
        if okc.any():
            err[okc] = np.nanmedian(np.where(np.isfinite(e[:, okc]), e[:, okc], np.nan), axis=0)
        return err

    def to_dict(self) -> dict:
        def mat(a):
            return [[float(v) if np.isfinite(v) else None for v in row] for row in np.round(a, 4)]

        out = {"partners": [], "local_mm": [], "weight": [], "mean_mm": [], "std_mm": [],
               "err_mm": [float(v) if np.isfinite(v) else None for v in self.err_mm],
               "pair_mean_mm": mat(self.pair_mean_mm), "pair_std_mm": mat(self.pair_std_mm),
               "groups": [{"markers": g, "shape_mm": mat(s)} for g, s in self.groups]}
        for k in range(self.m):
            n = int(self.real[k].sum())
            if n < 3:
                n = 0
            out["partners"].append([int(j) for j in self.partners[k, :n]])
            loc = np.vstack([self.own[k:k + 1], self.src[k, :n]]) if n else np.zeros((0, 3))
            out["local_mm"].append(np.round(loc, 4).tolist())
            out["weight"].append([float(v) for v in self.weight[k, :n]])
            out["mean_mm"].append([float(v) for v in self.mean_mm[k, :n]])
            out["std_mm"].append([float(v) for v in self.std_mm[k, :n]])
        return out

    @classmethod
    def from_dict(cls, data: Mapping, m: int) -> "_Predictor":
        try:
            partners = [list(map(int, p)) for p in data["partners"]]
            local = [np.asarray(v, dtype=float).reshape(-1, 3) for v in data["local_mm"]]
            weight = [np.asarray(v, dtype=float) for v in data["weight"]]
            means = [np.asarray(v, dtype=float) for v in data["mean_mm"]]
            stds = [np.asarray(v, dtype=float) for v in data["std_mm"]]
            err = np.array([np.nan if v is None else float(v) for v in data["err_mm"]])

            def mat(rows):
                return np.array([[np.nan if v is None else float(v) for v in row] for row in rows], dtype=float)

            pair_mean = mat(data["pair_mean_mm"])
            pair_std = mat(data["pair_std_mm"])
            groups = [([int(k) for k in g["markers"]], mat(g["shape_mm"])) for g in data["groups"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"state 'predictor': malformed ({exc!r})") from None
        if not all(len(v) == m for v in (partners, local, weight, means, stds, err)):
            raise ValueError(f"state 'predictor': expected {m} markers per field")
        for k in range(m):
            n = len(partners[k])
            if n and (local[k].shape != (n + 1, 3) or weight[k].shape != (n,) or means[k].shape != (n,)
                      or stds[k].shape != (n,) or min(partners[k]) < 0 or max(partners[k]) >= m
                      or k in partners[k]):
                raise ValueError(f"state 'predictor': marker {k} is inconsistent")
        if pair_mean.shape != (m, m) or pair_std.shape != (m, m):
            raise ValueError(f"state 'predictor': expected ({m}, {m}) pair statistics, got {pair_mean.shape}")
        for g, s in groups:
            if len(g) < 3 or s.shape != (len(g), 3) or min(g) < 0 or max(g) >= m:
                raise ValueError("state 'predictor': a re-identification group is inconsistent")
        return cls(partners, local, weight, means, stds, err, pair_mean_mm=pair_mean, pair_std_mm=pair_std,
                   groups=groups)

    # -- per frame -----------------------------------------------------------

    def n_visible_partners(self, seen_ext: np.ndarray, markers: np.ndarray) -> np.ndarray:
        """(len(markers),) visible partner count; seen_ext (n_markers + 1,) bool, False last."""
        return (self.real[markers] & seen_ext[self.partners[markers]]).sum(axis=1)

    def _weights(self, visible: np.ndarray, std: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """Partners used for a prediction: the three steadiest visible ones and any other
        visible one about as steady (partners are sorted steadiest first).

        visible, std, weight : (..., K).  The third visible partner's std decides (any slot
        where fewer than three are visible: those predictions are NaN anyway); one frame's
        (M, K) by plain indexing, which costs fewer calls on the per-frame path."""
        third = np.minimum((np.cumsum(visible, axis=-1) < 3).sum(axis=-1), visible.shape[-1] - 1)
        if visible.ndim == 2:
            s3 = std[np.arange(third.size), third][:, None]
        else:
            s3 = np.take_along_axis(std, third[..., None], axis=-1)
        use = visible & (std <= np.maximum(1.5 * s3, self.rigid_mm))
        return np.where(use, weight, 0.0)

    def _apply(self, markers: np.ndarray, r: np.ndarray, cs: np.ndarray, cd: np.ndarray) -> np.ndarray:
        """Markers' own positions under their partners' fits (R, local and observed centroids)."""
        return cd + (r @ (self.own[markers] - cs)[:, :, None])[:, :, 0]

    def fit_frame(self, pos_ext: np.ndarray, markers: np.ndarray):
        """The rigid fit behind :meth:`predict`: R (M, 3, 3), the partners' local centroid
        cs (M, 3), their observed centroid cd (M, 3), the partner weights w (M, K) and the
        number of partners used n (M,)."""
        x = pos_ext[self.partners[markers]]                       # (M, K, 3)
        w = self._weights(self.real[markers] & ~np.isnan(x[..., 0]), self.std_mm[markers], self.weight[markers])
        r, cs, cd, n = _kabsch(self.src[markers], x, w)
        return r, cs, cd, w, n

    def predict(self, pos_ext: np.ndarray, markers: np.ndarray) -> np.ndarray:
        """Predict markers (one frame) from their visible partners; (len(markers), 3), NaN if < 3."""
        markers = np.asarray(markers, dtype=np.intp)
        r, cs, cd, _, n = self.fit_frame(pos_ext, markers)
        pred = self._apply(markers, r, cs, cd)
        pred[n < 3] = np.nan
        return pred

    def predict_moved(self, pos_ext: np.ndarray, markers: np.ndarray, before_ext: np.ndarray,
                      pred_before: np.ndarray, centre_before: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Predict markers from their prediction in the frame before and how their partners
        moved since, without a fit (no LAPACK call but a 3x3 solve): the partners' weighted
        centroid now, and the small rotation that carries their configuration then
        (``before_ext``, centred on ``centre_before``) onto theirs now, by linearised least
        squares, applied to second order.  ``w`` (M, K): the partner weights of the fit made
        then; those partners must all be seen in both frames (the caller checks)."""
        pk = self.partners[markers]
        wk = w[..., None]
        x1 = np.where(wk > 0, pos_ext[pk], 0.0)
        x0 = np.where(wk > 0, before_ext[pk], 0.0)
        c1 = (x1 * wk).sum(axis=1) / w.sum(axis=1)[:, None]
        a = (x0 - centre_before[:, None]) * (wk > 0)
        b = x1 - c1[:, None]
        # sum w (|a|^2 I - a a^T) theta = sum w (a x b)
        s = np.einsum("mk,mki,mkj->mij", w, a, a).reshape(-1, 9)
        lhs = s[:, [0, 4, 8]].sum(axis=1)[:, None] * _EYE9 - s          # (M, 9), symmetric
        rhs = np.einsum("ijk,mnj,mnk,mn->mi", _EPS, a, b, w)
        # Solved by its adjugate (cofactors of a symmetric 3x3: few calls, no LAPACK).
        cof = lhs[:, _COF[0]] * lhs[:, _COF[1]] - lhs[:, _COF[2]] * lhs[:, _COF[3]]   # (M, 6)
        det = (lhs[:, :3] * cof[:, :3]).sum(axis=1)
        theta = (cof[:, _ADJ].reshape(-1, 3, 3) @ rhs[..., None])[..., 0] / det[:, None]
        v = pred_before - centre_before
        tv = np.einsum("ijk,mj,mk->mi", _EPS, theta, v)
        ttv = np.einsum("ijk,mj,mk->mi", _EPS, theta, tv)
        out = c1 + v + tv + 0.5 * ttv
        # The partners must have moved as one rigid body by a small rotation: not so (a
        # partner relabeled between the frames, a fast turn) gives NaN, for a full fit.
        res = b - a - np.einsum("ijk,mj,mnk->mni", _EPS, theta, a)
        off = ((w > 0) & (np.einsum("mni,mni->mn", res, res) > self.moved_tol_mm ** 2)).any(axis=1)
        out[off | ~np.isfinite(out[:, 0])] = np.nan
        return out

    def predict_frames(self, pos_ext: np.ndarray) -> np.ndarray:
        """Predict every marker in every frame: pos_ext (F, n_markers + 1, 3) -> (F, n_markers, 3)."""
        f = pos_ext.shape[0]
        m = self.m
        x = pos_ext[:, self.partners].reshape(f * m, -1, 3)
        vis = self.real[None] & ~np.isnan(pos_ext[:, self.partners, 0])
        w = self._weights(vis, np.broadcast_to(self.std_mm, vis.shape), np.broadcast_to(self.weight, vis.shape))
        w = w.reshape(f * m, -1)
        src = np.broadcast_to(self.src[None], (f,) + self.src.shape).reshape(f * m, -1, 3)
        own = np.broadcast_to(self.own[None], (f, m, 3)).reshape(f * m, 3)
        r, cs, cd, n = _kabsch(src, x, w)
        pred = cd + np.einsum("mij,mj->mi", r, own - cs)
        pred[n < 3] = np.nan
        return pred.reshape(f, m, 3)

    def residual(self, pos_ext: np.ndarray) -> np.ndarray:
        """How far every marker is from fitting its steadiest partners, mm.

        For each of (up to) the five steadiest partners, ``max(0, |d - mean|
        - 2 std)`` (``d``: observed distance; ``mean``, ``std``: over the
        calibration); the residual is the second smallest of these, so that
        it stays small when up to all but two partners are themselves wrong,
        and a marker is only judged wrong when it misfits all but one of
        them.  pos_ext : (..., n_markers + 1, 3).  Returns (..., n_markers),
        NaN where the marker or all but one of its partners are not seen.
        """
        m = self.m
        x = pos_ext[..., self.c_partners, :]                      # (..., m, C, 3)
        diff = x - pos_ext[..., :m, None, :]
        d = np.sqrt(np.einsum("...i,...i->...", diff, diff))
        dev = np.maximum(np.abs(d - self.c_mean), self.c_tol) - self.c_tol
        # NaN (a partner or the marker not seen, or no partner in the slot) orders last
        # in a partition, as in a sort: the second smallest is NaN when < 2 are seen.
        return np.partition(dev, 1, axis=-1)[..., 1]


def _assign(cost: np.ndarray, gate: np.ndarray, *, margin: np.ndarray | None = None):
    """Optimal assignment of rows (markers) to columns (points) within per-row gates.

    A pair is kept when within its row's gate and unambiguous: no other
    column within ``margin`` of its cost for that row, and no other row
    within ``margin`` of it for that column.  Returns (rows, cols) arrays.
    """
    within = cost <= gate[:, None]
    if not within.any():
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    r, c = linear_sum_assignment(np.where(within, cost, 1e9))
    ok = within[r, c]
    r, c = r[ok], c[ok]
    if r.size == 0:
        return r, c
    mg = 0.25 * gate[r] if margin is None else margin[r]
    lim = cost[r, c] + mg
    alt_c = (cost[r] <= lim[:, None]).sum(axis=1)                 # columns about as close, incl. own
    alt_r = (cost[:, c] <= lim[None, :]).sum(axis=0)              # rows about as close, incl. own
    good = (alt_c == 1) & (alt_r == 1)
    return r[good], c[good]


# ---------------------------------------------------------------------------
# re-identification from scratch against the subject's own geometry
# ---------------------------------------------------------------------------


class _Reidentifier:
    """Label a single frame without any anchor, from the subject's exact geometry."""

    def __init__(self, pred: _Predictor, gate_mm: np.ndarray, *, max_hyps: int = 4000,
                 keep_hyps: int = 4) -> None:
        self.pred = pred
        self.mu = pred.pair_mean_mm
        self.sigma = pred.pair_std_mm
        self.gate = gate_mm
        self.max_hyps = max_hyps
        self.keep_hyps = keep_hyps
        self.m = pred.m
        self.pair_rel = 0.04
        self._perm_cache: dict[int, np.ndarray] = {}
        groups = []
        for g, shape in pred.groups:
            sg = self.sigma[np.ix_(g, g)]
            if not np.isfinite(sg).all():
                continue
            groups.append((g, shape, float(np.max(sg))))
        # Biggest and steadiest segments first.
        groups.sort(key=lambda z: (-len(z[0]), z[2]))
        self.groups = groups

    def _group_hypotheses(self, g, shape, x, d):
        """Point tuples of x matching a rigid group (marker indices g, shape (len(g), 3))."""
        n = x.shape[0]
        mu = np.linalg.norm(shape[:, None] - shape[None], axis=-1)
        # Skin moves with the joints: a pose the calibration did not show (a trial's first
        # frames) can stretch a long pair by 10 mm more than its std says (the elbow marker
        # to the wrist); the shape fit below has the last word.
        tol = np.minimum(3.0 * self.sigma[np.ix_(g, g)] + 6.0 + self.pair_rel * mu, 25.0)
        a01 = np.abs(d - mu[0, 1]) <= tol[0, 1]
        np.fill_diagonal(a01, False)
        i0, i1 = np.nonzero(a01)
        h = np.column_stack([i0, i1])
        for b in range(2, len(g)):
            if h.shape[0] == 0 or h.shape[0] > self.max_hyps:
                return []
            ok = np.ones((h.shape[0], n), dtype=bool)
            for a in range(b):
                ok &= np.abs(d[h[:, a]] - mu[a, b]) <= tol[a, b]
            ok[np.arange(h.shape[0])[:, None], h] = False
            r, c = np.nonzero(ok)
            h = np.column_stack([h[r], c])
        if h.shape[0] == 0 or h.shape[0] > self.max_hyps:
            return []
        rms = self._shape_rms(shape, x[h])
        keep = np.flatnonzero(rms <= self._tol_rms(g))
        keep = keep[np.argsort(rms[keep])][: self.keep_hyps]
        return [h[i] for i in keep]

    def _grow(self, mr, x, d, max_iter: int = 64):
        """Extend a labeling (marker -> row of x) through rigid predictions, then distances."""
        pred = self.pred
        m, n = self.m, x.shape[0]
        mr = mr.copy()
        used = np.zeros(n, dtype=bool)
        used[mr[mr >= 0]] = True
        for _ in range(max_iter):
            lab = mr >= 0
            unl = np.flatnonzero(~lab & pred.can)
            free = np.flatnonzero(~used)
            if unl.size == 0 or free.size == 0:
                break
            pos_ext = np.full((m + 1, 3), np.nan)
            pos_ext[:m][lab] = x[mr[lab]]
            seen_ext = np.append(lab, False)
            cand = unl[pred.n_visible_partners(seen_ext, unl) >= 3]
            if cand.size:
                p = pred.predict(pos_ext, cand)
                okp = ~np.isnan(p[:, 0])
                cand, p = cand[okp], p[okp]
                if cand.size:
                    rr, cc = _assign(cdist(p, x[free]), self.gate[cand])
                    if rr.size:
                        mr[cand[rr]] = free[cc]
                        used[free[cc]] = True
                        continue
            # No rigid prediction helps: the single most certain marker by distances.
            labm = np.flatnonzero(lab)
            mu = self.mu[np.ix_(unl, labm)]
            sg = self.sigma[np.ix_(unl, labm)]
            valid = np.isfinite(mu) & np.isfinite(sg) & (sg <= 40.0)
            cnt = valid.sum(axis=1)
            if not (cnt >= 3).any():
                break
            dq = d[np.ix_(free, mr[labm])]                            # (Q, I)
            z = (dq[:, None, :] - np.where(valid, mu, 0.0)[None]) / (2.0 * np.where(valid, sg, 1.0)[None] + 10.0)
            z2 = np.where(valid[None], z * z, 0.0)
            cost = z2.sum(axis=2) / np.maximum(cnt, 1)[None]          # (Q, J)
            bad = (z2 > 4.0).any(axis=2) | (cnt < 3)[None]
            cost = np.where(bad, np.inf, cost)
            if not np.isfinite(cost).any():
                break
            # Margin of every (point, marker) pair to the next best alternative on both sides.
            order_q = np.sort(cost, axis=0)
            best_q = order_q[0]
            second_q = order_q[1] if cost.shape[0] > 1 else np.full(cost.shape[1], np.inf)
            jq = np.argmin(cost, axis=0)                              # best point per marker
            alt_j = np.sort(cost[jq], axis=1)                         # markers competing for that point
            second_j = alt_j[np.arange(jq.size), 1] if cost.shape[1] > 1 else np.full(jq.size, np.inf)
            with np.errstate(invalid="ignore"):
                margin = np.minimum(second_q, second_j) - best_q
            margin = np.where(np.isfinite(best_q) & (best_q <= 1.0), np.nan_to_num(margin, nan=-np.inf), -np.inf)
            j = int(np.argmax(margin))
            if not margin[j] >= 0.5:
                break
            mr[unl[j]] = free[jq[j]]
            used[free[jq[j]]] = True
        return mr

    def _shape_ok(self, mr, x, markers):
        """(m,) bool: which of ``markers`` belong to a rigid group labeled in full whose
        points fit the group's shape in that order only (a foot turned end for end fits its
        near-symmetric shape too: such a group proves nothing)."""
        ok = np.zeros(self.m, dtype=bool)
        for g, shape, _ in self.groups:
            ga = np.asarray(g, dtype=np.intp)
            rows = mr[ga]
            if (rows < 0).any() or not np.isin(ga, markers).any():
                continue
            rms = self._shape_rms(shape, x[rows][self._perms(len(ga))])   # identity order first
            tol = self._tol_rms(g)
            if rms[0] <= tol and not (rms[1:] <= tol).any():
                ok[ga] = True
        return ok

    @staticmethod
    def _shape_rms(shape, dst):
        """(B,) rms residual (mm) of a rigid fit of ``shape`` (k, 3) onto each of ``dst`` (B, k, 3)."""
        src = np.ascontiguousarray(np.broadcast_to(shape, dst.shape))
        r, cs, cd, _ = _kabsch(src, dst, np.ones(dst.shape[:2]))
        fit = np.einsum("bij,bkj->bki", r, src - cs[:, None]) + cd[:, None]
        return np.sqrt(((fit - dst) ** 2).sum(-1).mean(-1))

    def _tol_rms(self, g) -> float:
        """Largest rms residual (mm) of a rigid group's points that fit its shape."""
        return 2.0 * float(np.max(self.sigma[np.ix_(g, g)])) + 5.0

    def _perms(self, k):
        """(k!, k) every order of k items, the identity first (cached)."""
        if k not in self._perm_cache:
            self._perm_cache[k] = np.array(list(itertools.permutations(range(k))), dtype=np.intp)
        return self._perm_cache[k]

    def _verify(self, mr, x):
        """Drop labels that do not fit their partners; returns the kept labels."""
        pred = self.pred
        m = self.m
        for _ in range(3):
            lab = mr >= 0
            pos_ext = np.full((m + 1, 3), np.nan)
            pos_ext[:m][lab] = x[mr[lab]]
            mk = np.flatnonzero(lab & pred.can)
            if mk.size == 0:
                break
            p = pred.predict(pos_ext, mk)
            e = np.linalg.norm(p - pos_ext[mk], axis=1)
            bad = mk[np.isfinite(e) & (e > 1.5 * self.gate[mk])]
            if bad.size:
                # A prediction from partners across a joint is off in a pose the calibration
                # did not show (the elbow at a new angle: 80 mm); a marker whose whole rigid
                # group is labeled and fits the group's shape is right all the same.
                bad = bad[~self._shape_ok(mr, x, bad)[bad]]
            if bad.size == 0:
                break
            mr = mr.copy()
            mr[bad] = -1
        return mr

    def _merge(self, mr, hyps, x, d, *, min_fraction: float = 0.75):
        """Add the segment hypotheses that agree with a labeling, most consistent first,
        growing after each."""
        while True:
            lab = np.flatnonzero(mr >= 0)
            used = np.zeros(x.shape[0], dtype=bool)
            used[mr[lab]] = True
            best, best_key = None, None
            for g, rows in hyps:
                new = mr[g] < 0
                if not new.any() or (mr[g][~new] != rows[~new]).any() or used[rows[new]].any():
                    continue
                gm, rn = g[new], rows[new]
                mu = self.mu[np.ix_(gm, lab)]
                sg = self.sigma[np.ix_(gm, lab)]
                ok = np.isfinite(mu) & np.isfinite(sg) & (sg <= 60.0)
                if ok.sum() < 3:
                    continue
                # A hypothesis that shares markers with the labeling (a forearm on the elbow
                # marker the upper arm found) is judged by those: the group's shape ties the
                # rest to them, and distances to far segments depend on a pose the calibration
                # may not have shown (a trial's first frames: a hand 8 stds from where the
                # window saw it relative to the shoulder). One that shares none is judged by
                # the whole body (a foot turned end for end fits its own shape).
                anchored = np.isin(lab, g[~new])
                if (ok & anchored[None]).any():
                    ok &= anchored[None]
                z = np.abs(d[np.ix_(rn, mr[lab])] - mu) / (3.0 * np.where(ok, sg, 1.0) + 15.0)
                frac = float((z[ok] <= 1.0).mean())
                key = (frac, int(ok.sum()))
                if frac >= min_fraction and (best_key is None or key > best_key):
                    best, best_key = (gm, rn), key
            if best is None:
                return mr
            mr = mr.copy()
            mr[best[0]] = best[1]
            mr = self._grow(mr, x, d)

    def extend(self, x: np.ndarray, mr: np.ndarray) -> np.ndarray:
        """Labels for markers missing from a labeling (marker -> row of x), from the segments
        found among the unlabeled points; existing labels are kept as they are."""
        if (mr < 0).sum() == 0 or x.shape[0] < 3:
            return mr
        d = cdist(x, x)
        used = np.zeros(x.shape[0], dtype=bool)
        used[mr[mr >= 0]] = True
        hyps = []
        for g, shape, _ in self.groups:
            ga = np.asarray(g, dtype=np.intp)
            if (mr[ga] >= 0).all():
                continue
            for rows in self._group_hypotheses(g, shape, x, d):
                rows = np.asarray(rows, dtype=np.intp)
                lab = mr[ga] >= 0
                if (mr[ga][lab] == rows[lab]).all() and not used[rows[~lab]].any():
                    hyps.append((ga, rows))
        out = self._merge(self._grow(mr, x, d), hyps, x, d)
        checked = self._verify(out, x)
        new = (mr < 0) & (checked >= 0)
        result = mr.copy()
        result[new] = checked[new]
        return result

    def __call__(self, x: np.ndarray, *, min_labels: int, max_seeds: int = 6) -> np.ndarray | None:
        """Marker -> row of x (-1 none), or None when no labeling reaches min_labels.

        Every rigid group (segment) of the subject is looked for by its
        pairwise distances and shape; each of the first few hypotheses seeds
        a labeling that grows through the subject's predictors and absorbs
        the other segments' hypotheses that agree with it; the labeling with
        the most verified markers wins.
        """
        n = x.shape[0]
        if n < 3:
            return None
        d = cdist(x, x)
        hyps = []
        for g, shape, _ in self.groups:
            ga = np.asarray(g, dtype=np.intp)
            for rows in self._group_hypotheses(g, shape, x, d):
                hyps.append((ga, np.asarray(rows, dtype=np.intp)))
        best, best_score = None, -1
        enough = max(min_labels, int(0.9 * min(n, self.pred.n_can)))
        for g, rows in hyps[:max_seeds]:
            mr = np.full(self.m, -1, dtype=np.intp)
            mr[g] = rows
            mr = self._verify(self._merge(self._grow(mr, x, d), hyps, x, d), x)
            score = int((mr >= 0).sum())
            if score > best_score:
                best, best_score = mr, score
            if best_score >= enough:
                break
        if best is None or best_score < min_labels:
            return None
        return best


# ---------------------------------------------------------------------------
# calibration buffer and job
# ---------------------------------------------------------------------------


class _Buffer:
    """Tracked frames kept for calibration (track id -> column at labeling time)."""

    def __init__(self, max_frames: int) -> None:
        self.frames: deque = deque(maxlen=max_frames)

    def __len__(self) -> int:
        return len(self.frames)

    def append(self, ids: np.ndarray, points: np.ndarray) -> None:
        self.frames.append((ids, points))

    def drop_oldest(self, n: int) -> None:
        for _ in range(min(n, len(self.frames))):
            self.frames.popleft()

    def dense(self, frames=None, *, min_samples: int = 3):
        """(points (F, C, 3), track ids (C,)) of the buffered frames (or a list of them)."""
        frames = list(self.frames) if frames is None else frames
        f_n = len(frames)
        if f_n == 0:
            return np.zeros((0, 0, 3)), np.zeros(0, dtype=np.int64)
        ids = np.concatenate([f[0] for f in frames])
        pts = np.concatenate([f[1] for f in frames]) if ids.size else np.zeros((0, 3))
        fr = np.repeat(np.arange(f_n), [f[0].size for f in frames])
        uniq, inv, counts = np.unique(ids, return_inverse=True, return_counts=True)
        keep = counts >= min_samples
        col = np.cumsum(keep) - 1
        sel = keep[inv]
        out = np.full((f_n, int(keep.sum()), 3), np.nan)
        out[fr[sel], col[inv[sel]]] = pts[sel]
        return out, uniq[keep]

    def motion_fraction(self, *, std_mm: float, n_samples: int = 60, min_coverage: float = 0.8,
                        last: int | None = None) -> float:
        """Fraction of pairs of steadily tracked points whose distance std exceeds std_mm
        (over the latest ``last`` frames, or all)."""
        n = len(self.frames)
        first = 0 if last is None else max(0, n - last)
        if n - first < 3:
            return 0.0
        idx = np.unique(np.linspace(first, n - 1, min(n - first, n_samples)).round().astype(int))
        sample = [self.frames[i] for i in idx]
        x, _ = self.dense(sample, min_samples=1)
        cover = (~np.isnan(x[..., 0])).mean(axis=0)
        x = x[:, cover >= min_coverage]
        if x.shape[1] < 3:
            return 0.0
        sd, _, _ = distance_std(x)
        iu = np.triu_indices(x.shape[1], 1)
        s = sd[iu]
        s = s[np.isfinite(s)]
        return float((s > std_mm).mean()) if s.size else 0.0


@dataclass
class _Calibration:
    """What a calibration (or a saved state) gives the per-frame labeler."""

    subject_template: Template
    model: SubjectModel
    predictor: "_Predictor"
    threshold_mm: np.ndarray          # (m,) drift thresholds
    gate_mm: np.ndarray               # (m,) matching gates
    marker_track: np.ndarray | None   # (m,) track id per marker at the end of the buffer, -1
    labeled_mm: np.ndarray | None = None   # (F, m, 3) labeled calibration frames (not saved)
    n_frames: int = 0
    info: dict | None = None


def _thresholds(pred: _Predictor, points_mm: np.ndarray | None, drift_threshold_mm: float,
                opts: LiveOptions) -> tuple[np.ndarray, np.ndarray]:
    gate = np.clip(3.0 * pred.err_mm + 6.0, opts.gate_floor_mm, opts.gate_cap_mm)
    thr = np.full(pred.m, float(drift_threshold_mm))
    if points_mm is not None and points_mm.shape[0]:
        f = points_mm.shape[0]
        rows = np.unique(np.linspace(0, f - 1, min(f, 300)).round().astype(int))
        ext = np.concatenate([points_mm[rows], np.full((rows.size, 1, 3), np.nan)], axis=1)
        res = pred.residual(ext)
        p99 = np.zeros(pred.m)
        okc = np.isfinite(res).any(axis=0)
        if okc.any():
            p99[okc] = np.nanpercentile(res[:, okc], 99, axis=0)
        thr = np.clip(opts.drift_factor * p99, drift_threshold_mm, 3.0 * drift_threshold_mm)
    return thr, gate


def _track_labels(assign: np.ndarray, track_ids: np.ndarray) -> dict[int, int]:
    """Track id -> marker (the marker it carried most often) from a label_trial assignment."""
    f, k = np.nonzero(assign >= 0)
    out: dict[int, int] = {}
    if f.size == 0:
        return out
    cols = assign[f, k]
    pairs, counts = np.unique(np.stack([cols, k], axis=1), axis=0, return_counts=True)
    best: dict[int, int] = {}
    for (c, mk), n in zip(pairs.tolist(), counts.tolist()):
        if n > best.get(c, 0):
            best[c] = n
            out[int(track_ids[c])] = int(mk)
    return out


def _agree(a: dict[int, int], b: dict[int, int], need: int) -> tuple[bool, int, int]:
    """Whether two calibrations label the tracks they share the same way (and share enough)."""
    common = set(a) & set(b)
    differ = sum(a[t] != b[t] for t in common)
    return differ == 0 and len(common) >= need, len(common), differ


def _run_calibration(points_mm: np.ndarray, track_ids: np.ndarray, template: Template, rate_hz: float,
                     drift_threshold_mm: float, opts: LiveOptions,
                     previous: dict[int, int] | None = None) -> _Calibration:
    """Label a buffer offline and learn the subject from it (may run in a worker thread).

    With ``opts.calibration_agreement > 1`` the subject is only learned when
    the labels agree with ``previous`` (the track labels of the last attempt);
    otherwise the result carries its track labels only (``model`` None).

    Raises
    ------
    LabelingError, TemplateError
        When the buffer cannot be labeled well enough.
    """
    # Calibration tracks only: what the window's tracks are is all the subject model
    # below needs (the live labeler finds the rest per frame).
    res = label_trial(points_mm, template, rate_hz=rate_hz, options=LabelOptions(assign_fragments=False))
    assign = res.assignment
    m = assign.shape[1]
    found = (assign >= 0).any(axis=0)
    need = max(3, int(math.ceil(opts.min_marker_fraction * int(template.present.sum()))))
    if int(found.sum()) < need:
        raise LabelingError(f"calibration identified {int(found.sum())} of the {m} markers, "
                            f"expected at least {need}")
    tracks = _track_labels(assign, track_ids)
    if opts.calibration_agreement > 1:
        ok, n_common, n_differ = (False, 0, 0) if previous is None else _agree(previous, tracks, need // 2)
        if not ok:
            return _Calibration(subject_template=None, model=None, predictor=None, threshold_mm=None,
                                gate_mm=None, marker_track=None, n_frames=int(assign.shape[0]),
                                info={"tracks": tracks, "common": n_common, "differ": n_differ})
    f, k = np.nonzero(assign >= 0)
    lab = np.full((assign.shape[0], m, 3), np.nan)
    lab[f, k] = points_mm[f, assign[f, k]]
    model = SubjectModel.fit(lab)
    if int(model.can_predict().sum()) < need:
        raise LabelingError(f"the subject model predicts {int(model.can_predict().sum())} of the {m} markers, "
                            f"expected at least {need}")
    subject = build_template(lab, marker_set=template.marker_set, source="live calibration")
    pred = _Predictor.fit(lab, model, segments=_segments(template), template=template)
    thr, gate = _thresholds(pred, lab, drift_threshold_mm, opts)
    # Label the tracks: every marker takes the track it was on in the last frame it was seen.
    marker_track = np.full(m, -1, dtype=np.int64)
    seen = assign >= 0
    last = np.where(seen.any(axis=0), assign.shape[0] - 1 - np.argmax(seen[::-1], axis=0), -1)
    owner: dict[int, tuple[int, int]] = {}
    for kk in np.flatnonzero(last >= 0):
        tid = int(track_ids[assign[last[kk], kk]])
        if tid in owner and owner[tid][1] >= last[kk]:
            continue
        if tid in owner:
            marker_track[owner[tid][0]] = -1
        owner[tid] = (int(kk), int(last[kk]))
        marker_track[kk] = tid
    info = {"n_frames": int(assign.shape[0]), "n_markers_found": int(found.sum()),
            "timings_s": dict(res.timings_s), "tracks": tracks}
    return _Calibration(subject_template=subject, model=model, predictor=pred, threshold_mm=thr, gate_mm=gate,
                        marker_track=marker_track, labeled_mm=lab.astype(np.float32),
                        n_frames=int(assign.shape[0]), info=info)


def _segments(template: Template) -> list[tuple[int, ...]]:
    ms = template.marker_set
    return [ms.segment_indices(s.name) for s in ms.segments]


def _run_relabel(points_mm: np.ndarray, track_ids: np.ndarray, template: Template,
                 rate_hz: float) -> dict[int, int]:
    """Track id -> marker for a buffer of tracked frames, labeled offline against the
    subject's template (may run in a worker); raises LabelingError when it cannot."""
    res = label_trial(points_mm, template, rate_hz=rate_hz, options=LabelOptions(assign_fragments=False))
    return _track_labels(res.assignment, track_ids)


def _run_refit(points_mm: np.ndarray, model: SubjectModel, segments, drift_threshold_mm: float,
               opts: LiveOptions, template: Template | None = None):
    """Refit the per-frame predictor on labeled frames (may run in a worker thread)."""
    pred = _Predictor.fit(points_mm, model, segments=segments, template=template)
    thr, gate = _thresholds(pred, points_mm, drift_threshold_mm, opts)
    return pred, thr, gate


class _Job:
    """A calibration or refit running in the background: on ``executor`` when one is given
    (e.g. a process pool, which keeps the work off this process's GIL), else in a worker
    thread.  A job whose executor is broken or shut down (its worker process died) runs
    in a thread instead."""

    def __init__(self, fn, args, executor: Executor | None = None) -> None:
        self._fn, self._args = fn, args
        self._future: Future | None = None
        self._result = None
        self._error: BaseException | None = None
        self._done = threading.Event()
        self.executor_broken = False  # the labeler then stops using it
        if executor is not None:
            try:
                self._future = executor.submit(fn, *args)
            except (BrokenExecutor, RuntimeError) as exc:
                self.executor_broken = True
                logger.warning("live labeler: background executor unusable (%r); using threads", exc)
        if self._future is None:
            self._start_thread()

    def _start_thread(self) -> None:
        thread = threading.Thread(target=self._run, name="kdlabel-live-calibration", daemon=True)
        thread.start()

    def _run(self) -> None:
        try:
            self._result = self._fn(*self._args)
        except BaseException as exc:  # noqa: BLE001 - handed to the owner thread
            self._error = exc
        finally:
            self._done.set()

    def _settle(self) -> bool:
        """Collect the future's outcome once it is done; False while still running."""
        fut = self._future
        if fut is None:
            return self._done.is_set()
        if not fut.done():
            return False
        self._future = None
        exc = fut.exception()
        if isinstance(exc, BrokenExecutor):
            self.executor_broken = True
            logger.warning("live labeler: background worker died (%r); running the job (and the next "
                           "ones) in threads", exc)
            self._start_thread()
            return False
        self._result, self._error = (None, exc) if exc is not None else (fut.result(), None)
        self._done.set()
        return True

    @property
    def result(self):
        return self._result

    @property
    def error(self) -> BaseException | None:
        return self._error

    def done(self) -> bool:
        return self._settle()

    def wait(self, timeout_s: float | None) -> bool:
        fut = self._future
        if fut is not None:
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            futures_wait([fut], timeout=timeout_s)
            if self._settle():
                return True
            if self._future is not None:
                return False
            timeout_s = None if deadline is None else max(0.0, deadline - time.monotonic())
        return self._done.wait(timeout_s)


# ---------------------------------------------------------------------------
# source ids
# ---------------------------------------------------------------------------


class _SourceIds:
    """Internal track ids from the source's point ids (a source id keeps its track across
    gaps of at most ``max_missing_frames`` frames; negative or duplicated ids get fresh ids)."""

    def __init__(self, max_missing_frames: int, next_id: int = 0) -> None:
        self.max_missing = max_missing_frames
        self.next_id_ = next_id
        self._src = np.zeros(0, dtype=np.int64)
        self._int = np.zeros(0, dtype=np.int64)
        self._last = np.zeros(0, dtype=np.int64)
        self._frame = 0

    def update(self, points: np.ndarray, src_ids: np.ndarray) -> np.ndarray:
        self._frame += 1
        n = src_ids.size
        out = np.full(n, -1, dtype=np.int64)
        valid = np.isfinite(points).all(axis=1)
        s = src_ids.astype(np.int64)
        good = valid & (s >= 0)
        if good.any():
            gs = s[good]
            u, inv, cnt = np.unique(gs, return_inverse=True, return_counts=True)
            dup = cnt[inv] > 1
            g_rows = np.flatnonzero(good)
            good[g_rows[dup]] = False
        rows = np.flatnonzero(good)
        gs = s[rows]
        internal = np.empty(rows.size, dtype=np.int64)
        if self._src.size and rows.size:
            pos = np.minimum(np.searchsorted(self._src, gs), self._src.size - 1)
            hit = (self._src[pos] == gs) & (self._frame - self._last[pos] <= self.max_missing + 1)
        else:
            pos = np.zeros(rows.size, dtype=np.intp)
            hit = np.zeros(rows.size, dtype=bool)
        internal[hit] = self._int[pos[hit]]
        n_new = int((~hit).sum())
        internal[~hit] = np.arange(self.next_id_, self.next_id_ + n_new)
        self.next_id_ += n_new
        out[rows] = internal
        other = np.flatnonzero(valid & ~good)                 # no usable source id: a fresh id
        out[other] = np.arange(self.next_id_, self.next_id_ + other.size)
        self.next_id_ += other.size
        # Table: this frame's ids plus older ones that may still come back.
        alive = self._frame - self._last <= self.max_missing
        old = alive.copy()
        if self._src.size and rows.size:
            old[pos[hit]] = False
        src = np.concatenate([self._src[old], gs])
        order = np.argsort(src, kind="stable")
        self._src = src[order]
        self._int = np.concatenate([self._int[old], internal])[order]
        self._last = np.concatenate([self._last[old], np.full(rows.size, self._frame)])[order]
        return out


# ---------------------------------------------------------------------------
# the labeler
# ---------------------------------------------------------------------------


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
    return v


class LiveLabeler:
    """Per-frame labeler of a marker stream (see the module docstring).

    Parameters
    ----------
    template : Template
        Generic template of the marker set (what calibration matches
        against); its markers are the output order.
    calibration_max_s : float, default=10.0
        Longest calibration window, seconds of stream.
    calibration_min_s : float, default=2.0
        Shortest calibration window (once the subject has moved enough).
    drift_threshold_mm : float, default=15.0
        Millimetres.  A labeled marker's residual is how far its distances
        to its steadiest partners are from their calibrated values (beyond
        twice their calibrated std; the second best of up to five partners).
        When it exceeds its own slow baseline by more than this (or exceeds
        this plus twice the marker's calibrated threshold) for
        ``drift_frames`` consecutive frames, and the marker's rigid
        prediction does not excuse it, the label is dropped (a drift event)
        and re-matched.
    executor : concurrent.futures.Executor or None, default=None
        Where background calibrations and refits run (with ``background``):
        None starts a thread per job; a process pool (whose workers import
        this module) keeps their Python work off the labeling thread's GIL,
        so that they do not delay frames.  A job whose worker dies is rerun
        in a thread.
    **options
        Fields of :class:`LiveOptions`.

    Attributes
    ----------
    markers : tuple of str
        Output marker order (the template's).
    state : str
        ``"calibrating"``, ``"labeling"`` or ``"rematching"``.
    calibration_id : str
        ``""`` until calibrated; a new unique id for every calibration that
        takes over (kept across :meth:`state_dict` / :meth:`from_state_dict`).
    rate_hz_ : float
        Frame rate in use (from ``t_capture_ns`` once known).
    n_frames_ : int
        Frames pushed so far.

    Raises
    ------
    TypeError
        For an unknown option.
    ValueError
        For an invalid option value.
    """

    def __init__(self, template: Template, *, calibration_max_s: float = 10.0, calibration_min_s: float = 2.0,
                 drift_threshold_mm: float = 15.0, executor: Executor | None = None,
                 **options: Any) -> None:
        if not isinstance(template, Template):
            raise TypeError(f"template: expected a Template, got {type(template).__name__}")
        known = {f.name for f in fields(LiveOptions)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise TypeError(f"unknown option(s) {', '.join(unknown)}; expected some of {', '.join(sorted(known))}")
        self.calibration_max_s = _positive("calibration_max_s", calibration_max_s)
        self.calibration_min_s = _positive("calibration_min_s", calibration_min_s)
        if self.calibration_min_s > self.calibration_max_s:
            raise ValueError(f"calibration_min_s: expected at most calibration_max_s "
                             f"({self.calibration_max_s}), got {self.calibration_min_s}")
        self.drift_threshold_mm = _positive("drift_threshold_mm", drift_threshold_mm)
        if executor is not None and not callable(getattr(executor, "submit", None)):
            raise TypeError(f"executor: expected a concurrent.futures.Executor or None, "
                            f"got {type(executor).__name__}")
        self._executor = executor
        self.options = replace(LiveOptions(), **options)
        self.template = template
        self.markers = tuple(template.markers)
        self._m = len(self.markers)
        ms = template.marker_set
        self._segment_of = [ms.segments_of(name)[0] if ms.segments_of(name) else "" for name in self.markers]
        # (m + 1, m + 1) bool: markers on a common segment (row and column m: a predictor's
        # padded partner slot, no marker).
        self._mates = np.zeros((self._m + 1, self._m + 1), dtype=bool)
        for seg in ms.segments:
            idx = ms.segment_indices(seg.name)
            self._mates[np.ix_(idx, idx)] = True
        o = self.options
        self.rate_hz_ = float(o.default_rate_hz)
        self._rate_known = False
        self._deltas: list[int] = []
        self._t_last: int | None = None
        self.n_frames_ = 0
        self._tracker = PointTracker(rate_hz=self.rate_hz_, gate_mm=o.tracker_gate_mm,
                                     max_missing_frames=o.tracker_max_missing_frames)
        self._src_ids: _SourceIds | None = None
        self._events: deque = deque(maxlen=o.max_drift_events)
        m = self._m
        self._none_pos = np.full((m, 3), np.nan, dtype=np.float32)
        self._none_idx = np.full(m, -1, dtype=np.int32)
        self._none_conf = np.zeros(m, dtype=np.float32)
        for a in (self._none_pos, self._none_idx, self._none_conf):
            a.setflags(write=False)
        self._generation = 0
        self._start_calibrating()

    # ------------------------------------------------------------ state machine

    def _start_calibrating(self) -> None:
        self._generation += 1
        self.state = "calibrating"
        self.calibration_id = ""
        self._cal: _Calibration | None = None
        self._job: _Job | None = None
        self._decimation = self._decimation_for(self.rate_hz_)
        self._buffer = _Buffer(self._max_frames())
        self._buffer_count = 0          # frames offered to the buffer (before decimation)
        self._motion_ok = False
        self._next_motion_check = 0
        self._next_attempt = 0
        self._calibrated_frames = 0
        self._candidate: dict[int, int] | None = None
        self._clear_labels()

    def _clear_labels(self) -> None:
        m = self._m
        self._marker_track = np.full(m, -1, dtype=np.int64)
        self._lab_ids = np.zeros(0, dtype=np.int64)
        self._lab_mk = np.zeros(0, dtype=np.intp)
        self._bad_count = np.zeros(m, dtype=np.int64)
        self._unchecked = np.zeros(m, dtype=np.int64)
        self._res_base = np.full(m, np.nan)
        self._prev: np.ndarray | None = None        # marker positions in the previous frame
        self._prev2: np.ndarray | None = None       # ... and the one before
        self._no_int = np.zeros(0, dtype=np.intp)
        self._no_float = np.zeros(0)
        self._blacklist: dict[tuple[int, int], int] = {}
        self._rematch: dict[int, int] = {}       # marker -> frame until which it counts as re-matching
        self._need_reid = False
        self._reid_since = -1
        self._next_reid = 0
        self._reid_fails = 0
        self._id_mark = 0
        self._next_extend = 0
        self._extend_interval = 1
        self._pending_check = None
        self._pending_extend = None
        self._pending_confirm = None
        self._force_match = False
        # Rigid fits of the markers missing in the last frame (made after publishing, in
        # maintain()): a marker that reappears is matched from them without a fit.
        self._fits: tuple | None = None

    def _decimation_for(self, rate_hz: float) -> int:
        return max(1, int(math.ceil(self.calibration_max_s * rate_hz / self.options.max_buffer_frames)))

    def _max_frames(self) -> int:
        return max(2, int(round(self.calibration_max_s * self.rate_hz_ / self._decimation)))

    def _min_frames(self) -> int:
        return max(2, min(self._buffer.frames.maxlen,
                          int(round(self.calibration_min_s * self.rate_hz_ / self._decimation))))

    @property
    def _alpha(self) -> float:
        return min(1.0, 1.0 / (self.options.drift_baseline_s * self.rate_hz_))

    def _frames_for(self, seconds: float) -> int:
        return max(1, int(round(seconds * self.rate_hz_)))

    # ---------------------------------------------------------------- public API

    def push(self, points_mm: np.ndarray, *, ids: np.ndarray | None = None,
             t_capture_ns: int | None = None) -> FrameLabels:
        """Label one frame.

        Parameters
        ----------
        points_mm : array-like of shape (n_points, 3)
            The frame's points in mm, unordered; rows with NaN are missing.
        ids : array-like of shape (n_points,) of int, or None
            The source's tracking id of every point (negative: none).  When
            given they replace the internal tracker.
        t_capture_ns : int or None
            Capture time; the frame rate is inferred from its steps.

        Returns
        -------
        FrameLabels

        Raises
        ------
        ValueError
            If ``points_mm`` or ``ids`` has the wrong shape.
        """
        p = np.asarray(points_mm, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points_mm: expected shape (n_points, 3), got {np.shape(points_mm)}")
        if ids is not None:
            ids = np.asarray(ids)
            if ids.shape != (p.shape[0],) or (ids.size and ids.dtype.kind not in "iu"):
                raise ValueError(f"ids: expected integers of shape ({p.shape[0]},), "
                                 f"got shape {ids.shape} dtype {ids.dtype}")
        if (self._pending_check is not None or self._pending_extend is not None
                or self._pending_confirm is not None):
            self.maintain()
        frame = self.n_frames_
        self.n_frames_ += 1
        if t_capture_ns is not None and not self._rate_known:
            self._observe_time(int(t_capture_ns))
        tids = self._track(p, ids)
        if self.state == "calibrating":
            self._calibration_step(p, tids, frame)
            if self.state == "calibrating":
                return FrameLabels(self._none_pos, self._none_idx, self._none_conf, "calibrating",
                                   int((tids >= 0).sum()))
        return self._label_step(p, tids, frame)

    def progress(self) -> dict:
        """Calibration progress: ``{"frames", "needed_frames", "fraction", "motion_ok"}``."""
        if self.state != "calibrating":
            n = int(self._calibrated_frames)
            return {"frames": n, "needed_frames": n, "fraction": 1.0, "motion_ok": True}
        o = self.options
        frames = len(self._buffer)
        maxlen = self._buffer.frames.maxlen
        if self._motion_ok:
            extra = (o.calibration_agreement - 1) * self._frames_for(o.retry_s) // self._decimation
            needed = min(maxlen, self._min_frames() + extra)
        else:
            needed = maxlen
        fraction = min(0.99, frames / needed) if needed else 0.99
        return {"frames": int(frames), "needed_frames": int(needed), "fraction": float(fraction),
                "motion_ok": bool(self._motion_ok)}

    def drift_events(self) -> list[dict]:
        """Recent drift events, oldest first (at most ``max_drift_events``).

        Each is ``{"frame", "segment", "markers", "kind", "residual_mm"}``;
        ``frame`` counts pushed frames from 0; ``kind`` is ``"swap"`` when
        several markers stopped fitting at once, else ``"drift"``.
        """
        return [dict(ev, markers=list(ev["markers"])) for ev in self._events]

    def maintain(self) -> None:
        """Run the work deferred by ``defer_checks`` (the periodic rigid check of the last
        frame's labels, the search for missing segments); what it repairs or finds applies
        from the next frame on.  Cheap when nothing is pending; call it after each
        :meth:`push` once the labels were used."""
        pending, self._pending_check = self._pending_check, None
        extend, self._pending_extend = self._pending_extend, None
        confirm, self._pending_confirm = self._pending_confirm, None
        if self.state == "calibrating":
            return
        if confirm is not None:
            dropped, p, rows, res, frame = confirm
            pos_ext = np.concatenate([self._prev, np.full((1, 3), np.nan)])  # the frame's labels
            dropped = self._confirm_drift(dropped, p, rows, pos_ext)
            if dropped.size:
                self._drop(dropped, res, frame)
                self._prev[dropped] = np.nan
                self._force_match = True
                if pending is not None:
                    # The rigid check of the same frame sees them unlabeled, as without deferral.
                    mk_rows, index = pending[3], pending[4]
                    index[dropped] = -1
                    mk_rows[np.isin(mk_rows, dropped)] = -1
        if pending is not None:
            p, rows, vids, mk_rows, index, pos_ext, frame, res = pending
            before = self._marker_track.copy()
            self._verify_rigid(p, rows, vids, mk_rows, index, pos_ext, frame, res=res)
            # A swap or a drop changes the markers' tracks: match on the next frame.
            if not np.array_equal(before, self._marker_track):
                self._force_match = True
        if extend is not None:
            p, rows, vids, index, pos_ext, mk_rows, frame = extend
            self._extend_done(self._extend(p, rows, vids, index, pos_ext, mk_rows, frame), frame)
        if self.options.defer_checks and self.rate_hz_ <= self.options.prefit_below_hz:
            self._fit_missing()
        else:
            self._fits = None

    def _fit_missing(self) -> None:
        """Fit the partners of the markers missing in the last frame (see ``_fits``)."""
        prev, pred = self._prev, self._pred
        self._fits = None
        if prev is None:
            return
        seen_ext = np.append(~np.isnan(prev[:, 0]), False)
        missing = np.flatnonzero(~seen_ext[:-1] & pred.can)
        missing = missing[pred.n_visible_partners(seen_ext, missing) >= 3]
        if missing.size == 0:
            return
        pos_ext = np.concatenate([prev, np.full((1, 3), np.nan)])
        r, cs, cd, w, n = pred.fit_frame(pos_ext, missing)
        ok = n >= 3
        slot = np.full(self._m, -1, dtype=np.intp)
        slot[missing[ok]] = np.arange(int(ok.sum()))
        at = pred._apply(missing[ok], r[ok], cs[ok], cd[ok])
        self._fits = (self.n_frames_ - 1, pred, slot, at, cd[ok], w[ok], pos_ext)

    def recalibrate(self) -> None:
        """Drop the calibration (a running one included) and start a new calibration window."""
        logger.info("live labeler: recalibrating")
        self._start_calibrating()

    def wait_calibration(self, timeout_s: float | None = None) -> bool:
        """Wait for a background calibration to finish (it is installed by the next push).

        Returns
        -------
        bool
            False if one is still running after ``timeout_s``.
        """
        job = self._job
        return True if job is None else job.wait(timeout_s)

    def state_dict(self) -> dict:
        """The calibration as plain JSON-able data (read back with :meth:`from_state_dict`).

        Raises
        ------
        ValueError
            While no calibration is in use.
        """
        cal = self._cal
        if cal is None:
            raise ValueError("state_dict: no calibration in use (the labeler is calibrating)")
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "calibration_id": self.calibration_id,
            "markers": list(self.markers),
            "rate_hz": float(self.rate_hz_),
            "subject_template": cal.subject_template.to_dict(),
            "subject_model": cal.model.to_dict(),
            "predictor": cal.predictor.to_dict(),
            "threshold_mm": [float(v) for v in cal.threshold_mm],
            "gate_mm": [float(v) for v in cal.gate_mm],
        }

    @classmethod
    def from_state_dict(cls, template: Template, data: Mapping, **kwargs: Any) -> "LiveLabeler":
        """A labeler that resumes a saved calibration: it re-identifies the subject from
        scratch as soon as it is in view, without a calibration window.

        Parameters
        ----------
        template : Template
            The generic template (used if the labeler later recalibrates); its
            markers must be those of the saved calibration.
        data : mapping
            A :meth:`state_dict` (e.g. read back from JSON).
        **kwargs
            As for the constructor.

        Raises
        ------
        ValueError
            If ``data`` is not a calibration of this template's markers.
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"state: expected a mapping, got {type(data).__name__}")
        if data.get("format") != STATE_FORMAT:
            raise ValueError(f"state 'format': expected {STATE_FORMAT!r}, got {data.get('format')!r}")
        if data.get("version") != STATE_VERSION:
            raise ValueError(f"state 'version': expected {STATE_VERSION}, got {data.get('version')!r}")
        markers = data.get("markers")
        if not isinstance(markers, (list, tuple)) or tuple(markers) != tuple(template.markers):
            got = markers[:5] + ["..."] if isinstance(markers, list) and len(markers) > 5 else markers
            raise ValueError(f"state 'markers': expected the template's {len(template.markers)} markers "
                             f"{list(template.markers)[:5] + ['...']}, got {got!r}")
        cid = data.get("calibration_id")
        if not isinstance(cid, str) or not cid:
            raise ValueError(f"state 'calibration_id': expected a non-empty string, got {cid!r}")
        try:
            subject = Template.from_dict(data["subject_template"], source="state subject_template")
            model = SubjectModel.from_dict(data["subject_model"])
            rate = float(data["rate_hz"])
        except KeyError as exc:
            raise ValueError(f"state: missing key {exc}") from None
        except (TypeError, AttributeError) as exc:
            raise ValueError(f"state: malformed calibration ({exc})") from None
        m = len(template.markers)
        if tuple(subject.markers) != tuple(template.markers):
            raise ValueError("state 'subject_template': its markers differ from the template's")
        if model.n_markers != m:
            raise ValueError(f"state 'subject_model': expected {m} markers, got {model.n_markers}")
        if not math.isfinite(rate) or rate <= 0:
            raise ValueError(f"state 'rate_hz': expected a positive number, got {data['rate_hz']!r}")
        lab = cls(template, **kwargs)
        if "predictor" in data:
            pred = _Predictor.from_dict(data["predictor"], m)
        else:
            raise ValueError("state: missing key 'predictor'")
        thr, gate = _thresholds(pred, None, lab.drift_threshold_mm, lab.options)
        for key, default in (("threshold_mm", thr), ("gate_mm", gate)):
            if key in data:
                v = np.asarray(data[key], dtype=float)
                if v.shape != (m,) or not np.isfinite(v).all() or (v <= 0).any():
                    raise ValueError(f"state {key!r}: expected {m} positive numbers, got shape {v.shape}")
                if key == "threshold_mm":
                    thr = v
                else:
                    gate = v
        lab.rate_hz_ = rate
        lab._tracker.rate_hz = rate
        cal = _Calibration(subject_template=subject, model=model, predictor=pred, threshold_mm=thr, gate_mm=gate,
                           marker_track=None)
        lab._install(cal, calibration_id=cid)
        return lab

    # ------------------------------------------------------------------- frames

    def _observe_time(self, t_ns: int) -> None:
        if self._t_last is not None:
            dt = t_ns - self._t_last
            if dt > 0:
                self._deltas.append(dt)
        self._t_last = t_ns
        if len(self._deltas) >= 16:
            rate = 1e9 / float(np.median(self._deltas))
            self._rate_known = True
            if math.isfinite(rate) and rate > 0:
                self._set_rate(rate)

    def _set_rate(self, rate: float) -> None:
        old = self.rate_hz_
        self.rate_hz_ = rate
        self._tracker.rate_hz = rate
        if abs(rate - old) > 0.05 * old:
            logger.info("live labeler: frame rate %.1f Hz (assumed %.1f Hz until now)", rate, old)
            if self.state == "calibrating" and self._job is None:
                dec = self._decimation_for(rate)
                if dec != self._decimation:
                    self._decimation = dec
                    self._buffer = _Buffer(self._max_frames())
                else:
                    self._buffer.frames = deque(self._buffer.frames, maxlen=self._max_frames())

    def _track(self, p: np.ndarray, ids: np.ndarray | None) -> np.ndarray:
        if ids is None:
            if self._src_ids is not None:
                self._tracker.next_id_ = max(self._tracker.next_id_, self._src_ids.next_id_)
                self._tracker.reset()
                self._src_ids = None
            return self._tracker.update(p)
        if self._src_ids is None:
            self._src_ids = _SourceIds(self.options.tracker_max_missing_frames, self._tracker.next_id_)
        return self._src_ids.update(p, ids)

    # -------------------------------------------------------------- calibration

    def _calibration_step(self, p: np.ndarray, tids: np.ndarray, frame: int) -> None:
        o = self.options
        job = self._job
        if job is not None and self._job_done(job):
            self._job = None
            self._finish(job.result, job.error)
            if self.state != "calibrating":
                return
        # Frames keep coming in while an attempt runs (it has its own copy of the buffer):
        # the next attempt can start as soon as this one is done.
        self._buffer_count += 1
        if (self._buffer_count - 1) % self._decimation == 0:
            rows = np.flatnonzero(tids >= 0)
            self._buffer.append(tids[rows], p[rows].copy())
        n = len(self._buffer)
        window = self._min_frames() if o.calibration_agreement > 1 else None
        if n >= 3 and self._buffer_count >= self._next_motion_check:
            self._next_motion_check = self._buffer_count + self._frames_for(o.motion_check_s)
            # Judged on the frames the next attempt will see (the latest window when
            # attempts must agree): tracks broken earlier in the buffer do not count.
            self._motion_ok = self._buffer.motion_fraction(std_mm=o.motion_std_mm,
                                                           last=window) >= o.motion_fraction
        ready = (n >= self._min_frames() and self._motion_ok) or n >= self._buffer.frames.maxlen
        if self._job is not None or not ready or self._buffer_count < self._next_attempt:
            return
        self._next_attempt = self._buffer_count + self._frames_for(o.retry_s)
        frames = None
        if o.calibration_agreement > 1:
            # Attempts that must agree look at the latest frames only, so that they see
            # (mostly) different data.
            frames = list(self._buffer.frames)[-self._min_frames():]
        points, col_ids = self._buffer.dense(frames)
        args = (points, col_ids, self.template, self.rate_hz_ / self._decimation, self.drift_threshold_mm, o,
                self._candidate)
        logger.info("live labeler: calibrating on %d frames (%d tracks)", points.shape[0], points.shape[1])
        if o.background:
            self._job = _Job(_run_calibration, args, self._executor)
            self._job_done(self._job, poll=False)
            return
        try:
            result, error = _run_calibration(*args), None
        except (ValueError, np.linalg.LinAlgError) as exc:
            result, error = None, exc
        self._finish(result, error)

    def _job_done(self, job: _Job, *, poll: bool = True) -> bool:
        """Whether a background job finished; stops using an executor the job found broken."""
        done = job.done() if poll else False
        if job.executor_broken and self._executor is not None:
            self._executor = None
        return done

    def _finish(self, result: _Calibration | None, error: BaseException | None) -> None:
        if error is not None:
            if not isinstance(error, (ValueError, np.linalg.LinAlgError)):
                raise error
            logger.info("live labeler: calibration failed (%s); retrying on a sliding window", error)
            # Slide: forget the oldest half, keep collecting.
            self._buffer.drop_oldest(len(self._buffer) // 2)
            return
        if result.model is None:
            info = result.info or {}
            if self._candidate is not None:
                logger.info("live labeler: calibration attempt disagrees with the previous one "
                            "(%d of %d shared tracks); trying again", info.get("differ", 0), info.get("common", 0))
            self._candidate = info.get("tracks", {})
            return
        self._calibrated_frames = result.n_frames
        self._install(result, calibration_id=uuid.uuid4().hex)
        logger.info("live labeler: calibration %s in use (%d markers found on %d frames)",
                    self.calibration_id, int((result.marker_track >= 0).sum()) if result.marker_track is not None
                    else 0, result.n_frames)

    def _install(self, cal: _Calibration, *, calibration_id: str) -> None:
        self._clear_labels()
        self._cal = cal
        self._use_predictor(cal.predictor, cal.threshold_mm, cal.gate_mm)
        self.calibration_id = calibration_id
        o = self.options
        m = self._m
        self._res_frames = np.full((o.refine_frames, m, 3), np.nan, dtype=np.float32)
        self._res_fill = 0
        self._res_seen = 0
        self._res_rng = np.random.default_rng(0)
        self._refine_job: _Job | None = None
        self._labeled_frames = 0
        self._refine_interval = self._frames_for(o.refine_first_s)
        self._next_refine = self._refine_interval
        self._refits_left = o.refine_count
        self._sample_stride = max(1, int(round(self.rate_hz_ / 30.0)))
        self._recent = _Buffer(max(2, self._frames_for(o.relabel_window_s) // self._decimation))
        self._recent_count = 0
        self._relabel_job: _Job | None = None
        self._stuck_since = -1
        self._next_relabel = 0
        self._relabel_backoff = 1
        if cal.labeled_mm is not None and cal.labeled_mm.shape[0]:
            f = cal.labeled_mm.shape[0]
            take = np.unique(np.linspace(0, f - 1, min(f, o.refine_frames // 2)).round().astype(int))
            self._res_frames[: take.size] = cal.labeled_mm[take]
            self._res_fill = take.size
            self._res_seen = take.size
        if cal.marker_track is not None:
            self._marker_track = cal.marker_track.astype(np.int64).copy()
            self._marker_track[~self._pred.can] = -1
        self._rebuild_lookup()
        if self._lab_ids.size == 0:
            self._need_reid = True
        self.state = "labeling" if not self._need_reid else "rematching"

    # ----------------------------------------------------------------- labeling

    def _use_predictor(self, pred: _Predictor, threshold_mm: np.ndarray, gate_mm: np.ndarray) -> None:
        self._pred = pred
        self._thr = np.asarray(threshold_mm, dtype=float)
        self._gate = np.asarray(gate_mm, dtype=float)
        self._wide = np.minimum(self.options.wide_factor * self._gate, self.options.wide_cap_mm)
        self._abs_thr = self._thr + 2.0 * self.drift_threshold_mm
        self._conf_k = 2.0 / self._thr
        self._reid = _Reidentifier(pred, self._gate)
        # _steady's partner of each marker, per partner slot: the rank of its distance spread,
        # segment mates (no joint in between) before all others.
        mate = self._mates[np.arange(self._m)[:, None], pred.partners] & pred.real
        self._steady_rank = np.where(pred.real, pred.std_mm + np.where(mate, 0.0, 1e6), np.inf)
        self._res_base = np.full(self._m, np.nan)
        self._bad_count = np.zeros(self._m, dtype=np.int64)

    def _refine_step(self, positions: np.ndarray, n_seen: int) -> None:
        """Sample labeled frames; start, and install, refits of the predictor."""
        o = self.options
        self._labeled_frames += 1
        job = self._refine_job
        if job is not None and self._job_done(job):
            self._refine_job = None
            self._settle(job.result, job.error, self._refit_done, self._refit_failed)
        if self._labeled_frames % self._sample_stride == 0 and n_seen >= 0.5 * self._pred.n_can:
            self._res_seen += 1
            if self._res_fill < self._res_frames.shape[0]:
                self._res_frames[self._res_fill] = positions
                self._res_fill += 1
            else:
                j = int(self._res_rng.integers(0, self._res_seen))
                if j < self._res_frames.shape[0]:
                    self._res_frames[j] = positions
        if (self._labeled_frames < self._next_refine or self._refine_job is not None
                or self._refits_left <= 0):
            return
        self._next_refine = self._labeled_frames + self._refine_interval
        self._refine_interval *= 2
        if self._res_fill < 50:
            return
        self._refits_left -= 1
        args = (self._res_frames[: self._res_fill].astype(float), self._cal.model, _segments(self.template),
                self.drift_threshold_mm, o, self.template)
        self._refine_job = self._start(_run_refit, args, self._refit_done, self._refit_failed)

    def _refit_done(self, result) -> None:
        self._take_refit(*result)

    @staticmethod
    def _refit_failed(exc: BaseException) -> None:
        logger.info("live labeler: refit failed (%s); keeping the current predictor", exc)

    def _start(self, fn, args, done, failed) -> _Job | None:
        """Run ``fn(*args)``: as a background job (returned, to be collected with
        :meth:`_settle` once :meth:`_job_done`) with ``background``, else now, handing its
        result to ``done`` or its labeling failure to ``failed`` (None returned)."""
        if self.options.background:
            job = _Job(fn, args, self._executor)
            self._job_done(job, poll=False)
            return job
        try:
            result = fn(*args)
        except (ValueError, np.linalg.LinAlgError) as exc:
            failed(exc)
            return None
        done(result)
        return None

    @staticmethod
    def _settle(result, error: BaseException | None, done, failed) -> None:
        """A finished job's outcome: ``done(result)``, ``failed(error)`` for a labeling
        failure (ValueError, LinAlgError); anything else is a bug and is raised."""
        if error is None:
            done(result)
        elif isinstance(error, (ValueError, np.linalg.LinAlgError)):
            failed(error)
        else:
            raise error

    def _relabel_step(self, p: np.ndarray, tids: np.ndarray, rows: np.ndarray, n_seen: int,
                      frame: int) -> None:
        """Keep the recent tracks; label them offline when markers stay missing (see
        ``relabel_after_s``), and adopt what that labeling agrees on."""
        o = self.options
        self._recent_count += 1
        if (self._recent_count - 1) % self._decimation == 0:
            self._recent.append(tids[rows], p[rows].copy())
        job = self._relabel_job
        if job is not None:
            if self._job_done(job):
                self._relabel_job = None
                self._settle(job.result, job.error, functools.partial(self._adopt_relabel, frame=frame),
                             self._relabel_failed)
            return
        # Stuck: markers missing while points stay unlabeled. Many of each (a limb the
        # per-frame search cannot find) is tried at once; one or two (a loose marker that took
        # a missing rigid marker's point, the point it left unlabeled) too, backing off while
        # relabeling finds nothing (an occluded marker beside a ghost).
        stuck = rows.size - n_seen >= 1 and self._pred.n_can - n_seen >= 1
        if not stuck:
            self._stuck_since = -1
            return
        if self._stuck_since < 0:
            self._stuck_since = frame
        # A quarter of the window is enough to try (a resumed labeler has no history: its
        # first attempt comes 0.1 s in); a window not yet full is tried again sooner.
        have = len(self._recent)
        if (frame - self._stuck_since < self._frames_for(o.relabel_after_s) or frame < self._next_relabel
                or have < self._recent.frames.maxlen // 4):
            return
        full = have >= self._recent.frames.maxlen
        few = rows.size - n_seen < 3 or self._pred.n_can - n_seen < 3
        wait = (2 if full else 1) * (self._relabel_backoff if few else 1)
        self._next_relabel = frame + wait * self._frames_for(o.relabel_window_s)
        points, col_ids = self._recent.dense()
        template = self._cal.subject_template if self._cal.subject_template is not None else self.template
        args = (points, col_ids, template, self.rate_hz_ / self._decimation)
        logger.info("live labeler: markers missing for %.1f s; labeling the last %d frames again",
                    (frame - self._stuck_since) / self.rate_hz_, points.shape[0])
        self._relabel_job = self._start(_run_relabel, args, functools.partial(self._adopt_relabel, frame=frame),
                                        self._relabel_failed)

    @staticmethod
    def _relabel_failed(exc: BaseException) -> None:
        logger.debug("live labeler: relabeling the recent tracks failed: %s", exc)

    def _adopt_relabel(self, tracks: dict[int, int], frame: int) -> None:
        """Give missing markers the tracks an offline relabeling found for them, when it
        agrees with the labels in use on (nearly) every track both have; the few labels it
        contradicts (single-frame guesses, e.g. a shank marker taken on the ankle's point)
        are given up for its own."""
        current = {int(t): int(k) for k, t in enumerate(self._marker_track) if t >= 0}
        common = [t for t in tracks if t in current]
        agree = sum(tracks[t] == current[t] for t in common)
        if len(common) < 6 or agree < 0.9 * len(common):
            logger.info("live labeler: relabeling agrees on %d of %d labeled tracks; not used",
                        agree, len(common))
            self._relabel_backoff = min(2 * self._relabel_backoff, 8)
            return
        dropped = []
        for t in common:
            if tracks[t] != current[t]:
                self._marker_track[current[t]] = -1
                dropped.append(current[t])
                del current[t]
        taken = set(current)
        new = []
        for t, k in tracks.items():
            if t in taken or self._marker_track[k] >= 0 or not self._pred.can[k]:
                continue
            if self._blacklist.get((int(t), int(k)), -1) >= frame:
                continue
            self._marker_track[k] = t
            taken.add(t)
            new.append(k)
        self._relabel_backoff = 1 if new or dropped else min(2 * self._relabel_backoff, 8)
        if new or dropped:
            self._rebuild_lookup()
            self._force_match = True
            logger.info("live labeler: relabeling found %s (gave up %s)",
                        ",".join(self.markers[k] for k in sorted(new)) or "none",
                        ",".join(self.markers[k] for k in sorted(dropped)) or "none")

    def _take_refit(self, pred: _Predictor, thr: np.ndarray, gate: np.ndarray) -> None:
        self._cal = replace(self._cal, predictor=pred, threshold_mm=thr, gate_mm=gate)
        self._use_predictor(pred, thr, gate)
        self.calibration_id = uuid.uuid4().hex
        logger.info("live labeler: predictor refitted on %d labeled frames; calibration %s in use",
                    self._res_fill, self.calibration_id)

    def _rebuild_lookup(self) -> None:
        mk = np.flatnonzero(self._marker_track >= 0)
        ids = self._marker_track[mk]
        order = np.argsort(ids)
        self._lab_ids = ids[order]
        self._lab_mk = mk[order]

    def _label_step(self, p: np.ndarray, tids: np.ndarray, frame: int) -> FrameLabels:
        o = self.options
        m = self._m
        pred = self._pred
        rows = np.flatnonzero(tids >= 0)
        vids = tids[rows]
        # 1. Labels carried by the tracks.
        if self._lab_ids.size and rows.size:
            at = np.searchsorted(self._lab_ids, vids)
            at[at == self._lab_ids.size] = 0
            mk_rows = np.where(self._lab_ids[at] == vids, self._lab_mk[at], -1)
        else:
            mk_rows = np.full(rows.size, -1, dtype=np.intp)
        lr = np.flatnonzero(mk_rows >= 0)
        mk = mk_rows[lr]
        index = np.full(m, -1, dtype=np.intp)
        index[mk] = rows[lr]
        pos_ext = np.full((m + 1, 3), np.nan)
        pos_ext[mk] = p[rows[lr]]
        # 2. Verification against the partners.  A drift is a jump of the residual above its
        # own slow baseline (a swap, a ghost taken for the marker, a marker that fell off), or
        # a residual that is plainly too large; a slow change with the pose is absorbed by
        # the baseline.  Unchecked markers (NaN residual) keep their baseline.
        res = pred.residual(pos_ext)
        base = self._res_base
        bad = (res - base > self.drift_threshold_mm) | (res > self._abs_thr)
        moved = np.where(np.isnan(base), res, base + self._alpha * (res - base))
        self._res_base = np.where(bad | np.isnan(res), base, moved)
        self._bad_count = (self._bad_count + 1) * bad
        dropped = np.flatnonzero(self._bad_count >= o.drift_frames)
        if dropped.size:
            if o.defer_checks:
                # Their rigid prediction (a fit per marker) is checked after publishing; a
                # confirmed drift drops the label from the next frame on.
                self._pending_confirm = (dropped, p, rows, res, frame)
                dropped = self._no_int
            else:
                dropped = self._confirm_drift(dropped, p, rows, pos_ext)
        # A label no partner can check (its partners are not labeled) for unverified_s while
        # points are left unlabeled: possibly a re-identification that put it on a segment
        # mate's point (LSHN on LANK's), which keeps the rest of the segment from being found.
        # Let it go: the segment is then looked for among the unlabeled points.
        unchecked = (index >= 0) & np.isnan(res) & pred.can
        self._unchecked = (self._unchecked + 1) * unchecked
        if rows.size - lr.size >= 3:
            stale = np.flatnonzero(self._unchecked >= self._frames_for(o.unverified_s))
            if stale.size:
                self._unchecked[stale] = 0
                dropped = np.union1d(dropped, stale)
        jump = False
        if self._src_ids is not None and self._prev is not None:
            # A labeled point that jumps between consecutive frames (the source swapped ids).
            prev, prev2 = self._prev, self._prev2
            expect = prev if prev2 is None else np.where(np.isnan(prev2), prev, 2.0 * prev - prev2)
            step = pos_ext[:m] - expect
            jumped = np.flatnonzero(np.einsum("ij,ij->i", step, step) > o.jump_mm ** 2)
            if jumped.size:
                dropped = np.union1d(dropped, jumped)
                jump = True
        if dropped.size:
            self._drop(dropped, res, frame, jump=jump)
            index[dropped] = -1
            pos_ext[dropped] = np.nan
            mk_rows[np.isin(mk_rows, dropped)] = -1
        if frame % o.verify_every_frames == 0:
            if o.defer_checks:
                # pos_ext[:m] becomes self._prev below: the check updates it in place.
                self._pending_check = (p, rows, vids, mk_rows.copy(), index.copy(), pos_ext, frame, res)
            else:
                self._verify_rigid(p, rows, vids, mk_rows, index, pos_ext, frame, res=res)
        # 3. Matching: missing markers against unlabeled points, when something is missing
        # and something is new (or just dropped, or every match_every_frames frames).
        new_mk = self._no_int
        new_cost = self._no_float
        unl = np.flatnonzero(mk_rows < 0)
        force, self._force_match = self._force_match, False
        if unl.size and (dropped.size or force or self._need_reid or frame % o.match_every_frames == 0
                         or vids[unl].max() >= self._id_mark):
            seen = index >= 0
            cont = np.isnan(pos_ext[:m, 0]) & ~np.isnan(self._prev[:, 0]) if self._prev is not None else None
            missing = np.flatnonzero(~seen & (pred.can if cont is None else (pred.can | cont)))
            if missing.size:
                new_mk, new_cost = self._match(p, rows, vids, mk_rows, unl, index, pos_ext, missing, frame)
        if rows.size:
            self._id_mark = max(self._id_mark, int(vids.max()) + 1)
        # 4. Anchors lost altogether: re-identify from scratch.
        n_seen = int(np.count_nonzero(index >= 0))
        if n_seen < 3 and rows.size >= o.reid_min_points:
            if not self._need_reid:
                self._need_reid = True
                self._reid_since = frame
                logger.info("live labeler: no labeled anchor left at frame %d; re-identifying", frame)
        elif self._need_reid and n_seen >= 3:
            self._need_reid = False
        if self._need_reid and rows.size >= o.reid_min_points and frame >= self._next_reid:
            if self._reid_since < 0:
                self._reid_since = frame
            # Back off (up to 16 times the interval) while the attempts keep failing.
            self._next_reid = frame + self._frames_for(o.reid_interval_s) * 2 ** min(self._reid_fails, 4)
            self._reid_fails += 1
            if self._reidentify(p, rows, vids, index, pos_ext, frame):
                self._reid_fails = 0
                new_mk = np.flatnonzero(index >= 0)
                new_cost = 0.5 * self._gate[new_mk]
                n_seen = new_mk.size
            elif frame - self._reid_since > self._frames_for(o.reid_timeout_s):
                logger.info("live labeler: subject not re-identified in %.0f s; calibrating afresh",
                            o.reid_timeout_s)
                self._start_calibrating()
                return FrameLabels(self._none_pos, self._none_idx, self._none_conf, "calibrating",
                                   int(rows.size))
        elif (frame >= self._next_extend_now(index, rows.size - n_seen, frame)
              and rows.size - n_seen >= 1 and self._pred.n_can - n_seen >= 1 and not self._need_reid):
            # Markers (a whole limb, say) that no labeled partner can predict: look for their
            # segments among the unlabeled points (4-10 ms: deferred with defer_checks).
            if o.defer_checks:
                self._pending_extend = (p, rows, vids, index.copy(), pos_ext, mk_rows.copy(), frame)
                self._next_extend = frame + self._extend_interval
            else:
                got = self._extend(p, rows, vids, index, pos_ext, mk_rows, frame)
                self._extend_done(got, frame)
                if got.size:
                    new_mk = np.concatenate([new_mk, got])
                    new_cost = np.concatenate([new_cost, 0.5 * self._gate[got]])
                    n_seen += got.size
        # 5. Output and bookkeeping.
        seen = index >= 0
        c = 1.0 / (1.0 + (res * self._conf_k) ** 2)
        conf = np.where(seen, np.where(np.isnan(c), 0.5, c), 0.0).astype(np.float32)
        if new_mk.size:
            g = np.maximum(self._gate[new_mk], 1.0)
            conf[new_mk] = np.exp(-0.5 * (new_cost / (0.5 * g)) ** 2)
        pos = pos_ext[:m]
        self._prev2 = self._prev
        self._prev = pos
        positions = pos.astype(np.float32)
        if o.refine:
            self._refine_step(positions, n_seen)
        if o.relabel_after_s > 0:
            self._relabel_step(p, tids, rows, n_seen, frame)
        if self._rematch:
            for k in [k for k, until in self._rematch.items() if seen[k] or frame > until]:
                del self._rematch[k]
        if (self._need_reid and rows.size >= o.reid_min_points) or self._rematch:
            self.state = "rematching"
        else:
            self.state = "labeling"
        return FrameLabels(positions, index.astype(np.int32), conf, self.state, int(rows.size - n_seen))

    def _verify_rigid(self, p, rows, vids, mk_rows, index, pos_ext, frame, *, res=None) -> None:
        """The periodic check of the frame's labels (updates the arrays in place)."""
        self._verify_labeled(p, rows, vids, mk_rows, index, pos_ext, frame, res=res)
        self._reassign_missing(p, rows, vids, mk_rows, index, pos_ext, frame)

    def _verify_labeled(self, p, rows, vids, mk_rows, index, pos_ext, frame, *, res=None) -> None:
        """Every labeled marker against its rigid prediction: a marker whose prediction lands
        on another point (much closer than its own) is swapped with that point's marker when
        that one's prediction lands on it in turn, else unlabeled (the matching then gives it
        the better point).  This catches what the residual baseline absorbs: labels that
        slid onto another marker slowly."""
        pred = self._pred
        lab = (index >= 0) & pred.can
        if res is not None:
            # Skipped: markers that fit every steady partner within its calibrated spread
            # (residual 0): a label that slid onto another marker misfits some of them.
            lab &= ~(res <= 0.0)
        lab = np.flatnonzero(lab)
        if lab.size == 0:
            return
        pr = pred.predict(pos_ext, lab)
        err = np.linalg.norm(pr - pos_ext[lab], axis=1)
        sus = np.flatnonzero(np.isfinite(err) & (err > self._gate[lab]))
        if sus.size == 0:
            return
        d = cdist(pr[sus], p[rows])                               # (S, n_valid)
        pos_of = {int(k): i for i, k in enumerate(lab)}
        row_pos = np.full(p.shape[0], -1, dtype=np.intp)
        row_pos[rows] = np.arange(rows.size)
        done: set[int] = set()
        swaps, drops = [], []
        for s_i, i in enumerate(sus):
            k = int(lab[i])
            if k in done:
                continue
            own = row_pos[index[k]]
            dk = d[s_i].copy()
            dk[own] = np.inf
            j = int(np.argmin(dk))
            if not (dk[j] <= self._gate[k] and dk[j] < 0.5 * err[i]):
                continue
            c = int(mk_rows[j])
            if c >= 0 and c in pos_of and c not in done:
                ic = pos_of[c]
                back = np.linalg.norm(pr[ic] - pos_ext[k]) if np.isfinite(pr[ic, 0]) else np.inf
                if back <= self._gate[c]:
                    swaps.append((k, c, float(err[i])))
                    done.update((k, c))
                    continue
            drops.append(k)
            done.add(k)
        for k, c, e in swaps:
            tk, tc = self._marker_track[k], self._marker_track[c]
            self._marker_track[k], self._marker_track[c] = tc, tk
            rk, rc = index[k], index[c]
            index[k], index[c] = rc, rk
            pos_ext[[k, c]] = pos_ext[[c, k]]
            mk_rows[row_pos[rk]], mk_rows[row_pos[rc]] = c, k
            self._res_base[[k, c]] = np.nan
            self._bad_count[[k, c]] = 0
            self._events.append({"frame": int(frame), "segment": self._segment_of[k],
                                 "markers": [self.markers[k], self.markers[c]], "kind": "swap", "residual_mm": e})
            logger.debug("live labeler: frame %d: swapped %s and %s back", frame, self.markers[k], self.markers[c])
        if swaps:
            self._rebuild_lookup()
        if drops:
            dk = np.array(drops, dtype=np.intp)
            res = np.full(self._m, np.nan)
            res[dk] = err[[pos_of[k] for k in drops]]
            self._drop(dk, res, frame)
            mk_rows[np.isin(mk_rows, dk)] = -1
            index[dk] = -1
            pos_ext[dk] = np.nan

    def _reassign_missing(self, p, rows, vids, mk_rows, index, pos_ext, frame) -> None:
        """A missing marker j whose rigid prediction lands on the point of a labeled marker k
        (well inside j's gate), while an unlabeled point is much nearer to k's prediction
        than k's point: k moves to that point and j takes k's.

        What the rigid check cannot see when k is a loose marker that fits its partners
        anyway: LTOE on LMT5's point (10 mm away in a fast-moving foot) keeps LMT5, which
        its rigid foot predicts to within a few mm, out of the frame for good.
        """
        pred = self._pred
        unl = np.flatnonzero(mk_rows < 0)
        missing = np.flatnonzero((index < 0) & pred.can)
        if unl.size == 0 or missing.size == 0:
            return
        pj = pred.predict(pos_ext, missing)
        ok = np.isfinite(pj[:, 0])
        if not ok.any():
            return
        missing, pj = missing[ok], pj[ok]
        d = cdist(pj, p[rows])                                        # (J, n_valid)
        near = d.argmin(axis=1)
        dj = d[np.arange(missing.size), near]
        owner = mk_rows[near]
        cand = np.flatnonzero((owner >= 0) & (dj <= 0.5 * self._gate[missing]))
        if cand.size == 0:
            return
        ks = owner[cand]
        pk = pred.predict(pos_ext, ks)
        moved = False
        taken: set[int] = set()
        for c, k, pkk in zip(cand.tolist(), ks.tolist(), pk):
            j = int(missing[c])
            if not np.isfinite(pkk[0]) or k in taken or j in taken:
                continue
            ek = float(np.linalg.norm(pkk - pos_ext[k]))
            du = np.linalg.norm(p[rows[unl]] - pkk, axis=1)
            u = int(np.argmin(du))
            if not (du[u] <= self._gate[k] and du[u] < 0.5 * ek and dj[c] < 0.5 * ek):
                continue
            q, ru = int(near[c]), int(unl[u])                          # positions in rows
            self._marker_track[j] = self._marker_track[k]
            self._marker_track[k] = vids[ru]
            index[j], index[k] = rows[q], rows[ru]
            pos_ext[j], pos_ext[k] = p[rows[q]], p[rows[ru]]
            mk_rows[q], mk_rows[ru] = j, k
            unl = unl[unl != ru]
            self._res_base[[j, k]] = np.nan
            self._bad_count[[j, k]] = 0
            self._blacklist[(int(vids[q]), k)] = frame + self._frames_for(self.options.rematch_timeout_s)
            taken.update((j, k))
            moved = True
            self._events.append({"frame": int(frame), "segment": self._segment_of[j],
                                 "markers": [self.markers[k], self.markers[j]], "kind": "swap",
                                 "residual_mm": ek})
            logger.debug("live labeler: frame %d: %s moved off %s's point", frame, self.markers[k],
                         self.markers[j])
            if unl.size == 0:
                break
        if moved:
            self._rebuild_lookup()

    def _confirm_drift(self, dropped, p, rows, pos_ext):
        """Of the markers that misfit their partners, those that their rigid prediction does
        not excuse.

        A marker within its matching gate of where its partners put it is kept (the
        distances were merely looser than during calibration); beyond the gate (up to 1.5
        times the wide gate) it is kept while its own point is clearly the nearest to that
        prediction (a swap or a ghost puts the true marker nearer; markers without a rigid
        segment of their own, such as THI, are often predicted 30-40 mm off in poses the
        calibration window did not show).  That benefit of the doubt needs trustworthy partners: it is
        not given when more than a tenth of the labeled markers (at least two) misfit at once.
        """
        pr = self._pred.predict(pos_ext, dropped)
        err = np.linalg.norm(pr - pos_ext[dropped], axis=1)
        g = self._gate[dropped]
        fine = np.isfinite(err) & (err <= g)
        wide = np.isfinite(err) & ~fine & (err <= 1.5 * self._wide[dropped])
        n_labeled = int(np.count_nonzero(~np.isnan(pos_ext[:-1, 0])))
        if wide.any() and dropped.size <= max(2, n_labeled // 10):
            others = cdist(pr[wide], p[rows])
            own = cdist(pos_ext[dropped[wide]], p[rows]) < 1e-9
            others[own] = np.inf                                 # the marker's own point
            # Kept while its own point is clearly the nearest to the prediction: nothing
            # explains the prediction better (a swap or a ghost puts the true marker there).
            fine[wide] = others.min(axis=1) >= 1.25 * err[wide]
        self._bad_count[dropped[fine]] = 0
        return dropped[~fine]

    def _drop(self, dropped: np.ndarray, res: np.ndarray, frame: int, *, jump: bool = False) -> None:
        names = [self.markers[k] for k in dropped]
        kind = "swap" if dropped.size >= 2 else ("jump" if jump else "drift")
        residual = float(np.nanmax(res[dropped])) if np.isfinite(res[dropped]).any() else 0.0
        self._events.append({"frame": int(frame), "segment": self._segment_of[int(dropped[0])],
                             "markers": names, "kind": kind, "residual_mm": residual})
        logger.debug("live labeler: frame %d: %s %s (residual %.1f mm)", frame, kind, ",".join(names), residual)
        until = frame + self._frames_for(self.options.rematch_timeout_s)
        for k in dropped:
            tid = int(self._marker_track[k])
            if tid >= 0 and not jump:
                # The point may not take the label back for a while (a jump needs no such
                # guard: the source's id moved to another point).
                self._blacklist[(tid, int(k))] = until
            self._marker_track[k] = -1
            self._rematch[int(k)] = until
        self._bad_count[dropped] = 0
        self._res_base[dropped] = np.nan
        if len(self._blacklist) > 4 * self._m:
            for key in sorted(self._blacklist, key=self._blacklist.get)[: len(self._blacklist) - 2 * self._m]:
                del self._blacklist[key]
        self._rebuild_lookup()

    def _match(self, p, rows, vids, mk_rows, unl, index, pos_ext, missing, frame):
        """Give unlabeled points to missing markers; updates the arrays in place.

        Runs on the few frames where a point appears or a label was dropped, so it is
        always run cold: written with few numpy calls (boolean masks, no set routines).
        """
        o = self.options
        pred = self._pred
        seen_ext = np.append(index >= 0, False)
        cnt = pred.n_visible_partners(seen_ext, missing)
        rig_ok = (cnt >= 3) & pred.can[missing]
        rig = missing[rig_ok]
        if rig.size:
            pr = self._predict_missing(pos_ext, rig, frame)
            ok = ~np.isnan(pr[:, 0])
            mk, pr = rig[ok], pr[ok]
            gate = self._gate[mk]
            rig_ok[rig_ok] = ok
            rest = missing[~rig_ok]
        else:
            mk, pr, gate = rig, np.zeros((0, 3)), np.zeros(0)
            rest = missing
        if rest.size and self._prev is not None:
            last = self._prev[rest]
            has = ~np.isnan(last[:, 0])
            if has.any():
                cont, last = rest[has], last[has]
                if self._prev2 is not None:
                    before = self._prev2[cont]
                    last = np.where(np.isnan(before), last, 2.0 * last - before)
                mk = np.concatenate([mk, cont])
                pr = np.concatenate([pr, last])
                gate = np.concatenate([gate, np.full(cont.size, o.continuity_gate_mm)])
        if mk.size == 0:
            return self._no_int, self._no_float
        cost = cdist(pr, p[rows[unl]])
        if self._blacklist:
            col_of = {int(t): j for j, t in enumerate(vids[unl])}
            row_of = {int(k): i for i, k in enumerate(mk)}
            expired = []
            for (tid, k), until in self._blacklist.items():
                if frame > until:
                    expired.append((tid, k))
                elif tid in col_of and k in row_of:
                    cost[row_of[k], col_of[tid]] = np.inf
            for key in expired:
                del self._blacklist[key]
        r, c = _assign(cost, gate)
        if r.size < mk.size:
            n_near = r.size
            wide = np.minimum(o.wide_factor * gate, o.wide_cap_mm)
            # A marker the calibration never saw is predicted from the template (its error
            # unknown): only within its gate (a ghost by an absent forearm marker was taken
            # 41 mm off); the relabeling finds it otherwise, by its rigidity. (mk: the markers
            # predicted from their partners first, then those carried on from the last frame.)
            n_rig = int(rig_ok.sum())
            wide[:n_rig] = np.where(np.isinf(pred.err_mm[mk[:n_rig]]), gate[:n_rig], wide[:n_rig])
            r, c = self._wide_matches(cost, gate, wide, r, c)
            if r.size > n_near:
                keep = self._steady(mk[r[n_near:]], p[rows[unl[c[n_near:]]]], pos_ext)
                r = np.concatenate([r[:n_near], r[n_near:][keep]])
                c = np.concatenate([c[:n_near], c[n_near:][keep]])
        if r.size == 0:
            return self._no_int, self._no_float
        ks = mk[r]
        urows = unl[c]
        self._marker_track[ks] = vids[urows]
        index[ks] = rows[urows]
        pos_ext[ks] = p[rows[urows]]
        mk_rows[urows] = ks
        self._bad_count[ks] = 0
        self._res_base[ks] = np.nan
        self._rebuild_lookup()
        return ks, cost[r, c]

    def _predict_missing(self, pos_ext: np.ndarray, markers: np.ndarray, frame: int) -> np.ndarray:
        """:meth:`_Predictor.predict` of missing markers; those fitted after the last frame
        (``_fits``) whose partners are all seen in both frames are carried on by how their
        partners moved (:meth:`_Predictor.predict_moved`): no rigid fit on this frame's
        latency.  On cmu_02_05 (1 % occluded, 120 Hz) within 0.5 mm of the full fit (median
        0.01 mm)."""
        pred = self._pred
        fits = self._fits
        if fits is None or fits[0] != frame - 1 or fits[1] is not pred:
            return pred.predict(pos_ext, markers)
        _, _, slot, at_before, centre, w, before_ext = fits
        at = slot[markers]
        have = at >= 0
        if have.any():
            pk = pred.partners[markers[have]]
            seen = ~np.isnan(pos_ext[pk, 0]) & ~np.isnan(before_ext[pk, 0])
            have[have] = ((w[at[have]] > 0) <= seen).all(axis=1)
        if not have.any():
            return pred.predict(pos_ext, markers)
        out = np.empty((markers.size, 3))
        if not have.all():
            out[~have] = pred.predict(pos_ext, markers[~have])
        i = at[have]
        moved = pred.predict_moved(pos_ext, markers[have], before_ext, at_before[i], centre[i], w[i])
        redo = np.isnan(moved[:, 0])
        if redo.any():
            moved[redo] = pred.predict(pos_ext, markers[have][redo])
        out[have] = moved
        return out

    def _steady(self, markers: np.ndarray, points: np.ndarray, pos_ext: np.ndarray) -> np.ndarray:
        """(n,) bool: each candidate point keeps its marker's distance to one steady seen
        partner (a segment mate if one is seen, else any partner; the steadiest) within
        ``wide_partner_tol`` times that distance's spread (2 std), and at least
        ``wide_partner_floor_mm``; True where no partner is seen.  A point taken beyond the
        gate is far from the prediction: a ghost wandering there (by a marker that is poorly
        predicted, such as an upper-arm marker) breaks that distance by tens of mm, the
        marker itself keeps it.  (A partner across a joint can look steady over a
        calibration window that did not bend it: a hand marker against the elbow.)"""
        o = self.options
        pred = self._pred
        pk = pred.partners[markers]                                     # (n, K)
        rank = np.where(np.isnan(pos_ext[pk, 0]), np.inf, self._steady_rank[markers])
        best = np.argmin(rank, axis=1)
        at = np.arange(markers.size)
        has = np.isfinite(rank[at, best])
        j = pk[at, best]
        d = np.linalg.norm(points - pos_ext[j], axis=1)
        mean = pred.mean_mm[markers, best]
        tol = np.maximum(o.wide_partner_tol * 2.0 * pred.std_mm[markers, best], o.wide_partner_floor_mm)
        return ~has | (np.abs(d - mean) <= tol)

    @staticmethod
    def _wide_matches(cost, gate, wide, r, c):
        """Add matches beyond the gate, within the wide gate, for rows (markers) left
        unmatched whose best column (point) is the only one anywhere near (and for which no
        other row is anywhere near either)."""
        free_r = np.ones(cost.shape[0], dtype=bool)
        free_r[r] = False
        free_c = np.ones(cost.shape[1], dtype=bool)
        free_c[c] = False
        if not free_r.any() or not free_c.any():
            return r, c
        # Each free row's nearest free column.
        sub = np.where(free_c, cost, np.inf)
        fr = np.flatnonzero(free_r)
        best = sub[fr].argmin(axis=1)
        bc = sub[fr, best]
        need = np.maximum(2.0 * bc, bc + gate[fr])
        cand = np.flatnonzero(np.isfinite(bc) & (bc <= wide[fr]))
        add_r, add_c = [], []
        for i in cand:
            col = int(best[i])
            row = int(fr[i])
            # The nearest other column of the row, and other row of the column.
            cr = cost[row].copy()
            cr[col] = np.inf
            cc = cost[:, col].copy()
            cc[row] = np.inf
            if cr.min(initial=np.inf) < need[i] or cc.min(initial=np.inf) < need[i]:
                continue
            if col in add_c:
                continue
            add_r.append(row)
            add_c.append(col)
        if not add_r:
            return r, c
        return np.concatenate([r, add_r]).astype(np.intp), np.concatenate([c, add_c]).astype(np.intp)

    def _next_extend_now(self, index: np.ndarray, n_unlabeled: int, frame: int) -> int:
        """The frame from which the search for missing segments may run: at once when labeled
        markers were just lost while points are unlabeled (tracks broken together, e.g. a limb
        that changed direction abruptly), else as scheduled by :meth:`_extend_done`."""
        if n_unlabeled and self._prev is not None and np.any((index < 0) & ~np.isnan(self._prev[:, 0])):
            self._next_extend = min(self._next_extend, frame)
            self._extend_interval = self._frames_for(self.options.extend_interval_s)
        return self._next_extend

    def _extend_done(self, got: np.ndarray, frame: int) -> None:
        """Next extension attempt: a few frames after a success (what it found anchors more),
        backing off from ``extend_interval_s`` (up to 8 times it) while nothing is found."""
        o = self.options
        if got.size:
            self._extend_interval = max(1, self._frames_for(o.extend_interval_s) // 8)
        else:
            self._extend_interval = min(2 * self._extend_interval, self._frames_for(8 * o.extend_interval_s))
        self._next_extend = frame + self._extend_interval

    def _extend(self, p, rows, vids, index, pos_ext, mk_rows, frame) -> np.ndarray:
        row_pos = np.full(p.shape[0], -1, dtype=np.intp)
        row_pos[rows] = np.arange(rows.size)
        mr = np.where(index >= 0, row_pos[np.maximum(index, 0)], -1)
        x = p[rows]
        out = self._reid.extend(x, mr)
        new = np.flatnonzero((mr < 0) & (out >= 0))
        if new.size == 0:
            return new
        self._marker_track[new] = vids[out[new]]
        index[new] = rows[out[new]]
        pos_ext[new] = x[out[new]]
        mk_rows[out[new]] = new
        self._bad_count[new] = 0
        self._res_base[new] = np.nan
        self._rebuild_lookup()
        logger.debug("live labeler: frame %d: %d markers found among unlabeled points", frame, new.size)
        return new

    def _reidentify(self, p, rows, vids, index, pos_ext, frame) -> bool:
        o = self.options
        x = p[rows]
        n_pred = int(self._pred.can.sum())
        need = max(6, int(math.ceil(o.reid_min_fraction * min(rows.size, n_pred))))
        mr = self._reid(x, min_labels=need)
        if mr is None:
            return False
        self._marker_track[:] = -1
        lab = np.flatnonzero(mr >= 0)
        self._marker_track[lab] = vids[mr[lab]]
        self._rebuild_lookup()
        index[:] = -1
        index[lab] = rows[mr[lab]]
        pos_ext[:] = np.nan
        pos_ext[lab] = x[mr[lab]]
        self._bad_count[:] = 0
        self._res_base[:] = np.nan
        self._need_reid = False
        self._reid_since = -1
        # Every marker was lost: the recent tracks from before are of no help to the
        # relabeling of what this one left out (it would label those old tracks instead).
        self._recent.drop_oldest(len(self._recent))
        self._next_relabel = 0
        self._relabel_backoff = 1
        logger.info("live labeler: re-identified %d markers at frame %d", lab.size, frame)
        return True
