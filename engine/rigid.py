"""Least-squares rigid and similarity transforms (Arun 1987, Umeyama 1991), batched.

All functions take point sets with a leading batch axis and NaN for missing
points; a point missing in either set is left out of that batch's fit.
"""

from __future__ import annotations

import math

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
        Batches with fewer valid points (seen in both sets, weight > 0) get NaN results.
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
    if src.shape != dst.shape:
        src, dst = np.broadcast_arrays(src, dst)
    batch, m = src.shape[:-2], src.shape[-2]
    n_b = math.prod(batch)
    if weights is not None:
        weights = np.broadcast_to(np.asarray(weights, dtype=float), batch + (m,)).reshape(n_b, m)
    src2, dst2 = src.reshape(n_b, m, 3), dst.reshape(n_b, m, 3)
    if n_b < _QCP_MIN_BATCH:
        r, t, s, rms = _fit_small(src2, dst2, weights, scale, min_points, compute_rms)
    else:
        r, t = np.empty((n_b, 3, 3)), np.empty((n_b, 3))
        s = np.empty(n_b)
        rms = np.empty(n_b) if compute_rms else None
        for i in range(0, n_b, _CHUNK):
            sl = slice(i, min(i + _CHUNK, n_b))
            out = _fit_soa(src2[sl], dst2[sl], None if weights is None else weights[sl], scale,
                           min_points, compute_rms)
            r[sl], t[sl], s[sl] = out[:3]
            if compute_rms:
                rms[sl] = out[3]
    return (r.reshape(batch + (3, 3)), t.reshape(batch + (3,)), s.reshape(batch),
            None if rms is None else rms.reshape(batch))


def _rot_from_outer(o):
    """The 9 entries (row-major) of the rotation of a unit quaternion q = (q0, qx, qy, qz),
    from ``o[i][j] = q_i q_j`` (arrays of one shape): linear in them."""
    return (o[0][0] + o[1][1] - o[2][2] - o[3][3], 2 * (o[1][2] - o[0][3]), 2 * (o[1][3] + o[0][2]),
            2 * (o[2][1] + o[0][3]), o[0][0] - o[1][1] + o[2][2] - o[3][3], 2 * (o[2][3] - o[0][1]),
            2 * (o[3][1] - o[0][2]), 2 * (o[3][2] + o[0][1]), o[0][0] - o[1][1] - o[2][2] + o[3][3])


def _horn_entries(sm):
    """The 10 distinct entries of Horn's symmetric 4x4 matrix from the 3x3 correlation S
    (``sm[i][j]`` indexable), as a 4x4 nested list (symmetric entries shared)."""
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = [[sm[i][j] for j in range(3)] for i in range(3)]
    n01, n02, n03 = syz - szy, szx - sxz, sxy - syx
    n12, n13, n23 = sxy + syx, szx + sxz, syz + szy
    return [[sxx + syy + szz, n01, n02, n03],
            [n01, sxx - syy - szz, n12, n13],
            [n02, n12, -sxx + syy - szz, n23],
            [n03, n13, n23, -sxx - syy + szz]]


