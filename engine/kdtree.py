"""Local k-d trees (Huang & Xia, §3.2) and the similarity k-d tree baseline (Li, Meng & Holstein 2005).

A local k-d tree is built on the aligned template points of one rigid
segment; its structure (split axis and number of points sent left at every
interior node) is then *replayed* on the aligned acquired points of the
same segment, and the left-to-right order of the leaves of the two trees
gives the correspondence.

Alignment (paper Eq. 2–5): both sets are centred on their centroid; the
acquired set is rotated so that its orientation vector (Eq. 3–4, the
first weighted moment ``mean((p - c) * |p - c|)``) points along the
template's. That leaves the rotation about the orientation vector free,
and the vector's direction itself is unstable for near-symmetric sets, so
:meth:`LocalKDTree.candidates` also replays the tree under a few twists
about that axis and with the vector reversed; the caller verifies each
candidate by the residual of a best similarity transform.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["orientation_vector", "rotation_onto", "axis_rotation", "LocalKDTree",
           "similarity_kdtree_match"]


def orientation_vector(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (Eq. 2) and orientation vector (Eq. 3–4) of a point set.

    Parameters
    ----------
    points : ndarray of shape (m, 3)

    Returns
    -------
    centroid : ndarray of shape (3,)
    orientation : ndarray of shape (3,)
        ``mean((p_i - c) * |p_i - c|)``; zero for a centrally symmetric set.
    """
    p = np.asarray(points, dtype=float)
    c = p.mean(axis=0)
    d = p - c
    return c, (d * np.linalg.norm(d, axis=1, keepdims=True)).mean(axis=0)


