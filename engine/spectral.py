"""Clustering rigid point sets (Huang & Xia, §3.1).

Markers are clustered on the std of their pairwise distances over a
calibration window with the self-tuning affinity of Zelnik-Manor & Perona
(the paper's Eq. 1) and the spectral algorithm of Ng, Jordan & Weiss,
applied hierarchically: first a two-way split of the whole body (legs |
rest), then recursive two-way splits of each part until every cluster is
rigid (its largest within-cluster distance std is at most a tolerance).

scikit-learn's ``SpectralClustering(affinity="precomputed")`` is not NJW
(it skips the row normalisation), so NJW is written here on numpy/scipy
with scikit-learn's KMeans for the embedding step.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.linalg import eigh
from sklearn.cluster import KMeans
from threadpoolctl import ThreadpoolController

__all__ = ["self_tuning_affinity", "njw_spectral", "RigidClusters", "hierarchical_rigid_clusters"]


def self_tuning_affinity(std_mm: np.ndarray, *, k_neighbors: int = 5, floor_mm: float = 0.5) -> np.ndarray:
    """Self-tuning affinity of a distance-std matrix (paper Eq. 1).

    ``A[i, j] = exp(-d_ij**2 / (2 * delta_i * delta_j))`` for i != j and
    ``A[i, i] = 0``, where ``delta_i`` is the std to the K-th nearest
    neighbour of i.

    Parameters
    ----------
    std_mm : ndarray of shape (n, n)
        Symmetric; NaN where a pair was not observed together (affinity 0).
    k_neighbors : int
        K. Clipped to ``n - 1``.
    floor_mm : float
        Lower bound on ``delta_i``, so that perfectly rigid (noise-free)
        groups do not divide by zero.

    Returns
    -------
    ndarray of shape (n, n)
    """
    d = np.asarray(std_mm, dtype=float)
    n = d.shape[0]
    if d.ndim != 2 or d.shape != (n, n):
        raise ValueError(f"std_mm: expected a square matrix, got shape {d.shape}")
    if n < 2:
        return np.zeros((n, n))
    k = int(min(max(k_neighbors, 1), n - 1))
    off = d.copy()
    np.fill_diagonal(off, np.nan)
    srt = np.sort(np.where(np.isnan(off), np.inf, off), axis=1)
    delta = srt[:, k - 1]
    finite = np.isfinite(delta)
    if not finite.all():
        # Too few observed neighbours: use the farthest one that was seen.
        fallback = np.where(np.isfinite(srt), srt, -np.inf).max(axis=1)
        delta = np.where(finite, delta, fallback)
    delta = np.maximum(np.where(np.isfinite(delta), delta, floor_mm), floor_mm)
    a = np.exp(-(np.nan_to_num(d, nan=np.inf) ** 2) / (2.0 * delta[:, None] * delta[None, :]))
    np.fill_diagonal(a, 0.0)
    return a


@functools.lru_cache(maxsize=1)
def _threadpools() -> ThreadpoolController:
    """The process's thread pools, found once (finding them costs about 1.3 ms, more than a
    clustering step; threadpool_limits would look for them on every call)."""
    return ThreadpoolController()


def njw_spectral(affinity: np.ndarray, n_clusters: int, *, random_state=0, n_init: int = 3) -> np.ndarray:
    """Ng–Jordan–Weiss spectral clustering of a precomputed affinity.

    Parameters
    ----------
    affinity : ndarray of shape (n, n)
        Symmetric, non-negative, zero diagonal.
    n_clusters : int

    Returns
    -------
    labels : ndarray of shape (n,) int
    """
    a = np.asarray(affinity, dtype=float)
    n = a.shape[0]
    if n_clusters < 1:
        raise ValueError(f"n_clusters must be >= 1, got {n_clusters}")
    if n <= n_clusters:
        return np.arange(n)
    deg = a.sum(axis=1)
    inv = np.where(deg > 0, 1.0 / np.sqrt(np.where(deg > 0, deg, 1.0)), 0.0)
    lap = inv[:, None] * a * inv[None, :]
    _, vecs = eigh(lap, subset_by_index=[n - n_clusters, n - 1])
    norms = np.linalg.norm(vecs, axis=1, keepdims=True)
    y = vecs / np.where(norms > 0, norms, 1.0)
    km = KMeans(n_clusters=n_clusters, n_init=n_init, random_state=random_state)
    # Tiny problems: a BLAS thread pool costs ~10x the work itself.
    with _threadpools().limit(limits=1):
        return km.fit_predict(y)


@dataclass(frozen=True)
class RigidClusters:
    """Result of :func:`hierarchical_rigid_clusters`.

    Attributes
    ----------
    labels : ndarray of shape (n,) int
        Rigid-cluster index per track (0..n_clusters-1).
    part : ndarray of shape (n,) int
        Top-level part per track (0 or 1) from the first two-way split.
    max_std_mm : ndarray of shape (n_clusters,)
        Largest within-cluster distance std of each cluster.
    """

    labels: np.ndarray
    part: np.ndarray
    max_std_mm: np.ndarray

    @property
    def n_clusters(self) -> int:
        return int(self.max_std_mm.shape[0])

    def members(self, k: int) -> np.ndarray:
        return np.flatnonzero(self.labels == k)


def _max_std(std_mm, idx):
    if len(idx) < 2:
        return 0.0
    sub = std_mm[np.ix_(idx, idx)]
    return float(np.nanmax(np.where(np.isnan(sub), 0.0, sub)))


def hierarchical_rigid_clusters(std_mm: np.ndarray, *, k_neighbors: int = 5, k_neighbors_sub: int = 3,
                                rigid_tol_mm: float = 12.0, random_state=0) -> RigidClusters:
    """Hierarchical NJW clustering of tracks into rigid groups.

    Parameters
    ----------
    std_mm : ndarray of shape (n, n)
        Distance std (NaN = not observed together).
    k_neighbors : int
        K of the self-tuning affinity for the first (whole-body) split.
    k_neighbors_sub : int
        K for the splits below it.
    rigid_tol_mm : float
        A cluster whose largest within-cluster std is at most this is
        rigid and is not split further.

    Returns
    -------
    RigidClusters
    """
    s = np.asarray(std_mm, dtype=float)
    n = s.shape[0]
    if n == 0:
        return RigidClusters(np.zeros(0, int), np.zeros(0, int), np.zeros(0))
    if n == 1:
        return RigidClusters(np.zeros(1, int), np.zeros(1, int), np.zeros(1))
    top = njw_spectral(self_tuning_affinity(s, k_neighbors=k_neighbors), 2, random_state=random_state)
    leaves: list[np.ndarray] = []
    stack = [np.flatnonzero(top == 0), np.flatnonzero(top == 1)]
    while stack:
        idx = stack.pop()
        if len(idx) == 0:
            continue
        if len(idx) == 1 or _max_std(s, idx) <= rigid_tol_mm:
            leaves.append(idx)
            continue
        sub = s[np.ix_(idx, idx)]
        lab = njw_spectral(self_tuning_affinity(sub, k_neighbors=k_neighbors_sub), 2,
                           random_state=random_state)
        a, b = idx[lab == 0], idx[lab == 1]
        if len(a) == 0 or len(b) == 0:
            # Spectral split degenerate: peel off the least rigid member.
            worst = np.nanargmax(np.nanmean(sub, axis=1))
            a, b = idx[[worst]], np.delete(idx, worst)
        stack += [a, b]
    leaves.sort(key=lambda ix: ix.min())
    labels = np.empty(n, dtype=int)
    for k, ix in enumerate(leaves):
        labels[ix] = k
    return RigidClusters(labels=labels, part=top.astype(int),
                         max_std_mm=np.array([_max_std(s, ix) for ix in leaves]))
