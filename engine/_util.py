"""Small internal helpers."""

from __future__ import annotations

import functools
import warnings


def missing_points(points_mm):
    """(...) bool: points with a NaN coordinate, of an array of shape (..., 3).

    Coordinate by coordinate: ``np.isnan(p).any(axis=-1)`` reduces over a length-3 axis,
    about 5x slower on a fragmented trial's (frames, columns, 3) points."""
    import numpy as np

    p = np.asarray(points_mm)
    return np.isnan(p[..., 0]) | np.isnan(p[..., 1]) | np.isnan(p[..., 2])


def quiet_nan(func):
    """Silence numpy's RuntimeWarnings about all-NaN slices and empty means inside *func*.

    Missing data is NaN by design throughout the engine and is handled
    explicitly; the warnings would only be noise for library users.
    """
    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return func(*args, **kwargs)
    return wrapper


def nanmedian(x, axis: int = -1):
    """``np.nanmedian(x, axis=axis)`` by one sort (NaN sorts last), without the masked
    arrays numpy uses for small inputs (several times faster on the engine's small
    arrays); all-NaN slices give NaN, silently."""
    import numpy as np

    x = np.asarray(x, dtype=float)
    if x.ndim == 0:
        return x
    v = np.moveaxis(np.sort(x, axis=axis), axis, -1)
    if v.shape[-1] == 0:
        return np.full(v.shape[:-1], np.nan)
    cnt = (~np.isnan(v)).sum(axis=-1)
    lo = np.take_along_axis(v, np.maximum((cnt - 1) // 2, 0)[..., None], axis=-1)[..., 0]
    hi = np.take_along_axis(v, np.minimum(cnt // 2, v.shape[-1] - 1)[..., None], axis=-1)[..., 0]
    out = np.where(cnt % 2 == 1, lo, (lo + hi) / 2.0)
    return np.where(cnt > 0, out, np.nan)


def nan_mean_std(x, axis: int = 0):
    """``(np.nanmean(x, axis), np.nanstd(x, axis), count)`` by plain sums (numpy's nan
    functions cost several times more on the engine's many small arrays); all-NaN slices
    give NaN, silently."""
    import numpy as np

    x = np.asarray(x, dtype=float)
    seen = ~np.isnan(x)
    cnt = seen.sum(axis=axis)
    x0 = np.where(seen, x, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mu = x0.sum(axis=axis) / cnt
        sd = np.sqrt(np.where(seen, (x0 - np.expand_dims(mu, axis)) ** 2, 0.0).sum(axis=axis) / cnt)
    return mu, sd, cnt


def nanmean(x, axis: int = 0, *, keepdims: bool = False):
    """``np.nanmean(x, axis=axis, keepdims=keepdims)`` with the same sums (so the same
    values), without its checks and warnings (a few times faster on the engine's small
    arrays); all-NaN slices give NaN, silently."""
    import numpy as np

    x = np.asarray(x, dtype=float)
    miss = np.isnan(x)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (np.where(miss, 0.0, x).sum(axis=axis, keepdims=keepdims)
                / (~miss).sum(axis=axis, keepdims=keepdims))


def nansum(x, axis: int = 0):
    """``np.nansum(x, axis=axis)`` (NaN counts as zero), the same sums without its checks."""
    import numpy as np

    x = np.asarray(x, dtype=float)
    return np.where(np.isnan(x), 0.0, x).sum(axis=axis)


def take_points(points_mm, frames, columns):
    """``points_mm[frames, columns]`` of an (n_frames, n_columns, 3) array, shape
    ``broadcast(frames, columns).shape + (3,)``: by flat indices and ``np.take``, several
    times faster than fancy indexing on the engine's large, mostly empty arrays."""
    import numpy as np

    p = np.ascontiguousarray(points_mm)
    return np.take(p.reshape(-1, 3), np.asarray(frames) * p.shape[1] + np.asarray(columns), axis=0)


def nanquantile(x, q: float, axis: int = -1):
    """``np.nanquantile(x, q, axis=axis)`` (linear interpolation, numpy's default) by one
    sort (NaN sorts last), several times faster on the engine's small arrays; all-NaN
    slices give NaN, silently."""
    import numpy as np

    x = np.asarray(x, dtype=float)
    v = np.moveaxis(np.sort(x, axis=axis), axis, -1)
    if v.shape[-1] == 0:
        return np.full(v.shape[:-1], np.nan)
    cnt = (~np.isnan(v)).sum(axis=-1)
    pos = q * np.maximum(cnt - 1, 0)
    lo = np.floor(pos).astype(int)
    hi = np.minimum(lo + 1, np.maximum(cnt - 1, 0))
    a = np.take_along_axis(v, lo[..., None], axis=-1)[..., 0]
    b = np.take_along_axis(v, hi[..., None], axis=-1)[..., 0]
    t = pos - lo
    out = np.where(t >= 0.5, b - (b - a) * (1 - t), a + (b - a) * t)
    return np.where(cnt > 0, out, np.nan)
