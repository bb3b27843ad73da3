"""Tests for kdlabel.engine._util."""

from __future__ import annotations

import warnings

import numpy as np

from kdlabel.engine._util import nan_mean_std, nanmean, nanmedian, nanquantile, nansum, take_points


def test_nanmedian_equals_numpy_on_random_shapes_gaps_and_infinities():
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(400):
        shape = tuple(int(v) for v in rng.integers(0, 7, size=rng.integers(1, 4)))
        x = rng.normal(size=shape)
        if x.size:
            x[rng.random(shape) < rng.random()] = np.nan
            if rng.random() < 0.3:
                x.flat[rng.integers(x.size)] = np.inf * rng.choice([-1, 1])
        for axis in range(x.ndim):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                want = np.nanmedian(x, axis=axis)
            got = nanmedian(x, axis=axis)
            assert got.shape == want.shape, (shape, axis)
            np.testing.assert_array_equal(got, want, err_msg=f"shape {shape}, axis {axis}")
            checked += 1
    assert checked > 500


def test_nanquantile_equals_numpy_bit_for_bit():
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(300):
        shape = tuple(int(v) for v in rng.integers(1, 9, size=rng.integers(1, 4)))
        x = rng.normal(size=shape) * 50
        x[rng.random(shape) < rng.random()] = np.nan
        for axis in range(x.ndim):
            for q in (0.0, 0.1, 0.5, 0.9, 1.0):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    want = np.nanquantile(x, q, axis=axis)
                got = nanquantile(x, q, axis=axis)
                assert got.shape == want.shape, (shape, axis)
                np.testing.assert_array_equal(got, want, err_msg=f"shape {shape}, axis {axis}, q {q}")
                checked += 1
    assert checked > 1000
    assert nanquantile(np.zeros((3, 0)), 0.9, axis=1).shape == (3,)


def test_nan_mean_std_equals_numpy_with_gaps_and_empty_slices():
    rng = np.random.default_rng(5)
    for shape, axis in (((30, 7), 0), ((4, 25, 3), 1), ((6, 5, 4, 4), 0)):
        x = rng.normal(size=shape) * 100
        x[rng.random(shape) < 0.3] = np.nan
        idx = [slice(None)] * x.ndim
        idx[(axis + 1) % x.ndim] = 0
        x[tuple(idx)] = np.nan                              # all-NaN slices along the axis: NaN out
        mu, sd, cnt = nan_mean_std(x, axis=axis)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            want_mu, want_sd = np.nanmean(x, axis=axis), np.nanstd(x, axis=axis)
        np.testing.assert_array_equal(np.isnan(mu), np.isnan(want_mu))
        assert np.isnan(mu).any() and np.isnan(sd).any()
        np.testing.assert_allclose(mu[~np.isnan(mu)], want_mu[~np.isnan(want_mu)], rtol=1e-12)
        np.testing.assert_allclose(sd[~np.isnan(sd)], want_sd[~np.isnan(want_sd)], rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(cnt, (~np.isnan(x)).sum(axis=axis))


def test_nanmean_and_nansum_equal_numpy_bit_for_bit():
    """The engine's nanmean/nansum give numpy's values exactly (the costs built on them must
    not move), on random shapes, axes, gaps, all-missing slices and keepdims."""
    rng = np.random.default_rng(1)
    for _ in range(300):
        shape = tuple(int(v) for v in rng.integers(1, 7, size=rng.integers(1, 4)))
        x = rng.normal(0.0, 100.0, size=shape)
        x[rng.random(shape) < rng.random()] = np.nan
        axis = int(rng.integers(0, len(shape)))
        keep = bool(rng.random() < 0.5)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            want = np.nanmean(x, axis=axis, keepdims=keep)
        np.testing.assert_array_equal(nanmean(x, axis=axis, keepdims=keep), want)
        np.testing.assert_array_equal(nansum(x, axis=axis), np.nansum(x, axis=axis))


def test_take_points_is_fancy_indexing():
    rng = np.random.default_rng(2)
    p = rng.normal(size=(30, 11, 3))
    p[rng.random((30, 11)) < 0.5] = np.nan
    f = rng.integers(0, 30, size=(4, 5))
    c = rng.integers(0, 11, size=(1, 5))
    np.testing.assert_array_equal(take_points(p, f, c), p[f, c])
    np.testing.assert_array_equal(take_points(p[:, ::2], f, c // 2), p[:, ::2][f, c // 2])   # not contiguous