def _fit_small(src, dst, weights, scale, min_points, compute_rms):
    """fit_transform of (B, m, 3) point sets, B small: numpy arrays of matrices, LAPACK's eigh."""
    valid = ~(np.isnan(src).any(-1) | np.isnan(dst).any(-1))
    w = valid.astype(float)
    if weights is not None:
        w = w * weights
    wsum = w.sum(-1)
    ok = ((w > 0).sum(-1) >= min_points) & (wsum > 0)       # points that count: seen, weight > 0
    safe_w = np.where(wsum > 0, wsum, 1.0)
    a = np.where(valid[..., None], src, 0.0)
    b = np.where(valid[..., None], dst, 0.0)
    ca = (w[..., None] * a).sum(-2) / safe_w[..., None]
    cb = (w[..., None] * b).sum(-2) / safe_w[..., None]
    a0 = (a - ca[..., None, :]) * valid[..., None]
    b0 = (b - cb[..., None, :]) * valid[..., None]
    # Horn's closed form: the rotation is the unit quaternion of the largest eigenvalue of a
    # symmetric 4x4 matrix (always a proper rotation).
    sm = np.matmul(np.swapaxes(w[..., None] * a0, -1, -2), b0) / safe_w[..., None, None]   # S_ij = sum a_i b_j
    # Horn's matrix and the rotation of a quaternion are linear in the entries of S and of
    # q q^T: one matrix product each (fewer numpy calls for these small batches).
    n4 = (sm.reshape(sm.shape[:-2] + (9,)) @ _HORN).reshape(sm.shape[:-2] + (4, 4))
    n4 = np.where(np.isfinite(n4), n4, 0.0)
    ga = (w * (a0 * a0).sum(-1)).sum(-1) / safe_w
    evals, evecs = np.linalg.eigh(n4)
    q = evecs[..., :, 3]
    lam = evals[..., 3]
    r = ((q[..., :, None] * q[..., None, :]).reshape(q.shape[:-1] + (16,)) @ _QROT).reshape(sm.shape)
    s = lam / np.where(ga > 0, ga, 1.0) if scale else np.ones(wsum.shape)
    t = cb - s[..., None] * np.matmul(r, ca[..., None])[..., 0]
    rms = None
    if compute_rms:
        pred = s[..., None, None] * np.matmul(a, np.swapaxes(r, -1, -2)) + t[..., None, :]
        res = ((pred - b) ** 2).sum(-1)
        rms = np.sqrt((w * res).sum(-1) / safe_w)
    return _nan_where(~ok, r, t, s, rms)


# The same two linear maps as matrices, for small batches (one matrix product each):
# S (row-major) -> Horn's matrix (row-major), and q q^T (row-major) -> the rotation (row-major).
_HORN = np.array([np.ravel(_horn_entries(e.reshape(3, 3))) for e in np.eye(9)])            # (9, 16)
_QROT = np.array([np.ravel(_rot_from_outer(e.reshape(4, 4))) for e in np.eye(16)])         # (16, 9)


def _nan_where(bad, r, t, s, rms):
    if np.any(bad):
        r = np.where(bad[..., None, None], np.nan, r)
        t = np.where(bad[..., None], np.nan, t)
        s = np.where(bad, np.nan, s)
        if rms is not None:
            rms = np.where(bad, np.nan, rms)
    return r, t, s, rms


# From this many fits on, the structure-of-arrays quaternion-polynomial path (_fit_soa);
# below, numpy's per-call overhead makes arrays of matrices with LAPACK's eigh the faster.
_QCP_MIN_BATCH = 128
# Fits per _fit_soa call: its temporaries stay in cache (several times faster than one
# call on 40,000 fits, whose fresh arrays are paged in on every operation).
_CHUNK = 8192


def _minors(a):
    """2x2 minors of the top two rows (s0..s5) and of the bottom two rows (c0..c5, in the
    complementary order) of 4x4 matrices given as nested lists ``a[i][j]`` of arrays."""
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
    return s, c


def _adjugate_sym(a):
    """The 10 distinct entries of the adjugate of symmetric 4x4 matrices given as nested
    lists of arrays, by Laplace's expansion in 2x2 minors: rows 00 01 02 03 11 12 13 22 23 33,
    a list of 10 arrays (not stacked: _fit_soa reads four of them, then one row per fit)."""
    (s0, s1, s2, s3, s4, s5), (c0, c1, c2, c3, c4, c5) = _minors(a)
    return [
        a[1][1] * c5 - a[1][2] * c4 + a[1][3] * c3,
        -a[0][1] * c5 + a[0][2] * c4 - a[0][3] * c3,
        a[3][1] * s5 - a[3][2] * s4 + a[3][3] * s3,
        -a[2][1] * s5 + a[2][2] * s4 - a[2][3] * s3,
        a[0][0] * c5 - a[0][2] * c2 + a[0][3] * c1,
        -a[3][0] * s5 + a[3][2] * s2 - a[3][3] * s1,
        a[2][0] * s5 - a[2][2] * s2 + a[2][3] * s1,
        a[3][0] * s4 - a[3][1] * s2 + a[3][3] * s0,
        -a[2][0] * s4 + a[2][1] * s2 - a[2][3] * s0,
        a[2][0] * s3 - a[2][1] * s1 + a[2][2] * s0]


