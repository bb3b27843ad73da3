"""Broken trajectories: duplicates, fragments, and label-free stitching.

Real unlabeled captures are not continuous trajectories: a marker that is
occluded for a few frames comes back as a *new* point column. This module
turns point columns into fragments (contiguous runs of one column) and
stitches fragments that belong to the same physical marker into tracks,
without any label, by predicting where a vanished point should be from the
rigid motion of the points that moved with it just before it vanished.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from ._util import nan_mean_std, nanmedian, quiet_nan, take_points
from .rigid import fit_transform, apply_transform
from .stats import DistanceStats

__all__ = ["Fragments", "remove_duplicates", "find_fragments", "stitch_fragments", "tracks_points",
           "computed_tracks", "body_labels"]


def remove_duplicates(points_mm: np.ndarray, *, tol_mm: float = 0.5, copy: bool = True) -> tuple[np.ndarray, int]:
    """Blank out coincident duplicate points.

    Some files hold the same physical point twice in one frame (two columns
    at the same position). The later column's sample is set to NaN.

    Parameters
    ----------
    points_mm : ndarray of shape (n_frames, n_columns, 3)
        NaN = missing.
    tol_mm : float
        Points closer than this (per coordinate, after rounding to this
        grid) count as the same.
    copy : bool, default=True
        False: blank the duplicates in *points_mm* itself when it is a
        float64 array (the caller's own copy).

    Returns
    -------
    points : ndarray of shape (n_frames, n_columns, 3)
        A copy with duplicates removed (*points_mm* itself with ``copy=False``).
    n_removed : int
    """
    p = np.array(points_mm, dtype=float, copy=True) if copy else np.asarray(points_mm, dtype=float)
    if p.ndim != 3 or p.shape[1] < 2:
        return p, 0
    # Two points can only coincide in a frame where two of them share one key computed from
    # their rounded coordinates (equal points give equal keys; unequal ones rarely do): the full
    # comparison is made in those frames only (a sort of the keys per frame finds them).
    g = np.divide(p, tol_mm)
    np.round(g, out=g)
    key = g[..., 0] * 1e10
    key += g[..., 1] * 1e5
    key += g[..., 2]
    key.sort(axis=1)                                                            # NaN last
    cand = np.flatnonzero((key[:, 1:] == key[:, :-1]).any(axis=1))
    if cand.size == 0:
        return p, 0
    sub = np.zeros((p.shape[0],), dtype=bool)
    sub[cand] = True
    f, c = np.nonzero(~np.isnan(p[..., 0]) & sub[:, None])
    if f.size == 0:
        return p, 0
    q = np.round(p[f, c] / tol_mm).astype(np.int64)
    order = np.lexsort((c, q[:, 2], q[:, 1], q[:, 0], f))
    keys = np.column_stack([f[order], q[order]])
    dup = np.zeros(order.size, dtype=bool)
    dup[1:] = (keys[1:] == keys[:-1]).all(axis=1)
    if dup.any():
        p[f[order][dup], c[order][dup]] = np.nan
    return p, int(dup.sum())


@dataclass(frozen=True)
class Fragments:
    """Contiguous runs of point columns.

    Attributes
    ----------
    column, start, stop : ndarray of shape (n_fragments,) int
        Fragment k is column ``column[k]`` over frames ``start[k]:stop[k]``.
    id_map : ndarray of shape (n_frames, n_columns) int32
        Fragment index of every sample, -1 where the column is missing.
    """

    column: np.ndarray
    start: np.ndarray
    stop: np.ndarray
    id_map: np.ndarray

    @property
    def n(self) -> int:
        return int(self.column.shape[0])

    @property
    def length(self) -> np.ndarray:
        return self.stop - self.start


def find_fragments(points_mm: np.ndarray, *, max_jump_mm: float | None = None) -> Fragments:
    """Split every column into fragments at gaps (and, optionally, at jumps).

    Parameters
    ----------
    points_mm : ndarray of shape (n_frames, n_columns, 3)
        NaN = missing.
    max_jump_mm : float or None
        A frame-to-frame displacement larger than this also ends a fragment
        (a column that jumps from one marker to another).

    Returns
    -------
    Fragments
    """
    p = np.asarray(points_mm, dtype=float)
    n_frames, n_cols = p.shape[:2]
    present = ~np.isnan(p[..., 0])
    begin = present.copy()
    begin[1:] &= ~present[:-1]
    if max_jump_mm is not None and n_frames > 1:
        # Steps of the samples present in consecutive frames only (most columns of a
        # fragmented file are empty at any time).
        f, c = np.nonzero(present[1:] & present[:-1])
        d = take_points(p, f + 1, c) - take_points(p, f, c)
        jump = np.sqrt((d * d).sum(-1)) > max_jump_mm
        begin[f[jump] + 1, c[jump]] = True
    # Column-major numbering: fragments of one column are consecutive.
    bt = begin.T
    cum = np.cumsum(bt.ravel(), dtype=np.int32).reshape(bt.shape)
    cum -= 1
    id_map = np.where(present.T, cum, np.int32(-1)).T
    fc, fs = np.nonzero(bt)
    # A fragment's last sample: present, and the next sample is missing or begins another.
    end = present.copy()
    end[:-1] &= ~present[1:] | begin[1:]
    _, fe = np.nonzero(end.T)                  # the same column-major order as the beginnings
    return Fragments(column=fc.astype(np.int64), start=fs.astype(np.int64), stop=fe.astype(np.int64) + 1,
                     id_map=id_map)


def _pos(points, frags, frag_ids, t):
    """Positions at frame t of fragments (array), NaN where the fragment does not cover t."""
    out = np.full((len(frag_ids), 3), np.nan)
    for i, k in enumerate(frag_ids):
        if k >= 0 and frags.start[k] <= t < frags.stop[k]:
            out[i] = points[t, frags.column[k]]
    return out


class _DirectFits:
    """stitch_fragments' partner fits made before its loop: ``fits[k, t1]`` is (row, gone):
    row (-1: no fit) into ``pred`` (where the fit of fragment k's partners between its last
    frame and frame t1 carries k's last point) and ``rms``; gone: the partners whose own
    fragment no longer covers t1 (the fit holds when none of their tracks covers t1)."""

    def __init__(self, index, pred, rms, fitted, partners, gone):
        self._index, self.pred, self.rms = index, pred, rms
        self._fitted, self._partners, self._gone = fitted, partners, gone

    def __getitem__(self, key):
        b = self._index.get(key)
        if b is None:
            return -1, None
        return (b if self._fitted[b] else -1), self._partners[b, self._gone[b]]


def _direct_fits(p, frags: Fragments, partners, start_times, max_gap, n_partners) -> _DirectFits:
    """For every fragment end k with partners and every frame t1 within max_gap of it where
    fragments start: the rigid fit of k's partners still seen at t1 in their own fragment,
    all in one batch (see stitch_fragments)."""
    ks = np.array(sorted(partners), dtype=np.intp)
    starts = np.asarray(start_times, dtype=np.intp)
    if ks.size == 0 or starts.size == 0:
        return _DirectFits({}, None, None, None, None, None)
    stop = frags.stop[ks]
    lo = np.searchsorted(starts, stop)
    hi = np.searchsorted(starts, stop + max_gap - 1, side="right")
    n_t = np.maximum(hi - lo, 0)
    which = np.repeat(np.arange(ks.size), n_t)
    if which.size == 0:
        return _DirectFits({}, None, None, None, None, None)
    offset = np.arange(which.size) - np.repeat(np.cumsum(n_t) - n_t, n_t)
    t1 = starts[lo[which] + offset]
    k = ks[which]
    pk = np.full((ks.size, n_partners), -1, dtype=np.intp)
    for i, kk in enumerate(ks):
        q = partners[int(kk)][0]
        pk[i, :len(q)] = q
    pq = pk[which]                                                                # (B, P)
    valid = pq >= 0
    col = frags.column[np.maximum(pq, 0)]
    t0 = frags.stop[k] - 1
    src = np.where(valid[..., None], p[t0[:, None], col], np.nan)
    covers = valid & (frags.id_map[t1[:, None], col] == pq)
    dst = np.where(covers[..., None], p[t1[:, None], col], np.nan)
    r, t, s, rms = fit_transform(src, dst)
    last = p[t0, frags.column[k]]
    pred = apply_transform(r, t, s, last[:, None])[:, 0]
    fitted = ~np.isnan(rms)
    index = dict(zip(zip(k.tolist(), t1.tolist()), range(which.size)))
    return _DirectFits(index, pred, rms, fitted, pq, valid & ~covers)


#: Fragment ends whose partner distances _end_partners measures in one batch (bounds its
#: temporaries to a few MB).
_END_BATCH = 64


def _end_partners(p, frags: Fragments, n_frames, hist, n_partners, partner_std_mm) -> dict:
    """stitch_fragments' partners of every fragment that ends before the trial's end.

    For fragment k ending at frame t0: the columns seen at t0 whose distance to k's point
    had the lowest std over the last *hist* frames of k (at most n_partners of them, those
    within max(partner_std_mm, the third lowest std)); at least three, else k has none.
    Returns dict k -> (partner fragment ids, their columns, mean std of their distances).
    The distances of a batch of ends are measured at once (padded with missing points,
    which the sums skip), the choice made per end.
    """
    idm = frags.id_map
    ends = np.flatnonzero(frags.stop < n_frames)
    partners: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
    if ends.size == 0:
        return partners
    t0s = frags.stop[ends] - 1
    los = np.maximum(frags.start[ends], t0s - hist + 1)
    cols_k = frags.column[ends]
    alive = []
    for t0, ck in zip(t0s.tolist(), cols_k.tolist()):
        ca = np.flatnonzero(idm[t0] >= 0)
        alive.append(ca[ca != ck])
    n_alive = np.array([a.size for a in alive])
    todo = np.flatnonzero(n_alive >= 3)
    for b0 in range(0, todo.size, _END_BATCH):
        rows = todo[b0:b0 + _END_BATCH]
        width = int(n_alive[rows].max())
        cols = np.full((rows.size, width), -1)
        for i, e in enumerate(rows.tolist()):
            cols[i, :n_alive[e]] = alive[e]
        span = t0s[rows] - los[rows] + 1
        fr = los[rows, None] + np.arange(int(span.max()))[None]                   # (B, H)
        fr_ok = fr <= t0s[rows, None]
        fr = np.where(fr_ok, fr, t0s[rows, None])
        x = take_points(p, fr[:, :, None], np.maximum(cols, 0)[:, None, :])                 # (B, H, C, 3)
        x -= take_points(p, fr, cols_k[rows, None])[:, :, None]
        d = np.sqrt(np.einsum("bfci,bfci->bfc", x, x))
        d[~fr_ok[:, :, None] | (cols < 0)[:, None, :]] = np.nan
        _, sds, cnts = nan_mean_std(d, axis=1)                                     # (B, C)
        for i, e in enumerate(rows.tolist()):
            n_c = n_alive[e]
            sd = np.where(cnts[i, :n_c] >= min(3, span[i]), sds[i, :n_c], np.inf)
            order = np.argsort(sd)[:n_partners]
            third = min(2, sd.size - 1)
            order = order[sd[order] <= max(partner_std_mm, np.partition(sd, third)[third])]
            if order.size < 3:
                continue
            k = int(ends[e])
            pc = alive[e][order]
            partners[k] = (idm[t0s[e], pc].astype(int), pc, float(np.mean(sd[order])))
    return partners


def stitch_fragments(points_mm: np.ndarray, frags: Fragments, *, rate_hz: float, max_gap_s: float = 0.5,
                     gate_mm: float = 20.0, history_s: float = 0.5, n_partners: int = 6,
                     partner_std_mm: float = 8.0) -> np.ndarray:
    """Join fragments of the same marker into tracks, without labels.

    When a fragment ends, the fragments that moved rigidly with it (lowest
    std of distance over the preceding *history_s*) are its partners. A
    fragment that starts within *max_gap_s* is joined to it when it appears
    where the partners' rigid motion carries the vanished point (a
    least-squares rigid fit of the partners between the two frames),
    within *gate_mm*; candidates are resolved by optimal assignment.

    Parameters
    ----------
    points_mm : ndarray of shape (n_frames, n_columns, 3)
    frags : Fragments
    rate_hz : float

    Returns
    -------
    track : ndarray of shape (n_fragments,) int
        Track index per fragment (tracks are numbered 0..n_tracks-1).
    """
    p = np.asarray(points_mm, dtype=float)
    n_frames = p.shape[0]
    nf = frags.n
    track = np.arange(nf)
    if nf == 0:
        return track
    max_gap = max(int(round(max_gap_s * rate_hz)), 1)
    hist = max(int(round(history_s * rate_hz)), 3)
    # Fragment id per frame, as a dense (n_frames, n_columns) map.
    idm = frags.id_map
    # For each fragment that ends before the trial end, its partners at the end.
    partners = _end_partners(p, frags, n_frames, hist, n_partners, partner_std_mm)
    starts_l, stops_l, cols_l = frags.start.tolist(), frags.stop.tolist(), frags.column.tolist()

    # Process fragment starts in time order; dormant = ended tracks awaiting a continuation.
    starts = np.argsort(frags.start, kind="stable")
    last_frag_of_track = {}
    dormant: dict[int, int] = {}   # track -> its last fragment
    by_start: dict[int, list[int]] = {}
    for k in starts:
        by_start.setdefault(int(frags.start[k]), []).append(int(k))
    end_at: dict[int, list[int]] = {}
    for k in range(nf):
        end_at.setdefault(int(frags.stop[k]), []).append(k)

    frag_track = track  # alias, updated in place
    # Map track -> list of fragments (to look up a partner track's position at t1).
    members: dict[int, list[int]] = {k: [k] for k in range(nf)}

    def pos_of_track(tr, t):
        for k in reversed(members[tr]):
            if starts_l[k] <= t < stops_l[k]:
                return p[t, cols_l[k]]
            if stops_l[k] <= t:
                break
        return None

    fits = _direct_fits(p, frags, partners, sorted(t for t in by_start if t > 0), max_gap, n_partners)

    for t1 in sorted(set(by_start) | set(end_at)):
        for k in end_at.get(t1, ()):
            dormant[int(frag_track[k])] = k
        new = by_start.get(t1, [])
        if not new or t1 == 0:
            continue
        cands = [tr for tr, k in dormant.items() if t1 - stops_l[k] + 1 <= max_gap and k in partners
                 and stops_l[k] <= t1]
        # expire old dormant tracks
        for tr in [tr for tr, k in dormant.items() if t1 - stops_l[k] + 1 > max_gap]:
            del dormant[tr]
        if not cands:
            continue
        pred = np.full((len(cands), 3), np.nan)
        tol = np.full(len(cands), gate_mm)
        # Where the partners at the end of each candidate are now (a partner that ended since
        # is followed along its track): fitted before the loop when every partner seen now
        # is still its own fragment; otherwise here, the candidates of this frame at once.
        src = dst = None
        fit_rows = []
        for i, tr in enumerate(cands):
            k = dormant[tr]
            row, gone = fits[k, t1]
            if gone is not None and not any(pos_of_track(int(frag_track[q]), t1) is not None for q in gone):
                if row >= 0:
                    pred[i] = fits.pred[row]
                    tol[i] = gate_mm + 2.0 * fits.rms[row] + partners[k][2]
                continue
            if src is None:
                src = np.full((len(cands), n_partners, 3), np.nan)
                dst = np.full((len(cands), n_partners, 3), np.nan)
            t0 = frags.stop[k] - 1
            n_ok = 0
            for q in partners[k][0]:
                xb = pos_of_track(int(frag_track[q]), t1)
                if xb is not None:
                    src[i, n_ok] = p[t0, frags.column[q]]
                    dst[i, n_ok] = xb
                    n_ok += 1
            if n_ok >= 3:
                fit_rows.append(i)
        if fit_rows:
            rows_f = np.array(fit_rows)
            r, t, s, rms = fit_transform(src[rows_f], dst[rows_f])
            ks = np.array([dormant[cands[i]] for i in fit_rows])
            last_pos = p[frags.stop[ks] - 1, frags.column[ks]]                      # (F, 3)
            fitted = ~np.isnan(rms)
            rows_ok = rows_f[fitted]
            pred[rows_ok] = apply_transform(r[fitted], t[fitted], s[fitted], last_pos[fitted][:, None])[:, 0]
            tol[rows_ok] = gate_mm + 2.0 * rms[fitted] + np.array([partners[k][2] for k in ks[fitted]])
        newpos = p[t1, [cols_l[g] for g in new]]
        cost = np.linalg.norm(newpos[:, None] - pred[None], axis=-1)
        cost = np.where(np.isnan(cost) | (cost > tol[None]), 1e9, cost)
        if not (cost < 1e9).any():
            continue
        rows, cols = linear_sum_assignment(cost)
        for g_i, c_i in zip(rows, cols):
            if cost[g_i, c_i] >= 1e9:
                continue
            g = new[g_i]
            tr = cands[c_i]
            old = int(frag_track[g])
            frag_track[g] = tr
            members[tr].append(g)
            members.pop(old, None)
            del dormant[tr]
    # Renumber tracks 0..n-1 in order of first appearance.
    _, inv = np.unique(frag_track, return_inverse=True)
    return inv


def tracks_points(points_mm: np.ndarray, frags: Fragments, track: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Assemble stitched tracks into an array.

    Returns
    -------
    track_points : ndarray of shape (n_frames, n_tracks, 3)
    track_id_map : ndarray of shape (n_frames, n_columns) int
        Track of every sample, -1 where missing.
    """
    p = np.asarray(points_mm, dtype=float)
    n_tracks = int(track.max()) + 1 if track.size else 0
    if n_tracks == 0:
        return np.full((p.shape[0], 0, 3), np.nan), np.full(frags.id_map.shape, -1)
    tmap = np.where(frags.id_map >= 0, track[np.maximum(frags.id_map, 0)], -1)
    out = np.full((p.shape[0], n_tracks, 3), np.nan)
    f, c = np.nonzero(tmap >= 0)
    out.reshape(-1, 3)[f * n_tracks + tmap[f, c]] = take_points(p, f, c)      # out[f, tmap[f, c]] = p[f, c]
    return out, tmap


def _runs(ms_, link_mm, min_mean_mm):
    """Runs along each row of sorted mean distances ms_ (NaN or inf: no link): neighbours
    under link_mm apart, over min_mean_mm.  Returns (row, first index, length) per run."""
    with np.errstate(invalid="ignore"):
        link = (np.diff(ms_, axis=1) < link_mm) & (ms_[:, 1:] > min_mean_mm)
    pad = np.zeros((ms_.shape[0], 1), dtype=bool)
    edge = np.diff(np.concatenate([pad, link, pad], axis=1).astype(np.int8), axis=1)
    r0, a = np.nonzero(edge == 1)
    _, b = np.nonzero(edge == -1)
    return r0, a, b - a + 1


def _near_equal_groups(count, mean_d, need, *, max_mean_mm=800.0, link_mm=3.0, min_mean_mm=20.0,
                       max_size=12, tight_mm=0.05):
    """Candidate groups of computed_tracks' axes test, every common point at once.

    For each track o (the common point), its candidates are the tracks seen with it in at
    least ``need`` sampled frames at a mean distance under max_mean_mm (count, mean_d: (n,
    n); mean_d inf where never seen together).  Sorted by mean distance, runs of at least
    three neighbours linked by means under link_mm apart (and over min_mean_mm) are the
    groups; a long run (over max_size) is surface points, not axes, but runs linked by
    under tight_mm inside it are groups (axes among markers at similar distances).  A group needs a member
    that shares sampled frames with two others (fragments of one marker, one after the
    other, never do).

    Yields (o, members, size) per common point with a group: members (G, max_size) int,
    the tracks of each group (the first size (G,) of each row; the rest padding)."""
    n = count.shape[0]
    near = mean_d < max_mean_mm
    cand = (count >= need) & near
    np.fill_diagonal(cand, False)
    rows = np.flatnonzero((near.sum(axis=1) >= 3) & (cand.sum(axis=1) >= 3))
    if rows.size == 0:
        return
    mu = np.where(cand[rows], mean_d[rows], np.inf)
    order = np.argsort(mu, axis=1, kind="stable")
    ms_ = np.take_along_axis(mu, order, axis=1)
    r0, a, size = _runs(ms_, link_mm, min_mean_mm)
    long_ = np.flatnonzero(size > max_size)
    if long_.size:
        # A run too long for axes at link_mm may hide a group at one exact distance among
        # markers at nearly the same distance (a femur's axis ends, 433 mm from its origin,
        # among the dozens of points 400-450 mm from a knee): runs linked at tight_mm
        # inside it are groups too.
        pos = np.arange(ms_.shape[1])
        inside = (pos >= a[long_, None]) & (pos < (a + size)[long_, None])
        lr, ea, esz = _runs(np.where(inside, ms_[r0[long_]], np.nan), tight_mm, min_mean_mm)
        r0, a, size = np.concatenate([r0, r0[long_][lr]]), np.concatenate([a, ea]), np.concatenate([size, esz])
        by_row = np.argsort(r0, kind="stable")
        r0, a, size = r0[by_row], a[by_row], size[by_row]
    ok = (size >= 3) & (size <= max_size)
    r0, a, size = r0[ok], a[ok], size[ok]
    if r0.size == 0:
        return
    slot = np.arange(max_size)
    inside = slot[None] < size[:, None]                                        # (G, max_size)
    members = np.where(inside, order[r0[:, None], np.minimum(a[:, None] + slot, n - 1)], 0)
    co = (count[members[:, :, None], members[:, None, :]] > 0) & inside[:, :, None] & inside[:, None, :]
    co[:, slot, slot] = False
    keep = (co.sum(axis=2) >= 2).any(axis=1)
    r0, size, members = r0[keep], size[keep], members[keep]
    bounds = np.flatnonzero(np.diff(r0)) + 1                                 # r0 ascends
    for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, r0.size]):
        yield int(rows[r0[lo]]), members[lo:hi], size[lo:hi]


