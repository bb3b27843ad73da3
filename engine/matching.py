"""Articulated matching of clustered tracks against a template (Huang & Xia, §3.2–3.3, extended).

Given tracks observed over a calibration window (their distance statistics
and a sample of frames), label them segment by segment: the root (waist)
first, then every segment in propagation order, each one constrained by
the markers its parent already labeled (shared markers), by rigidity, and
by where the template says it sits relative to its context segment.

For each segment, candidate point sets come from a constrained search
(an interpretation tree: every pair must stay rigid over the window and
have a distance compatible with the template's at the subject's scale).
Correspondences within a set come from the segment's local k-d tree
(replayed under twists about, and reversal of, the orientation vector,
since the paper's alignment leaves that rotation free) together with the
orders found by the search. Every candidate is verified by:

- the residual of a best similarity transform, per frame, over the window
  (markers the marker set flags as *variable* — wands, freely placed
  markers — weigh less, because their placement differs between people);
- how rigid the set stayed (the clustering signal itself);
- where its markers sit in the frame of the context segment;
- which of its markers face the parent segment (anatomical chirality that
  shape cannot give across subjects, e.g. the thumb side of the wrist);
- for the root, how well the whole template body lands on the tracks.

The search over the segment tree tries each segment's few best hypotheses
with its whole subtree, so that a hypothesis that only looks right (the
heel taken for the ankle) loses when its children fail to fit.
"""

from __future__ import annotations

import collections
import functools
import heapq
import logging
from operator import itemgetter
from dataclasses import dataclass, replace, field

import numpy as np

from ._util import nanmean, nanmedian, nansum, quiet_nan

from .kdtree import LocalKDTree
from .markersets import mirror_name
from .rigid import apply_transform, fit_transform, procrustes_mean
from .template import Template, cloud_size_mm, side_coordinates