# Row i of a symmetric 4x4 matrix as indices into _adjugate_sym's 10 entries; its diagonal.
_SYM_ROWS = np.array([[0, 1, 2, 3], [1, 4, 5, 6], [2, 5, 7, 8], [3, 6, 8, 9]])
_SYM_DIAG = np.array([0, 4, 7, 9])


def _fit_soa(src, dst, weights, scale, min_points, compute_rms):
    """fit_transform of (B, m, 3) point sets (views welcome) in structure-of-arrays form.

    Every quantity is an array over the batch (coordinates as (3, m, B)), so each
    operation is one numpy call for all fits. The rotation is Horn's quaternion,
    found by the quaternion characteristic polynomial method (Theobald 2005):
    Newton's iteration on ``det(lambda I - N) = l^4 + c2 l^2 + c1 l + c0`` from an
    upper bound of the largest root (sqrt(Ga Gb)) converges to it monotonically;
    the eigenvector is the row of the adjugate of the symmetric ``N - lambda I`` whose diagonal
    entry is largest (the adjugate is symmetric: 10 of its 16 entries are computed).
    Where that row vanishes (a repeated eigenvalue: collinear points) LAPACK's eigh decides.
    """
    n_b = dst.shape[0]
    a = np.transpose(src, (2, 1, 0)).copy()                                # (3, m, B), our own
    b = np.transpose(dst, (2, 1, 0)).copy()
    miss = a[0] + a[1]
    miss += a[2]
    miss += b[0]
    miss += b[1]
    miss += b[2]
    miss = np.isnan(miss)
    valid = ~miss                                                           # (m, B)
    w = valid.astype(float)
    if weights is not None:
        w *= weights.T
    wsum = w.sum(0)
    ok = ((w > 0).sum(0) >= min_points) & (wsum > 0)
    inv = 1.0 / np.where(wsum > 0, wsum, 1.0)
    miss_any = bool(miss.any())
    if miss_any:
        a[:, miss] = 0.0
        b[:, miss] = 0.0
    ca = np.einsum("pb,ipb->ib", w, a) * inv                                 # (3, B)
    cb = np.einsum("pb,ipb->ib", w, b) * inv
    if compute_rms:
        a0 = a - ca[:, None]
        b0 = b - cb[:, None]
    else:                                           # a and b are not needed uncentred
        a0, b0 = a, b
        a0 -= ca[:, None]
        b0 -= cb[:, None]
    # Unit weights (no point missing, none given): w * a0 is a0 itself.
    wa = a0 if weights is None and not miss_any else w * a0
    sm = np.einsum("ipb,jpb->ijb", wa, b0) * inv                             # (3, 3, B): S_ij
    sm = np.where(np.isfinite(sm), sm, 0.0)
    ga = np.einsum("ipb,ipb->b", wa, a0) * inv
    gb = np.einsum("pb,ipb,ipb->b", w, b0, b0) * inv
    nn = _horn_entries(sm)
    diag = [nn[i][i] for i in range(4)]
    off = [nn[0][1], nn[0][2], nn[0][3], nn[1][2], nn[1][3], nn[2][3]]
    c2 = -0.5 * (sum(d * d for d in diag) + 2.0 * sum(o * o for o in off))   # -tr(N^2)/2
    c1 = -8.0 * (sm[0, 0] * (sm[1, 1] * sm[2, 2] - sm[1, 2] * sm[2, 1])
                 - sm[0, 1] * (sm[1, 0] * sm[2, 2] - sm[1, 2] * sm[2, 0])
                 + sm[0, 2] * (sm[1, 0] * sm[2, 1] - sm[1, 1] * sm[2, 0]))     # -tr(N^3)/3
    s_, c_ = _minors(nn)
    c0 = s_[0] * c_[5] - s_[1] * c_[4] + s_[2] * c_[3] + s_[3] * c_[2] - s_[4] * c_[1] + s_[5] * c_[0]
    scale_n = np.abs(diag[0])
    for e in diag[1:] + off:
        np.maximum(scale_n, np.abs(e), out=scale_n)
    np.maximum(scale_n, 1e-300, out=scale_n)
    gg = ga * gb
    lam = np.sqrt(np.where(np.isfinite(gg) & (gg > 0), gg, 0.0)) * (1.0 + 1e-9) + 1e-12 * scale_n
    # Newton's steps, on the fits still moving only once they are a minority (idx: which).
    idx = np.arange(n_b)
    la, c2a, c1a, c0a, tol = lam, c2, c1, c0, 1e-13 * scale_n
    for _ in range(60):
        l2 = la * la
        p = (l2 + c2a) * l2 + c1a * la + c0a
        dp = (4.0 * l2 + 2.0 * c2a) * la + c1a
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(dp > 0, p / dp, 0.0)
        step = np.where(np.isfinite(step), step, 0.0)
        la = la - step
        lam[idx] = la
        moving = np.abs(step) > tol
        n_moving = int(np.count_nonzero(moving))
        if n_moving == 0:
            break
        if n_moving < 0.5 * la.size:
            idx = idx[moving]
            la, c2a, c1a, c0a, tol = la[moving], c2a[moving], c1a[moving], c0a[moving], tol[moving]
    # The eigenvector is any nonzero row of the adjugate of the singular N - lambda I, which is
    # q q^T times a constant: row i's size goes with |q_i|, as its diagonal entry (q_i^2) does,
    # so the row of the largest diagonal entry is the best conditioned.
    adj = _adjugate_sym([[nn[i][j] - lam if i == j else nn[i][j] for j in range(4)] for i in range(4)])
    best = np.argmax(np.abs(np.stack([adj[d] for d in _SYM_DIAG])), axis=0)
    q = np.stack([np.choose(best, [adj[_SYM_ROWS[r, i]] for r in range(4)]) for i in range(4)])   # (4, B)
    top = np.sqrt((q * q).sum(0))
    q /= np.maximum(top, 1e-300)
    # Rayleigh quotient: the eigenvalue to (nearly) machine precision even where Newton
    # crept (two close roots).
    lam = sum(d * q[i] * q[i] for i, d in enumerate(diag)) + 2.0 * sum(
        nn[i][j] * q[i] * q[j] for i in range(4) for j in range(i + 1, 4))
    weak = ~(top > 1e-8 * scale_n ** 3) & ok              # fits that fail anyway need no eigh
    if weak.any():
        wi = np.flatnonzero(weak)
        n4 = np.stack([np.stack([nn[i][j][wi] for j in range(4)], -1) for i in range(4)], -2)
        evals, evecs = np.linalg.eigh(n4)
        q[:, wi] = evecs[..., :, 3].T
        lam[wi] = evals[..., 3]
    r3 = np.stack(_rot_from_outer(q[:, None] * q[None])).reshape(3, 3, n_b)
    s = lam / np.where(ga > 0, ga, 1.0) if scale else np.ones(n_b)
    t = cb - s * np.einsum("ijb,jb->ib", r3, ca)
    rms = None
    if compute_rms:
        pred = s * np.einsum("ijb,jpb->ipb", r3, a) + t[:, None]
        rms = np.sqrt(np.einsum("pb,pb->b", w, ((pred - b) ** 2).sum(0)) * inv)
    return _nan_where(~ok, np.moveaxis(r3, -1, 0), t.T, s, rms)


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
