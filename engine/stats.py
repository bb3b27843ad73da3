"""Calibration statistics: the std over time of every pairwise marker distance.

The distance between two markers on one rigid segment stays constant, so
the std of that distance over a calibration window is the signal the
spectral clustering works on (Huang & Xia, §3.1). Real trajectories have
gaps and exist only in part of the window, so every statistic here is
computed over the frames where *both* markers are present, and comes with
the number of such frames.
"""

from __future__ import annotations

import heapq

import numpy as np
from scipy.spatial.distance import pdist

from ._util import missing_points

__all__ = ["DistanceStats", "distance_std", "pairwise_distances"]


def pairwise_distances(points_mm: np.ndarray) -> np.ndarray:
    """Pairwise Euclidean distances.

    Parameters
    ----------
    points_mm : ndarray of shape (..., n, 3)
        NaN = missing.

    Returns
    -------
    ndarray of shape (..., n, n)
        NaN where either point is missing.
    """
    p = np.asarray(points_mm, dtype=float)
    # Coordinate by coordinate: no (..., n, n, 3) array (twice as fast).
    out = None
    for k in range(3):
        x = p[..., k]
        d = x[..., :, None] - x[..., None, :]
        d *= d
        out = d if out is None else out + d
    return np.sqrt(out)


class DistanceStats:
    """Running mean/std of all pairwise distances between *n* tracks.

    Robust to gaps: a pair is updated only in frames where both tracks
    are present. Sums are kept relative to a per-pair shift (the first
    distance seen) so that the variance does not suffer from cancellation.

    Parameters
    ----------
    n_tracks : int
        Number of tracks (point columns).

    Attributes
    ----------
    count_ : ndarray of shape (n_tracks, n_tracks)
        Frames in which both tracks were present.
    """

    def __init__(self, n_tracks: int):
        if n_tracks < 0:
            raise ValueError(f"n_tracks must be >= 0, got {n_tracks}")
        n = int(n_tracks)
        self.n_tracks = n
        self.count_ = np.zeros((n, n), dtype=np.int64)
        self._shift = np.full((n, n), np.nan)
        self._s1 = np.zeros((n, n))
        self._s2 = np.zeros((n, n))

    def update(self, points_mm: np.ndarray) -> "DistanceStats":
        """Add frames.

        Parameters
        ----------
        points_mm : ndarray of shape (n_tracks, 3) or (n_frames, n_tracks, 3)
            NaN = missing.
        """
        p = np.asarray(points_mm, dtype=float)
        if p.ndim == 2:
            p = p[None]
        if p.ndim != 3 or p.shape[1:] != (self.n_tracks, 3):
            raise ValueError(f"points_mm: expected shape (n_frames, {self.n_tracks}, 3) or "
                             f"({self.n_tracks}, 3), got {np.shape(points_mm)}")
        n = self.n_tracks
        seen = ~missing_points(p)                                          # (f, n)
        n_seen = seen.sum(axis=1)
        if p.shape[0] and (n > 64 or float(np.mean(n_seen)) < 0.3 * n):
            # Many tracks, or sparse frames (a trial cut into fragments: hundreds of columns,
            # a few dozen present at a time): the dense (frames, n, n, 3) arrays below would
            # cost tens of times more.  A few dozen at a time: the pairs present in each
            # frame; more: tracks packed into lanes.
            if n_seen.max() <= self._SPARSE_MAX_PRESENT:
                self._update_sparse(p, seen, n_seen, np.flatnonzero(n_seen > 0))
            else:
                self._update_lanes(p, seen)
            return self
        # Chunks of frames small enough that the (chunk, n, n, 3) difference array stays
        # around 40 MB, whatever the number of tracks.
        chunk = int(max(1, min(256, 5_000_000 // max(n * n, 1))))
        for start in range(0, p.shape[0], chunk):
            d = pairwise_distances(p[start:start + chunk])
            ok = ~np.isnan(d)
            fresh = np.isnan(self._shift) & ok.any(axis=0)
            if fresh.any():
                first = np.argmax(ok, axis=0)
                vals = np.take_along_axis(d, first[None], axis=0)[0]
                self._shift[fresh] = vals[fresh]
            x = np.where(ok, d - self._shift, 0.0)
            self._s1 += x.sum(axis=0)
            self._s2 += (x * x).sum(axis=0)
            self.count_ += ok.sum(axis=0)
        return self

    def _update_lanes(self, p, seen):
        """Add the frames of p, tracks packed into *lanes* (many tracks, or a trial cut into
        fragments: hundreds of columns, a few dozen present at a time).

        A lane holds tracks whose spans (first to last frame present) do not overlap, one
        after the other, so that there are about as many lanes as tracks present at a time
        (greedy interval partitioning).  Frame by frame, the distances of every pair of lanes
        are summed into per-lane-pair accumulators (condensed, upper triangle); while
        neither lane changes track, the pair of tracks does not change either.  When a lane
        changes track, the sums of its pairs are handed to their pair of tracks and its
        accumulators start afresh.  A pair of tracks shares one such stretch at most, so
        every pair's sums come from one hand-over per update; per frame the cost is that of
        one ``pdist`` of the lanes (about 10x less than gathering the pairs present in every
        frame on 300 frames of 660 fragment columns)."""
        n = self.n_tracks
        f_n = p.shape[0]
        ii = np.arange(n)
        diag = seen.sum(axis=0)
        self.count_[ii, ii] += diag
        self._shift[ii[diag > 0], ii[diag > 0]] = 0.0
        cols = np.flatnonzero(diag > 0)
        if cols.size < 2:
            return
        first = np.argmax(seen[:, cols], axis=0)
        last = f_n - 1 - np.argmax(seen[::-1, cols], axis=0)
        # Greedy interval partitioning, tracks in order of their first frame.
        lane_end: list = []                       # heap of (last frame, lane)
        lane_of = np.empty(cols.size, dtype=np.intp)
        n_lanes = 0
        for i in np.argsort(first, kind="stable"):
            if lane_end and lane_end[0][0] < first[i]:
                _, lane = heapq.heapreplace(lane_end, (int(last[i]), lane_end[0][1]))
            else:
                lane = n_lanes
                n_lanes += 1
                heapq.heappush(lane_end, (int(last[i]), lane))
            lane_of[i] = lane
        if n_lanes < 2:
            return
        colmap = np.full((f_n, n_lanes), -1, dtype=np.intp)        # track in each lane, per frame
        for i in range(cols.size):
            colmap[first[i]:last[i] + 1, lane_of[i]] = cols[i]
        q = np.where((colmap >= 0)[..., None], p[np.arange(f_n)[:, None], np.maximum(colmap, 0)], np.nan)
        n_pairs = n_lanes * (n_lanes - 1) // 2
        la, lb = np.triu_indices(n_lanes, 1)
        # cidx[l, m]: condensed index of lanes l != m.
        cidx = np.full((n_lanes, n_lanes), -1, dtype=np.intp)
        cidx[la, lb] = np.arange(n_pairs)
        cidx[lb, la] = cidx[la, lb]
        a1 = np.zeros(n_pairs)
        a2 = np.zeros(n_pairs)
        ac = np.zeros(n_pairs, dtype=np.int64)
        sh = np.full(n_pairs, np.nan)
        s1, s2, cnt, shift = self._s1, self._s2, self.count_, self._shift

        def hand_over(idx, lanes_cols):
            idx = idx[ac[idx] > 0]
            if idx.size == 0:
                return
            ca, cb = lanes_cols[la[idx]], lanes_cols[lb[idx]]
            c = ac[idx]
            old = shift[ca, cb]
            delta = np.where(np.isnan(old), 0.0, sh[idx] - old)
            base = np.where(np.isnan(old), sh[idx], old)
            add1 = a1[idx] + c * delta
            add2 = a2[idx] + 2.0 * delta * a1[idx] + c * delta * delta
            for x, y in ((ca, cb), (cb, ca)):
                s1[x, y] += add1
                s2[x, y] += add2
                cnt[x, y] += c
                shift[x, y] = base
            a1[idx] = 0.0
            a2[idx] = 0.0
            ac[idx] = 0
            sh[idx] = np.nan

        switch = np.zeros((f_n, n_lanes), dtype=bool)
        switch[1:] = colmap[1:] != colmap[:-1]
        for f in range(f_n):
            sw = np.flatnonzero(switch[f])
            if sw.size:
                rows = cidx[sw]
                hand_over(np.unique(rows[rows >= 0]), colmap[f - 1])
            d = pdist(q[f])
            fresh = np.isnan(sh)
            fresh &= ~np.isnan(d)
            sh[fresh] = d[fresh]
            d -= sh
            ok = ~np.isnan(d)
            np.nan_to_num(d, copy=False, nan=0.0)
            a1 += d
            d *= d
            a2 += d
            ac += ok
        hand_over(np.arange(n_pairs), colmap[f_n - 1])

    #: Most tracks present in a frame for the sparse update (more: lanes, which cost
    #: 3-4x less from about a hundred at a time on, and 2x more with 40).
    _SPARSE_MAX_PRESENT = 64

    #: Pairs per batch of the sparse update (a few tens of MB of temporaries).
    _SPARSE_BATCH_PAIRS = 1_000_000

    def _update_sparse(self, p, seen, n_seen, frames):
        """Add the frames ``frames`` of p, only the pairs present in each (a trial cut into
        fragments: hundreds of columns, a few dozen present at a time).

        Frames with the same number of present tracks are stacked, so that every pair of
        every frame is one element of flat arrays; the sums go in with ``bincount`` (no
        per-frame fancy indexing: 1.3-1.8x faster than frame by frame on 300 frames of 80-345
        columns)."""
        n = self.n_tracks
        if frames.size == 0:
            return
        # A present track is seen with itself, at distance 0.
        diag = seen[frames].sum(axis=0)
        ii = np.arange(n)
        self.count_[ii, ii] += diag
        self._shift[ii[diag > 0], ii[diag > 0]] = 0.0
        ks = n_seen[frames]
        frames = frames[ks >= 2]
        ks = ks[ks >= 2]
        if frames.size == 0:
            return
        keys_all, d_all = [], []
        for k in np.unique(ks):
            fk = frames[ks == k]
            a, b = np.triu_indices(int(k), 1)
            step = max(1, self._SPARSE_BATCH_PAIRS // a.size)
            for s0 in range(0, fk.size, step):
                fb = fk[s0:s0 + step]
                cols = np.nonzero(seen[fb])[1].reshape(fb.size, int(k))       # (F, k), ascending
                ia, ib = cols[:, a], cols[:, b]                              # (F, P)
                q = p[fb[:, None], cols]                                     # (F, k, 3)
                d2 = None
                for c in range(3):
                    x = q[..., c]
                    dx = x[:, a] - x[:, b]                                   # (F, P)
                    dx *= dx
                    d2 = dx if d2 is None else d2 + dx
                keys_all.append((ia * n + ib).ravel())
                d_all.append(np.sqrt(d2).ravel())
        keys = np.concatenate(keys_all)
        d = np.concatenate(d_all)
        shift = self._shift.ravel()          # a view: (n, n) is contiguous
        fresh = np.isnan(shift[keys])
        if fresh.any():
            # Any distance of the pair serves as its shift (it only keeps the sums small).
            shift[keys[fresh]] = d[fresh]
        x = d - shift[keys]
        m = n * n
        s1 = np.bincount(keys, weights=x, minlength=m).reshape(n, n)
        s2 = np.bincount(keys, weights=x * x, minlength=m).reshape(n, n)
        c = np.bincount(keys, minlength=m).reshape(n, n)
        self._s1 += s1 + s1.T
        self._s2 += s2 + s2.T
        self.count_ += c + c.T
        # Keep the shift symmetric.
        upd = c > 0
        self._shift.T[upd] = self._shift[upd]

    def mean(self) -> np.ndarray:
        """Mean distance per pair, shape (n_tracks, n_tracks); NaN where never seen together."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.count_ > 0, self._shift + self._s1 / self.count_, np.nan)

    def std(self, *, min_count: int = 2) -> np.ndarray:
        """Std of distance per pair, shape (n_tracks, n_tracks).

        NaN where the pair was seen together in fewer than *min_count*
        frames; 0 on the diagonal.
        """
        c = self.count_.astype(float)
        with np.errstate(invalid="ignore", divide="ignore"):
            m1 = self._s1 / c
            var = np.maximum(self._s2 / c - m1 * m1, 0.0)
        s = np.where(self.count_ >= max(min_count, 1), np.sqrt(var), np.nan)
        np.fill_diagonal(s, 0.0)
        return s


def distance_std(points_mm: np.ndarray, *, min_count: int = 2, max_samples: int | None = None):
    """Std over time of every pairwise distance, robust to gaps.

    Parameters
    ----------
    points_mm : ndarray of shape (n_frames, n_tracks, 3)
        NaN = missing.
    min_count : int
        Pairs seen together in fewer frames get NaN.
    max_samples : int or None
        When given, use at most this many evenly spaced frames (the std of
        a smooth signal is well estimated from a subsample).

    Returns
    -------
    std : ndarray of shape (n_tracks, n_tracks)
    mean : ndarray of shape (n_tracks, n_tracks)
    count : ndarray of shape (n_tracks, n_tracks)
    """
    p = np.asarray(points_mm, dtype=float)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"points_mm: expected shape (n_frames, n_tracks, 3), got {p.shape}")
    if max_samples is not None and p.shape[0] > max_samples:
        idx = np.linspace(0, p.shape[0] - 1, int(max_samples)).round().astype(int)
        p = p[np.unique(idx)]
    st = DistanceStats(p.shape[1]).update(p)
    return st.std(min_count=min_count), st.mean(), st.count_
