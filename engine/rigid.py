"""Least-squares rigid and similarity transforms (Arun 1987, Umeyama 1991), batched.

All functions take point sets with a leading batch axis and NaN for missing
points; a point missing in either set is left out of that batch's fit.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fit_transform", "apply_transform", "procrustes_mean"]


def fit_transform(src: np.ndarray, dst: np.ndarray, *, scale: bool = False, weights=None,
                  min_points: int = 3, compute_rms: bool = True):
    """Fit ``dst ≈ s * R @ src + t`` for every batch.

    Parameters
    ----------
    src, dst : ndarray of shape (..., m, 3)
        Corresponding points; NaN = missing (in either).
    scale : bool
        Fit a uniform scale ``s`` (similarity) instead of ``s = 1`` (rigid).
    weights : ndarray of shape (m,) or (..., m), optional
        Non-negative point weights.
    min_points : int
        Batches with fewer valid points get NaN results.
    compute_rms : bool
        Compute the residual (else ``rms`` is None: a caller that only applies
        the transform saves that pass over the points).

    Returns
    -------
    R : ndarray of shape (..., 3, 3)
        Proper rotations (det = +1).
    t : ndarray of shape (..., 3)
    s : ndarray of shape (...)
    rms : ndarray of shape (...), or None
        Root-mean-square residual over the valid points, in dst units (None
        with ``compute_rms=False``).
    """
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    src, dst = np.broadcast_arrays(src, dst)
    valid = ~(np.isnan(src).any(-1) | np.isnan(dst).any(-1))
    w = valid.astype(float)
    if weights is not None:
        w = w * np.broadcast_to(np.asarray(weights, dtype=float), w.shape)
    wsum = w.sum(-1)
    ok = (valid.sum(-1) >= min_points) & (wsum > 0)
    safe_w = np.where(wsum > 0, wsum, 1.0)
    a = np.where(valid[..., None], src, 0.0)
    b = np.where(valid[..., None], dst, 0.0)
    ca = (w[..., None] * a).sum(-2) / safe_w[..., None]
    cb = (w[..., None] * b).sum(-2) / safe_w[..., None]
    a0 = (a - ca[..., None, :]) * valid[..., None]
    b0 = (b - cb[..., None, :]) * valid[..., None]
    # Horn's closed form: the rotation is the unit quaternion of the largest
    # eigenvalue of a symmetric 4x4 matrix (always a proper rotation; about
    # twice as fast as a batched 3x3 SVD).
    sm = np.matmul(np.swapaxes(w[..., None] * a0, -1, -2), b0) / safe_w[..., None, None]   # S_ij = sum a_i b_j
    sxx, sxy, sxz = sm[..., 0, 0], sm[..., 0, 1], sm[..., 0, 2]
    syx, syy, syz = sm[..., 1, 0], sm[..., 1, 1], sm[..., 1, 2]
    szx, szy, szz = sm[..., 2, 0], sm[..., 2, 1], sm[..., 2, 2]
    n4 = np.empty(sm.shape[:-2] + (4, 4))
    n4[..., 0, 0] = sxx + syy + szz
    n4[..., 0, 1] = n4[..., 1, 0] = syz - szy
    n4[..., 0, 2] = n4[..., 2, 0] = szx - sxz
    n4[..., 0, 3] = n4[..., 3, 0] = sxy - syx
    n4[..., 1, 1] = sxx - syy - szz
    n4[..., 1, 2] = n4[..., 2, 1] = sxy + syx
    n4[..., 1, 3] = n4[..., 3, 1] = szx + sxz
    n4[..., 2, 2] = -sxx + syy - szz
    n4[..., 2, 3] = n4[..., 3, 2] = syz + szy
    n4[..., 3, 3] = -sxx - syy + szz
    n4 = np.where(np.isfinite(n4), n4, 0.0)
    ga = (w * (a0 * a0).sum(-1)).sum(-1) / safe_w
    gb = (w * (b0 * b0).sum(-1)).sum(-1) / safe_w
    q, lam = _top_eigenpair(n4, np.sqrt(np.where(np.isfinite(ga * gb), ga * gb, 0.0)))
    q0, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(sm.shape)
    r[..., 0, 0] = q0 * q0 + qx * qx - qy * qy - qz * qz
    r[..., 0, 1] = 2 * (qx * qy - q0 * qz)
    r[..., 0, 2] = 2 * (qx * qz + q0 * qy)
    r[..., 1, 0] = 2 * (qy * qx + q0 * qz)
    r[..., 1, 1] = q0 * q0 - qx * qx + qy * qy - qz * qz
    r[..., 1, 2] = 2 * (qy * qz - q0 * qx)
    r[..., 2, 0] = 2 * (qz * qx - q0 * qy)
    r[..., 2, 1] = 2 * (qz * qy + q0 * qx)
    r[..., 2, 2] = q0 * q0 - qx * qx - qy * qy + qz * qz
    if scale:
        s = lam / np.where(ga > 0, ga, 1.0)
    else:
        s = np.ones(wsum.shape)
    t = cb - s[..., None] * np.matmul(r, ca[..., None])[..., 0]
    rms = None
    if compute_rms:
        pred = s[..., None, None] * np.matmul(a, np.swapaxes(r, -1, -2)) + t[..., None, :]
        res = ((pred - b) ** 2).sum(-1)
        rms = np.sqrt((w * res).sum(-1) / safe_w)
    nan = ~ok
    if np.any(nan):
        r = np.where(nan[..., None, None], np.nan, r)
        t = np.where(nan[..., None], np.nan, t)
        s = np.where(nan, np.nan, s)
        if rms is not None:
            rms = np.where(nan, np.nan, rms)
    return r, t, s, rms


# Below this many matrices numpy's per-call overhead makes LAPACK's eigh the faster.
_QCP_MIN_BATCH = 400


def _minors4(m):
    """Entries of (B, 4, 4) matrices, and the 2x2 minors of their top two rows (s0..s5) and
    of their bottom two rows (c0..c5, in the complementary order) for Laplace's expansion."""
    a = [[m[:, i, j] for j in range(4)] for i in range(4)]
    s = (a[0][0] * a[1][1] - a[1][0] * a[0][1],
         a[0][0] * a[1][2] - a[1][0] * a[0][2],
         a[0][0] * a[1][3] - a[1][0] * a[0][3],
         a[0][1] * a[1][2] - a[1][1] * a[0][2],
         a[0][1] * a[1][3] - a[1][1] * a[0][3],
         a[0][2] * a[1][3] - a[1][2] * a[0][3])
    c = (a[2][0] * a[3][1] - a[3][0] * a[2][1],
         a[2][0] * a[3][2] - a[3][0] * a[2][2],
         a[2][0] * a[3][3] - a[3][0] * a[2][3],
         a[2][1] * a[3][2] - a[3][1] * a[2][2],
         a[2][1] * a[3][3] - a[3][1] * a[2][3],
         a[2][2] * a[3][3] - a[3][2] * a[2][3])
    return a, s, c