#: A pair of tracks is exact (see computed_tracks) only when its distance std is also below
#: this fraction of the smaller of the two tracks' position stds (the larger of x, y, z).
_EXACT_MOTION_RATIO = 0.2

#: Frames on which computed_tracks screens a group's equal distances before all of them.
_SCREEN_FRAMES = 24

#: Groups computed_tracks screens at once (temporaries of a few MB).
_SCREEN_BATCH_GROUPS = 256


def _equal_distance_ends(q, o, ro, members, size, strict_mm):
    """The members of each group at equal distances from o in every frame of ro.

    Two members' distances from o are equal when their difference has a nanmean under
    0.1 mm and a nanstd under strict_mm over the frames of ro where both are seen; a member
    counts when it equals two others.  The pairs are screened on a few frames first: a pair
    whose distances differ by tau or more in any frame fails over the frames they share
    (N <= ro.size of them), since one such frame alone makes |mean| >= 0.1 or std >=
    strict_mm (std >= |x_f - mean| / sqrt(N)); only the pairs left are measured on every
    frame.

    q : (f, n, 3) sampled frames; members, size : from _near_equal_groups.
    Returns a list of (ends (k,) track indices, k >= 3, and their distances from o (ro.size,
    k)), one per group with three or more such members."""
    g_n, width = members.shape
    slot = np.arange(width)
    inside = slot[None] < size[:, None]                                         # (G, S)
    cols = np.unique(members[inside])
    loc = np.searchsorted(cols, members)                                        # (G, S); padding: any
    probe = np.unique(np.linspace(0, ro.size - 1, min(ro.size, _SCREEN_FRAMES)).round().astype(int))
    rp = ro[probe]
    dp = np.linalg.norm(q[np.ix_(rp, cols)] - q[rp, o][:, None], axis=-1)      # (F, C)
    tau = (0.1 + strict_mm * np.sqrt(ro.size)) * (1.0 + 1e-9)
    sub = dp[:, loc]                                                            # (F, G, S)
    with np.errstate(invalid="ignore"):
        off = (np.abs(sub[:, :, :, None] - sub[:, :, None, :]) >= tau).any(axis=0)   # (G, S, S)
    possible = ~off & inside[:, :, None] & inside[:, None, :]
    possible[:, slot, slot] = False
    groups_ok = ((possible.sum(axis=2) >= 2).sum(axis=1) >= 3)                 # 3 members, 2 equals each
    if not groups_ok.any():
        return []
    g, x, y = np.nonzero(possible & np.triu(np.ones((width, width), dtype=bool), 1)[None]
                         & groups_ok[:, None, None])
    cx, cy = loc[g, x], loc[g, y]
    dd = np.full((ro.size, cols.size), np.nan)
    need = np.unique(np.concatenate([cx, cy]))
    dd[:, need] = np.linalg.norm(q[np.ix_(ro, cols[need])] - q[ro, o][:, None], axis=-1)
    mu_d, sd_d, _ = nan_mean_std(dd[:, cx] - dd[:, cy], axis=0)
    with np.errstate(invalid="ignore"):
        same = (sd_d < strict_mm) & (np.abs(mu_d) < 0.1)
    n_same = np.ones((g_n, width), dtype=np.intp)                              # itself
    np.add.at(n_same, (g[same], x[same]), 1)
    np.add.at(n_same, (g[same], y[same]), 1)
    out = []
    for gi in np.flatnonzero(groups_ok):
        mem = np.flatnonzero(inside[gi] & (n_same[gi] >= 3))
        if mem.size >= 3:
            out.append((cols[loc[gi, mem]], dd[:, loc[gi, mem]]))
    return out