def axis_rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rotation matrix of *angle_rad* about *axis* (Rodrigues)."""
    a = np.asarray(axis, dtype=float)
    n = np.linalg.norm(a)
    if n == 0:
        return np.eye(3)
    k = a / n
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * kx + (1 - np.cos(angle_rad)) * (kx @ kx)


def rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation that turns direction *a* into direction *b*.

    Identity when either vector is zero.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return np.eye(3)
    a, b = a / na, b / nb
    (a0, a1, a2), (b0, b1, b2) = a.tolist(), b.tolist()
    v = np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])   # np.cross(a, b), cheaper
    c = float(np.dot(a, b))
    s = np.linalg.norm(v)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Opposite: rotate 180° about any axis perpendicular to a.
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return axis_rotation(perp, np.pi)
    return axis_rotation(v, np.arctan2(s, c))


@dataclass(frozen=True)
class _Node:
    axis: int = -1          # -1: leaf
    n_left: int = 0
    left: "_Node | None" = None
    right: "_Node | None" = None
    index: int = -1         # leaf: template point index


def _build(points: np.ndarray, idx: np.ndarray) -> _Node:
    if len(idx) == 1:
        return _Node(index=int(idx[0]))
    sub = points[idx]
    best_axis, best_gap, best_val = 0, -1.0, 0.0
    for axis in range(3):
        vals = np.sort(sub[:, axis])
        gaps = np.diff(vals)
        k = int(np.argmax(gaps))
        # Eq. 6: the axis with the largest coordinate interval; the split
        # plane lies half-way across that interval.
        if gaps[k] > best_gap:
            best_axis, best_gap, best_val = axis, float(gaps[k]), 0.5 * (vals[k] + vals[k + 1])
    order = idx[np.argsort(sub[:, best_axis], kind="stable")]
    n_left = int((points[order, best_axis] < best_val).sum())
    n_left = min(max(n_left, 1), len(idx) - 1)
    return _Node(axis=best_axis, n_left=n_left,
                 left=_build(points, order[:n_left]), right=_build(points, order[n_left:]))


def _leaves(node: _Node, out: list):
    if node.axis < 0:
        out.append(node.index)
    else:
        _leaves(node.left, out)
        _leaves(node.right, out)


def _replay(node: _Node, points: np.ndarray, idx: np.ndarray, out: list):
    """The template's tree structure replayed on R acquired point sets at once: points
    (R, m, 3), idx (R, s) the points at this node; appends, leaf by leaf, the (R,) point
    of every set (a node's subsets have one size in every set, so each split is one stable
    argsort of all of them)."""
    if node.axis < 0:
        out.append(idx[:, 0])
        return
    vals = np.take_along_axis(points[:, :, node.axis], idx, axis=1)
    order = np.take_along_axis(idx, np.argsort(vals, axis=1, kind="stable"), axis=1)
    _replay(node.left, points, order[:, :node.n_left], out)
    _replay(node.right, points, order[:, node.n_left:], out)


class LocalKDTree:
    """The local k-d tree of one template segment.

    Parameters
    ----------
    template_mm : ndarray of shape (m, 3)
        Template points of the segment (any pose; they are centred here,
        the template's rotation is the identity).

    Attributes
    ----------
    centroid_ : ndarray of shape (3,)
    orientation_ : ndarray of shape (3,)
        Template orientation vector (Eq. 3).
    leaf_order_ : ndarray of shape (m,)
        Template point indices in left-to-right leaf order.
    """

    def __init__(self, template_mm: np.ndarray):
        t = np.asarray(template_mm, dtype=float)
        if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] < 1:
            raise ValueError(f"template_mm: expected shape (m, 3) with m >= 1, got {t.shape}")
        if np.isnan(t).any():
            raise ValueError("template_mm: NaN in template points")
        self.centroid_, self.orientation_ = orientation_vector(t)
        self.aligned_ = t - self.centroid_
        self.m = t.shape[0]
        self._root = _build(self.aligned_, np.arange(self.m))
        leaves: list[int] = []
        _leaves(self._root, leaves)
        self.leaf_order_ = np.array(leaves, dtype=int)

    def align(self, acquired_mm: np.ndarray, *, twist_rad: float = 0.0, flip: bool = False) -> np.ndarray:
        """Align acquired points to the template frame (Eq. 5), optionally twisted/flipped.

        Parameters
        ----------
        acquired_mm : ndarray of shape (m, 3)

        Returns
        -------
        ndarray of shape (m, 3)
        """
        c, co = orientation_vector(acquired_mm)
        target = -self.orientation_ if flip else self.orientation_
        r = axis_rotation(self.orientation_, twist_rad) @ rotation_onto(co, target)
        return (np.asarray(acquired_mm, dtype=float) - c) @ r.T

    def correspond(self, acquired_mm: np.ndarray, *, twist_rad: float = 0.0, flip: bool = False) -> np.ndarray:
        """Correspondence from leaf order.

        Parameters
        ----------
        acquired_mm : ndarray of shape (m, 3)
            The acquired points of the segment (same count as the template).

        Returns
        -------
        ndarray of shape (m,) int
            ``perm[i]`` is the acquired point matched to template point i.
        """
        a = np.asarray(acquired_mm, dtype=float)
        if a.shape != (self.m, 3):
            raise ValueError(f"acquired_mm: expected shape ({self.m}, 3) like the template, got {a.shape}")
        aligned = self.align(a, twist_rad=twist_rad, flip=flip)
        out: list = []
        _replay(self._root, aligned[None], np.arange(self.m)[None], out)
        perm = np.empty(self.m, dtype=int)
        perm[self.leaf_order_] = np.concatenate(out)
        return perm

    def candidates(self, acquired_mm: np.ndarray, *, n_twists: int = 12, flips: bool = True) -> list[np.ndarray]:
        """Distinct correspondences over twists about (and reversal of) the orientation vector.

        The first entry is the paper's correspondence (no twist, no flip).

        Returns
        -------
        list of ndarray of shape (m,)
        """
        a = np.asarray(acquired_mm, dtype=float)
        if a.shape != (self.m, 3):
            raise ValueError(f"acquired_mm: expected shape ({self.m}, 3) like the template, got {a.shape}")
        n = max(int(n_twists), 1)
        key = (n, flips)
        cache = self.__dict__.setdefault("_twists", {})
        if key not in cache:
            cache[key] = [axis_rotation(self.orientation_, 2 * np.pi * k / n) for k in range(n)]
        twists = cache[key]
        c, co = orientation_vector(a)
        centred = a - c
        aligned = []
        for flip in ((False, True) if flips else (False,)):
            base = centred @ rotation_onto(co, -self.orientation_ if flip else self.orientation_).T
            aligned += [base @ rot.T for rot in twists]
        # Every twist and flip replayed at once (the same leaves as one by one).
        al = np.stack(aligned)                                                 # (R, m, 3)
        leaves: list = []
        _replay(self._root, al, np.broadcast_to(np.arange(self.m), (al.shape[0], self.m)), leaves)
        perms = np.empty((al.shape[0], self.m), dtype=int)
        perms[:, self.leaf_order_] = np.stack(leaves, axis=1)
        seen, out = set(), []
        for perm in perms:
            key2 = perm.tobytes()
            if key2 not in seen:
                seen.add(key2)
                out.append(perm.copy())
        return out


def similarity_kdtree_match(template_mm: np.ndarray, acquired_mm: np.ndarray, *, up: np.ndarray) -> np.ndarray:
    """Label one frame with a single whole-body similarity k-d tree (Li, Meng & Holstein 2005).

    Both sets are centred and scaled to unit RMS radius; the acquired set is
    rotated about the vertical axis only, so that the horizontal projections
    of the two orientation vectors agree. The template's tree is replayed on
    the acquired set. When the counts differ, each node sends a proportional
    share of the acquired points left; leaves that receive exactly one point
    label it.

    Parameters
    ----------
    template_mm : ndarray of shape (m, 3)
        Template marker positions (no NaN).
    acquired_mm : ndarray of shape (n, 3)
        Visible points of the frame (no NaN).
    up : ndarray of shape (3,)
        Unit vertical axis.

    Returns
    -------
    ndarray of shape (n,) int
        Template marker index per acquired point, -1 where none.
    """
    t = np.asarray(template_mm, dtype=float)
    a = np.asarray(acquired_mm, dtype=float)
    up = np.asarray(up, dtype=float) / np.linalg.norm(up)
    n = a.shape[0]
    result = np.full(n, -1, dtype=int)
    if n == 0:
        return result

    def norm(p):
        c = p.mean(0)
        d = p - c
        return d / max(np.sqrt((d ** 2).sum(1).mean()), 1e-9)

    tn, an = norm(t), norm(a)
    _, cot = orientation_vector(tn)
    _, coa = orientation_vector(an)
    ht = cot - up * (cot @ up)
    ha = coa - up * (coa @ up)
    ang = np.arctan2(np.cross(ha, ht) @ up, ha @ ht)
    an = an @ axis_rotation(up, ang).T
    root = _build(tn, np.arange(t.shape[0]))

    def replay(node, idx, m_here):
        if len(idx) == 0:
            return
        if node.axis < 0:
            if len(idx) == 1:
                result[idx[0]] = node.index
            return
        order = idx[np.argsort(an[idx, node.axis], kind="stable")]
        k = int(round(node.n_left * len(idx) / m_here))
        replay(node.left, order[:k], node.n_left)
        replay(node.right, order[k:], m_here - node.n_left)

    replay(root, np.arange(n), t.shape[0])
    return result