__all__ = ["MatchOptions", "SegmentMatch", "ArticulatedMatch", "match_articulated"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MatchOptions:
    """Tunables of the articulated matching.

    Attributes
    ----------
    rigid_tol_mm, root_rigid_tol_mm : float
        Largest distance std (over the window) allowed between two tracks of
        one segment (of the root segment).
    ratio_tol, ratio_tol_bony, root_ratio_tol : float
        Allowed factor between an observed distance and the template's at
        the subject's scale, for pairs involving a variable marker / for
        pairs of bony landmarks / for the root, whose scale is only roughly
        known (from the size of the whole point cloud) when it is searched.
    short_mm : float
        Without a scale estimate, template distances below this are only
        bounded above.
    abs_tol_mm : float
        A distance is also compatible when within this many mm (scaled;
        doubled for variable markers) of the template's, whatever the ratio.
    scale_range : tuple of float
        Plausible subject/template scale ratios (root search). The built-in
        templates are those of a subject of about 1.9 m at scale 1: from
        0.45, a child of 0.9 m is in range (from 0.65, children under 1.25 m
        were labeled at a clipped scale: synthetic walks of 1.1 m, 0-90 %
        correct).
    scale_small, scale_small_rel : float
        Scales under *scale_small* are searched only down to the cloud's
        size ratio divided by *scale_small_rel*.
    shape_weight, shape_weight_min : float
        Relative shape residual that costs one unit of score, at most and at
        least: the root's own fit sets it in between (a template of the same
        subject fits within a percent or two, and shapes are then trusted
        more).
    variable_weight : float
        Weight of variable markers in similarity fits.
    leftover_weight : float
        Score per track left unlabeled in the rigid clusters a leaf segment
        (no children) uses.
    rigid_weight, rigid_scale_mm : float
        Weight and scale of the (saturating) cost of within-set distance std.
    place_floor_mm, place_gate : float
        Lower bound of placement spreads; placement cost above which a track
        is not a candidate for a marker.
    side_floor_mm, relative_spread : float
        Lower bounds of the parent-facing coordinate spread: absolute, and
        relative to the coordinate itself (the side matters, not the distance).
    reach_spread : float
        Placement spreads are at least this fraction of the marker's distance
        from the context segment's centre.
    reach_rel, reach_weight : float
        That distance itself (the marker's *reach*) is compared with the
        template's, with a spread of at least this fraction, at this weight.
    missing_penalty, missing_penalty_variable, fail_penalty : float
        Score per bony / variable template marker left unmatched; score of a
        segment that cannot be matched at all.
    absent_pass, absent_penalty, absent_gain : bool, float, float
        When the matching leaves a bony marker without a track, search again with
        any one marker per segment allowed absent from the trial, at
        ``absent_penalty`` per bony marker, and keep that labeling when its
        total score is lower by more than ``absent_gain``.
    poor_score, poor_gain : float
        The same second search runs when the matching labels every marker but
        some segment scores over ``poor_score`` (points put in an absent
        marker's place: a head without RFHD on four points of a head model);
        its labeling is kept when lower by more than ``poor_gain``, a margin
        against a second pass that only drops markers that are there but fit
        the template poorly (a label dropped that way where both passes label
        the segment alike otherwise comes back: see ``_restore_first_pass``).
    elimination_std_mm, elimination_std_factor : float
        A segment's last missing marker, a variable one, is given the one
        unlabeled track rigid with all its labeled markers (propagation by
        elimination) only when that track's distance stds to them are within
        ``elimination_std_factor`` times the largest std among the labeled
        markers themselves, or ``elimination_std_mm``, whichever is larger
        (and within ``rigid_tol_mm``).
    shared_repair_gain : float
        A shared marker's track moves to a bony marker the child segment left
        out (the shared marker then absent, charged once) when the two
        segments' scores drop by more than this (see ``_shared_repair``).
    sibling_repair_gain : float
        A segment scoring more than twice ``fail_penalty`` is solved before its
        siblings, and that labeling kept when their total drops by more than
        this (see ``_sibling_repair``).
    turn_penalty, max_turn_deg : float
        Score added to a trunk segment hypothesis (no left/right twin: thorax,
        head) whose orientation relative to its context segment is more than
        ``max_turn_deg`` (median over the sample frames) from the template's:
        a thorax cannot face backwards on its pelvis.
    lone_penalty : float
        Added when a two-marker segment keeps only one (its bony marker, the
        variable one absent from the trial): one point gives the segment
        neither shape nor orientation, so a plausible second track should
        win unless it fits badly.
    order_penalty, order_margin_mm : float
        Two labeled markers of a leaf segment of three or more (one of them
        absent or not yet labeled) have no shape to be judged by: added when
        their order away from the parent's markers that the segment does not
        share (which one is the farther, median over the sample frames) is the
        opposite of the template's, both differences exceeding the margin (the
        finger point taken for a wrist marker and the wrist point for the
        finger, on a hand without its other wrist marker).  When the best
        result of a segment whose children are all leaves leaves a bony marker
        out, one more of its hypotheses is tried with its subtree, so that the
        children's order can decide.
    max_candidates : int
        Candidate tracks kept per marker (best placement first).
    max_hypotheses, max_hypotheses_root : int
        Cap on assignments enumerated per segment (for the root, which has no
        anchor and is searched among all tracks).
    full_score, full_score_root : int
        Hypotheses (best by a frame-free prefilter) that get the full per-frame
        scoring (for the root, with the whole-body fit, which the prefilter
        cannot anticipate).
    full_score_root_pattern : int
        In the second pass (markers allowed absent), the root hypotheses of
        every pattern of absent markers that get the full scoring too, best by
        the prefilter. cmu_16_07 without LFWT, built-in template: the three
        pelvis markers ranked past the 100th hypothesis with LFWT absent on
        some fragmentations, so the whole-body fit, which fits them far
        better (0.48-0.55 against 1.7 for the forearm and hand chosen),
        never saw them (25 before).
    n_twists, kd_sets : int
        Twists of the local k-d tree about the orientation vector; point sets
        (best first) whose k-d tree correspondences are added.
    branch, branch_trunk : int
        Hypotheses of a segment tried with their whole subtree (the trunk:
        root and its children; deeper segments).
    branch_gap : float
        Only alternatives scoring within this of the segment's best are tried.
    body_gap : float
        The root hypothesis the whole body fits best (lowest whole-body cost)
        among those scoring within this of the root's best is tried with its
        subtree too. cmu_06_01_probable without LFWT, built-in template: its
        three pelvis markers scored 9.8 above four points of the shoulders and
        head (whole-body cost 0.65 against 1.9-2.0): past 8, the gap of the
        other alternatives, the whole body was labeled wrong.
    branch_close, branch_max : float, int
        Alternatives within *branch_close* of the best are tried too (up to
        *branch_max* in all): when the segment cannot tell them apart, its
        children decide.
    branch_close_weak, branch_max_weak : float, int
        The same for a segment none of whose markers shared with its parent is
        labeled (a shank below a thigh without its knee marker: a shank
        shifted down by one marker, SHN on the ankle and the ankle on the
        heel, fits as well). cmu_07_12 without LKNE: the true left shank
        scored 2.3 above the best (15th), the foot below it 2.8 below, 1.3
        less in all.
    branch_pattern, branch_pattern_gap : int, float
        Second pass, segments just below the root (thorax, thighs): up to
        *branch_pattern* hypotheses of each pattern of absent markers are
        tried with their subtree, those after the pattern's first when
        within *branch_pattern_gap* of the segment's best (deeper segments:
        the pattern's best alone). A marker's absence does not say which
        point is which: cmu_07_01 without CLAV, the thorax that puts C7 on
        RSHO scores 3.6 better than the true one (6th, the same pattern),
        and the right arm below it shifts down to the leg (51 worse in all);
        cmu_07_01 without RTHI, the true thigh (RKNE alone) is 2nd of its
        pattern, 0.7 behind RKNE put on the shank's RSHN (the shank, without
        RSHN then, 4.5 worse in all).
    scale_prior_rel, scale_prior_weight : float
        Soft prior tying the root's scale to the point cloud's size.
    mirror_weight, mirror_rel, mirror_check : float
        Left/right consistency (same subject): per marker pair, weight and
        relative tolerance of the distance disagreement between a segment and
        its mirror image; a left/right pair of limbs whose disagreement
        exceeds *mirror_check* is re-solved, each side with the other as a
        reference, and the most consistent labeling kept.
    extra_weight, extra_abs_mm, extra_rel : float
        Template extras (unnamed points of the template trial on a segment,
        :attr:`~kdlabel.engine.template.SegmentModel.extras_dist_mm`): weight
        of an extra point that no track explains, and the spread of its
        distances (absolute, scaled, plus relative to the distance).
    extra_std_mm : float
        An extra's distance to a hypothesis track counts by how rigid the pair
        is in the trial: weight ``1 / (1 + (std / extra_std_mm)**2)``. A
        wand's cluster markers move with each other to 1 mm, a knee
        marker slides on the thigh by 5 mm and sits 20 mm off the static's
        place in a walk: the cluster's distances tell which point is the wand
        marker, the knee's do not (pycgm_test_movement's LTHI and the wand
        cluster marker 61 mm from it). 0 gives every distance the same weight.
    extra_rigid_mm : float
        A track explains an extra only when it is rigid with every track of
        the hypothesis to this std: down-weighted, a distance far off would
        otherwise count for nothing. pycgm_test_movement: LTHI with the right
        knee's RKNE scored better than with LKNE, the right shank's cluster
        markers (rigid with RKNE, 14-29 mm std to LTHI) standing in for the
        thigh's extras at their knee distances.
    best_first : bool
        Enumerate a segment's assignments best placement first (up to
        *max_hypotheses*), not depth first.
    coverage_weight : float
        Score per assigned track and fraction of the window it is missing
        (when :func:`match_articulated` is given the coverage).
    use_kdtree : bool
        Generate correspondences with the local k-d tree (the paper's method).
    cache_results : int
        Hypotheses kept per cached segment match.
    scale_step : float
        The subject scale a root hypothesis gives its subtree is rounded to
        this step in log scale (0.005 = 0.5 %), so that root hypotheses with
        nearly the same scale share their subtrees' segment matches; 0 keeps
        it exact.
    scale_alternatives, scale_alt_rel, scale_alt_gain : bool, float, float
        The subject's scale comes from the root's own fit and the size of the
        whole point cloud (see :func:`_root_scales`). The best root
        hypothesis is also solved at the root's and the cloud's scales where
        they differ from that by more than *scale_alt_rel* (a ratio), and at
        the scale its labeled limbs say; a labeling at another scale is kept
        when its total is lower by *scale_alt_gain* (totals at scales 10 %
        apart differ by up to ~30 either way on real trials, the same labels
        or not; a wrong scale costs 45-200). A pelvis whose markers sit 1.35
        times wider than the template's (markers on a belt or on soft
        tissue) gave its scale to the whole body, and every limb took points
        of the neighbouring segment to make up the length (synthetic walks:
        25-54 % correct); pycgm_test_movement's 39 Plug-in Gait markers
        alone: 23 % correct, its pelvis 1.31 times the built-in one's, its
        limbs 0.92-1.1. A narrow pelvis in a small cloud (both scales low)
        needs the limbs' scale. They are tried only where the labeling at the
        usual scale leaves a marker out or fits a segment over *poor_score*
        (a chain of limbs matched at the wrong scale runs out of points), and
        in the second pass (absent markers) only where one won the first.
    """

    rigid_tol_mm: float = 30.0
    root_rigid_tol_mm: float = 20.0
    ratio_tol: float = 2.5
    ratio_tol_bony: float = 1.5
    root_ratio_tol: float = 1.8
    root_ratio_tol_internal: float = 1.6
    short_mm: float = 70.0
    abs_tol_mm: float = 40.0
    scale_range: tuple = (0.45, 1.5)
    scale_small: float = 0.65
    scale_small_rel: float = 1.3
    shape_weight: float = 0.05
    shape_weight_min: float = 0.015
    variable_weight: float = 0.05
    rigid_weight: float = 1.0
    rigid_scale_mm: float = 4.0
    cluster_penalty: float = 1.0
    leftover_weight: float = 1.0
    place_floor_mm: float = 25.0
    place_gate: float = 12.0
    side_floor_mm: float = 15.0
    relative_spread: float = 0.5
    reach_spread: float = 0.25
    reach_rel: float = 0.08
    reach_weight: float = 1.0
    missing_penalty: float = 6.0
    missing_penalty_variable: float = 6.0
    lone_penalty: float = 3.0
    order_penalty: float = 3.0
    order_margin_mm: float = 15.0
    turn_penalty: float = 20.0
    max_turn_deg: float = 100.0
    absent_pass: bool = True
    elimination_std_mm: float = 10.0
    elimination_std_factor: float = 3.0
    absent_penalty: float = 12.0
    absent_gain: float = 30.0
    poor_score: float = 40.0
    poor_gain: float = 8.0
    shared_repair_gain: float = 4.0
    sibling_repair_gain: float = 4.0
    fail_penalty: float = 20.0
    max_candidates: int = 25
    max_hypotheses: int = 3000
    max_hypotheses_root: int = 40000
    full_score: int = 40
    full_score_root: int = 200
    full_score_root_pattern: int = 200
    n_twists: int = 8
    kd_sets: int = 1
    branch: int = 2
    branch_trunk: int = 3
    branch_gap: float = 8.0
    body_gap: float = 12.0
    branch_close: float = 1.0
    branch_close_weak: float = 3.0
    branch_max_weak: int = 16
    branch_max: int = 4
    branch_pattern: int = 8
    branch_pattern_gap: float = 4.0
    cache_results: int = 12
    scale_step: float = 0.005
    scale_prior_rel: float = 0.3
    scale_prior_weight: float = 2.0
    mirror_weight: float = 1.0
    mirror_rel: float = 0.08
    mirror_check: float = 3.0
    best_first: bool = True
    coverage_weight: float = 2.0
    extra_weight: float = 1.0
    extra_abs_mm: float = 8.0
    extra_rel: float = 0.05
    extra_std_mm: float = 3.0
    extra_rigid_mm: float = 15.0
    use_kdtree: bool = True
    scale_alternatives: bool = True
    scale_alt_rel: float = 1.08
    scale_alt_gain: float = 40.0


@dataclass
class SegmentMatch:
    """Outcome for one segment.

    Attributes
    ----------
    name : str
    tracks : dict of int to int
        Marker index (into the marker set) -> track index.
    score : float
        Lower is better.
    shape_residual : float
        Shape cost of the chosen hypothesis (relative residual / shape_weight).
    margin : float
        Score difference to the best hypothesis that labels differently.
    n_hypotheses : int
    failed : bool
        No hypothesis fitted: only the markers the parent labeled (``fail_penalty``).
    body_cost : float
        Root hypotheses: the whole-body fit's part of the score (NaN for other segments).
    weak_context : bool
        None of the markers the segment shares with its parent was labeled (the
        parent left them out), so nothing ties it to its place in the chain and its
        children decide more (see :attr:`MatchOptions.branch_close_weak`).
    """

    name: str
    tracks: dict
    score: float = np.inf
    shape_residual: float = np.nan
    margin: float = 0.0
    n_hypotheses: int = 0
    failed: bool = False
    body_cost: float = np.nan
    weak_context: bool = False


@dataclass
class ArticulatedMatch:
    """Result of :func:`match_articulated`.

    Attributes
    ----------
    track_marker : ndarray of shape (n_tracks,) int
        Marker index per track, -1 when unlabeled.
    track_confidence : ndarray of shape (n_tracks,) float
    segments : list of SegmentMatch
    scale : float
        Subject / template scale ratio.
    score : float
        Total score of the labeling (lower is better).
    """

    track_marker: np.ndarray
    track_confidence: np.ndarray
    segments: list = field(default_factory=list)
    scale: float = 1.0
    score: float = np.inf


@functools.lru_cache(maxsize=64)
def _triu(k: int):
    """np.triu_indices(k, 1), read-only (asked for by every batch of hypotheses)."""
    a, b = np.triu_indices(k, 1)
    a.setflags(write=False)
    b.setflags(write=False)
    return a, b


def _hyp_array(hyps):
    """Hypotheses (dicts template index -> track, -1 missing) as an array.

    Returns the sorted template indices (keys of any hypothesis) and an int
    array of shape (n_hyps, n_keys): the track, -1 missing, -2 not a key of
    that hypothesis.
    """
    keys = sorted(set().union(*hyps))
    if all(len(h) == len(keys) for h in hyps):
        get = itemgetter(*keys)
        rows = [get(h) for h in hyps] if len(keys) > 1 else [(get(h),) for h in hyps]
        return keys, np.array(rows, dtype=np.intp).reshape(len(hyps), len(keys))
    out = np.full((len(hyps), len(keys)), -2, dtype=np.intp)
    col = {k: c for c, k in enumerate(keys)}
    for r, h in enumerate(hyps):
        for k, v in h.items():
            out[r, col[k]] = v
    return keys, out


def _rho(z2):
    return np.log1p(z2)


def _bits(mask) -> int:
    """A boolean vector as a Python int bit set (bit i set where mask[i])."""
    return int.from_bytes(np.packbits(np.asarray(mask, dtype=bool), bitorder="little").tobytes(), "little")


class _Matcher:
    """Scoring machinery shared by every beam state."""

    def __init__(self, template: Template, samples, std, mean, opts: MatchOptions, cluster_labels=None):
        self.t = template
        self.ms = template.marker_set
        self.x = samples                                   # (n_s, n_tracks, 3)
        self.s = np.where(np.isnan(std), np.inf, std)
        self.m = np.where(np.isnan(mean), np.inf, mean)
        self.o = opts
        self.n_tracks = samples.shape[1]
        self.cluster = cluster_labels
        if cluster_labels is not None:
            # Cluster labels as codes 0..C-1 (any label, -1 included, is one category).
            self._cluster_code = np.unique(np.asarray(cluster_labels), return_inverse=True)[1].ravel()
        self.variable = np.array([m in set(self.ms.variable) for m in self.ms.markers])
        self._kdtrees = {}
        self._cache = {}
        self._frames_cache = {}       # (segment, its markers' tracks, scale) -> segment_frames
        self.mirror_ref = {}          # segment name -> {template index: track} of its mirror image
        self.shape_weight = opts.shape_weight
        self.scale0 = None
        self._unlabeled_mask = None   # (n_tracks,) bool: tracks unlabeled in the current match
        self.missing_cover = None     # (n_tracks,) fraction of the window a track is not seen
        self.absent_pass = False      # any one marker of a segment may be absent (see match_articulated)
        self.try_scale_alts = True    # solve the best root hypothesis at other subject scales too
        self.scale_alt_won = False    # ... and one of them won (see MatchOptions.scale_alternatives)
        self._turn = None             # (context rotations, template relative rotation): see _turn_costs
        self._template_turns = {}     # (segment, context) -> _template_turn

    # ---- poses of labeled segments -----------------------------------------
    def segment_frames(self, seg_name, marker_track, scale):
        """Per-sample-frame similarity pose (r, t, s) of a labeled segment, or None.

        A function of the segment's tracks and the scale only: cached (the arrays are
        shared between callers, which only read them)."""
        idx, tr, ok = self._pose_markers(seg_name, marker_track)
        key = (seg_name, tuple(tr.tolist()), scale)
        if key not in self._frames_cache:
            self._frames_cache[key] = self._segment_frames(seg_name, idx, tr, ok, scale)
        return self._frames_cache[key]

    def _segment_frames(self, seg_name, idx, tr, ok, scale):
        sm = self.t.segments[seg_name]
        if ok.sum() < 3:
            return None
        x = self.x[:, tr[ok]]
        w = np.where(self.variable[idx[ok]], self.o.variable_weight, 1.0)
        r, t, s, _ = fit_transform(np.broadcast_to(sm.shape_mm[ok], x.shape), x, scale=True, weights=w,
                                   compute_rms=False)
        s = np.full_like(s, scale if scale else nanmedian(s))
        return r, t, s

    def parent_centre(self, seg_name, marker_track, scale):
        seg = self.ms.segment(seg_name)
        if seg.parent is None:
            return None
        fr = self.segment_frames(seg.parent, marker_track, scale)
        if fr is not None:
            return fr[1]
        tr = marker_track[np.array(self.ms.segment_indices(seg.parent))]
        if not (tr >= 0).any():
            return None
        with np.errstate(invalid="ignore"):
            return nanmean(self.x[:, tr[tr >= 0]], axis=1)

    # ---- batched scores -----------------------------------------------------
    def _fit_batch(self, shape, trs, weights):
        """Similarity fits of one template sub-shape onto H track tuples, per frame."""
        x = np.moveaxis(self.x[:, trs], 0, 1)              # (H, n_s, k, 3)
        return fit_transform(np.broadcast_to(shape, x.shape), x, scale=True, weights=weights, compute_rms=False), x

    def _shape_costs(self, sm, idx, trs, weights, scale, parent_c, order_ref=None):
        """Shape and side costs for H hypotheses with the same template subset idx.

        trs : (H, k) int; order_ref : see _order_reference. Returns shape (H,), side (H,)
        (for two markers: the order cost), fits.
        """
        o = self.o
        shape = sm.shape_mm[idx]
        h = trs.shape[0]
        if len(idx) < 2:
            return np.zeros(h), np.zeros(h), None
        if len(idx) < 3:
            d_obs = self.m[trs[:, 0], trs[:, 1]]
            d_t = np.linalg.norm(shape[0] - shape[1])
            sc = scale if scale else 1.0
            cost = weights.min() * np.abs(np.log(np.maximum(d_obs, 1e-6) / max(sc * d_t, 1e-6))) * 0.25
            return cost / self.shape_weight, self._order_costs(sm, idx, trs, sc, order_ref), None
        (r, t, s, _), x = self._fit_batch(shape, trs, weights)
        size = np.sqrt((shape ** 2).sum(-1).mean())
        pred = apply_transform(r, t, s, shape)                       # (H, n_s, k, 3)
        e = np.linalg.norm(pred - x, axis=-1) / np.maximum(s * size, 1e-6)[..., None]
        with np.errstate(invalid="ignore"):
            rel = nanmean(np.minimum(e, 1.0), axis=1)             # (H, k) per-marker relative residual
        shape_cost = nansum(rel * weights, axis=1) / self.shape_weight
        shape_cost = np.where(np.isnan(rel).all(axis=1), np.inf, shape_cost)
        side = np.zeros(h)
        if parent_c is not None and sm.side_mean_mm is not None:
            mu0 = sm.side_mean_mm[idx]
            ok = np.isfinite(mu0)
            if ok.any():
                sc = scale if scale else 1.0
                c = side_coordinates(r.reshape(-1, 3, 3), t.reshape(-1, 3),
                                     np.broadcast_to(parent_c, (h,) + parent_c.shape).reshape(-1, 3),
                                     sm.axis, x.reshape((-1,) + x.shape[2:])).reshape(h, -1, len(idx))
                # Which side matters, not how far: the spread grows with the offset itself.
                sd = np.maximum(np.maximum(sm.side_std_mm[idx], o.side_floor_mm),
                                o.relative_spread * np.abs(mu0)) * sc
                z2 = ((c - mu0 * sc) / sd) ** 2
                with np.errstate(invalid="ignore"):
                    v = nanmean(_rho(z2), axis=1)                 # (H, k)
                side = nansum(np.where(ok, v, 0.0) * weights, axis=1)
        return shape_cost, side, (r, t, s)

    def _order_reference(self, seg_name, marker_track):
        """The parent's labeled markers that a leaf segment does not share, as the reference
        of _order_costs: (template centroid (3,) in the body frame, observed centroid per
        sample frame (f, 3)), or None (not a leaf, nothing labeled).  Markers it shares are
        left out: a wrong labeling of them would move the reference along with it.  (On
        segments with children it shifted whole legs on a CMU walk without LKNE, and an arm
        beside the head on a synthetic range of motion.)"""
        seg = self.ms.segment(seg_name)
        if seg.parent is None or not self.o.order_penalty or self.ms.children(seg_name):
            return None
        own = set(self.ms.segment_indices(seg_name))
        ref = [k for k in self.ms.segment_indices(seg.parent)
               if k not in own and marker_track[k] >= 0 and not np.isnan(self.t.body_mean_mm[k, 0])]
        if not ref:
            return None
        with np.errstate(invalid="ignore"):
            c_obs = nanmean(self.x[:, marker_track[ref]], axis=1)
        return self.t.body_mean_mm[ref].mean(axis=0), c_obs

    def _order_costs(self, sm, idx, trs, scale, order_ref):
        """order_penalty for H two-marker hypotheses of a segment of three or more markers
        whose order away from the parent's reference markers contradicts the template's (see
        MatchOptions.order_penalty)."""
        o = self.o
        h = trs.shape[0]
        out = np.zeros(h)
        if order_ref is None or int(sm.present.sum()) < 3:
            return out
        c_t, c_obs = order_ref
        g = np.array(self.ms.segment_indices(sm.name))[list(idx)]
        bm = self.t.body_mean_mm
        if np.isnan(bm[g, 0]).any():
            return out
        d_t = (np.linalg.norm(bm[g[0]] - c_t) - np.linalg.norm(bm[g[1]] - c_t)) * scale
        if abs(d_t) <= o.order_margin_mm:
            return out
        d = np.linalg.norm(self.x[:, trs] - c_obs[:, None, None, :], axis=-1)   # (f, H, 2)
        with np.errstate(invalid="ignore"):
            d_obs = nanmedian(d[..., 0] - d[..., 1], axis=0)                    # (H,)
        conflict = np.isfinite(d_obs) & (np.abs(d_obs) > o.order_margin_mm) & (np.sign(d_obs) != np.sign(d_t))
        return np.where(conflict, o.order_penalty, 0.0)

    def _body_costs(self, fits):
        """Whole-body chamfer for H root hypotheses placed by their per-frame fits."""
        r, t, s = fits
        bm = self.t.body_mean_mm
        ok = ~np.isnan(bm[:, 0])
        pred = apply_transform(r, t, s, bm[ok])          # (H, n_s, k, 3)
        sig0 = np.maximum(np.linalg.norm(self.t.body_std_mm[ok], axis=1), 40.0)
        # Distance of every predicted point to the nearest track in its frame (all pairs of a
        # frame at once: a few thousand predictions against a few dozen tracks); inf where the
        # frame has no point, NaN where no prediction.
        dmin = np.full(pred.shape[:3], np.nan)
        for f in range(self.x.shape[0]):
            xf = self.x[f]
            xf = xf[~np.isnan(xf).any(axis=1)]
            q = pred[:, f]                                                   # (H, k, 3)
            if xf.shape[0]:
                # |q - x|^2 = |q|^2 + (|x|^2 - 2 q.x): the track term minimised first.
                g = (xf * xf).sum(-1) - q @ (2.0 * xf).T
                dmin[:, f] = np.sqrt(np.maximum(g.min(axis=-1) + (q * q).sum(-1), 0.0))   # NaN stays NaN
            else:
                dmin[:, f] = np.where(np.isnan(q[..., 0]), np.nan, np.inf)
        z2 = np.minimum((dmin / (sig0[None, None] * s[:, :, None])) ** 2, 25.0)
        with np.errstate(invalid="ignore"):
            out = nanmean(_rho(z2).reshape(pred.shape[0], -1), axis=1)
        return np.where(np.isnan(out), 10.0, out)

    def _extras_costs(self, sm, idx_l, trs, scale):
        """(H,) cost of the template's extra points (:attr:`SegmentModel.extras_dist_mm`) for H hypotheses.

        Each extra point should have a track, rigid with the hypothesis' and
        none of them, at the template's distances (at the subject's scale)
        from the hypothesis' tracks: per extra, the saturating cost of the
        best such track, summed over extras. A track's distances count by how
        rigid they are in the trial (:attr:`MatchOptions.extra_std_mm`).
        """
        o = self.o
        dt = sm.extras_dist_mm[:, idx_l]                                  # (k, a)
        use = ~np.isnan(dt).all(axis=1)
        h = trs.shape[0]
        if not use.any() or not scale:
            return np.zeros(h)
        dt = dt[use]
        m = self.m[:, trs]                                                # (n, H, a)
        sd = o.extra_abs_mm * scale + o.extra_rel * scale * dt            # (k, a)
        z2 = np.minimum(((m[None] - scale * dt[:, None, None, :]) / sd[:, None, None, :]) ** 2, 25.0)
        known = ~np.isnan(dt)[:, None, None, :]
        wgt = known.astype(float)
        if o.extra_std_mm > 0:
            # (k, n, H, a): each distance weighted by the pair's std in the trial
            wgt = wgt / (1.0 + (np.minimum(self.s[:, trs], 1e3) / o.extra_std_mm) ** 2)[None]
        c = (wgt * _rho(np.where(known, z2, 0.0))).sum(-1) / np.maximum(wgt.sum(-1), 1e-12)  # (k, n, H)
        bad = (self.s[:, trs] > o.extra_rigid_mm).any(axis=-1)            # (n, H)
        bad[trs.T, np.arange(h)[None, :]] = True
        c = np.where(bad[None], _rho(25.0), c)
        return o.extra_weight * c.min(axis=1).sum(axis=0)

    def _body_placement(self, midx):
        """Placement arrays of some markers in the root frame, shaped like a SegmentModel's."""
        from types import SimpleNamespace
        bm = self.t.body_mean_mm[midx]
        bs = self.t.body_std_mm[midx]
        return SimpleNamespace(place_mean_mm=bm, place_std_mm=bs, reach_mean_mm=np.linalg.norm(bm, axis=-1),
                               reach_std_mm=np.linalg.norm(bs, axis=-1))

    def _placement_costs(self, sm, free, pool, frames):
        """(len(free), len(pool)) mean placement cost in the context frame."""
        r, t, s = frames
        x = self.x[:, pool]
        local = np.einsum("fji,fkj->fki", r, x - t[:, None, :]) / s[:, None, None]
        mu = sm.place_mean_mm[free]
        # Far from the context segment, joints give more play (and templates from a
        # static trial have no spread at all): the floor grows with the distance.
        reach = np.linalg.norm(mu, axis=-1, keepdims=True)
        sd = np.maximum(np.maximum(sm.place_std_mm[free], self.o.place_floor_mm), self.o.reach_spread * reach)
        z2 = ((local[:, None, :, :] - mu[None, :, None, :]) / sd[None, :, None, :]) ** 2
        with np.errstate(invalid="ignore"):
            c = nanmean(_rho(z2).sum(-1), axis=0)
        if sm.reach_mean_mm is not None:
            # Distance from the context centre: fixed by bone lengths, nearly pose-free.
            rm = sm.reach_mean_mm[free]
            rsd = np.maximum(np.maximum(sm.reach_std_mm[free], self.o.place_floor_mm), self.o.reach_rel * rm)
            r_obs = np.linalg.norm(local, axis=-1)                       # (f, n_pool)
            with np.errstate(invalid="ignore"):
                r_med = nanmedian(r_obs, axis=0)
            zr = (r_med[None, :] - rm[:, None]) / rsd[:, None]
            c = c + self.o.reach_weight * np.where(np.isfinite(zr), _rho(zr ** 2), 0.0)
        return np.where(np.isnan(c), 30.0, c)

    # ---- search -------------------------------------------------------------
    def _allowed(self, shape, var, tol, scale, root=False):
        """Boolean compatibility matrices for every pair of template points."""
        o = self.o
        dt = np.linalg.norm(shape[:, None] - shape[None], axis=-1)
        rigid = self.s <= tol
        m = len(shape)
        allowed = {}
        for i in range(m):
            for i2 in range(m):
                if i == i2 or np.isnan(dt[i, i2]):
                    continue
                loose = var[i] or var[i2]
                rt = o.ratio_tol if loose else (o.root_ratio_tol if root else o.ratio_tol_bony)
                d = dt[i, i2]
                if scale is not None and loose:
                    # Variable markers can sit anywhere on their segment: only bound the distance.
                    ok = self.m <= rt * scale * d + 2 * o.abs_tol_mm * scale
                elif scale is not None:
                    ratio = self.m / (scale * d)
                    slack = o.abs_tol_mm * scale
                    ok = ((ratio >= 1 / rt) & (ratio <= rt)) | (np.abs(self.m - scale * d) <= slack)
                else:
                    if d < o.short_mm:
                        ok = self.m <= o.short_mm * 2.5
                    else:
                        ratio = self.m / d
                        ok = (ratio >= o.scale_range[0] / rt) & (ratio <= o.scale_range[1] * rt)
                allowed[(i, i2)] = ok & rigid
        return allowed, dt

    def _search(self, order, cands, anchors, allowed, allow_missing, missable=None, limit=None, costs=None,
                miss_cost=None):
        """Assignments of tracks to the free markers (``order``), consistent pair by pair.

        With ``costs`` ((m, n_tracks) placement cost of every candidate) and
        ``miss_cost`` ((m,) cost of leaving a marker out), the assignments come
        best first by their summed cost (a uniform-cost search), so that the
        *limit* kept are the most plausible ones even when many extra points
        compete; without, in depth-first order.
        """
        o = self.o
        limit = limit or o.max_hypotheses
        if costs is not None:
            return self._best_first(order, cands, anchors, allowed, allow_missing, missable, limit, costs,
                                    miss_cost)
        out = []
        cand_arr = {i: np.asarray(cands[i], dtype=int) for i in order}

        def rec(k, assigned, used, n_missing):
            if len(out) >= limit:
                return
            if k == len(order):
                out.append(dict(assigned))
                return
            i = order[k]
            c = cand_arr[i]
            if c.size:
                mask = np.ones(c.size, dtype=bool)
                for i2, j2 in assigned.items():
                    if j2 >= 0:
                        mask &= allowed[(i, i2)][c, j2]
                for j in c[mask]:
                    j = int(j)
                    if j in used:
                        continue
                    assigned[i] = j
                    used.add(j)
                    rec(k + 1, assigned, used, n_missing)
                    used.discard(j)
                    del assigned[i]
            if n_missing < allow_missing and (missable is None or i in missable):
                assigned[i] = -1
                rec(k + 1, assigned, used, n_missing + 1)
                del assigned[i]

        rec(0, dict(anchors), set(j for _, j in anchors), 0)
        return out

    def _best_first(self, order, cands, anchors, allowed, allow_missing, missable, limit, costs, miss_cost):
        """Uniform-cost enumeration, lazily: a node is a prefix plus the options at the next
        level that are compatible with the prefix and not yet taken (computed once per
        prefix), in cost order; popping it pushes its next sibling and its first child, so
        each output costs a few heap operations however many candidates there are.

        Sets of options are Python ints used as bit sets (bit a: the level's a-th option by
        cost): intersecting and taking the cheapest is then a couple of integer operations,
        where numpy's per-call overhead on these few dozen options costs several times more.
        """
        n_lv = len(order)
        base = tuple(anchors)
        if n_lv == 0:
            return [dict(base)]
        opts_t, opts_c = [], []
        for i in order:
            c = np.asarray(cands[i], dtype=int)
            cc = costs[i, c]
            if missable is None or i in missable:
                c = np.append(c, -1)
                cc = np.append(cc, miss_cost[i])
            srt = np.argsort(cc, kind="stable")
            opts_t.append(c[srt])
            opts_c.append(cc[srt])
        step_min = [float(cc[0]) if cc.size else np.inf for cc in opts_c]
        rest = np.concatenate([np.cumsum(step_min[::-1])[::-1], [0.0]])
        rest = np.where(np.isfinite(rest), rest, 0.0).tolist()
        tracks_l = [t.tolist() for t in opts_t]
        costs_l = [c.tolist() for c in opts_c]
        reals = [_bits(t >= 0) for t in opts_t]
        every = [(1 << t.size) - 1 for t in opts_t]
        pair_ok: dict = {}          # (level, marker, track) -> options of the level compatible with it

        def compatible(k, i2, j2):
            key = (k, i2, j2)
            v = pair_ok.get(key)
            if v is None:
                t = opts_t[k]
                v = _bits((t < 0) | (allowed[(order[k], i2)][np.maximum(t, 0), j2] & (t != j2)))
                pair_ok[key] = v
            return v

        def valid(k, prefix, n_missing):
            """Options at level k compatible with the prefix (a bit set)."""
            ok = reals[k] if n_missing >= allow_missing else every[k]
            for i2, j2 in base + prefix:
                if j2 >= 0:
                    ok &= compatible(k, i2, j2)
            return ok

        out = []
        heap = []                    # (bound, tie, cost of the prefix, level, prefix, n_missing, options left)
        tie = 0
        left = valid(0, (), 0)
        if left:
            a = (left & -left).bit_length() - 1                       # the cheapest left
            heap.append((costs_l[0][a] + rest[1], 0, 0.0, 0, (), 0, left))
        push, pop = heapq.heappush, heapq.heappop
        while heap and len(out) < limit:
            _, _, g_prefix, k, prefix, n_missing, left = pop(heap)
            a = (left & -left).bit_length() - 1
            sib = left & (left - 1)                                     # next sibling
            if sib:
                tie += 1
                push(heap, (g_prefix + costs_l[k][(sib & -sib).bit_length() - 1] + rest[k + 1], tie, g_prefix,
                            k, prefix, n_missing, sib))
            tk = tracks_l[k][a]
            assigned = prefix + ((order[k], tk),)
            if k + 1 == n_lv:
                out.append(dict(base + assigned))
                continue
            n_m = n_missing + (tk < 0)
            child = valid(k + 1, assigned, n_m)                           # first child
            if child:
                g = g_prefix + costs_l[k][a]
                tie += 1
                push(heap, (g + costs_l[k + 1][(child & -child).bit_length() - 1] + rest[k + 2], tie, g, k + 1,
                            assigned, n_m, child))
        return out

    def _root_search(self, sm, var, tol, free, allow_missing, missable):
        """Assignments for the root, whose scale is unknown: the longest bony template edge
        fixes a scale for every candidate pair of tracks, and every further marker must fit
        that scale (incrementally, so the search stays small among many tracks)."""
        o = self.o
        out = []
        # Without an anchor, the longest bony edge must be present; with a marker allowed
        # absent, each bony marker is also tried absent with the longest edge of the others.
        drops = [None]
        if allow_missing >= 1:
            drops += [i for i in free if not var[i] and (missable is None or i in missable)]
        for drop in drops:
            pts = [i for i in free if i != drop]
            out += self._root_search_base(sm, var, tol, pts, allow_missing - (drop is not None), missable,
                                          {} if drop is None else {drop: -1})
        return out

    def _root_search_base(self, sm, var, tol, pts, allow_missing, missable, fixed):
        o = self.o
        shape = sm.shape_mm
        bony = [i for i in pts if not var[i]]
        dt = np.linalg.norm(shape[:, None] - shape[None], axis=-1)
        pairs_t = [(a, b) for ai, a in enumerate(bony) for b in bony[ai + 1:]]
        if not pairs_t:
            return []
        a0, b0 = max(pairs_t, key=lambda ab: dt[ab[0], ab[1]])
        rt = o.root_ratio_tol_internal
        lo, hi = o.scale_range
        r = self.m / max(dt[a0, b0], 1e-6)
        cand_pairs = np.argwhere((self.s <= tol) & (r >= lo) & (r <= hi))
        rest = [i for i in pts if i not in (a0, b0)]
        rest.sort(key=lambda i: (var[i], -dt[i, a0] - dt[i, b0]))
        out = []
        limit = o.max_hypotheses_root
        rigid = self.s <= tol

        def pair_ok(i, i2, j2, scale):
            """Tracks that may be marker i, given marker i2 on track j2, at this scale."""
            d = self.m[:, j2]
            e = scale * dt[i, i2]
            t = o.ratio_tol if (var[i] or var[i2]) else rt
            return rigid[:, j2] & (d >= e / t) & (d <= e * t)

        for j, k in cand_pairs:
            if len(out) >= limit:
                break
            scale = r[j, k]
            chosen = {**fixed, a0: int(j), b0: int(k)}
            # What the markers fixed for this pair allow at every level, made once per level.
            first = [(i2, j2) for i2, j2 in chosen.items() if j2 >= 0]
            base: dict[int, np.ndarray] = {}

            def rec(q, chosen, n_missing):
                if len(out) >= limit:
                    return
                if q == len(rest):
                    out.append(dict(chosen))
                    return
                i = rest[q]
                if q not in base:
                    ok = np.ones(self.n_tracks, dtype=bool)
                    for i2, j2 in first:
                        ok &= pair_ok(i, i2, j2, scale)
                    base[q] = ok
                ok = base[q].copy()
                for i2 in rest[:q]:
                    j2 = chosen[i2]
                    if j2 >= 0:
                        ok &= pair_ok(i, i2, j2, scale)
                for j2 in chosen.values():
                    if j2 >= 0:
                        ok[j2] = False
                for c in np.flatnonzero(ok):
                    chosen[i] = int(c)
                    rec(q + 1, chosen, n_missing)
                    del chosen[i]
                if n_missing < allow_missing and (missable is None or i in missable):
                    chosen[i] = -1
                    rec(q + 1, chosen, n_missing + 1)
                    del chosen[i]

            rec(0, chosen, 0)
        return out

    def _kd_orders(self, seg_name, idx, shape, trs):
        key = (seg_name, tuple(idx))
        if key not in self._kdtrees:
            self._kdtrees[key] = LocalKDTree(shape[list(idx)])
        x = self.x[:, list(trs)]
        full = ~np.isnan(x[..., 0]).any(axis=1)
        if not full.any():
            return []
        acq = x[np.flatnonzero(full)[len(np.flatnonzero(full)) // 2]]
        perms = self._kdtrees[key].candidates(acq, n_twists=self.o.n_twists)
        return [{idx[a]: trs[p[a]] for a in range(len(idx))} for p in perms]

    # ---- one segment --------------------------------------------------------
    def match_segment(self, seg_name, marker_track, track_marker, scale, *, root=False, need=None,
                      also_missable=frozenset()):
        """Best few hypotheses for one segment given a partial labeling.

        Results depend on the labels of the segment's own, context, parent and
        root markers; the rest of the labeling only removes tracks from the
        pool. So results are cached on the former and filtered for the latter
        (recomputed exactly when filtering leaves too few).
        """
        sm = self.t.segments[seg_name]
        seg = self.ms.segment(seg_name)
        midx = np.array(self.ms.segment_indices(seg_name))
        related = set(midx)
        for other in (sm.context, seg.parent):
            if other:
                related |= set(self.ms.segment_indices(other))
        if root or not self._context_labeled(sm.context, marker_track):
            # The root frame stands in for a context that is not labeled (see _match_segment).
            related |= set(self.ms.segment_indices(self.ms.root.name))
        related = sorted(related)
        key = (seg_name, tuple(marker_track[related]), scale,
               tuple(sorted(self.mirror_ref.get(seg_name, {}).items())), also_missable, self.absent_pass)
        if key not in self._cache:
            tm_rel = np.full_like(track_marker, -1)
            for m in related:
                if marker_track[m] >= 0:
                    tm_rel[marker_track[m]] = m
            self._cache[key] = self._match_segment(seg_name, sm, midx, marker_track, tm_rel, scale, root,
                                                   n_results=self.o.cache_results, also_missable=also_missable)
        results = self._cache[key]
        rel_tracks = {int(marker_track[m]) for m in related if marker_track[m] >= 0}
        used = set(np.flatnonzero(track_marker >= 0).tolist()) - rel_tracks
        if not used:
            return results
        kept = [r for r in results if not (set(r.tracks.values()) - rel_tracks) & used]
        need = need or max(self.o.branch, self.o.branch_trunk)
        if len(kept) >= min(need, len(results)) and kept:
            return kept
        return self._match_segment(seg_name, sm, midx, marker_track, track_marker, scale, root,
                                   also_missable=also_missable)

    def _pose_markers(self, seg_name, marker_track):
        """A segment's marker indices, their tracks, and which are labeled and present
        (segment_frames poses a segment with >= 3 of them)."""
        idx = np.array(self.ms.segment_indices(seg_name))
        tr = marker_track[idx]
        return idx, tr, (tr >= 0) & self.t.segments[seg_name].present

    def _context_labeled(self, context, marker_track) -> bool:
        """Whether segment_frames(context) has a pose."""
        return bool(context) and int(self._pose_markers(context, marker_track)[2].sum()) >= 3

    def _match_segment(self, seg_name, sm, midx, marker_track, track_marker, scale, root, n_results=None,
                       also_missable=frozenset()):
        o = self.o
        present = sm.present
        var = self.variable[midx]
        anchors = [(i, int(marker_track[midx[i]])) for i in range(len(midx))
                   if present[i] and marker_track[midx[i]] >= 0]
        free = [i for i in range(len(midx)) if present[i] and marker_track[midx[i]] < 0]
        fail = [SegmentMatch(name=seg_name, tracks={int(midx[i]): j for i, j in anchors},
                             score=o.fail_penalty if free else 0.0, failed=bool(free))]
        if not free:
            return fail
        unl = np.flatnonzero(track_marker < 0)
        self._unlabeled_mask = track_marker < 0
        tol = o.root_rigid_tol_mm if root else o.rigid_tol_mm
        if anchors:
            a_tr = np.array([j for _, j in anchors])
            pool = unl[np.all(self.s[np.ix_(unl, a_tr)] <= tol, axis=1)]
        else:
            pool = unl
        if pool.size == 0:
            return fail
        ctx = self.segment_frames(sm.context, marker_track, scale) if (sm.context and not root) else None
        ctx_name = sm.context
        place_model = sm
        # Unanchored: none of the markers shared with the parent is labeled (the parent left
        # them out), so nothing ties this segment to its place in the chain.
        weak = (o.branch_max_weak > 0 and not root and not anchors
                and bool(self.ms.segment(seg_name).shared))
        if ctx is None and not root:
            # The context segment is not (fully) labeled: fall back to the root frame and the
            # whole-body placements, so that an unanchored segment cannot land anywhere.
            ctx = self.segment_frames(self.ms.root.name, marker_track, scale)
            ctx_name = self.ms.root.name
            place_model = self._body_placement(midx)
        # Trunk segments (no left/right twin: thorax, head) cannot turn round on their context.
        self._turn = None
        if ctx is not None and not root and mirror_name(seg_name) is None and o.turn_penalty:
            q_t = self._template_turn(seg_name, ctx_name)
            if q_t is not None:
                self._turn = (ctx[0], q_t)
        place = np.zeros((len(midx), self.n_tracks))
        cands = {}
        if ctx is not None:
            pc = self._placement_costs(place_model, free, pool, ctx)
            for a, i in enumerate(free):
                place[i, pool] = pc[a]
                ordr = np.argsort(pc[a])
                keep = ordr[pc[a][ordr] <= o.place_gate][:o.max_candidates]
                cands[i] = pool[keep]
        else:
            for i in free:
                cands[i] = pool
        allowed, _ = self._allowed(sm.shape_mm, var, tol, scale, root)
        order = sorted(free, key=lambda i: (var[i], len(cands[i])))
        m_total = len(anchors) + len(free)
        max_missing = max(0, m_total - 2) if m_total >= 3 else 0
        hyps = []
        # A variable marker may always be absent (trials often lack wands); bony markers
        # only when nothing else fits.
        var_free = {i for i in free if var[i]}
        miss_cost = np.where(var, o.missing_penalty_variable,
                             o.absent_penalty if self.absent_pass else o.missing_penalty)
        # A two-marker segment may keep one marker alone when the other is absent from the
        # trial (a thigh without its wand, or without its knee): otherwise the nearest rigid
        # neighbour (the shank's SHN, the thigh's THI) stands in for the absent one, and the
        # labels below it shift. Bony markers are otherwise left out only when nothing fits.
        if m_total == 2 and not var.all():
            n_required, first_missing, first_set = 1, 1, set(free)
        else:
            n_required, first_missing, first_set = min(m_total, 2), min(1, max_missing), var_free
            # Markers the caller lets go (shared with a child segment that failed: see _solve),
            # and those shared with the parent that the parent left out (likely absent).
            shared = {self.ms.index(m) for m in self.ms.segment(seg_name).shared}
            first_set = first_set | {i for i in free if int(midx[i]) in also_missable or int(midx[i]) in shared}
            if self.absent_pass:
                # Second pass: any one marker may be absent from the trial (a pelvis or
                # shoulder marker that fell off), at a higher price than a variable one.
                first_set = set(free)
        plans = [(first_missing, first_set)] + [(k, set(free)) for k in range(0, max_missing + 1)]
        for allow_missing, missable in plans:
            if root and not anchors:
                hyps = self._root_search(sm, var, tol, free, allow_missing, missable)
            else:
                hyps = self._search(order, cands, anchors, allowed, allow_missing, missable,
                                    limit=o.max_hypotheses_root if root else o.max_hypotheses,
                                    costs=place if (ctx is not None and o.best_first) else None,
                                    miss_cost=miss_cost)
            if hyps:
                n_assigned = (_hyp_array(hyps)[1] >= 0).sum(axis=1)
                hyps = [hyps[r] for r in np.flatnonzero(n_assigned >= n_required)]
            if root:
                hyps = [h for h, ok in zip(hyps, self._root_ratios_ok(sm, var, hyps)) if ok]
            if hyps:
                break
        if not hyps:
            return fail
        parent_c = None if root else self.parent_centre(seg_name, marker_track, scale)
        order_ref = None if root else self._order_reference(seg_name, marker_track)
        anchor_tracks = [j for _, j in anchors]
        scored = self._score_hyps(sm, var, hyps, place, anchor_tracks, scale, parent_c, root, order_ref)
        if o.use_kdtree:
            keys = {tuple(sorted(h.items())) for _, _, h, _ in scored}
            extra, sets = [], []
            for _, _, h, _ in scored:
                idx = tuple(sorted(i for i, j in h.items() if j >= 0))
                trs = tuple(sorted(h[i] for i in idx))
                if len(idx) < 3 or (idx, trs) in sets:
                    continue
                sets.append((idx, trs))
                if len(sets) > o.kd_sets:
                    break
                for hk in self._kd_orders(seg_name, idx, sm.shape_mm, list(trs)):
                    if all(hk.get(i, j) == j for i, j in anchors):
                        hk = {**{i: -1 for i in h}, **hk}
                        k = tuple(sorted(hk.items()))
                        if k not in keys:
                            keys.add(k)
                            extra.append(hk)
            if extra:
                scored += self._score_hyps(sm, var, extra, place, anchor_tracks, scale, parent_c, root,
                                           order_ref)
                scored.sort(key=lambda z: z[0])
        results, seen = [], []
        limit = max(n_results or max(o.branch, o.branch_trunk), o.branch_max_weak if weak else 0)
        for total, shp, h, body in scored:
            lab = {int(midx[i]): int(j) for i, j in h.items() if j >= 0}
            if lab in seen:
                continue
            seen.append(lab)
            results.append(SegmentMatch(name=seg_name, tracks=lab, score=float(total),
                                        shape_residual=float(shp), n_hypotheses=len(scored),
                                        body_cost=float(body), weak_context=weak))
            if len(results) > limit:
                break
        if root and scored:
            # The root hypothesis within the gap that the rest of the body fits best is kept
            # among the results, however far down (see _solve).
            near = [z for z in scored if z[0] <= scored[0][0] + o.body_gap and np.isfinite(z[3])]
            if near:
                total, shp, h, body = min(near, key=lambda z: z[3])
                lab = {int(midx[i]): int(j) for i, j in h.items() if j >= 0}
                if lab not in seen:
                    results.append(SegmentMatch(name=seg_name, tracks=lab, score=float(total),
                                                shape_residual=float(shp), n_hypotheses=len(scored),
                                                body_cost=float(body)))
        for r in results:
            others = [q.score for q in results if q is not r]
            r.margin = (min(others) - r.score) if others else np.inf
        return results

    def _root_ratios_ok(self, sm, var, hyps) -> np.ndarray:
        """(H,) bool: every hypothesis whose bony distances (template distance short_mm or
        more) agree on one scale: largest / smallest ratio of observed to template distance
        within ratio_tol_bony squared (true with fewer than one such distance)."""
        if not hyps:
            return np.zeros(0, dtype=bool)
        keys, a_all = _hyp_array(hyps)
        pairs, dts = [], []
        for ia in range(len(keys)):
            for ib in range(ia + 1, len(keys)):
                ka, kb = keys[ia], keys[ib]
                if var[ka] or var[kb]:
                    continue
                d = np.linalg.norm(sm.shape_mm[ka] - sm.shape_mm[kb])
                if d >= self.o.short_mm:
                    pairs.append((ia, ib))
                    dts.append(d)
        if not pairs:
            return np.ones(len(hyps), dtype=bool)
        pa, pb = np.array(pairs).T
        ta, tb = a_all[:, pa], a_all[:, pb]
        both = (ta >= 0) & (tb >= 0)
        ratio = self.m[np.maximum(ta, 0), np.maximum(tb, 0)] / np.array(dts)
        hi = np.where(both, ratio, -np.inf).max(axis=1)
        lo = np.where(both, ratio, np.inf).min(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return ~both.any(axis=1) | (hi / lo <= self.o.ratio_tol_bony ** 2)

    def _mirror_costs(self, idx_l, trs, ref, var):
        """Disagreement of a hypothesis' distances with the mirror-image segment's (same subject)."""
        o = self.o
        pairs = [(a, b) for a in range(len(idx_l)) for b in range(a + 1, len(idx_l))
                 if idx_l[a] in ref and idx_l[b] in ref]
        if not pairs:
            return np.zeros(trs.shape[0])
        a = np.array([p[0] for p in pairs])
        b = np.array([p[1] for p in pairs])
        d_h = self.m[trs[:, a], trs[:, b]]
        d_r = self.m[[ref[idx_l[i]] for i in a], [ref[idx_l[i]] for i in b]]
        w = np.where(var[np.array(idx_l)[a]] | var[np.array(idx_l)[b]], o.variable_weight, 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            lr = np.log(np.maximum(d_h, 1e-6) / np.maximum(d_r, 1e-6))
        return o.mirror_weight * (w * _rho((lr / o.mirror_rel) ** 2)).sum(axis=1)

    def _cheap_costs(self, sm, var, idx_l, trs, place, anchor_tracks, scale, missing_pen, free_scale=False):
        """Frame-free part of the score: distance-matrix shape, placement, rigidity, clusters, missing."""
        o = self.o
        h = trs.shape[0]
        total = missing_pen + place[np.array(idx_l)[None, :], trs].sum(axis=1)
        if self.missing_cover is not None and o.coverage_weight:
            total = total + o.coverage_weight * self.missing_cover[trs].sum(axis=1)
        if anchor_tracks:
            allt = np.concatenate([trs, np.broadcast_to(anchor_tracks, (h, len(anchor_tracks)))], 1)
        else:
            allt = trs
        if allt.shape[1] >= 2:
            iu = _triu(allt.shape[1])
            sub = np.minimum(self.s[allt[:, iu[0]], allt[:, iu[1]]], 200.0)
            # Saturating: a few mm of skin motion more or less says little; tens of mm a lot.
            total = total + o.rigid_weight * _rho((sub / o.rigid_scale_mm) ** 2).mean(axis=1) * trs.shape[1]
        if self.cluster is not None:
            cl = np.sort(self.cluster[allt], axis=1)
            total = total + o.cluster_penalty * (np.diff(cl, axis=1) != 0).sum(axis=1)
            if not self.ms.children(sm.name) and self._unlabeled_mask is not None:
                # A leaf segment should explain its rigid cluster: tracks of the cluster left
                # over are extra points (a head model's surface points beside the head markers).
                # Per row: unlabeled tracks in the row's clusters, not in the row.
                code = self._cluster_code
                in_cl = np.zeros((allt.shape[0], code.max() + 1), dtype=bool)
                in_cl[np.arange(allt.shape[0])[:, None], code[allt]] = True
                unl = self._unlabeled_mask
                left = (in_cl[:, code] & unl[None]).sum(axis=1) - unl[allt].sum(axis=1)
                total = total + o.leftover_weight * np.minimum(left, 6)
        ref = self.mirror_ref.get(sm.name)
        if ref:
            total = total + self._mirror_costs(idx_l, trs, ref, var)
        # Distance-matrix agreement with the template (bony pairs), as a quick shape proxy.
        if len(idx_l) >= 2 and scale:
            a, b = _triu(len(idx_l))
            dt = np.linalg.norm(sm.shape_mm[idx_l][a] - sm.shape_mm[idx_l][b], axis=-1)
            w = np.where(var[np.array(idx_l)[a]] | var[np.array(idx_l)[b]], o.variable_weight, 1.0)
            d = self.m[trs[:, a], trs[:, b]]
            with np.errstate(divide="ignore", invalid="ignore"):
                lr = np.log(np.maximum(d, 1e-6) / np.maximum(scale * dt, 1e-6))
            if free_scale:
                # The root's scale is only roughly known: compare shapes up to a common scale.
                lr = lr - (w * lr).sum(axis=1, keepdims=True) / w.sum()
            proxy = (w * np.minimum(np.abs(lr), 1.0)).sum(axis=1) / self.shape_weight * 0.5
        else:
            proxy = np.zeros(h)
        return total, proxy

    def _template_turn(self, seg_name, ctx_name):
        """(3, 3) rotation of a segment's shape frame in its context segment's, in the template
        (both shapes fitted onto the template's mean body), or None."""
        key = (seg_name, ctx_name)
        if key not in self._template_turns:
            out = None
            rots = []
            for name in (ctx_name, seg_name):
                sm = self.t.segments[name]
                idx = np.array(self.ms.segment_indices(name))
                ok = sm.present & ~np.isnan(self.t.body_mean_mm[idx, 0])
                if ok.sum() < 3:
                    break
                r, _, _, _ = fit_transform(sm.shape_mm[ok], self.t.body_mean_mm[idx[ok]], scale=True,
                                           compute_rms=False)
                rots.append(r)
            if len(rots) == 2 and np.isfinite(rots[0]).all() and np.isfinite(rots[1]).all():
                out = rots[0].T @ rots[1]
            self._template_turns[key] = out
        return self._template_turns[key]

    def _turn_costs(self, r_h):
        """(H,) cost of H segment hypotheses (per-frame rotations (H, n_s, 3, 3)) turned round on
        their context beyond ``max_turn_deg`` from the template's relative orientation."""
        r_ctx, q_t = self._turn
        q = np.matmul(np.swapaxes(r_ctx, -1, -2)[None], r_h)                 # (H, n_s, 3, 3)
        cos = (np.einsum("ij,hfij->hf", q_t, q) - 1.0) / 2.0
        with np.errstate(invalid="ignore"):
            ang = np.degrees(np.arccos(np.clip(nanmedian(cos, axis=1), -1.0, 1.0)))
        return np.where(ang > self.o.max_turn_deg, self.o.turn_penalty, 0.0)

    def _score_hyps(self, sm, var, hyps, place, anchor_tracks, scale, parent_c, root, order_ref=None):
        """Score hypotheses (batched per template subset). Returns sorted (total, shape, h, body)
        (body: the whole-body fit's cost of a root hypothesis, else NaN).

        A frame-free prefilter ranks all hypotheses; only the best few get the
        full per-frame similarity fit, side cue and (root) whole-body fit.
        """
        o = self.o
        keys, a_all = _hyp_array(hyps)
        bony_pen = o.absent_penalty if self.absent_pass else o.missing_penalty
        pen = np.array([o.missing_penalty_variable if var[i] else bony_pen for i in keys])
        missing_all = ((a_all == -1) * pen).sum(axis=1)
        assigned = a_all >= 0
        if len(keys) == 2:
            # One marker of a two-marker segment says nothing of its shape or orientation.
            missing_all = missing_all + o.lone_penalty * (assigned.sum(axis=1) == 1)
        # Hypotheses grouped by the template markers they assign, groups in order of appearance.
        code = assigned @ (1 << np.arange(len(keys), dtype=np.int64))
        _, first, inv = np.unique(code, return_index=True, return_inverse=True)
        # The prefilter's totals of all groups, in order of appearance; the best (a stable
        # sort of the totals) are scored in full, grouped by pattern again.
        tots, rows_g, idxs = [], [], []
        for g in np.argsort(first, kind="stable"):
            rows = np.flatnonzero(inv.ravel() == g)
            pattern = assigned[rows[0]]
            idx = tuple(int(k) for k, p in zip(keys, pattern) if p)
            idx_l = list(idx)
            trs = a_all[np.ix_(rows, np.flatnonzero(pattern))]
            base, proxy = self._cheap_costs(sm, var, idx_l, trs, place, anchor_tracks, scale, missing_all[rows],
                                            free_scale=root)
            tots.append(base + proxy)
            rows_g.append(rows)
            idxs.append(idx)
        tot = np.concatenate(tots)
        row_all = np.concatenate(rows_g)
        grp = np.repeat(np.arange(len(idxs)), [r.size for r in rows_g])
        if np.isnan(tot).any():          # as Python's sort of the floats would order them
            order = sorted(range(tot.size), key=lambda i: float(tot[i]))
        else:
            order = np.argsort(tot, kind="stable").tolist()
        n_keep = o.full_score_root if root else o.full_score
        keep = order[:n_keep]
        if root and self.absent_pass:
            # The prefilter cannot see the whole-body fit, which is what tells a pelvis without
            # one of its markers from four points of a forearm: every pattern of absent markers
            # gets some full scorings of its own.
            seen = set(keep)
            per: dict = {}
            for i in order:
                n_per = per.get(grp[i], 0)
                if n_per < o.full_score_root_pattern:
                    per[grp[i]] = n_per + 1
                    if i not in seen:
                        keep.append(i)
                        seen.add(i)
        groups2: dict = {}
        for i in keep:
            groups2.setdefault(idxs[grp[i]], []).append(i)
        out = []
        for idx, kept in groups2.items():
            body = np.full(len(kept), np.nan)
            idx_l = list(idx)
            items = [hyps[row_all[i]] for i in kept]
            trs = np.array([[h[i] for i in idx_l] for h in items], dtype=int)
            w = np.where(var[idx_l], o.variable_weight, 1.0)
            shape_c, side_c, fits = self._shape_costs(sm, idx_l, trs, w, scale, parent_c, order_ref)
            if self._turn is not None and fits is not None:
                shape_c = shape_c + self._turn_costs(fits[0])
            # The similarity fit has its own scale (two bony markers always fit exactly);
            # the distances at the subject's scale (the prefilter's proxy) count too.
            total = tot[kept] + shape_c + side_c
            if len(sm.extras_dist_mm):
                total = total + self._extras_costs(sm, idx_l, trs, scale)
            if root and fits is not None:
                body = self._body_costs(fits)
                total = total + body
                if self.scale0:
                    # Soft prior: the root's scale should agree with the size of the whole cloud.
                    s_h = nanmedian(fits[2], axis=1)
                    z = np.log(np.maximum(s_h, 1e-6) / self.scale0) / o.scale_prior_rel
                    total = total + o.scale_prior_weight * _rho(z ** 2)
            out += [(float(total[a]), float(shape_c[a]), items[a], float(body[a])) for a in range(len(items))]
        out.sort(key=lambda z: z[0])
        return out


def _root_scale(mt: _Matcher, template: Template, seg, tracks):
    ms = template.marker_set
    sm = template.segments[seg.name]
    sidx = np.array(ms.segment_indices(seg.name))
    idx = [i for i, m in enumerate(sidx) if m in tracks]
    if len(idx) < 3:
        d = [mt.m[tracks[sidx[a]], tracks[sidx[b]]] / np.linalg.norm(sm.shape_mm[a] - sm.shape_mm[b])
             for a in idx for b in idx if a < b]
        return float(np.median(d)) if d else 1.0
    trs = [tracks[sidx[i]] for i in idx]
    x = mt.x[:, trs]
    w = np.where(mt.variable[sidx[idx]], mt.o.variable_weight, 1.0)
    _, _, s, _ = fit_transform(np.broadcast_to(sm.shape_mm[idx], x.shape), x, scale=True, weights=w,
                               compute_rms=False)
    return float(nanmedian(s))


@quiet_nan
def match_articulated(template: Template, samples_mm: np.ndarray, std_mm: np.ndarray, mean_mm: np.ndarray, *,
                      options: MatchOptions | None = None, cluster_labels=None,
                      coverage=None) -> ArticulatedMatch:
    """Label tracks segment by segment, from the root through shared markers.

    Parameters
    ----------
    template : Template
    samples_mm : ndarray of shape (n_samples, n_tracks, 3)
        A sample of calibration-window frames (NaN = missing).
    std_mm, mean_mm : ndarray of shape (n_tracks, n_tracks)
        Distance std and mean over the window (NaN where never co-visible).
    options : MatchOptions, optional
    cluster_labels : ndarray of shape (n_tracks,), optional
        Rigid clusters from the spectral clustering; hypotheses spread over
        several clusters pay a small penalty.
    coverage : ndarray of shape (n_tracks,), optional
        Fraction of the window each track is seen in: a marker is seen most
        of the time, a ghost beside it less, so shorter tracks pay
        ``coverage_weight`` per missing fraction.

    Returns
    -------
    ArticulatedMatch
    """
    opts = options or MatchOptions()
    x = np.asarray(samples_mm, float)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"samples_mm: expected shape (n_samples, n_tracks, 3), got {x.shape}")
    n_tr = x.shape[1]
    for name, a in (("std_mm", std_mm), ("mean_mm", mean_mm)):
        if np.shape(a) != (n_tr, n_tr):
            raise ValueError(f"{name}: expected shape ({n_tr}, {n_tr}), got {np.shape(a)}")
    # A first scale estimate from the size of the whole cloud bounds the root search;
    # the root's own fit then refines it.
    scale0 = cloud_size_mm(x) / template.size_mm if template.size_mm > 0 else np.nan
    lo, hi = opts.scale_range
    if lo < opts.scale_small:
        # A child's scale only where the cloud is a child's too (else a hand or head that
        # has the pelvis's shape at half the size may win: cmu_16_07 without LFWT, built-in
        # template, matched at 0.50 with its cloud at 0.80: nothing right).
        lo = max(lo, min(opts.scale_small, scale0 / opts.scale_small_rel)) if np.isfinite(scale0) else opts.scale_small
        opts = replace(opts, scale_range=(lo, hi))
    mt = _Matcher(template, x, np.asarray(std_mm, float), np.asarray(mean_mm, float), opts, cluster_labels)
    if coverage is not None:
        cov = np.asarray(coverage, dtype=float)
        if cov.shape != (n_tr,):
            raise ValueError(f"coverage: expected shape ({n_tr},), got {cov.shape}")
        mt.missing_cover = 1.0 - np.clip(cov, 0.0, 1.0)
    ms = template.marker_set
    scale0 = float(np.clip(scale0, *opts.scale_range)) if np.isfinite(scale0) else None
    mt.scale0 = scale0
    state = (np.full(n_tr, -1), np.zeros(n_tr), np.full(ms.n_markers, -1), scale0)
    state0 = state
    total, state, segs = _solve(mt, template, ms.root.name, state0, 0)
    left_out, poor = _unsettled(template, state[2], segs, opts.poor_score)
    log.debug("articulated matching: first pass leaves out %s", [ms.markers[m] for m in np.flatnonzero(left_out)])
    # A segment that labels all its markers but fits very badly may have put points in an
    # absent marker's place: a head without RFHD matched on four points of a head model
    # rigid with it (cmu_16_07), which fit the template worse than the three head markers
    # and RFHD left out, but leave no marker out to say so.
    log.debug("articulated matching: first pass segments scoring over %.0f: %s", opts.poor_score, poor)
    if opts.absent_pass and (left_out.any() or poor):
        # A marker found no track (a bony one, or a variable one at the end of a chain of
        # shifted labels): it may be absent from the trial, and then the first pass, which
        # leaves a bony marker out only when nothing else fits, has often put another point
        # in its place and shifted the labels around it (a pelvis without LFWT matched on the
        # shoulders and head; a thorax without STRN turned round, both arms swapped, until a
        # variable UPA or FIN was left without a point). Search again with any one marker of
        # a segment allowed absent; see _second_pass_wins for which labeling is kept.
        shape_weight = mt.shape_weight
        mt.shape_weight, mt.absent_pass = opts.shape_weight, True
        # Other subject scales are tried again only where one won the first pass (they cost a
        # subtree solve each, and lose the second pass where they lost the first).
        mt.try_scale_alts = mt.scale_alt_won
        got = _solve(mt, template, ms.root.name, state0, 0)
        mt.absent_pass, mt.try_scale_alts = False, True
        log.debug("articulated matching: first pass %.2f, second pass (absent markers) %s", total,
                  "none" if got is None else f"{got[0]:.2f}")
        if got is not None:
            got = _restore_first_pass(template, (total, state, segs), got)
            log.debug("articulated matching: second pass leaves out %s",
                      [ms.markers[m] for m in np.flatnonzero(template.present & (got[1][2] < 0))])
        # Triggered by a poor segment alone, the second pass wins when cheaper by poor_gain.
        poor_win = got is not None and not left_out.any() and got[0] < total - opts.poor_gain
        if got is not None and (poor_win or _second_pass_wins(mt, template, (total, state), got, opts)):
            log.debug("articulated matching: second pass with absent markers %.2f -> %.2f", total, got[0])
            total, state, segs = got
            # The repairs below re-solve limbs: as the second pass did (else a limb without
            # its ankle takes the heel for it again).
            mt.absent_pass = True
        else:
            mt.shape_weight = shape_weight
    state, segs = _order_repair(mt, template, state, segs)
    state, segs = _mirror_repair(mt, template, state, segs)
    state, segs = _sibling_repair(mt, template, state, segs)
    state, segs = _shared_repair(mt, template, state, segs)
    mt.absent_pass = False
    tm, tc, mk, scale = state
    _fill_by_elimination(mt, template, tm, tc, mk, scale)
    log.debug("articulated matching: total score %.2f", total)
    return ArticulatedMatch(track_marker=tm, track_confidence=tc, segments=segs, scale=scale or 1.0,
                            score=float(total))


def _unsettled(template, mk, segs, poor_score):
    """What a labeling leaves unsettled: the template markers it leaves out ((n_markers,) bool)
    and the names of the segments scoring over *poor_score*."""
    return template.present & (mk < 0), [sg.name for sg in segs if sg.score > poor_score]


def _restore_first_pass(template, first, second):
    """The second pass's labeling, with the first pass's label back on every track it leaves
    unlabeled whose marker it leaves out, in segments both passes label alike otherwise
    (allowed to leave any one marker of a segment out, the second pass drops a marker that is
    there when the template fits that segment poorly: T10 on the CMU subjects, saving more
    than the absent penalty)."""
    tm1, _, mk1, _ = first[1]
    total, (tm, tc, mk, scale), segs = second
    ms = template.marker_set

    def same_segments(m):
        # Every segment with the marker is labeled alike by both passes but for it: the
        # first pass's label is then its, not part of a labeling the second pass undid.
        for seg in ms.segments:
            idx = ms.segment_indices(seg.name)
            if m in idx and any(mk[k] != mk1[k] for k in idx if k != m):
                return False
        return True

    back = [m for m in np.flatnonzero(template.present & (mk < 0))
            if mk1[m] >= 0 and tm[mk1[m]] < 0 and same_segments(m)]
    if not back:
        return second
    tm, tc, mk = tm.copy(), tc.copy(), mk.copy()
    segs = list(segs)
    conf1 = first[1][1]
    for m in back:
        j = int(mk1[m])
        mk[m], tm[j], tc[j] = j, m, conf1[j]
        for k, r in enumerate(segs):
            if ms.markers[m] in ms.segment(r.name).markers and m not in r.tracks:
                segs[k] = replace(r, tracks={**r.tracks, int(m): j})
    return total, (tm, tc, mk, scale), segs


def _second_pass_wins(mt, template, first, second, opts) -> bool:
    """Whether the second pass's labeling (markers allowed absent) replaces the first's: when
    clearly cheaper (``absent_gain``: a template that fits poorly also saves a little by
    leaving out a marker that is there), or cheaper at all while labeling every track the
    first pass labeled (then nothing there was left out: the first pass had put a point in
    an absent marker's place and shifted the labels around it).

    Both passes charge a bony marker left out once per segment that has it: an absent ankle
    twice, for the shank and for the foot. Compared here charged once.
    """
    ms = template.marker_set
    bony = template.present & ~mt.variable
    n_segs = np.array([sum(1 for seg in ms.segments if m in seg.markers) for m in ms.markers])

    def once(total, mk, penalty):
        return total - penalty * float(np.maximum(n_segs[bony & (mk < 0)] - 1, 0).sum())

    t1 = once(first[0], first[1][2], opts.missing_penalty)
    t2 = once(second[0], second[1][2], opts.absent_penalty)
    if t2 < t1 - opts.absent_gain:
        return True
    kept = set(np.flatnonzero(first[1][0] >= 0)) <= set(np.flatnonzero(second[1][0] >= 0))
    log.debug("articulated matching: first and second pass charging shared markers once %.2f, %.2f; "
              "the second labels every track of the first: %s", t1, t2, kept)
    return bool(t2 < t1 and kept)


def _root_scales(mt, template, seg, res, scale0):
    """Subject scales to try below a root hypothesis, the usual one first.

    The root's own scale says as much about marker placement as about the
    subject (pelvis widths vary more than statures); the geometric mean with
    the whole-cloud size ratio *scale0* is a steadier subject scale, unless
    the two disagree by more than 1.3 (points that are not markers inflate
    the cloud: the root's then). Where the root's, the cloud's and their
    mean differ from the usual one by more than ``scale_alt_rel``, they are
    alternatives (:attr:`MatchOptions.scale_alternatives`).
    """
    s_root = _root_scale(mt, template, seg, res.tracks)
    if scale0 and abs(np.log(s_root / scale0)) < np.log(1.3):
        first = float(np.sqrt(s_root * scale0))
    else:
        first = s_root
    out = [first]
    o = mt.o
    if o.scale_alternatives and scale0:
        lo, hi = o.scale_range
        for alt in (scale0, s_root, float(np.sqrt(s_root * scale0))):
            alt = float(np.clip(alt, lo, hi))
            if all(abs(np.log(alt / s)) > np.log(o.scale_alt_rel) for s in out):
                out.append(alt)
    return [_on_scale_grid(s, o.scale_step) for s in out]


def _on_scale_grid(scale, step):
    """*scale* rounded to *step* in log scale (0: as it is). On a grid, root hypotheses that
    differ in a marker or two give their subtrees the same scale, and the segment matches
    below are shared (cached)."""
    return float(np.exp(np.round(np.log(scale) / step) * step)) if step > 0 else float(scale)


def _posterior_scale(mt, template, mk, root_name):
    """Median over the labeled segments but the root (three markers or more) of their
    template shapes' scale in the trial, or None with fewer than three such segments."""
    ms = template.marker_set
    got = []
    for seg in ms.segments:
        if seg.name == root_name:
            continue
        tracks = {m: int(mk[m]) for m in ms.segment_indices(seg.name) if mk[m] >= 0}
        if len(tracks) >= 3:
            got.append(_root_scale(mt, template, seg, tracks))
    got = [g for g in got if np.isfinite(g) and g > 0]
    if len(got) < 3:
        return None
    lo, hi = mt.o.scale_range
    return float(np.clip(np.median(got), lo, hi))


def _commit(mt, template, seg, res, state, root, scale_to=None):
    """The state with the segment's hypothesis *res* labeled (a root's: at the subject scale
    *scale_to*, by default the first of :func:`_root_scales`)."""
    tm, tc, mk, scale = state
    tm, tc, mk = tm.copy(), tc.copy(), mk.copy()
    conf = 1.0 - np.exp(-max(res.margin, 0.0)) if np.isfinite(res.margin) else 1.0
    for mkr, tr in res.tracks.items():
        if mk[mkr] < 0 and tm[tr] < 0:
            mk[mkr], tm[tr], tc[tr] = tr, mkr, conf
    if root and res.tracks:
        scale = scale_to if scale_to is not None else _root_scales(mt, template, seg, res, scale)[0]
    return tm, tc, mk, scale


#: Relative margin by which a labeling's total must beat another's in _solve (rounding: the
#: same total computed along two paths differs in its last digits).
_TIE = 1e-9


def _solve(mt, template, seg_name, state, depth, budget=np.inf):
    """Best labeling of the subtree rooted at seg_name (its own hypotheses, then its children's).

    Each of the segment's few best hypotheses is tried with its whole
    subtree, so a hypothesis that only looks right (the heel taken for the
    ankle) loses when its children cannot fit. Siblings are solved one
    after the other on the state their elder siblings left.

    Branch and bound: every score is >= 0, so a hypothesis is abandoned as
    soon as its running total reaches the best total found so far (or
    ``budget``, what the caller can still afford); this changes no result.
    Returns (total, state, segments), or None when nothing beats ``budget``.
    """
    ms = template.marker_set
    seg = ms.segment(seg_name)
    tm, tc, mk, scale = state
    branch = mt.o.branch_trunk if depth < 2 else mt.o.branch
    results = mt.match_segment(seg_name, mk, tm, scale, root=(depth == 0), need=max(branch, mt.o.branch_max))
    if results:
        s0 = results[0].score
        every = results
        kids = ms.children(seg_name)
        if (depth > 0 and kids and mt.o.order_penalty and not any(ms.children(c.name) for c in kids)
                and _bony_left_out(mt, template, _with_tracks(mk, results[0]), [seg_name])):
            # A bony marker left out of a segment whose children are leaves: which neighbour
            # took its place, and which of its own neighbours is then without a label, shows
            # in the children's order (a finger point taken for the wrist marker of a forearm
            # without its other wrist marker; see MatchOptions.order_penalty).
            branch += 1
        close, n_max = mt.o.branch_close, mt.o.branch_max
        if results[0].weak_context:
            close, n_max = max(close, mt.o.branch_close_weak), max(n_max, mt.o.branch_max_weak)
        results = [r for k, r in enumerate(results[:max(branch, n_max)])
                   if (k < branch and r.score <= s0 + mt.o.branch_gap) or r.score <= s0 + close]
        if mt.absent_pass and depth > 0:
            # Second pass: the best hypothesis of every pattern of absent markers within the gap
            # is tried with its subtree too. Which marker is absent shows below: a thorax
            # without C7 that puts C7 on a shoulder point and leaves CLAV out fits a little
            # better on its own than the one that leaves C7 out, and shifts the arm below.
            # Below the root, where one choice decides a whole limb or the upper body, more
            # hypotheses of one pattern are tried (see MatchOptions.branch_pattern).
            seg_idx = ms.segment_indices(seg_name)

            def pattern(r):
                return frozenset(m for m in seg_idx if m not in r.tracks and mk[m] < 0)

            per_pattern = mt.o.branch_pattern if depth == 1 else 1
            n_pat = collections.Counter(pattern(r) for r in results)
            for r in every:
                pat = pattern(r)
                gap = mt.o.branch_gap if n_pat[pat] == 0 else mt.o.branch_pattern_gap
                if n_pat[pat] < per_pattern and r.score <= s0 + gap and all(r is not r2 for r2 in results):
                    n_pat[pat] += 1
                    results.append(r)
    if depth == 0 and results:
        # The whole-body fit is what tells the root apart from a few points of a limb that
        # happen to have its shape (a pelvis without one of its markers, three of another
        # subject's proportions, against a forearm and hand that fit them a little better):
        # the hypothesis within the gap that the rest of the body fits best is tried too.
        s0 = results[0].score
        near = [r for r in every if r.score <= s0 + mt.o.body_gap and np.isfinite(r.body_cost)]
        if near:
            by_body = min(near, key=lambda r: r.body_cost)
            if all(by_body.tracks != r.tracks for r in results):
                results.append(by_body)
    if depth == 0 and results and np.isfinite(results[0].shape_residual):
        # How well the root fits says whether the template is this subject (a static trial of
        # the same person) or somebody else: shapes are then trusted accordingly.
        n_root = max(1, len(results[0].tracks))
        rel = results[0].shape_residual * mt.shape_weight / n_root
        mt.shape_weight = float(np.clip(2.5 * rel, mt.o.shape_weight_min, mt.o.shape_weight))
    best = None

    def beats(total):
        # Without a bound yet (first hypothesis at the top), anything is a labeling. A total
        # must be lower by more than rounding: two branches often reach labelings of the
        # same total (the same subtree labeling through another hypothesis above it), and a
        # last-digit difference must not decide between them (the first found is kept).
        if best is not None:
            return total < best[0] - _TIE * max(1.0, abs(best[0]))
        return budget == np.inf or total < budget - _TIE * max(1.0, abs(budget))

    # Lowest total (this segment and its subtree) reached by each hypothesis tried, or a
    # lower bound of it where branch and bound cut it short: the margin the labeling wins by.
    reached: dict = {}

    def note(res, value, exact=False):
        key = frozenset(res.tracks.items())
        old = reached.get(key)
        if old is None or value < old[0]:
            reached[key] = (value, exact, res.score)

    def run(candidates, scales_to=(None,)):
        nonlocal best
        for res in candidates:
            if not beats(res.score):
                note(res, res.score)  # its subtree costs >= 0
                continue
            for scale_to in scales_to:
                # A root hypothesis at another subject scale than the usual one must be clearly
                # better: totals at scales 10 % apart differ by up to ~30 either way for the same
                # labeling quality (see MatchOptions.scale_alt_gain).
                pen = 0.0 if scale_to is None else mt.o.scale_alt_gain
                total = res.score + pen
                if not beats(total):
                    break
                st = _commit(mt, template, seg, res, state, depth == 0, scale_to)
                segs = [res]
                for child in _children_by_size(ms, seg_name):
                    limit = best[0] if best is not None else budget
                    bound = np.inf if limit == np.inf else limit - total
                    got = _solve(mt, template, child.name, st, depth + 1, bound)
                    if got is None:
                        note(res, total + max(bound, 0.0) - pen)  # the child could not beat its bound
                        total = None
                        break
                    c_total, st, c_segs = got
                    total += c_total
                    segs += c_segs
                    if not beats(total):
                        note(res, total - pen)
                        total = None
                        break
                if depth == 0 and log.isEnabledFor(logging.DEBUG):
                    log.debug("root hypothesis %s at scale %.3f: %s", sorted(res.tracks.values()), st[3],
                              "bounded" if total is None else f"{total - pen:.2f} (+{pen:.0f})")
                if total is not None:
                    note(res, total - pen, exact=True)
                    if beats(total):
                        best = (total - pen, st, segs)

    run(results)
    unsettled = (best is not None and depth == 0 and mt.try_scale_alts and mt.o.scale_alternatives
                 and bool(best[2][0].tracks) and _unsettled(template, best[1][2], best[2], mt.o.poor_score))
    if unsettled and (unsettled[0].any() or unsettled[1]):
        # The best root hypothesis again at the other subject scales, where its labeling leaves
        # a marker out or fits a segment poorly (a chain of limbs matched at the wrong scale
        # runs out of points): the root's own and the cloud's where they disagree, and the one
        # its labeled limbs say (the root's and the cloud's both off: a narrow pelvis in a
        # small cloud).
        root_res = best[2][0]
        first, *alts = _root_scales(mt, template, seg, root_res, state[3])
        s_post = _posterior_scale(mt, template, best[1][2], seg_name)
        if s_post is not None:
            s_post = _on_scale_grid(s_post, mt.o.scale_step)
            if all(abs(np.log(s_post / s)) > np.log(mt.o.scale_alt_rel) for s in [first, *alts]):
                alts.append(s_post)
        log.debug("root scale %.3f, the limbs' %s; alternatives %s", first,
                  "none" if s_post is None else f"{s_post:.3f}", [round(a, 3) for a in alts])
        if alts:
            run([root_res], alts)
        mt.scale_alt_won = best[1][3] != first
    if best is not None and depth > 0:
        # A child that found nothing may have lost its tracks to this segment: a marker they
        # share (a wrist marker absent from the window, the hand's finger marker taken for it).
        # Try this segment again with those shared markers allowed to be absent.
        shared = set()
        for r in best[2]:
            if r.failed and ms.segment(r.name).parent == seg_name:
                shared |= set(ms.segment(r.name).shared)
        shared = frozenset(ms.index(m) for m in shared)
        if shared:
            again = mt.match_segment(seg_name, mk, tm, scale, need=max(branch, mt.o.branch_max),
                                     also_missable=shared)
            again = [r for r in again if any(m not in r.tracks for m in shared)][:branch]
            run(again)
    if best is not None and best[2] and best[2][0].tracks:
        best = _decision_confidence(best, state, reached, every if results else [])
    return best


def _decision_confidence(best, state, reached, every):
    """The best labeling with its segment's confidence set by the margin of the decision.

    A hypothesis is often chosen over others that fit the segment alone better, because its
    subtree fits far better (a pelvis that the whole body confirms; a thigh whose shank and foot
    find their points): its own margin is then negative, and said nothing. The margin here is
    the lowest total (segment and subtree) any other hypothesis reached, less the chosen one's;
    hypotheses not tried with their subtree, or cut short by branch and bound, count by their
    own score's margin (their subtree assumed to cost as much as the chosen one's) where their
    bound says less. A label's confidence is ``1 - exp(-margin)`` over the hypotheses that
    label its marker otherwise; the segment's reported margin is over all of them.
    """
    total, st, segs = best
    chosen = segs[0]
    key = frozenset(chosen.tracks.items())
    # (tracks, margin) of every other hypothesis. Cut short, a hypothesis is known to cost at
    # least the bound it failed to beat (often the best total itself): then its own score's
    # margin says more.
    alts = [(dict(k), v - total if exact else max(v - total, own - chosen.score))
            for k, (v, exact, own) in reached.items() if k != key]
    alts += [(r.tracks, r.score - chosen.score) for r in every
             if (k := frozenset(r.tracks.items())) != key and k not in reached]
    margin = min((m for _, m in alts), default=np.inf)
    if not np.isfinite(margin) and np.isfinite(chosen.margin):
        margin = chosen.margin
    tm, tc, mk, scale = st
    mk0 = state[2]
    tc = tc.copy()
    for mkr, tr in chosen.tracks.items():
        if mk0[mkr] < 0 and mk[mkr] == tr:
            # A label is as sure as the closest alternative that labels that marker otherwise
            # (one that differs only in another marker says nothing about this one).
            m_k = min((m for t, m in alts if t.get(mkr) != tr), default=np.inf)
            tc[tr] = 1.0 - np.exp(-max(m_k, 0.0)) if np.isfinite(m_k) else 1.0
    return total, (tm, tc, mk, scale), [replace(chosen, margin=float(margin)), *segs[1:]]


def _subtree_size(ms, name):
    return len(ms.segment(name).markers) + sum(_subtree_size(ms, c.name) for c in ms.children(name))


def _children_by_size(ms, name):
    """Children with the largest subtree first: big, distinctive chains claim their tracks first."""
    return sorted(ms.children(name), key=lambda c: -_subtree_size(ms, c.name))


def _fill_by_elimination(mt: _Matcher, template: Template, tm, tc, mk, scale):
    """Label a segment's last missing marker, a variable one, with the one unlabeled track
    rigid with all the others.

    Shape alone cannot place a variable marker (a wand put anywhere on the
    segment), so the matching may leave it out; when exactly one unlabeled
    track moves rigidly with every labeled marker of that segment, it is
    that marker (the paper's propagation by elimination). Bony markers are
    not filled this way (see the loop).
    """
    ms = template.marker_set
    tol = mt.o.rigid_tol_mm
    changed = True
    while changed:
        changed = False
        wants = {}          # segment -> (its missing marker, the unlabeled tracks rigid with it,
        #                     those of them as steady as the segment itself)
        unl = np.flatnonzero(tm < 0)
        if unl.size == 0:
            break
        for seg in ms.segments:
            sm = template.segments[seg.name]
            idx = np.array(ms.segment_indices(seg.name))
            missing = [m for a, m in enumerate(idx) if mk[m] < 0 and sm.present[a]]
            labeled = [mk[m] for m in idx if mk[m] >= 0]
            if len(missing) != 1 or len(labeled) < 2:
                continue
            # Candidates: the tracks within the matching's rigid_tol_mm of every labeled marker
            # (exactly one, or the marker is not filled); that one must also be rigid with them
            # as they are with each other, within elimination_std_factor times their own
            # largest std (a walk's centre-of-mass point keeps to 24 mm of a forearm that keeps
            # to 3 mm; the thigh wand keeps to 29 mm of a shank that keeps to 2).
            own = mt.s[np.ix_(labeled, labeled)]
            own = float(np.nanmax(np.where(np.eye(len(labeled), dtype=bool), np.nan, own)))
            tol_seg = max(mt.o.elimination_std_mm, mt.o.elimination_std_factor * own)
            std = mt.s[np.ix_(unl, labeled)]
            ok = np.all(std <= tol, axis=1)
            wants[seg.name] = (missing[0], set(unl[ok].tolist()),
                               set(unl[ok & np.all(std <= tol_seg, axis=1)].tolist()))
        for name, (m, cand, steady) in wants.items():
            # Only a variable marker: a bony one the matching left out was left out because
            # its shape fits no track (absent from the trial), and a track rigid with the rest
            # is then a neighbour's (the pelvis without RBWT took T10, which the thorax had left
            # out). And not a track that is just as much another segment's only candidate
            # (one among others there is fine: the forearm's FRM track, which the hand could
            # also take, goes to the forearm, and the hand is left with its FIN).
            if not mt.variable[m] or len(cand) != 1 or not steady:
                continue
            (j,) = cand
            rivals = [other for other, (_, c, _) in wants.items() if other != name and c == {j}]
            if rivals:
                # The only candidate of two segments (the forearm's FRM and the hand's FIN when
                # the finger's track is not in the window): the segment whose template puts its
                # missing marker nearest the track has it, when clearly nearest.
                err = {n: _placement_error(mt, template, n, wants[n][0], j, mk, scale) for n in [name] + rivals}
                best = min(err, key=err.get)
                others = [e for n, e in err.items() if n != best]
                if best != name or not err[best] < 0.5 * min(others):
                    continue
            mk[m], tm[j], tc[j] = j, m, 0.5
            changed = True
            break


def _placement_error(mt, template, seg_name, m, j, mk, scale) -> float:
    """Median distance (mm) of track j from where the segment's template puts marker m, the
    segment posed on its labeled markers in every sample frame (``segment_frames``); inf
    when it has no pose (fewer than three labeled)."""
    fr = mt.segment_frames(seg_name, mk, scale)
    if fr is None:
        return np.inf
    sm = template.segments[seg_name]
    a = template.marker_set.segment_indices(seg_name).index(m)
    pred = apply_transform(*fr, sm.shape_mm[[a]])[:, 0]
    d = np.linalg.norm(pred - mt.x[:, j], axis=-1)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if d.size else np.inf


def _mirror_pairs(ms):
    """Top-level left/right subtree pairs: (left segment, right segment), parents not mirrored."""
    names = {s.name for s in ms.segments}
    pairs = []
    for seg in ms.segments:
        other = mirror_name(seg.name)
        if other is None or other not in names or seg.name > other:
            continue
        if seg.parent is not None and mirror_name(seg.parent) in names:
            continue
        pairs.append((seg.name, other))
    return pairs


def _subtree(ms, name):
    out = [name]
    for c in ms.children(name):
        out += _subtree(ms, c.name)
    return out


def _marker_mirror(ms):
    idx = {m: k for k, m in enumerate(ms.markers)}
    return {k: idx.get(mirror_name(m)) for k, m in enumerate(ms.markers)}


def _mirror_discrepancy(mt, ms, seg_a, seg_b, mk):
    """Sum over mirrored segment pairs of the mirror cost of side a against side b."""
    mm = _marker_mirror(ms)
    total = 0.0
    for sa in _subtree(ms, seg_a):
        sb = mirror_name(sa)
        if sb is None:
            continue
        idx_a = list(ms.segment_indices(sa))
        ref = {}
        for i, m in enumerate(idx_a):
            mb = mm.get(m)
            if mb is not None and mk[mb] >= 0:
                ref[i] = int(mk[mb])
        h = [i for i, m in enumerate(idx_a) if mk[m] >= 0 and i in ref]
        if len(h) < 2:
            continue
        trs = np.array([[mk[idx_a[i]] for i in h]])
        var = mt.variable[np.array(idx_a)]
        total += float(mt._mirror_costs(h, trs, {i: ref[i] for i in h}, var)[0])
    return total


def _clear_subtree(ms, state, seg_name):
    tm, tc, mk, scale = state
    tm, tc, mk = tm.copy(), tc.copy(), mk.copy()
    for s in _subtree(ms, seg_name):
        for m in ms.segment_indices(s):
            # Shared markers labeled by the parent (outside the subtree) stay.
            parent = ms.segment(seg_name).parent
            if parent is not None and m in ms.segment_indices(parent):
                continue
            if mk[m] >= 0:
                tm[mk[m]] = -1
                tc[mk[m]] = 0.0
                mk[m] = -1
    return tm, tc, mk, scale


def _set_mirror_refs(mt, ms, seg_name, mk):
    mm = _marker_mirror(ms)
    mt.mirror_ref = {}
    for s in _subtree(ms, seg_name):
        ref = {}
        for i, m in enumerate(ms.segment_indices(s)):
            mb = mm.get(m)
            if mb is not None and mk[mb] >= 0:
                ref[i] = int(mk[mb])
        if ref:
            mt.mirror_ref[s] = ref


def _in_order(ms, by_name):
    """Segment matches in the marker set's propagation order."""
    order = {s.name: k for k, s in enumerate(ms.segments)}
    return sorted(by_name.values(), key=lambda r: order[r.name])


def _order_repair(mt, template, state, segs):
    """Solve each left/right pair of limbs again, the right side first, and keep the cheaper.

    Siblings are solved one after the other, so the limb solved first may
    take its mirror image's tracks when those fit it better than its own
    (its own limb lacks a marker: the right leg, complete, is a better left
    leg than the left leg without its thigh marker); the limb solved second
    is then left with the rest, shifted by a marker. Solving the pair in the
    other order and comparing the two totals undoes that.
    """
    ms = template.marker_set
    by_name = {r.name: r for r in segs}
    for seg_a, seg_b in _mirror_pairs(ms):
        sub = _subtree(ms, seg_a) + _subtree(ms, seg_b)
        if not all(s in by_name for s in sub):
            continue
        base = sum(by_name[s].score for s in sub)
        st = _clear_subtree(ms, _clear_subtree(ms, state, seg_a), seg_b)
        depth = 1 if ms.segment(seg_a).parent == ms.root.name else 2
        got = _solve_in_order(mt, template, (seg_b, seg_a), st, depth, base)
        if got is not None and got[0] < base:
            total, st, new_segs = got
            log.debug("order repair of %s/%s: %.2f -> %.2f", seg_a, seg_b, base, total)
            state = st
            for r in new_segs:
                by_name[r.name] = r
    return state, _in_order(ms, by_name)


def _solve_in_order(mt, template, names, state, depth, budget):
    """Solve these segments with their subtrees one after the other, each on the state the
    previous left, within ``budget`` in all: (total, state, segments), or None."""
    total, segs = 0.0, []
    for name in names:
        got = _solve(mt, template, name, state, depth, budget - total)
        if got is None:
            return None
        c_total, state, c_segs = got
        total += c_total
        segs += c_segs
    return total, state, segs


def _depth(ms, name):
    d = 0
    while ms.segment(name).parent:
        name = ms.segment(name).parent
        d += 1
    return d


def _sibling_repair(mt, template, state, segs):
    """Solve a badly fitting segment before its siblings, and keep that when cheaper in all.

    Siblings are solved one after the other, the largest subtree first, on the state their
    elder siblings left: an arm raised beside the head may take a head marker for its elbow
    (a fine upper arm), and the head, solved last, is left with points of a forearm (a
    score of 77 for four markers). A segment scoring more than twice ``fail_penalty`` (what
    a segment that cannot be matched at all costs; heads and thighs fitting another subject
    often score 20-40) is solved first, then its siblings in their usual order; the labeling of all of them is kept when
    its total is lower by ``sibling_repair_gain`` (a synthetic range of motion: 175.9 -> 106.0;
    a real head without a clear fit, 91.5 -> 90.8, lost a marker that way).
    """
    ms = template.marker_set
    by_name = {r.name: r for r in segs}
    for par in ms.segments:
        kids = _children_by_size(ms, par.name)
        if len(kids) < 2:
            continue
        for first in kids[1:]:
            r = by_name.get(first.name)
            if r is None or r.score <= 2.0 * mt.o.fail_penalty:
                continue
            subs = [s for k in kids for s in _subtree(ms, k.name)]
            if not all(s in by_name for s in subs):
                continue
            base = sum(by_name[s].score for s in subs)
            st = state
            for k in kids:
                st = _clear_subtree(ms, st, k.name)
            order = [first.name] + [k.name for k in kids if k is not first]
            got = _solve_in_order(mt, template, order, st, _depth(ms, first.name), base)
            if got is not None and got[0] < base - mt.o.sibling_repair_gain:
                total, st, new_segs = got
                log.debug("sibling repair, %s first among the children of %s: %.2f -> %.2f", first.name,
                          par.name, base, total)
                state = st
                for q in new_segs:
                    by_name[q.name] = q
    return state, _in_order(ms, by_name)


def _segment_results(mt, seg_name, marker_track, track_marker, scale, n_results=24):
    """A segment's best hypotheses given the labels (uncached, more of them than a search keeps)."""
    sm = mt.t.segments[seg_name]
    midx = np.array(mt.ms.segment_indices(seg_name))
    return mt._match_segment(seg_name, sm, midx, marker_track, track_marker, scale, False, n_results=n_results)


def _shared_repair(mt, template, state, segs):
    """Give a shared marker's track to the marker its child segment left out, when cheaper.

    A marker two segments share (the ankle: shank and foot) that is absent from the trial has
    its place taken by a neighbour whose own label the child then leaves out (the heel labeled
    as the ankle, the foot without its heel): the search charges an absent shared marker once
    per segment, and that labeling is cheaper than the one that leaves the ankle out. For every
    child that leaves a marker out while sharing a labeled marker with its parent, both
    segments are scored again with the shared marker's track moved to the left-out marker and
    the shared marker absent (charged once); kept when the two cost less than they did by
    ``shared_repair_gain`` (the heel taken for an absent ankle on three CMU subjects: 8.9-9.5
    less; an ankle that is there moved to a heel no calibration track covers on a synthetic
    walk: 0.04-0.4). Scored as the second pass scores (markers allowed absent), from fresh
    segment matches.
    """
    ms = template.marker_set
    tm, tc, mk, scale = state
    by_name = {r.name: r for r in segs}
    saved = mt.absent_pass
    mt.absent_pass = True
    try:
        for seg in ms.segments:
            par = seg.parent
            if not par or seg.name not in by_name or par not in by_name:
                continue
            c_idx = list(ms.segment_indices(seg.name))
            p_idx = list(ms.segment_indices(par))
            p_anchor = {ms.index(x) for x in ms.segment(par).shared}
            p_own = [k for k in p_idx if k not in p_anchor]
            c_own = [k for k in c_idx if k not in p_idx]
            # Bony markers only: a variable one left out (a finger marker no calibration track
            # covers) is found later in its fragments.
            left = [b for b in c_idx if template.present[b] and mk[b] < 0 and not mt.variable[b]]
            for m in (ms.index(x) for x in seg.shared):
                j = int(mk[m])
                if j < 0 or not left:
                    continue
                # The parent from its own anchors (its markers unlabeled, those it shares with
                # its parent kept), the child from the parent's labels, with and without m.
                mk_p = mk.copy()
                mk_p[p_own] = -1
                tm_p = tm.copy()
                tm_p[np.isin(tm, p_own + c_own)] = -1
                p_res = _segment_results(mt, par, mk_p, tm_p, scale)
                p_old_lab = {k: int(mk[k]) for k in p_idx if mk[k] >= 0}
                p_new_lab = {k: t for k, t in p_old_lab.items() if k != m}
                p_old = next((r for r in p_res if r.tracks == p_old_lab), None)
                p_new = next((r for r in p_res if r.tracks == p_new_lab), None)
                if p_old is None or p_new is None:
                    log.debug("shared repair %s on %s: the parent's labeling with and without it not both "
                              "among its %d best", ms.markers[m], par, len(p_res))
                    continue
                mk_c = mk.copy()
                mk_c[c_own] = -1
                tm_c = tm.copy()
                tm_c[np.isin(tm, c_own)] = -1
                c_old_lab = {k: int(mk[k]) for k in c_idx if mk[k] >= 0}
                c_old = next((r for r in _segment_results(mt, seg.name, mk_c, tm_c, scale)
                              if r.tracks == c_old_lab), None)
                mk_c[m], tm_c[j] = -1, -1
                c_res_new = _segment_results(mt, seg.name, mk_c, tm_c, scale)
                pen = mt.o.missing_penalty_variable if mt.variable[m] else mt.o.absent_penalty
                best = None
                for b in left:
                    c_new_lab = {**{k: t for k, t in c_old_lab.items() if k != m}, b: j}
                    c_new = next((r for r in c_res_new if r.tracks == c_new_lab), None)
                    if c_old is None or c_new is None:
                        log.debug("shared repair %s -> %s on %s: the child's labeling before or after not among "
                                  "its best", ms.markers[m], ms.markers[b], seg.name)
                        continue
                    old = p_old.score + c_old.score
                    new = p_new.score + c_new.score - pen
                    log.debug("shared repair %s -> %s on %s/%s: %.2f -> %.2f", ms.markers[m], ms.markers[b],
                              par, seg.name, old, new)
                    if new < old - mt.o.shared_repair_gain and (best is None or new - old < best[0]):
                        best = (new - old, b, p_new, c_new)
                if best is not None:
                    _, b, p_new, c_new = best
                    tm, tc, mk = tm.copy(), tc.copy(), mk.copy()
                    mk[m], mk[b], tm[j] = -1, j, b
                    by_name[par], by_name[seg.name] = p_new, c_new
                    left = [x for x in c_idx if template.present[x] and mk[x] < 0 and not mt.variable[x]]
    finally:
        mt.absent_pass = saved
    return (tm, tc, mk, scale), _in_order(ms, by_name)


def _with_tracks(mk, res):
    """marker -> track with a segment result's labels added."""
    out = np.array(mk, copy=True)
    for m, j in res.tracks.items():
        out[m] = j
    return out


def _bony_left_out(mt, template, mk, seg_names=None) -> bool:
    """Whether a bony marker (of these segments; None: of any), present in the template,
    has no track in the labeling mk (marker -> track)."""
    bony = template.present & ~mt.variable
    if seg_names is not None:
        ms = template.marker_set
        mine = np.zeros_like(bony)
        mine[[m for s in seg_names for m in ms.segment_indices(s)]] = True
        bony &= mine
    return bool((np.asarray(mk)[bony] < 0).any())


def _mirror_repair(mt, template, state, segs):
    """Re-solve a limb whose labeling disagrees with its mirror image (see MatchOptions.mirror_check)."""
    ms = template.marker_set
    by_name = {r.name: r for r in segs}
    for seg_a, seg_b in _mirror_pairs(ms):
        mk = state[2]
        d0 = _mirror_discrepancy(mt, ms, seg_a, seg_b, mk)
        if d0 <= mt.o.mirror_check:
            continue
        sub_a, sub_b = _subtree(ms, seg_a), _subtree(ms, seg_b)
        if _bony_left_out(mt, template, mk, sub_a + sub_b):
            # A side without one of its markers (absent from the trial) is no reference for
            # the other: re-solving the complete side to agree with it shifts its labels.
            continue
        base = sum(by_name[s].score for s in sub_a + sub_b if s in by_name)
        options = [(base + mt.o.mirror_weight * d0, state, [by_name[s] for s in sub_a + sub_b if s in by_name])]
        for redo, keep in ((seg_a, sub_b), (seg_b, sub_a)):
            cleared = _clear_subtree(ms, state, redo)
            _set_mirror_refs(mt, ms, redo, cleared[2])
            depth = 1 if ms.segment(redo).parent == ms.root.name else 2
            got = _solve(mt, template, redo, cleared, depth)
            mt.mirror_ref = {}
            if got is None:
                continue
            _, st, new_segs = got
            # Score the new side on the template alone, then add the mirror disagreement.
            new_by = {r.name: r for r in new_segs}
            plain = sum(new_by[s].score - 0.0 for s in new_by) + sum(by_name[s].score for s in keep if s in by_name)
            d = _mirror_discrepancy(mt, ms, seg_a, seg_b, st[2])
            options.append((plain + mt.o.mirror_weight * d, st, new_segs + [by_name[s] for s in keep if s in by_name]))
        best = min(options, key=lambda z: z[0])
        if best[1] is not state:
            log.debug("mirror repair of %s/%s: %.2f -> %.2f", seg_a, seg_b, options[0][0], best[0])
            state = best[1]
            for r in best[2]:
                by_name[r.name] = r
    return state, _in_order(ms, by_name)