def _det_from_minors(s, c):
    return s[0] * c[5] - s[1] * c[4] + s[2] * c[3] + s[3] * c[2] - s[4] * c[1] + s[5] * c[0]


def _det4(m):
    """Determinants of (B, 4, 4) matrices (Laplace's expansion in 2x2 minors)."""
    _, s, c = _minors4(m)
    return _det_from_minors(s, c)


def _adjugate4(m):
    """Adjugate of (B, 4, 4) matrices (explicit 2x2-minor expansion) and their determinants."""
    a, (s0, s1, s2, s3, s4, s5), (c0, c1, c2, c3, c4, c5) = _minors4(m)
    out = np.empty(m.shape)
    out[:, 0, 0] = a[1][1] * c5 - a[1][2] * c4 + a[1][3] * c3
    out[:, 0, 1] = -a[0][1] * c5 + a[0][2] * c4 - a[0][3] * c3
    out[:, 0, 2] = a[3][1] * s5 - a[3][2] * s4 + a[3][3] * s3
    out[:, 0, 3] = -a[2][1] * s5 + a[2][2] * s4 - a[2][3] * s3
    out[:, 1, 0] = -a[1][0] * c5 + a[1][2] * c2 - a[1][3] * c1
    out[:, 1, 1] = a[0][0] * c5 - a[0][2] * c2 + a[0][3] * c1
    out[:, 1, 2] = -a[3][0] * s5 + a[3][2] * s2 - a[3][3] * s1
    out[:, 1, 3] = a[2][0] * s5 - a[2][2] * s2 + a[2][3] * s1
    out[:, 2, 0] = a[1][0] * c4 - a[1][1] * c2 + a[1][3] * c0
    out[:, 2, 1] = -a[0][0] * c4 + a[0][1] * c2 - a[0][3] * c0
    out[:, 2, 2] = a[3][0] * s4 - a[3][1] * s2 + a[3][3] * s0
    out[:, 2, 3] = -a[2][0] * s4 + a[2][1] * s2 - a[2][3] * s0
    out[:, 3, 0] = -a[1][0] * c3 + a[1][1] * c1 - a[1][2] * c0
    out[:, 3, 1] = a[0][0] * c3 - a[0][1] * c1 + a[0][2] * c0
    out[:, 3, 2] = -a[3][0] * s3 + a[3][1] * s1 - a[3][2] * s0
    out[:, 3, 3] = a[2][0] * s3 - a[2][1] * s1 + a[2][2] * s0
    return out, _det_from_minors((s0, s1, s2, s3, s4, s5), (c0, c1, c2, c3, c4, c5))


