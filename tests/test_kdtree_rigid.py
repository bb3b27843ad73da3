"""Tests of kdlabel.engine.kdtree (local k-d trees) and kdlabel.engine.rigid (Horn/Procrustes)."""

from __future__ import annotations

import numpy as np
import pytest

from kdlabel.engine.kdtree import (
    LocalKDTree,
    axis_rotation,
    orientation_vector,
    rotation_onto,
    similarity_kdtree_match,
)
from kdlabel.engine.rigid import apply_transform, fit_transform, procrustes_mean
from kdlabel.engine.synthetic import neutral_pose


def _random_rotation(rng):
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _assert_rotation(r):
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)


# --------------------------------------------------------------------------
# orientation vector, rotations

def test_orientation_vector_eq3():
    p = np.array([[0.0, 0, 0], [4, 0, 0], [0, 2, 0], [0, 0, 2]])
    c, o = orientation_vector(p)
    np.testing.assert_allclose(c, [1.0, 0.5, 0.5])
    d = p - c
    expected = (d * np.linalg.norm(d, axis=1, keepdims=True)).mean(0)
    np.testing.assert_allclose(o, expected)
    # hand value: the only asymmetric direction is +x
    assert o[0] > 0 and o[1] == pytest.approx(o[2])
    # centrally symmetric: zero
    sym = np.array([[1.0, 2, 3], [-1, -2, -3], [5, 0, 0], [-5, 0, 0]]) + 7.0
    _, o2 = orientation_vector(sym)
    np.testing.assert_allclose(o2, 0.0, atol=1e-12)
    # equivariance: rotate + translate + scale the set
    rng = np.random.default_rng(0)
    r = _random_rotation(rng)
    c3, o3 = orientation_vector(2.0 * p @ r.T + [10, 20, 30])
    np.testing.assert_allclose(o3, 4.0 * r @ o, atol=1e-12)
    np.testing.assert_allclose(c3, 2.0 * r @ c + [10, 20, 30])


def test_axis_rotation():
    r = axis_rotation([0, 0, 2.0], np.pi / 2)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(r @ [0, 0, 1], [0, 0, 1], atol=1e-15)
    _assert_rotation(r)
    rng = np.random.default_rng(1)
    for _ in range(20):
        axis = rng.standard_normal(3)
        ang = rng.uniform(-np.pi, np.pi)
        r = axis_rotation(axis, ang)
        _assert_rotation(r)
        np.testing.assert_allclose(r @ axis, axis, atol=1e-12)
        v = np.cross(axis, rng.standard_normal(3))
        cosang = (r @ v) @ v / (v @ v)
        assert cosang == pytest.approx(np.cos(ang), abs=1e-12)
    np.testing.assert_array_equal(axis_rotation([0, 0, 0], 1.0), np.eye(3))


