"""Tests of kdlabel.engine.stats (distance statistics) and kdlabel.engine.spectral (clustering)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from kdlabel.engine.spectral import (
    RigidClusters,
    hierarchical_rigid_clusters,
    njw_spectral,
    self_tuning_affinity,
)
from kdlabel.engine.stats import DistanceStats, distance_std, pairwise_distances
from kdlabel.engine.synthetic import generate_trial


def _random_with_gaps(n_frames=300, n=6, seed=0, p_missing=0.3):
    rng = np.random.default_rng(seed)
    p = rng.normal(0, 200, (n_frames, n, 3))
    p[rng.random((n_frames, n)) < p_missing] = np.nan
    return p


def _reference(p):
    """Per pair: (std, mean, count) over co-visible frames, computed the plain way."""
    n = p.shape[1]
    std = np.full((n, n), np.nan)
    mean = np.full((n, n), np.nan)
    count = np.zeros((n, n), dtype=int)
    for i in range(n):
        for j in range(n):
            both = ~np.isnan(p[:, i, 0]) & ~np.isnan(p[:, j, 0])
            count[i, j] = both.sum()
            if both.any():
                d = np.linalg.norm(p[both, i] - p[both, j], axis=-1)
                std[i, j] = np.std(d)
                mean[i, j] = np.mean(d)
    return std, mean, count


# --------------------------------------------------------------------------
# stats

def test_pairwise_distances_exact_and_nan():
    p = np.array([[0.0, 0, 0], [3, 4, 0], [np.nan, 0, 0], [0, 0, 2]])
    d = pairwise_distances(p)
    assert d.shape == (4, 4)
    assert d[0, 1] == d[1, 0] == 5.0
    assert d[0, 3] == 2.0
    assert d[1, 3] == pytest.approx(np.sqrt(9 + 16 + 4))
    assert np.isnan(d[2]).all() and np.isnan(d[:, 2]).all()
    assert d[0, 0] == 0.0
    # batched: leading axes are kept
    batch = np.stack([p, p + 10.0])
    db = pairwise_distances(batch)
    assert db.shape == (2, 4, 4)
    np.testing.assert_allclose(db[1], d, equal_nan=True)


def test_distance_std_matches_nanstd_with_gaps():
    p = _random_with_gaps(seed=1)
    std, mean, count = distance_std(p)
    rstd, rmean, rcount = _reference(p)
    np.testing.assert_array_equal(count, rcount)
    off = ~np.eye(p.shape[1], dtype=bool)
    np.testing.assert_allclose(std[off], rstd[off], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(mean, rmean, rtol=1e-12)
    np.testing.assert_array_equal(np.diag(std), 0.0)
    # nanstd of the NaN-masked distances gives the same thing
    d = pairwise_distances(p)
    np.testing.assert_allclose(std[0, 1], np.nanstd(d[:, 0, 1]), rtol=1e-9)
    assert std[0, 1] > 10.0  # random points: not a degenerate comparison


def test_incremental_update_equals_batch():
    p = _random_with_gaps(n_frames=700, n=5, seed=2)   # > 256 frames: internal chunks
    batch = DistanceStats(5).update(p)
    inc = DistanceStats(5)
    rng = np.random.default_rng(3)
    start = 0
    while start < p.shape[0]:
        size = int(rng.integers(1, 90))
        inc.update(p[start:start + size])
        start += size
    one = DistanceStats(5)
    for frame in p:                 # one (n_tracks, 3) frame at a time
        one.update(frame)
    for st in (inc, one):
        np.testing.assert_array_equal(st.count_, batch.count_)
        np.testing.assert_allclose(st.std(), batch.std(), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(st.mean(), batch.mean(), rtol=1e-12)
    rstd, _, _ = _reference(p)
    off = ~np.eye(5, dtype=bool)
    np.testing.assert_allclose(inc.std()[off], rstd[off], rtol=1e-9)


def test_update_returns_self_and_rejects_bad_shapes():
    st = DistanceStats(3)
    assert st.update(np.zeros((3, 3))) is st
    with pytest.raises(ValueError, match="expected shape"):
        st.update(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="expected shape"):
        st.update(np.zeros((2, 3, 2)))
    with pytest.raises(ValueError):
        DistanceStats(-1)
    with pytest.raises(ValueError, match="expected shape"):
        distance_std(np.zeros((5, 3)))


def test_min_count_gives_nan():
    p = np.full((10, 3, 3), np.nan)
    p[:, 0] = np.arange(10)[:, None] * [1.0, 0, 0]
    p[:, 1] = [100.0, 0, 0]
    p[:3, 2] = [[0, 5, 0], [0, 7, 0], [0, 9, 0]]      # co-visible with 0 and 1 in 3 frames
    std, mean, count = distance_std(p, min_count=3)
    assert count[0, 2] == 3 and count[1, 2] == 3 and count[0, 1] == 10
    np.testing.assert_allclose(std[0, 1], np.std(100.0 - np.arange(10)))
    np.testing.assert_allclose(std[0, 2], np.std([5.0, np.hypot(1, 7), np.hypot(2, 9)]))
    std4, _, _ = distance_std(p, min_count=4)
    assert np.isnan(std4[0, 2]) and np.isnan(std4[2, 1])
    assert not np.isnan(std4[0, 1])
    assert (np.diag(std4) == 0).all()
    # the mean needs only one frame
    assert mean[0, 2] == pytest.approx(np.mean([5.0, np.hypot(1, 7), np.hypot(2, 9)]))
    # a single co-visible frame: NaN std at the default min_count=2
    st = DistanceStats(2).update(np.array([[[0.0, 0, 0], [1, 0, 0]]]))
    assert np.isnan(st.std()[0, 1])
    assert st.std(min_count=1)[0, 1] == 0.0
    assert st.mean()[0, 1] == 1.0


def test_never_co_visible_is_nan():
    p = np.full((20, 3, 3), np.nan)
    p[:10, 0] = np.random.default_rng(0).normal(size=(10, 3))
    p[10:, 1] = np.random.default_rng(1).normal(size=(10, 3))
    p[:, 2] = 0.0
    std, mean, count = distance_std(p)
    assert count[0, 1] == 0
    assert np.isnan(std[0, 1]) and np.isnan(std[1, 0])
    assert np.isnan(mean[0, 1])
    assert np.isfinite(std[0, 2]) and np.isfinite(std[1, 2])
    assert count[0, 2] == 10 and count[1, 2] == 10 and count[2, 2] == 20


def test_numerical_stability_large_offsets():
    # Coordinates ~1e5 mm, pair distances up to ~2e5 mm, and motions of a
    # micrometre: a naive E[d^2] - E[d]^2 would lose everything.
    rng = np.random.default_rng(5)
    n_frames = 400
    base = np.array([[1e5, 1e5, 1e5], [-1e5, 1e5, 1e5], [1e5, 1e5 + 50.0, 1e5]])
    wobble = 1e-3 * rng.standard_normal((n_frames, 3, 3))
    p = base[None] + wobble
    p[rng.random((n_frames, 3)) < 0.1] = np.nan
    std, mean, _ = distance_std(p)
    rstd, rmean, _ = _reference(p)
    off = ~np.eye(3, dtype=bool)
    assert (rstd[off] > 2e-4).all() and (rstd[off] < 5e-3).all()
    np.testing.assert_allclose(std[off], rstd[off], rtol=1e-3)
    np.testing.assert_allclose(mean, rmean, rtol=1e-12)
    # incremental on the same data agrees too
    inc = DistanceStats(3)
    for k in range(0, n_frames, 37):
        inc.update(p[k:k + 37])
    np.testing.assert_allclose(inc.std()[off], rstd[off], rtol=1e-3)


def test_max_samples_uses_evenly_spaced_frames():
    p = _random_with_gaps(n_frames=1000, n=4, seed=7)
    std, mean, count = distance_std(p, max_samples=50)
    idx = np.unique(np.linspace(0, 999, 50).round().astype(int))
    rstd, rmean, rcount = _reference(p[idx])
    np.testing.assert_array_equal(count, rcount)
    assert count.max() <= 50
    off = ~np.eye(4, dtype=bool)
    np.testing.assert_allclose(std[off], rstd[off], rtol=1e-9)


# --------------------------------------------------------------------------
# self-tuning affinity (Eq. 1)

def test_affinity_eq1_exact():
    d = np.array([[0.0, 1.0, 4.0, 9.0],
                  [1.0, 0.0, 2.0, 8.0],
                  [4.0, 2.0, 0.0, 3.0],
                  [9.0, 8.0, 3.0, 0.0]])
    a = self_tuning_affinity(d, k_neighbors=2, floor_mm=0.1)
    # delta_i = 2nd smallest off-diagonal entry of row i
    delta = np.array([4.0, 2.0, 3.0, 8.0])
    expected = np.exp(-d ** 2 / (2 * delta[:, None] * delta[None, :]))
    np.fill_diagonal(expected, 0.0)
    np.testing.assert_allclose(a, expected, rtol=1e-12)
    np.testing.assert_allclose(a, a.T)
    assert (np.diag(a) == 0).all()
    # K = 1: nearest neighbour
    a1 = self_tuning_affinity(d, k_neighbors=1, floor_mm=0.1)
    delta1 = np.array([1.0, 1.0, 2.0, 3.0])
    assert a1[0, 3] == pytest.approx(np.exp(-81 / (2 * 1.0 * 3.0)))
    assert a1[1, 2] == pytest.approx(np.exp(-4 / (2 * delta1[1] * delta1[2])))
    # K clipped to n - 1 (= the farthest neighbour)
    abig = self_tuning_affinity(d, k_neighbors=50, floor_mm=0.1)
    delta3 = np.array([9.0, 8.0, 4.0, 9.0])
    assert abig[2, 3] == pytest.approx(np.exp(-9 / (2 * 4.0 * 9.0)))
    assert abig[0, 1] == pytest.approx(np.exp(-1 / (2 * delta3[0] * delta3[1])))


def test_affinity_nan_is_zero_and_floor():
    d = np.array([[0.0, 0.0, np.nan],
                  [0.0, 0.0, 0.2],
                  [np.nan, 0.2, 0.0]])
    a = self_tuning_affinity(d, k_neighbors=1, floor_mm=0.5)
    assert a[0, 2] == 0.0 and a[2, 0] == 0.0
    # delta_0 = delta_1 = 0 -> floored to 0.5; delta_2 = 0.2 -> 0.5
    assert a[0, 1] == 1.0
    assert a[1, 2] == pytest.approx(np.exp(-0.04 / (2 * 0.5 * 0.5)))
    # perfectly rigid: no division by zero, all ones off the diagonal
    z = self_tuning_affinity(np.zeros((4, 4)))
    np.testing.assert_array_equal(z, 1.0 - np.eye(4))
    assert np.isfinite(z).all()
    # tiny cases
    assert self_tuning_affinity(np.zeros((1, 1))).shape == (1, 1)
    with pytest.raises(ValueError, match="square"):
        self_tuning_affinity(np.zeros((2, 3)))


def test_affinity_too_few_observed_neighbours_uses_farthest_seen():
    d = np.array([[0.0, 2.0, np.nan, np.nan],
                  [2.0, 0.0, 1.0, 3.0],
                  [np.nan, 1.0, 0.0, 5.0],
                  [np.nan, 3.0, 5.0, 0.0]])
    a = self_tuning_affinity(d, k_neighbors=2, floor_mm=0.1)
    # row 0 sees one neighbour only: delta_0 = 2; delta_1 = 2, delta_2 = 5, delta_3 = 5
    assert a[0, 1] == pytest.approx(np.exp(-4 / (2 * 2.0 * 2.0)))
    assert a[1, 3] == pytest.approx(np.exp(-9 / (2 * 2.0 * 5.0)))
    assert a[0, 2] == 0.0 and a[0, 3] == 0.0


# --------------------------------------------------------------------------
# NJW

def _blocks(sizes, within=1.0, across=1e-3, seed=0):
    rng = np.random.default_rng(seed)
    n = sum(sizes)
    a = np.full((n, n), across)
    truth = np.repeat(np.arange(len(sizes)), sizes)
    a[truth[:, None] == truth[None, :]] = within
    a = a * rng.uniform(0.8, 1.0, (n, n))
    a = (a + a.T) / 2
    np.fill_diagonal(a, 0.0)
    perm = rng.permutation(n)
    return a[np.ix_(perm, perm)], truth[perm]


def _same_partition(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return all(len(set(b[a == k])) == 1 for k in set(a)) and len(set(a)) == len(set(b))


@pytest.mark.parametrize("sizes", [(4, 6), (7, 3), (5, 5, 5)])
def test_njw_separates_blocks(sizes):
    a, truth = _blocks(sizes, seed=sum(sizes))
    lab = njw_spectral(a, len(sizes))
    assert lab.shape == truth.shape
    assert _same_partition(lab, truth)


def test_njw_small_and_bad_input():
    np.testing.assert_array_equal(njw_spectral(np.zeros((2, 2)), 2), [0, 1])
    np.testing.assert_array_equal(njw_spectral(np.zeros((1, 1)), 3), [0])
    with pytest.raises(ValueError, match="n_clusters"):
        njw_spectral(np.zeros((4, 4)), 0)


def test_njw_deterministic():
    a, _ = _blocks((5, 6), seed=4)
    np.testing.assert_array_equal(njw_spectral(a, 2), njw_spectral(a, 2))


# --------------------------------------------------------------------------
# hierarchical rigid clustering

def test_hierarchical_on_constructed_std():
    # three rigid groups (std <= 1 mm) that move far apart from each other
    groups = [[0, 3, 6], [1, 4, 7, 9], [2, 5, 8]]
    n = 10
    rng = np.random.default_rng(0)
    s = rng.uniform(40, 80, (n, n))
    for g in groups:
        s[np.ix_(g, g)] = rng.uniform(0.2, 1.0, (len(g), len(g)))
    s = (s + s.T) / 2
    np.fill_diagonal(s, 0.0)
    rc = hierarchical_rigid_clusters(s)
    assert isinstance(rc, RigidClusters)
    assert rc.n_clusters == 3
    # labels numbered in order of the first member
    np.testing.assert_array_equal(rc.labels, [0, 1, 2, 0, 1, 2, 0, 1, 2, 1])
    for k, g in enumerate(groups):
        np.testing.assert_array_equal(rc.members(k), g)
        assert rc.max_std_mm[k] == pytest.approx(s[np.ix_(g, g)].max())
    # rigid clusters never straddle the top-level parts
    for k in range(rc.n_clusters):
        assert len(set(rc.part[rc.members(k)])) == 1
    assert set(rc.part) == {0, 1}


def test_hierarchical_trivial_sizes():
    rc0 = hierarchical_rigid_clusters(np.zeros((0, 0)))
    assert rc0.n_clusters == 0 and rc0.labels.shape == (0,)
    rc1 = hierarchical_rigid_clusters(np.zeros((1, 1)))
    assert rc1.n_clusters == 1 and list(rc1.labels) == [0]
    # a single rigid group stays together below the top split's parts
    rc = hierarchical_rigid_clusters(np.full((4, 4), 0.5) - 0.5 * np.eye(4), rigid_tol_mm=12.0)
    assert rc.max_std_mm.max() <= 12.0


def _bones(trial):
    placed = trial.subject.marker_offsets_mm[trial.marker_set]
    return [placed[m][0] for m in trial.labels]


@pytest.fixture(scope="module", params=[0, 3])
def rom_clusters(request):
    tr = generate_trial(marker_set="cmu41", motion="rom", duration_s=6, noise_mm=0.5,
                        seed=request.param, rate_hz=60.0)
    std, _, _ = distance_std(tr.points_mm)
    return tr, std, hierarchical_rigid_clusters(std)


def test_hierarchical_head_and_pelvis_are_clusters(rom_clusters):
    tr, _, rc = rom_clusters
    names = tr.labels
    clusters = [{names[i] for i in rc.members(k)} for k in range(rc.n_clusters)]
    assert {"LFHD", "RFHD", "LBHD", "RBHD"} in clusters
    assert {"LFWT", "RFWT", "LBWT", "RBWT"} in clusters
    # each forearm's wrist bar stays together
    for s in "LR":
        assert rc.labels[names.index(f"{s}WRA")] == rc.labels[names.index(f"{s}WRB")]
        assert rc.labels[names.index(f"{s}FRM")] == rc.labels[names.index(f"{s}WRA")]


def test_hierarchical_sides_and_limbs_apart(rom_clusters):
    tr, _, rc = rom_clusters
    names = tr.labels
    limb = {s: {i for i, m in enumerate(names) if m[0] == s and m[1:] not in ("SHO", "FHD", "BHD", "FWT", "BWT", "BAC")}
            for s in "LR"}
    legs = {i for i, m in enumerate(names) if m[1:] in ("THI", "KNE", "SHN", "ANK", "HEE", "TOE", "MT5")}
    feet = {s: {names.index(s + m) for m in ("HEE", "TOE", "MT5")} for s in "LR"}
    for k in range(rc.n_clusters):
        mem = set(rc.members(k).tolist())
        # no cluster holds limb markers of both sides, or a leg and anything else
        assert not (mem & limb["L"] and mem & limb["R"]), [names[i] for i in mem]
        assert not (mem & legs) or mem <= legs, [names[i] for i in mem]
        assert not (mem & feet["L"] and mem & feet["R"])
    # the left foot's markers are one cluster, the right foot's another
    assert len({rc.labels[i] for i in feet["L"]}) == 1
    assert len({rc.labels[i] for i in feet["R"]}) == 1
    assert rc.labels[min(feet["L"])] != rc.labels[min(feet["R"])]


def test_hierarchical_clusters_are_rigid_and_nested_in_parts(rom_clusters):
    tr, std, rc = rom_clusters
    assert rc.labels.shape == (41,)
    assert sorted(set(rc.labels)) == list(range(rc.n_clusters))
    assert 10 <= rc.n_clusters <= 20
    for k in range(rc.n_clusters):
        mem = rc.members(k)
        expected = std[np.ix_(mem, mem)].max() if len(mem) > 1 else 0.0
        assert rc.max_std_mm[k] == pytest.approx(expected)
        if len(mem) > 1:
            assert rc.max_std_mm[k] <= 12.0
        assert len(set(rc.part[mem])) == 1, "a rigid cluster straddles the top-level split"
    # the first split cuts the body in two non-trivial parts
    sizes = np.bincount(rc.part, minlength=2)
    assert sizes.min() >= 4
    # and the head and pelvis land in the same part as each other
    names = tr.labels
    assert rc.part[names.index("LFHD")] == rc.part[names.index("LFWT")]
    # nearly rigid bone pairs are never split
    bones = _bones(tr)
    for b in ("head", "pelvis", "foot_l", "foot_r"):
        idx = [i for i, x in enumerate(bones) if x == b]
        assert len(set(rc.labels[idx])) == 1, b


def _assert_plain_statistics(got, p):
    """``got`` (DistanceStats) holds the NaN-masked count, mean and std of every pair of p;
    returns the counts."""
    d = pairwise_distances(p)
    count = (~np.isnan(d)).sum(axis=0)
    np.testing.assert_array_equal(got.count_, count)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        np.testing.assert_allclose(got.mean(), np.nanmean(d, axis=0), rtol=1e-12)
        want = np.where(count >= 2, np.nanstd(d, axis=0), np.nan)
    np.fill_diagonal(want, 0.0)
    np.testing.assert_allclose(got.std(), want, rtol=1e-9, atol=1e-9)
    return count


@pytest.mark.parametrize("n, visible", [(90, 0.9), (200, 0.1), (30, 0.1)])
def test_many_or_sparse_tracks_give_the_plain_statistics(n, visible):
    """The frame-by-frame path (many tracks, or few present at a time, as in a trial cut
    into fragments) gives the NaN-masked mean and std of every pair."""
    rng = np.random.default_rng(n)
    p = rng.normal(0.0, 300.0, (60, n, 3))
    p[rng.random((60, n)) > visible] = np.nan
    count = _assert_plain_statistics(DistanceStats(n).update(p), p)
    assert (count >= 2).sum() > 2 * n  # not a degenerate comparison


def test_lanes_of_fragments_give_the_plain_statistics():
    """Many tracks present at a time, cut into fragments that end and start (each in a column
    of its own, lanes reused), some with gaps of their own, added in two updates that split
    fragments: the lane path gives the plain statistics of every pair."""
    rng = np.random.default_rng(11)
    n_frames, n_markers = 80, 90
    cols = []
    for _ in range(n_markers):
        x = rng.normal(0.0, 300.0, (n_frames, 3))
        cuts = np.sort(rng.choice(np.arange(5, n_frames - 5), size=rng.integers(0, 4), replace=False))
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, n_frames]):
            col = np.full((n_frames, 3), np.nan)
            col[a:b] = x[a:b]
            cols.append(col)
    p = np.stack(cols, axis=1)
    p[rng.random(p.shape[:2]) < 0.05] = np.nan              # gaps inside fragments
    p = p[:, rng.permutation(p.shape[1])]
    n = p.shape[1]
    assert (~np.isnan(p[..., 0])).sum(axis=1).max() > DistanceStats._SPARSE_MAX_PRESENT
    got = DistanceStats(n).update(p[:33]).update(p[33:])
    count = _assert_plain_statistics(got, p)
    np.testing.assert_array_equal(got.mean(), got.mean().T)
    assert (count[~np.eye(n, dtype=bool)] == 0).sum() > n     # fragments of one marker never meet


def test_sparse_path_mixed_frames_and_updates_in_parts():
    """Frames with every track present, frames with a few, frames with one track alone and
    empty frames, added in two updates, give the plain statistics (the sparse path stacks the
    frames by how many tracks are present: every group must land on its own pairs)."""
    rng = np.random.default_rng(7)
    n = 70
    p = rng.normal(0.0, 300.0, (90, n, 3))
    vis = rng.random((90, n)) < rng.choice([0.05, 0.2, 0.6], size=(90, 1))
    vis[::9] = True                       # all present
    vis[4] = False
    vis[4, 3] = True                      # one track alone
    vis[5] = False                        # empty
    p[~vis] = np.nan
    got = DistanceStats(n).update(p[:40]).update(p[40:])
    _assert_plain_statistics(got, p)
    np.testing.assert_array_equal(got.mean(), got.mean().T)