def _top_eigenpair(n4, upper):
    """Largest eigenvalue and its unit eigenvector of traceless symmetric 4x4 matrices.

    The quaternion characteristic polynomial method (Theobald 2005): Newton's
    iteration on ``det(lambda I - N) = l^4 - tr(N^2)/2 l^2 - tr(N^3)/3 l + det N``
    from an upper bound of the largest root (``upper``, here sqrt(Ga Gb))
    converges to it monotonically; the eigenvector is the largest column of the
    adjugate of ``N - lambda I``.  Where that column vanishes (a repeated
    eigenvalue: collinear points) LAPACK's eigh decides.  About 1.4 times faster
    than a batched eigh for these tiny matrices, from a few hundred of them
    on (eigh below ``_QCP_MIN_BATCH``).
    """
    shape = n4.shape[:-2]
    n = n4.reshape(-1, 4, 4)
    if n.shape[0] < _QCP_MIN_BATCH:
        evals, evecs = np.linalg.eigh(n)
        return evecs[..., :, 3].reshape(shape + (4,)), evals[..., 3].reshape(shape)
    lam = upper.reshape(-1).astype(float).copy()
    scale = np.maximum(np.abs(n).max(axis=(1, 2)), 1e-300)
    lam = np.maximum(lam, 0.0) * (1.0 + 1e-9) + 1e-12 * scale
    n2 = np.matmul(n, n)
    c2 = -0.5 * np.einsum("bii->b", n2)
    c1 = -np.einsum("bij,bji->b", n2, n) / 3.0
    c0 = _det4(n)
    for _ in range(60):
        l2 = lam * lam
        p = l2 * l2 + c2 * l2 + c1 * lam + c0
        dp = 4.0 * l2 * lam + 2.0 * c2 * lam + c1
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(dp > 0, p / dp, 0.0)
        step = np.where(np.isfinite(step), step, 0.0)
        lam = lam - step
        if not (np.abs(step) > 1e-13 * scale).any():
            break
    m = n - lam[:, None, None] * np.eye(4)
    adj, _ = _adjugate4(m)                     # symmetric: rows are its columns
    norm = np.linalg.norm(adj, axis=2)
    best = np.argmax(norm, axis=1)
    top = norm[np.arange(n.shape[0]), best]
    q = adj[np.arange(n.shape[0]), best] / np.maximum(top, 1e-300)[:, None]
    # Rayleigh quotient: the eigenvalue to (nearly) machine precision even where Newton
    # crept (two close roots).
    lam = np.einsum("bi,bij,bj->b", q, n, q)
    weak = ~(top > 1e-8 * scale ** 3)
    if weak.any():
        evals, evecs = np.linalg.eigh(n[weak])
        q[weak] = evecs[..., :, 3]
        lam[weak] = evals[..., 3]
    return q.reshape(shape + (4,)), lam.reshape(shape)


def apply_transform(r: np.ndarray, t: np.ndarray, s, points: np.ndarray) -> np.ndarray:
    """Apply ``s * R @ p + t``.

    Parameters
    ----------
    r : ndarray of shape (..., 3, 3)
    t : ndarray of shape (..., 3)
    s : ndarray of shape (...) or float
    points : ndarray of shape (..., m, 3) or (m, 3)

    Returns
    -------
    ndarray of shape (..., m, 3)
    """
    s = np.asarray(s, dtype=float)
    return s[..., None, None] * np.matmul(points, np.swapaxes(r, -1, -2)) + np.asarray(t)[..., None, :]


def procrustes_mean(points: np.ndarray, *, n_iter: int = 3, min_points: int = 3) -> np.ndarray:
    """Mean rigid shape of a point set observed over many frames.

    Every frame is rigidly aligned to the current mean, then averaged
    (generalised Procrustes without scaling).

    Parameters
    ----------
    points : ndarray of shape (n_frames, m, 3)
        NaN = missing.

    Returns
    -------
    ndarray of shape (m, 3)
        Centred mean shape; NaN for points never seen.
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise ValueError(f"points: expected shape (n_frames, m, 3), got {p.shape}")
    m = p.shape[1]
    if m == 0 or p.shape[0] == 0:
        return np.full((m, 3), np.nan)
    nvis = (~np.isnan(p[..., 0])).sum(1)
    usable = nvis >= min(min_points, m)
    if not usable.any():
        return np.full((m, 3), np.nan)
    ref = p[np.argmax(nvis)].copy()
    if m < 3:
        # No orientation to fit: mean inter-point vector is all there is.
        if m == 1:
            return np.zeros((1, 3))
        d = p[:, 1] - p[:, 0]
        length = np.nanmedian(np.linalg.norm(d, axis=1))
        return np.array([[0.0, 0.0, -length / 2], [0.0, 0.0, length / 2]])
    for _ in range(n_iter):
        ref_c = ref - np.nanmean(ref, axis=0)
        r, t, s, _ = fit_transform(p[usable], np.where(np.isnan(ref_c), np.nan, ref_c)[None],
                                   min_points=min(min_points, m), compute_rms=False)
        good = ~np.isnan(s)
        if not good.any():
            break
        # fit_transform maps each frame onto the reference: ref ≈ R p + t.
        aligned = apply_transform(r[good], t[good], 1.0, p[usable][good])
        with np.errstate(invalid="ignore"):
            new = np.nanmean(aligned, axis=0)
        new = np.where(np.isnan(new), ref_c, new)
        ref = new
    return ref - np.nanmean(ref, axis=0)