def test_rotation_onto():
    rng = np.random.default_rng(2)
    for _ in range(50):
        a, b = rng.standard_normal(3), 3.0 * rng.standard_normal(3)
        r = rotation_onto(a, b)
        _assert_rotation(r)
        np.testing.assert_allclose(r @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
        # smallest rotation: the axis a x b is left fixed
        ax = np.cross(a, b)
        np.testing.assert_allclose(r @ ax, ax, atol=1e-9)
        # rotation_onto(b, a) is its inverse
        np.testing.assert_allclose(rotation_onto(b, a) @ r, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(rotation_onto([1, 2, 3], [2, 4, 6]), np.eye(3))
    np.testing.assert_array_equal(rotation_onto([0, 0, 0], [1, 0, 0]), np.eye(3))
    np.testing.assert_array_equal(rotation_onto([1, 0, 0], [0, 0, 0]), np.eye(3))


@pytest.mark.parametrize("a", [[1.0, 0, 0], [-2.0, 0, 0], [0, 1.0, 0], [0, 0, 5.0], [1.0, -2.0, 0.5]])
def test_rotation_onto_opposite(a):
    a = np.asarray(a)
    r = rotation_onto(a, -3 * a)
    _assert_rotation(r)
    np.testing.assert_allclose(r @ a, -a, atol=1e-12)


# --------------------------------------------------------------------------
# local k-d tree: structure (Eq. 6)

def test_eq6_split_on_largest_gap_not_largest_extent():
    # x spans 30 with gaps of 10; y spans 25 with one gap of 25: y is split first.
    pts = np.array([[30.0, 25, 0], [0, 0, 0], [20, 25, 0], [10, 0, 0]])
    tree = LocalKDTree(pts)
    root = tree._root
    assert root.axis == 1 and root.n_left == 2
    assert root.left.axis == 0 and root.right.axis == 0
    np.testing.assert_array_equal(tree.leaf_order_, [1, 3, 2, 0])
    np.testing.assert_allclose(tree.centroid_, [15.0, 12.5, 0.0])
    np.testing.assert_allclose(tree.aligned_, pts - [15.0, 12.5, 0.0])


def test_eq6_three_levels():
    pts = np.array([[5.0, 3, 0],      # 0  low group
                    [0, 0, 0],        # 1  low group
                    [15, 8, 41],      # 2  high group, far in y
                    [20, 1, 43],      # 3  high group
                    [10, 0, 40]])     # 4  high group
    tree = LocalKDTree(pts)
    root = tree._root
    assert (root.axis, root.n_left) == (2, 2)            # z gap of 40
    assert (root.left.axis, root.left.n_left) == (0, 1)  # x gap 5 > y gap 3
    right = root.right
    assert (right.axis, right.n_left) == (1, 2)          # y gap 7 beats x 5, z 2
    assert (right.left.axis, right.left.n_left) == (0, 1)
    assert right.right.axis == -1 and right.right.index == 2
    np.testing.assert_array_equal(tree.leaf_order_, [1, 0, 4, 3, 2])


def test_tree_rejects_bad_templates():
    with pytest.raises(ValueError, match="expected shape"):
        LocalKDTree(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="expected shape"):
        LocalKDTree(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        LocalKDTree(np.array([[0.0, 0, 0], [np.nan, 1, 1]]))
    tree = LocalKDTree(np.eye(3))
    with pytest.raises(ValueError, match="like the template"):
        tree.correspond(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="like the template"):
        tree.candidates(np.zeros((2, 3)))
    single = LocalKDTree(np.array([[1.0, 2, 3]]))
    np.testing.assert_array_equal(single.correspond(np.array([[9.0, 9, 9]])), [0])


# --------------------------------------------------------------------------
# local k-d tree: correspondence

def test_correspond_exact_under_paper_alignment():
    rng = np.random.default_rng(3)
    for trial in range(25):
        m = int(rng.integers(3, 8))
        t = rng.uniform(-100, 100, (m, 3))
        tree = LocalKDTree(t)
        # a pose the paper's alignment undoes exactly: the orientation vector
        # turned onto any direction by the smallest rotation, plus scale and shift
        r = rotation_onto(tree.orientation_, rng.standard_normal(3))
        sigma = rng.permutation(m)
        scale = rng.uniform(0.5, 2.0)
        acquired = (scale * t @ r.T + rng.uniform(-2000, 2000, 3))[sigma]
        perm = tree.correspond(acquired)
        np.testing.assert_array_equal(perm, np.argsort(sigma))
        # the alignment brings the acquired set onto the (scaled) centred template
        np.testing.assert_allclose(tree.align(acquired)[perm], scale * tree.aligned_, atol=1e-8)
        # the paper's correspondence is the first candidate
        np.testing.assert_array_equal(tree.candidates(acquired)[0], perm)


def test_correspond_translation_and_permutation_only():
    t = np.array([[5.0, 3, 0], [0, 0, 0], [15, 8, 41], [20, 1, 43], [10, 0, 40]])
    tree = LocalKDTree(t)
    acquired = t[[3, 0, 4, 1, 2]] + [100.0, -50, 7]
    # template point i is acquired point perm[i]
    np.testing.assert_array_equal(tree.correspond(acquired), [1, 3, 4, 0, 2])


def test_candidates_contain_truth_for_random_similarities():
    misses = []
    for seed in range(100):
        rng = np.random.default_rng(seed)
        m = int(rng.integers(3, 7))
        t = rng.uniform(-100, 100, (m, 3))
        r = _random_rotation(rng)
        sigma = rng.permutation(m)
        acquired = (rng.uniform(0.7, 1.4) * t @ r.T + rng.uniform(-1000, 1000, 3))[sigma]
        cands = LocalKDTree(t).candidates(acquired)
        assert 1 <= len(cands) <= 24
        assert len({c.tobytes() for c in cands}) == len(cands)         # distinct
        assert all(sorted(c) == list(range(m)) for c in cands)          # permutations
        if not any((c == np.argsort(sigma)).all() for c in cands):
            misses.append(seed)
    assert misses == []


@pytest.mark.parametrize("seed", range(5))
def test_candidates_are_the_twisted_and_flipped_correspondences(seed):
    """candidates replays every twist and flip at once: the same correspondences, in the same
    order, as ``correspond`` one twist and flip at a time (duplicates dropped), also with
    tied coordinates and planar or coincident template points."""
    rng = np.random.default_rng(seed)
    for m in range(1, 9):
        t = rng.normal(0.0, 100.0, (m, 3))
        if seed % 2:
            t[:, 2] = 0.0
        if m > 2 and seed == 4:
            t[1] = t[0]
        a = t @ np.linalg.qr(rng.normal(size=(3, 3)))[0].T + rng.normal(0.0, 8.0, (m, 3))
        if seed == 3:
            a = np.round(a, -1)
        tree = LocalKDTree(t)
        for n_twists, flips in ((12, True), (5, False), (1, True)):
            want, seen = [], set()
            for flip in ((False, True) if flips else (False,)):
                for k in range(n_twists):
                    p = tree.correspond(a, twist_rad=2 * np.pi * k / n_twists, flip=flip)
                    if p.tobytes() not in seen:
                        seen.add(p.tobytes())
                        want.append(p)
            got = tree.candidates(a, n_twists=n_twists, flips=flips)
            assert len(got) == len(want)
            for g, w in zip(got, want):
                np.testing.assert_array_equal(g, w)


def test_candidates_twist_needed():
    # A twist about the orientation vector defeats the paper's single
    # correspondence for this shape, but one of the twisted candidates is right.
    rng = np.random.default_rng(11)
    found_needed = 0
    for _ in range(40):
        t = rng.uniform(-100, 100, (5, 3))
        tree = LocalKDTree(t)
        twist = axis_rotation(tree.orientation_, rng.uniform(0.5, 5.5))
        acquired = t @ twist.T
        truth = np.arange(5)
        cands = tree.candidates(acquired)
        assert any((c == truth).all() for c in cands)
        if not (tree.correspond(acquired) == truth).all():
            found_needed += 1
            assert not (cands[0] == truth).all()
    assert found_needed > 5
    # without flips and with a single twist, only the paper's correspondence is returned
    only = tree.candidates(acquired, n_twists=1, flips=False)
    assert len(only) == 1
    np.testing.assert_array_equal(only[0], tree.correspond(acquired))


# --------------------------------------------------------------------------
# similarity k-d tree baseline

def test_similarity_kdtree_upright_copy_labeled_exactly():
    t = neutral_pose(marker_set="cmu41")
    up = np.array([0.0, 0, 1])
    for seed in range(5):
        rng = np.random.default_rng(seed)
        sigma = rng.permutation(len(t))
        r = axis_rotation(up, rng.uniform(0, 2 * np.pi))
        acquired = (rng.uniform(0.8, 1.2) * t @ r.T + [*rng.uniform(-2000, 2000, 2), 0.0])[sigma]
        np.testing.assert_array_equal(similarity_kdtree_match(t, acquired, up=up * 3.0), sigma)


def test_similarity_kdtree_y_up():
    t = neutral_pose(marker_set="pig", up_axis="y")
    up = np.array([0.0, 1, 0])
    rng = np.random.default_rng(7)
    sigma = rng.permutation(len(t))
    acquired = (0.9 * t @ axis_rotation(up, 2.0).T + [300.0, 0, -800])[sigma]
    np.testing.assert_array_equal(similarity_kdtree_match(t, acquired, up=up), sigma)


def test_similarity_kdtree_count_mismatch():
    # Observed behaviour: with more points than template markers, every node
    # sends a rounded proportional share left; a leaf that receives two points
    # labels neither (-1), so at least n - m points are -1 and the labels that
    # are given are distinct. The extra point itself is not necessarily the
    # one left at -1, and neighbours of the mismatch can be mislabeled.
    t = neutral_pose(marker_set="cmu41")
    m = len(t)
    up = np.array([0.0, 0, 1])
    rng = np.random.default_rng(0)
    sigma = rng.permutation(m)
    acquired = t[sigma]
    for extra in ([[0, 0, 3000.0]], [[50.0, 0, 900], [-50.0, 0, 900]]):
        a = np.vstack([acquired, np.asarray(extra)])
        lab = similarity_kdtree_match(t, a, up=up)
        assert lab.shape == (len(a),)
        assert (lab == -1).sum() >= len(a) - m
        given = lab[lab >= 0]
        assert len(set(given.tolist())) == len(given)
        assert given.max() < m
    # fewer points than markers: labels stay distinct and in range
    lab = similarity_kdtree_match(t, acquired[:-3], up=up)
    given = lab[lab >= 0]
    assert len(set(given.tolist())) == len(given) and given.max() < m
    # (how many stay right depends on which markers are missing: about half here)
    assert (lab == sigma[:-3]).mean() >= 0.4
    # A hand-made 1-D case, worked through by hand. The template's tree splits
    # {0, 100, 150} | {400}, then {0} | {100, 150}, then {100} | {150}. With an
    # extra point at 405 (n=5, m=4) the root sends round(3 * 5/4) = 4 points
    # left, so 405 alone takes the label of 400 (3); on the left, {0} gets
    # round(1 * 4/3) = 1 point (label 0) and the {100, 150} node gets
    # 100, 150, 400 and sends round(1 * 3/2) = 2 left: a two-point leaf
    # (100, 150 -> -1) and 400 labeled as 150 (2).
    t1 = np.array([[0.0, 0, 0], [100, 0, 0], [150, 0, 0], [400, 0, 0]])
    a1 = np.vstack([t1, [[405.0, 0, 0]]])
    lab1 = similarity_kdtree_match(t1, a1, up=up)
    np.testing.assert_array_equal(lab1, [0, -1, -1, 2, 3])
    assert similarity_kdtree_match(t1, np.zeros((0, 3)), up=up).shape == (0,)


# --------------------------------------------------------------------------
# rigid: Horn's method

def _pose(rng, batch=()):
    r = np.array([_random_rotation(rng) for _ in range(int(np.prod(batch)) or 1)])
    return r.reshape(*batch, 3, 3) if batch else r[0]


def test_fit_transform_recovers_rigid_and_similarity():
    rng = np.random.default_rng(0)
    src = rng.uniform(-200, 200, (6, 3))
    r = _pose(rng)
    t = rng.uniform(-1000, 1000, 3)
    dst = src @ r.T + t
    rr, tt, ss, rms = fit_transform(src, dst)
    np.testing.assert_allclose(rr, r, atol=1e-10)
    np.testing.assert_allclose(tt, t, atol=1e-7)
    assert ss == 1.0 and rms < 1e-8
    dst2 = 1.7 * src @ r.T + t
    rr, tt, ss, rms = fit_transform(src, dst2, scale=True)
    np.testing.assert_allclose(rr, r, atol=1e-10)
    np.testing.assert_allclose(tt, t, atol=1e-7)
    assert ss == pytest.approx(1.7, rel=1e-12) and rms < 1e-8
    np.testing.assert_allclose(apply_transform(rr, tt, ss, src), dst2, atol=1e-8)
    # a rigid fit of scaled data keeps s = 1 and reports a residual
    _, _, s1, rms1 = fit_transform(src, dst2)
    assert s1 == 1.0 and rms1 > 10.0


def test_fit_transform_batched_with_nan_and_weights():
    rng = np.random.default_rng(1)
    n_batch, m = 7, 6
    src = rng.uniform(-100, 100, (n_batch, m, 3))
    r = _pose(rng, (n_batch,))
    t = rng.uniform(-500, 500, (n_batch, 3))
    s = rng.uniform(0.5, 2.0, n_batch)
    dst = s[:, None, None] * np.einsum("bij,bmj->bmi", r, src) + t[:, None]
    # NaN points in either set are skipped
    src[0, 1] = np.nan
    dst[2, 4] = np.nan
    dst[3, [0, 5]] = np.nan
    # a corrupted point with zero weight does not matter
    dst[4, 2] += 500.0
    w = np.ones((n_batch, m))
    w[4, 2] = 0.0
    rr, tt, ss, rms = fit_transform(src, dst, scale=True, weights=w)
    np.testing.assert_allclose(rr, r, atol=1e-9)
    np.testing.assert_allclose(tt, t, atol=1e-7)
    np.testing.assert_allclose(ss, s, rtol=1e-10)
    np.testing.assert_allclose(rms, 0.0, atol=1e-8)
    # ... but with equal weights it does
    rr2, _, _, rms2 = fit_transform(src, dst, scale=True)
    assert rms2[4] > 50.0 and not np.allclose(rr2[4], r[4], atol=1e-3)
    # (m,) weights broadcast over the batch
    _, _, ss3, rms3 = fit_transform(src[5], dst[5], scale=True, weights=np.arange(1.0, m + 1))
    assert rms3 < 1e-8 and ss3 == pytest.approx(s[5], rel=1e-10)


def test_fit_transform_src_broadcast():
    rng = np.random.default_rng(2)
    shape = rng.uniform(-50, 50, (4, 3))
    r = _pose(rng, (5,))
    t = rng.uniform(-300, 300, (5, 3))
    dst = np.einsum("bij,mj->bmi", r, shape) + t[:, None]
    rr, tt, ss, _ = fit_transform(shape[None], dst)
    assert rr.shape == (5, 3, 3) and tt.shape == (5, 3) and ss.shape == (5,)
    np.testing.assert_allclose(rr, r, atol=1e-10)


def test_fit_transform_always_proper_rotation():
    rng = np.random.default_rng(3)
    src = rng.uniform(-100, 100, (20, 5, 3))
    mirror = np.diag([1.0, 1.0, -1.0])
    dst = np.einsum("ij,bmj->bmi", mirror, src) @ _pose(rng).T     # reflected input
    rr, _, _, rms = fit_transform(src, dst)
    for r in rr:
        _assert_rotation(r)
    assert (rms > 1.0).all()   # a reflection cannot be fitted by a rotation
    # planar and collinear inputs still give rotations
    flat = src.copy()
    flat[..., 2] = 0.0
    rr, _, _, _ = fit_transform(flat, flat @ mirror.T)
    for r in rr:
        _assert_rotation(r)


def test_fit_transform_min_points():
    rng = np.random.default_rng(4)
    src = rng.uniform(-100, 100, (3, 4, 3))
    dst = src + 10.0
    src[1, :2] = np.nan            # 2 valid points left
    dst[2, 3] = np.nan             # 3 valid points left
    rr, tt, ss, rms = fit_transform(src, dst)
    assert np.isnan(rr[1]).all() and np.isnan(tt[1]).all() and np.isnan(ss[1]) and np.isnan(rms[1])
    np.testing.assert_allclose(tt[[0, 2]], 10.0, atol=1e-9)
    np.testing.assert_allclose(rr[2], np.eye(3), atol=1e-12)
    rr, tt, ss, rms = fit_transform(src, dst, min_points=4)
    assert np.isnan(ss[1]) and np.isnan(ss[2]) and not np.isnan(ss[0])
    rr, tt, ss, rms = fit_transform(src, dst, min_points=2)
    assert not np.isnan(ss).any()
    # all-NaN batch
    rr, tt, ss, rms = fit_transform(np.full((4, 3), np.nan), np.zeros((4, 3)))
    assert np.isnan(rr).all() and np.isnan(rms)
    # points of weight 0 do not count: two weighted points fix no rotation (nor, alone, a
    # scale), in small batches and big ones alike
    w = np.ones((3, 4))
    w[0, :2] = 0.0                 # 2 weighted points among 4 seen
    for n in (3, 600):
        big_src, big_dst, big_w = (np.concatenate([a] * (n // 3)) for a in (src, dst, w))
        rr, tt, ss, rms = fit_transform(big_src, big_dst, scale=True, weights=big_w)
        assert np.isnan(ss[0::3]).all() and np.isnan(rr[0::3]).all()
        np.testing.assert_allclose(ss[2::3], 1.0, atol=1e-9)


# --------------------------------------------------------------------------
# procrustes mean

def test_procrustes_mean_recovers_shape():
    rng = np.random.default_rng(5)
    shape = rng.uniform(-80, 80, (5, 3))
    n = 200
    r = _pose(rng, (n,))
    t = rng.uniform(-2000, 2000, (n, 3))
    frames = np.einsum("fij,mj->fmi", r, shape) + t[:, None] + 0.5 * rng.standard_normal((n, 5, 3))
    frames[rng.random((n, 5)) < 0.15] = np.nan
    mean = procrustes_mean(frames)
    assert mean.shape == (5, 3)
    np.testing.assert_allclose(mean.mean(0), 0.0, atol=1e-9)
    dm = np.linalg.norm(mean[:, None] - mean[None], axis=-1)
    ds = np.linalg.norm(shape[:, None] - shape[None], axis=-1)
    np.testing.assert_allclose(dm, ds, atol=0.3)
    # and it is the true shape up to a rigid transform
    _, _, _, rms = fit_transform(shape, mean)
    assert rms < 0.3


@pytest.mark.filterwarnings("ignore:Mean of empty slice:RuntimeWarning")
def test_procrustes_mean_edge_cases():
    rng = np.random.default_rng(6)
    p = np.full((30, 4, 3), np.nan)
    p[:, :3] = rng.uniform(-50, 50, (1, 3, 3)) + rng.uniform(-5, 5, (30, 1, 3))
    mean = procrustes_mean(p)
    assert np.isnan(mean[3]).all() and not np.isnan(mean[:3]).any()
    two = np.stack([np.zeros((10, 3)), np.tile([30.0, 40.0, 0.0], (10, 1))], axis=1)
    np.testing.assert_allclose(procrustes_mean(two), [[0, 0, -25.0], [0, 0, 25.0]])
    np.testing.assert_array_equal(procrustes_mean(np.ones((5, 1, 3))), [[0.0, 0, 0]])
    assert np.isnan(procrustes_mean(np.full((5, 3, 3), np.nan))).all()
    assert procrustes_mean(np.zeros((0, 3, 3))).shape == (3, 3)
    with pytest.raises(ValueError, match="expected shape"):
        procrustes_mean(np.zeros((5, 3)))


def test_batched_fits_agree_with_lapack_below_and_above_the_qcp_batch_size():
    # fit_transform takes the quaternion-polynomial path for big batches and eigh for
    # small ones: both must give the same similarity (noisy copies, mirrored sets,
    # collinear points, whose rotation about the line is free, and exact copies).
    from kdlabel.engine import rigid

    rng = np.random.default_rng(4)
    src = rng.normal(size=(5, 3)) * 80
    n = rigid._QCP_MIN_BATCH + 50
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w0, x, y, z = q.T
    r = np.stack([w0 * w0 + x * x - y * y - z * z, 2 * (x * y - w0 * z), 2 * (x * z + w0 * y),
                  2 * (x * y + w0 * z), w0 * w0 - x * x + y * y - z * z, 2 * (y * z - w0 * x),
                  2 * (x * z - w0 * y), 2 * (y * z + w0 * x), w0 * w0 - x * x - y * y + z * z], -1).reshape(n, 3, 3)
    dst = 1.2 * src @ np.swapaxes(r, -1, -2) + rng.normal(size=(n, 1, 3)) * 100 + rng.normal(size=(n, 5, 3))
    dst[:20] = -dst[:20]                                             # mirrored: no rotation fits
    line = np.outer(np.arange(5.0), [30.0, 0.0, 0.0])
    srcs = np.broadcast_to(src, dst.shape).copy()
    srcs[20:30] = line
    dst[20:30] = line @ r[20:30].swapaxes(-1, -2) * 0.9
    dst[30:40] = src
    big = fit_transform(srcs, dst, scale=True)
    small = [fit_transform(srcs[i:i + 10], dst[i:i + 10], scale=True) for i in range(0, n, 10)]
    r_big, t_big, s_big, rms_big = big
    r_sm, t_sm, s_sm, rms_sm = (np.concatenate(parts) for parts in zip(*small))
    np.testing.assert_allclose(s_big, s_sm, rtol=1e-9)
    np.testing.assert_allclose(rms_big, rms_sm, rtol=1e-7, atol=1e-5)     # mm
    rest = np.r_[0:20, 30:n]                                         # rotation unique there
    np.testing.assert_allclose(r_big[rest], r_sm[rest], atol=1e-8)
    np.testing.assert_allclose(t_big[rest], t_sm[rest], atol=1e-6)
    np.testing.assert_allclose(r_big[40:], r[40:], atol=0.05)        # and it is the truth
    np.testing.assert_allclose(np.linalg.det(r_big), 1.0, atol=1e-9)


@pytest.mark.parametrize("scale", [False, True])
def test_big_and_small_batch_fits_agree_with_gaps_and_weights(scale):
    # The structure-of-arrays path (>= _QCP_MIN_BATCH fits) against the small-batch path on
    # the same fits: noisy similarities, missing points in either set, weights (some zero).
    from kdlabel.engine import rigid

    rng = np.random.default_rng(11)
    n, m = rigid._QCP_MIN_BATCH + 172, 5
    src = rng.normal(size=(n, m, 3)) * 80
    rot = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    rot *= np.sign(np.linalg.det(rot))[:, None, None]
    dst = (np.einsum("bij,bmj->bmi", rot, src) * rng.uniform(0.8, 1.2, (n, 1, 1))
           + rng.normal(size=(n, 1, 3)) * 500 + rng.normal(size=(n, m, 3)))
    src[rng.random((n, m)) < 0.15] = np.nan
    dst[rng.random((n, m)) < 0.15] = np.nan
    w = rng.uniform(0.05, 2.0, (n, m))
    w[rng.random((n, m)) < 0.1] = 0.0
    big = fit_transform(src, dst, scale=scale, weights=w)
    small = [fit_transform(src[i:i + 50], dst[i:i + 50], scale=scale, weights=w[i:i + 50])
             for i in range(0, n, 50)]
    small = [np.concatenate(part) for part in zip(*small)]
    for a, b in zip(big, small):
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    ok = ~np.isnan(big[2])
    assert 0.5 * n < ok.sum() < n              # some fits have too few points, most do not
    np.testing.assert_allclose(big[0][ok], small[0][ok], atol=1e-7)
    np.testing.assert_allclose(big[1][ok], small[1][ok], atol=1e-5)
    np.testing.assert_allclose(big[2][ok], small[2][ok], rtol=1e-10)
    np.testing.assert_allclose(big[3][ok], small[3][ok], rtol=1e-7, atol=1e-7)
