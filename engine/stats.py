"""Calibration statistics: the std over time of every pairwise marker distance.

The distance between two markers on one rigid segment stays constant, so
the std of that distance over a calibration window is the signal the
spectral clustering works on (Huang & Xia, §3.1). Real trajectories have
gaps and exist only in part of the window, so every statistic here is
computed over the frames where *both* markers are present, and comes with
the number of such frames.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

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
        self._shift_full = False      # every pair has its shift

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
        seen = ~np.isnan(p).any(axis=2)                                   # (f, n)
        n_seen = seen.sum(axis=1)
        if p.shape[0] and (n > 64 or float(np.mean(n_seen)) < 0.3 * n):
            # Many tracks, or sparse frames (a trial cut into fragments: hundreds of columns,
            # a few dozen present at a time): only the pairs present in a frame are computed
            # and added (the dense (frames, n, n, 3) arrays below would cost tens of times
            # more).
            full = n_seen == n
            for f in np.flatnonzero(full):
                # Every track present (hundreds of computed points in every frame): whole
                # matrices, no fancy indexing (the same sums, three times faster).
                d = cdist(p[f], p[f])
                if not self._shift_full:
                    fresh = np.isnan(self._shift)
                    self._shift[fresh] = d[fresh]
                    self._shift_full = True
                d -= self._shift
                self._s1 += d
                d *= d
                self._s2 += d
                self.count_ += 1
            self._update_sparse(p, seen, n_seen, np.flatnonzero((n_seen > 0) & ~full))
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