def _screen_equal_distances(q, seen, items, strict_mm):
    """Which common points of :func:`_near_equal_groups` may have a group that
    :func:`_equal_distance_ends` finds: its screen (three members whose distances from o
    each differ from two others' by under tau in every probe frame) for all of them at once.

    q : (f, n, 3) sampled frames; seen : (f, n) bool; items : list of (o, members, size).
    Returns (len(items),) bool; False only where _equal_distance_ends would return nothing
    (its screen alone rejects every group), so that it need not be called.
    """
    if not items:
        return np.zeros(0, dtype=bool)
    width = items[0][1].shape[1]
    os_ = np.concatenate([np.full(len(sz), o) for o, _, sz in items])           # (G,)
    members = np.concatenate([m for _, m, _ in items])                          # (G, S)
    size = np.concatenate([sz for _, _, sz in items])
    owner = np.concatenate([np.full(len(sz), i) for i, (_, _, sz) in enumerate(items)])
    # Probe frames as linspace over the frames where o is seen (the rounding may repeat a
    # probe frame where _equal_distance_ends' unique does not: harmless).
    sv = seen[:, [o for o, _, _ in items]].T                                    # (I, f)
    n_ro = sv.sum(axis=1)
    unseen = n_ro == 0                        # (cannot happen: o has candidates seen with it)
    n_pr = np.minimum(n_ro, _SCREEN_FRAMES)
    k = np.arange(_SCREEN_FRAMES)[None]
    step = (n_ro - 1) / np.maximum(n_pr - 1, 1)
    last = np.maximum(n_ro - 1, 0)[:, None]
    pos = np.where(k < n_pr[:, None] - 1, np.minimum((k * step[:, None]).round(), last), last).astype(int)
    _, seen_f = np.nonzero(sv)                                                  # by item, then frame
    first = np.concatenate([[0], np.cumsum(n_ro)[:-1]])
    rp_items = seen_f[np.minimum(first[:, None] + pos, max(seen_f.size - 1, 0))] if seen_f.size else \
        np.zeros(pos.shape, dtype=int)
    rp = rp_items[owner]                                                        # (G, F)
    tau = ((0.1 + strict_mm * np.sqrt(n_ro)) * (1.0 + 1e-9))[owner]
    dp = np.linalg.norm(take_points(q, rp[:, :, None], members[:, None, :])
                        - take_points(q, rp, os_[:, None])[:, :, None], axis=-1)              # (G, F, S)
    slot = np.arange(width)
    inside = slot[None] < size[:, None]
    with np.errstate(invalid="ignore"):
        off = (np.abs(dp[:, :, :, None] - dp[:, :, None, :]) >= tau[:, None, None, None]).any(axis=1)   # (G, S, S)
    possible = ~off & inside[:, :, None] & inside[:, None, :]
    possible[:, slot, slot] = False
    group_ok = (possible.sum(axis=2) >= 2).sum(axis=1) >= 3
    out = np.zeros(len(items), dtype=bool)
    out[owner[group_ok]] = True
    out[unseen] = True
    return out


