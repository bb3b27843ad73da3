"""Tests for kdlabel.engine._util."""

from __future__ import annotations

import warnings

import numpy as np

from kdlabel.engine._util import nanmedian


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