@quiet_nan
def computed_tracks(track_points_mm: np.ndarray, *, std_mm: float = 0.05, min_count: int = 20,
                    max_samples: int = 150, body_radius_mm: float = 1500.0, body_min_points: int = 8,
                    exact_pairs: bool = True, split_bodies: bool = True) -> np.ndarray:
    """Flag tracks that are not measured markers.

    Files exported from modelling software mix other things in with the
    markers, and the labeler sees no names:

    - **computed points** (bone surfaces, joint centres, segment axes) keep
      their distances to the points they were computed with *exactly*
      (distance std of a few hundredths of a mm). Measured markers never do
      among themselves, not even on one rigid cluster plate (camera noise
      gives a tenth of a mm or more). Two kinds are told apart:

      * a point exactly rigid with four or more non-coincident points that
        are exactly rigid with each other belongs to a computed group (a
        bone surface) and is flagged (rigid marker plates have three or four
        markers and, over a short fragment, can look nearly exact);
      * a lone exact pair is a marker and a point computed at a fixed offset
        from it (a joint centre, a segment origin): such points lie inside
        the body, so the member nearer the body's centre is flagged.

    - **non-positions** stored as points (angles, forces, moments, powers)
      sit away from the body: a track farther than *body_radius_mm* from the
      body's centre (the per-frame median of all tracks) in most of its
      frames is flagged, unless it has a body of its own there: at least
      *body_min_points* other points within two thirds of *body_radius_mm*
      (a second subject in the capture volume, off to one side of the
      median of all points).

    Parameters
    ----------
    track_points_mm : ndarray of shape (n_frames, n_tracks, 3)
    std_mm : float
    min_count : int
    max_samples : int
        Frames used (evenly spaced over the frames with data).
    body_radius_mm : float
    body_min_points : int
        A far point with this many points within two thirds of *body_radius_mm*
        is on a body of its own; groups of this many tracks that keep their
        distances to each other (:func:`body_labels`) are bodies.
    exact_pairs : bool, default=True
        Apply the rules that rest on a pair's exactness alone (the group rule and the
        lone exact pairs). False keeps the points far from the body and the axis ends:
        for a subject who stands still, whose markers keep their distances as exactly
        as computed points do over short fragments (see
        :func:`kdlabel.engine.labeler.label_trial`).
    split_bodies : bool, default=True
        When there are several bodies (people captured together), apply the
        rules to each body's tracks alone (its own centre, its own frames), and
        to all tracks for those on no body.

    Returns
    -------
    ndarray of shape (n_tracks,) bool
    """
    p = np.asarray(track_points_mm, dtype=float)
    n = p.shape[1]
    flagged = np.zeros(n, dtype=bool)
    if n < 2:
        return flagged
    rows = np.flatnonzero((~np.isnan(p[..., 0])).sum(1) >= 2)
    if rows.size == 0:
        return flagged
    if rows.size > max_samples:
        rows = rows[np.linspace(0, rows.size - 1, max_samples).round().astype(int)]
    q = p[rows]
    with np.errstate(invalid="ignore"):
        centre = nanmedian(q, axis=1)[:, None]
        seen = ~np.isnan(q[..., 0])
        dist_c = np.linalg.norm(q - centre, axis=-1)
        far = dist_c > body_radius_mm
        frac_far = np.where(seen.sum(0) > 0, (far & seen).sum(0) / np.maximum(seen.sum(0), 1), 0.0)
    for j in np.flatnonzero(frac_far > 0.5):
        # A second subject in the capture volume is far from the median of all points too,
        # but has a body of points around it; a non-position, a prop's or a lab object's
        # marker has few.
        fr = np.flatnonzero(far[:, j] & seen[:, j])
        with np.errstate(invalid="ignore"):
            n_near = (np.linalg.norm(q[fr] - q[fr, j][:, None], axis=-1) < body_radius_mm / 1.5).sum(1) - 1
        frac_far[j] = np.count_nonzero(n_near < body_min_points) / max(int(seen[:, j].sum()), 1)
    flagged |= frac_far > 0.5
    st = DistanceStats(n).update(q)
    sd = st.std(min_count=min(min_count, max(2, rows.size // 2)))
    mean = st.mean()
    np.fill_diagonal(sd, np.inf)
    groups = _bodies(sd, mean, body_min_points) if split_bodies else []
    if groups:
        # Several people captured together: the rules below speak of one body (its centre, the
        # frames it is seen in). Each body is looked at alone, as its own file would be; the
        # points on no body as they are among all.
        kw = dict(std_mm=std_mm, min_count=min_count, max_samples=max_samples, body_radius_mm=body_radius_mm,
                  body_min_points=body_min_points, exact_pairs=exact_pairs, split_bodies=False)
        out = computed_tracks(p, **kw)
        for members in groups:
            out[members] = computed_tracks(p[:, members], **kw)
        return out
    # Exact only relative to how much the two points move: markers that stand still (feet on
    # the floor through a lift, a static trial's heel) keep their distances to camera noise,
    # as their positions do (distance std 0.4-1.8 times the position's); points computed from
    # markers keep them far better than they move (at most 0.023 times, static trials too).
    with np.errstate(invalid="ignore"):
        motion = np.nanmax(np.nanstd(q, axis=0), axis=1)                      # (n,) mm
    moving = np.minimum.outer(motion, motion) * _EXACT_MOTION_RATIO
    sd_moving = np.where(sd < np.nan_to_num(moving, nan=0.0), sd, np.inf)
    exact = np.where(np.isnan(sd), False, sd_moving < std_mm)
    # Points computed by a model from one marker, or as a frame's axes, are exact to rounding;
    # the rules that single out individual points ask for that (rigid plates come close to
    # std_mm over short fragments, never this close).
    strict_mm = std_mm / 4.0
    strict = np.where(np.isnan(sd), False, sd_moving < strict_mm)
    apart = np.where(np.isnan(mean), False, mean > 5.0)
    # Groups of at least five: rigid marker clusters (plates of three or four markers) can come
    # close to exact over short fragments; computed bone surfaces come by the dozen.
    if exact_pairs:
        for j in np.flatnonzero(exact.sum(1) >= 4):
            nb = np.flatnonzero(exact[j] & apart[j])
            if nb.size >= 4 and (exact[np.ix_(nb, nb)] & apart[np.ix_(nb, nb)]).sum() >= 6:
                flagged[j] = True
        # A point exact with three points of such a group, themselves exact with each other,
        # is one more of them, though it misses the fourth (a foot model's toe point at 0.044
        # mm from one of its five, 0.03 from the others): a measured marker is never that
        # rigid with points computed from other markers.
        _join_flagged(exact, apart, flagged)
    # Segment axes: three or more points at *identical* distances from a common point at every
    # frame are the ends of a computed frame's axes (a segment's anterior, lateral and proximal
    # axis points around its origin). Two alone may be markers with the common point computed
    # between them (a wrist centre between two styloid markers): those are left alone.
    # Every sampled frame counts, and a candidate needs to be seen with o in a twentieth of
    # them (at most min_count): trials may come cut into half-second fragments, and the
    # equal-distance test is exact, so that few frames do.
    need = min(min_count, max(2, q.shape[0] // 20))
    mean_d = np.where(np.isnan(mean), np.inf, mean)
    items = list(_near_equal_groups(st.count_, mean_d, need))

    def unflagged_groups(o, members, size):
        if flagged[o]:
            # A group of flagged points around a flagged one can flag nothing new.
            inside = np.arange(members.shape[1])[None] < size[:, None]
            new = (~flagged[members] & inside).any(axis=1)
            return members[new], size[new]
        return members, size

    # The screen of _equal_distance_ends, made for the next items at once (most common
    # points have no group that passes it). Flags only grow, so an item screened with the
    # groups it has now is screened with a superset of those it has when its turn comes:
    # a rejection then still holds.
    may: dict[int, bool] = {}
    for i, (o, members, size) in enumerate(items):
        members, size = unflagged_groups(o, members, size)
        if size.size == 0:
            continue
        if i not in may:
            batch, n_groups = [], 0
            for j in range(i, len(items)):
                if n_groups >= _SCREEN_BATCH_GROUPS:
                    break
                mj, sj = (members, size) if j == i else unflagged_groups(*items[j])
                if sj.size:
                    batch.append((j, (items[j][0], mj, sj)))
                    n_groups += sj.size
            may.update(zip([j for j, _ in batch],
                           _screen_equal_distances(q, seen, [it for _, it in batch], strict_mm).tolist()))
        if not may.get(i, True):
            continue
        ro = np.flatnonzero(seen[:, o])
        for ends, d_ends in _equal_distance_ends(q, o, ro, members, size, strict_mm):
            flagged[ends] = True
            # Ends of orthonormal axes (pairwise sqrt(2) times as far apart as from the
            # common point, in every frame): the common point is the computed frame's
            # origin. Some exports scale a frame's axes from frame to frame, so the test
            # is per frame, not on mean distances.
            qe = q[np.ix_(ro, ends)]
            radius = np.nanmean(d_ends, axis=1)                                  # (f,)
            pair = np.linalg.norm(qe[:, :, None] - qe[:, None], axis=-1)         # (f, k, k)
            with np.errstate(invalid="ignore"):
                dev = np.nanmax(np.abs(pair - np.sqrt(2.0) * radius[:, None, None]), axis=0)
            square = np.where(np.isnan(dev), False, dev < 0.5)
            np.fill_diagonal(square, False)
            if square.sum() >= 2:
                flagged[o] = True
    # Lone exact pairs: a marker and a point computed at a fixed offset from it. Such points
    # (joint centres, segment origins) lie inside the body, the marker on the skin: the member
    # nearer the body's centre (median of the remaining tracks) is the computed one.
    # Both members are compared over the frames where both are seen: tracks may be fragments
    # of different spans, and a knee marker over a stance phase can be nearer the body's
    # centre than its joint centre over a swing.
    # (Flags only get set in the loop: the pairs it can look at are among those unflagged now.)
    if not exact_pairs:
        return flagged
    pairs = strict & apart & ~flagged[None] & ~flagged[:, None]
    pairs = np.triu(pairs, 1)
    rows_j = np.flatnonzero(pairs.any(axis=1))
    if rows_j.size == 0:
        # The rules since may have flagged a group's points (axis ends) after the join above.
        _join_flagged(exact, apart, flagged)
        return flagged
    with np.errstate(invalid="ignore"):
        body = nanmedian(np.where(flagged[None, :, None], np.nan, q), axis=1)[:, None]
        inner = np.linalg.norm(q - body, axis=-1)                               # (f, n)
    near = np.where(np.isnan(mean), np.inf, mean)
    for j in rows_j:
        if flagged[j]:
            continue
        for k in np.flatnonzero(strict[j] & apart[j] & ~flagged):
            if k <= j or flagged[j] or flagged[k]:
                continue
            both = seen[:, j] & seen[:, k]
            if not both.any():
                continue
            dj, dk = np.median(inner[both, j]), np.median(inner[both, k])
            if near[j, k] < 30.0:
                # A few mm apart: the body's centre cannot tell; the segment's can. Its centre
                # from the nearest tracks that are neither flagged nor exact with either member
                # (the computed point's own axis ends, unflagged, would pull it their way).
                others = [t for t in np.argsort(near[j]) if t not in (j, k) and not flagged[t]
                          and not exact[j, t] and not exact[k, t]][:6]
                if len(others) >= 3:
                    with np.errstate(invalid="ignore"):
                        c_loc = np.nanmean(q[both][:, others], axis=1)
                        dj = np.nanmedian(np.linalg.norm(q[both, j] - c_loc, axis=-1))
                        dk = np.nanmedian(np.linalg.norm(q[both, k] - c_loc, axis=-1))
            if np.isfinite(dj) and np.isfinite(dk):
                flagged[j if dj < dk else k] = True
    # Once more, with the points flagged since (a piece of a foot model's toe point exact with
    # three of its points that only the axis and pair rules flag: cmu_16_07 fragmented).
    _join_flagged(exact, apart, flagged)
    return flagged


#: Two points are on one body when their distance keeps within this std and this mean
#: (mm): every marker has such a neighbour on its own body, none on another person's.
_BODY_STD_MM, _BODY_REACH_MM = 100.0, 600.0


def body_labels(sd, mean, *, std_mm: float = _BODY_STD_MM, reach_mm: float = _BODY_REACH_MM) -> np.ndarray:
    """(n,) int: the body of every track, numbered by size (0 = the largest).

    Two tracks are on one body when they keep their distance within *std_mm* (std) and
    stay within *reach_mm* of each other (mean): every marker has such a neighbour on its
    own body, segment to segment through the joints, and none on a second person who moves
    on their own a metre away. Bodies are the connected groups of that relation.

    Parameters
    ----------
    sd, mean : ndarray of shape (n, n)
        Distance std and mean of every pair of tracks, mm (NaN: never seen together).
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    with np.errstate(invalid="ignore"):
        link = (sd <= std_mm) & (mean <= reach_mm)
    _, lab = connected_components(csr_matrix(link), directed=False)
    order = np.argsort(-np.bincount(lab), kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return rank[lab]


def _bodies(sd, mean, min_points: int) -> list[np.ndarray]:
    """The tracks of each body (:func:`body_labels`) of at least *min_points* tracks, when
    there are several (two people captured together); [] otherwise."""
    lab = body_labels(sd, mean)
    groups = [np.flatnonzero(lab == g) for g in np.flatnonzero(np.bincount(lab) >= min_points)]
    return groups if len(groups) >= 2 else []


def _join_flagged(exact, apart, flagged) -> None:
    """Flag, in place, every point exact with three flagged points, two pairs of which are
    exact with each other (points of one computed group: the third pair may miss by a
    hair, 0.041 mm against 0.04 on cmu_16_07's right foot model)."""
    if not flagged.any():
        return
    for j in np.flatnonzero(~flagged & ((exact & flagged[None]).sum(1) >= 3)):
        nb = np.flatnonzero(exact[j] & apart[j] & flagged)
        if nb.size >= 3 and (exact[np.ix_(nb, nb)] & apart[np.ix_(nb, nb)]).sum() >= 4:
            flagged[j] = True
