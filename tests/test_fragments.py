"""Tests of kdlabel.engine.fragments: duplicates, fragments, stitching, computed tracks."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from kdlabel.engine.fragments import (
    Fragments,
    computed_tracks,
    find_fragments,
    remove_duplicates,
    stitch_fragments,
    tracks_points,
)
from kdlabel.engine.kdtree import axis_rotation
from kdlabel.engine.perturb import make_unlabeled
from kdlabel.engine.rigid import apply_transform, fit_transform
from kdlabel.engine.stats import distance_std
from kdlabel.engine.synthetic import generate_trial

NAN = np.nan


# --------------------------------------------------------------------------
# remove_duplicates

def test_remove_duplicates_blanks_later_coincident_columns():
    p = np.array([
        # frame 0: col 1 duplicates col 0; col 2 distinct
        [[1.0, 2, 3], [1.0, 2, 3], [1.0, 2, 9], [NAN, NAN, NAN]],
        # frame 1: col 2 within the 0.5 mm grid of col 1; col 3 = col 0 exactly (triple with nothing)
        [[7.0, 7, 7], [5.0, 5, 5], [5.1, 5, 5], [7.0, 7, 7]],
        # frame 2: three copies of one point -> two removed; col 3 missing
        [[0.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0], [NAN, NAN, NAN]],
        # frame 3: nothing coincides
        [[0.0, 0, 0], [10.0, 0, 0], [0, 10.0, 0], [0, 0, 10.0]],
    ])
    before = p.copy()
    out, n = remove_duplicates(p)
    assert n == 5
    np.testing.assert_array_equal(p, before)           # input untouched
    removed = np.isnan(out[..., 0]) & ~np.isnan(p[..., 0])
    expected = np.zeros((4, 4), dtype=bool)
    expected[0, 1] = expected[1, 2] = expected[1, 3] = expected[2, 1] = expected[2, 2] = True
    np.testing.assert_array_equal(removed, expected)
    # everything else is bit-identical
    keep = ~expected
    np.testing.assert_array_equal(out[keep], p[keep])


def test_remove_duplicates_tolerance_and_empty():
    p = np.array([[[0.0, 0, 0], [3.0, 0, 0]]])
    out, n = remove_duplicates(p)
    assert n == 0 and out is not p
    np.testing.assert_array_equal(out, p)
    _, n = remove_duplicates(p, tol_mm=10.0)      # both round to the 10 mm cell 0
    assert n == 1
    out, n = remove_duplicates(np.full((3, 2, 3), NAN))
    assert n == 0 and np.isnan(out).all()


# --------------------------------------------------------------------------
# find_fragments

def _hand_array():
    n_frames = 8
    p = np.full((n_frames, 3, 3), NAN)
    t = np.arange(n_frames, dtype=float)
    p[[0, 1, 2, 4, 5, 6, 7], 0] = np.stack([t, t, t], -1)[[0, 1, 2, 4, 5, 6, 7]]
    p[1:6, 1] = [[100.0, 0, 0]] * 5
    p[:, 2] = np.stack([t, 0 * t, 0 * t], -1)
    p[5:, 2] += [100.0, 0, 0]            # column 2 jumps by 100 mm at frame 5
    return p


def test_find_fragments_exact_table():
    fr = find_fragments(_hand_array())
    assert isinstance(fr, Fragments)
    assert fr.n == 4
    np.testing.assert_array_equal(fr.column, [0, 0, 1, 2])
    np.testing.assert_array_equal(fr.start, [0, 4, 1, 0])
    np.testing.assert_array_equal(fr.stop, [3, 8, 6, 8])
    np.testing.assert_array_equal(fr.length, [3, 4, 5, 8])
    expected = np.array([[0, -1, 3],
                         [0, 2, 3],
                         [0, 2, 3],
                         [-1, 2, 3],
                         [1, 2, 3],
                         [1, 2, 3],
                         [1, -1, 3],
                         [1, -1, 3]])
    np.testing.assert_array_equal(fr.id_map, expected)
    assert fr.id_map.dtype == np.int32


def test_find_fragments_max_jump_splits():
    p = _hand_array()
    fr = find_fragments(p, max_jump_mm=50.0)
    assert fr.n == 5
    np.testing.assert_array_equal(fr.column, [0, 0, 1, 2, 2])
    np.testing.assert_array_equal(fr.start, [0, 4, 1, 0, 5])
    np.testing.assert_array_equal(fr.stop, [3, 8, 6, 5, 8])
    np.testing.assert_array_equal(fr.id_map[:, 2], [3, 3, 3, 3, 3, 4, 4, 4])
    # a threshold above the jump keeps column 2 whole
    assert find_fragments(p, max_jump_mm=101.0).n == 4
    # below every step: column 0 moves sqrt(3) mm a frame (7 one-frame pieces),
    # column 1 stands still (1 piece), column 2 moves 1 mm a frame (8 pieces)
    assert find_fragments(p, max_jump_mm=0.5).n == 7 + 1 + 8


def test_find_fragments_empty_and_single_frame():
    fr = find_fragments(np.full((5, 2, 3), NAN))
    assert fr.n == 0 and (fr.id_map == -1).all()
    fr = find_fragments(np.zeros((1, 3, 3)), max_jump_mm=1.0)
    np.testing.assert_array_equal(fr.column, [0, 1, 2])
    np.testing.assert_array_equal(fr.stop, [1, 1, 1])


# --------------------------------------------------------------------------
# stitching

def _rigid_motion(n_frames=40, rate=30.0):
    """Four points of one rigid body, translating and turning; (n_frames, 4, 3)."""
    shape = np.array([[0.0, 0, 0], [120, 0, 0], [0, 90, 0], [40, 40, 70]])
    t = np.arange(n_frames) / rate
    out = np.empty((n_frames, 4, 3))
    for f in range(n_frames):
        r = axis_rotation([0.2, 0.3, 1.0], 0.8 * t[f])
        out[f] = shape @ r.T + [800.0 * t[f], 100.0 * np.sin(t[f]), 900.0]
    return out


def test_stitch_hand_made_gap_and_ghost():
    body = _rigid_motion()
    p = np.full((40, 6, 3), NAN)
    p[:, :3] = body[:, :3]
    p[:20, 3] = body[:20, 3]          # marker 3 vanishes at frame 20 ...
    p[22:, 4] = body[22:, 3]          # ... and comes back in column 4 at frame 22
    p[22:, 5] = body[22:, 3] + [0.0, 0, 100.0]     # a ghost 100 mm away, same frame
    fr = find_fragments(p)
    np.testing.assert_array_equal(fr.column, [0, 1, 2, 3, 4, 5])
    track = stitch_fragments(p, fr, rate_hz=30.0)
    np.testing.assert_array_equal(track, [0, 1, 2, 3, 3, 4])
    pts, tmap = tracks_points(p, fr, track)
    assert pts.shape == (40, 5, 3)
    np.testing.assert_array_equal(pts[:20, 3], body[:20, 3])
    np.testing.assert_array_equal(pts[22:, 3], body[22:, 3])
    assert np.isnan(pts[20:22, 3]).all()
    np.testing.assert_array_equal(tmap[:, 4], np.where(np.arange(40) >= 22, 3, -1))
    np.testing.assert_array_equal(tmap[:, 5], np.where(np.arange(40) >= 22, 4, -1))


def test_stitch_respects_max_gap_and_gate():
    body = _rigid_motion()
    p = np.full((40, 5, 3), NAN)
    p[:, :3] = body[:, :3]
    p[:10, 3] = body[:10, 3]
    p[30:, 4] = body[30:, 3]          # a 20-frame gap (0.67 s at 30 Hz)
    fr = find_fragments(p)
    np.testing.assert_array_equal(stitch_fragments(p, fr, rate_hz=30.0), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(stitch_fragments(p, fr, rate_hz=30.0, max_gap_s=1.0), [0, 1, 2, 3, 3])
    # a reappearance 60 mm off the prediction is refused at the default 20 mm gate
    q = p.copy()
    q[30:, 4] += [60.0, 0, 0]
    np.testing.assert_array_equal(stitch_fragments(q, fr, rate_hz=30.0, max_gap_s=1.0), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(
        stitch_fragments(q, fr, rate_hz=30.0, max_gap_s=1.0, gate_mm=80.0), [0, 1, 2, 3, 3])


def test_stitch_empty():
    p = np.full((5, 2, 3), NAN)
    fr = find_fragments(p)
    assert stitch_fragments(p, fr, rate_hz=100.0).shape == (0,)


def test_tracks_points_no_fragments():
    p = np.full((5, 2, 3), NAN)
    fr = find_fragments(p)
    track = stitch_fragments(p, fr, rate_hz=100.0)
    pts, tmap = tracks_points(p, fr, track)
    assert pts.shape == (5, 0, 3) and (tmap == -1).all()


@pytest.fixture(scope="module", params=[("rom", 0), ("rom", 3), ("walk", 1)], ids=str)
def stitched(request):
    motion, seed = request.param
    tr = generate_trial(marker_set="cmu41", motion=motion, duration_s=6, noise_mm=0.5,
                        seed=seed, rate_hz=60.0)
    u = make_unlabeled(tr.points_mm, rate_hz=60.0, seed=seed, fragment=True, shuffle=True)
    fr = find_fragments(u.points_mm)
    track = stitch_fragments(u.points_mm, fr, rate_hz=60.0)
    return tr, u, fr, track


def test_stitch_synthetic_tracks_are_pure(stitched):
    tr, u, fr, track = stitched
    n_markers = tr.points_mm.shape[1]
    assert fr.n > 2 * n_markers                       # really fragmented
    assert track.shape == (fr.n,)
    n_tracks = int(track.max()) + 1
    assert sorted(set(track.tolist())) == list(range(n_tracks))
    for k in range(n_tracks):
        truths = set(u.truth[fr.column[track == k]].tolist())
        assert len(truths) == 1, f"track {k} mixes markers {truths}"
    # close to one track per marker
    assert n_markers <= n_tracks <= n_markers + 4
    per_marker = np.bincount(u.truth[fr.column[np.unique(track, return_index=True)[1]]],
                             minlength=n_markers)
    assert (per_marker >= 1).all()
    assert (per_marker == 1).sum() >= n_markers - 4


def test_tracks_points_assembles_truth(stitched):
    tr, u, fr, track = stitched
    pts, tmap = tracks_points(u.points_mm, fr, track)
    n_tracks = int(track.max()) + 1
    assert pts.shape == (tr.points_mm.shape[0], n_tracks, 3)
    present = ~np.isnan(u.points_mm[..., 0])
    np.testing.assert_array_equal(tmap >= 0, present)
    np.testing.assert_array_equal(tmap[present], track[fr.id_map[present]])
    for k in range(n_tracks):
        marker = u.truth[fr.column[track == k]][0]
        have = ~np.isnan(pts[:, k, 0])
        # every sample of the track is its marker's sample, and it has all of them
        np.testing.assert_array_equal(pts[have, k], tr.points_mm[have, marker])
        cols = np.flatnonzero(np.isin(np.arange(u.points_mm.shape[1]), fr.column[track == k]))
        np.testing.assert_array_equal(have, present[:, cols].any(axis=1))


# --------------------------------------------------------------------------
# computed tracks

@pytest.fixture(scope="module")
def computed_scene():
    tr = generate_trial(marker_set="cmu41", motion="walk", duration_s=4, noise_mm=0.5, seed=1,
                        rate_hz=30.0)
    body = tr.points_mm + [6000.0, 0, 0]      # the walk stays >= 3 m from the origin
    n = body.shape[0]
    pelvis = [tr.labels.index(m) for m in ("LFWT", "RFWT", "LBWT", "RBWT")]
    ref = body[0, pelvis] - body[0, pelvis].mean(0)
    r, t, _, _ = fit_transform(np.broadcast_to(ref, (n, 4, 3)), body[:, pelvis])
    # a computed "bone surface": six points moving exactly with the pelvis
    surface = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100], [60, 60, 0], [-50, 0, 80]])
    group = apply_transform(r, t, 1.0, surface)
    knee = tr.labels.index("LKNE")
    # a point at a fixed offset from one marker, inside the body (like a joint centre computed
    # from a skin marker): 40 mm from the knee marker towards the pelvis' centre line
    inward = body[:, pelvis].mean(1) - body[:, knee]
    inward[:, 2] = 0.0
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    offset = (body[:, knee] + 40.0 * inward)[:, None]
    time = np.arange(n) / 30.0
    angles = np.stack([30 * np.sin(time), 10 * np.cos(2 * time), 5 * np.sin(3 * time + 1)], -1)[:, None]
    pts = np.concatenate([body, group, offset, angles], axis=1)
    return pts, knee


GROUP = list(range(41, 47))
OFFSET = 47
ANGLES = 48


def test_computed_tracks_flags_rigid_group_and_far_points(computed_scene):
    pts, knee = computed_scene
    flagged = computed_tracks(pts)
    assert flagged.shape == (pts.shape[1],)
    # the surface group, the knee offset (the inner one of its exact pair) and the angles
    np.testing.assert_array_equal(np.flatnonzero(flagged), GROUP + [OFFSET, ANGLES])
    assert not flagged[knee]


def test_computed_tracks_without_exact_pair_rules_keeps_groups_and_pairs(computed_scene):
    """exact_pairs=False (label_trial's second look when the first flags most of a trial's
    markers): the axis rule still finds the group's origin and its three orthonormal axis ends
    (its first four points) and the far test the angle column; the group's other two points and
    the knee's offset point stay."""
    pts, knee = computed_scene
    np.testing.assert_array_equal(np.flatnonzero(computed_tracks(pts, exact_pairs=False)),
                                  GROUP[:4] + [ANGLES])


def test_computed_tracks_real_markers_not_flagged(computed_scene):
    pts, _ = computed_scene
    assert not computed_tracks(pts[:, :41]).any()
    # a marker plus one offset point inside the body: only the offset point is flagged
    np.testing.assert_array_equal(
        np.flatnonzero(computed_tracks(np.concatenate([pts[:, :41], pts[:, [OFFSET]]], axis=1))), [41])
    # the far-away test alone: only the angle column
    np.testing.assert_array_equal(
        np.flatnonzero(computed_tracks(np.concatenate([pts[:, :41], pts[:, [ANGLES]]], axis=1))), [41])
    # a larger body radius keeps the angle column
    assert not computed_tracks(pts[:, list(range(41)) + [ANGLES]], body_radius_mm=1e5).any()
    # a rigid plate of four noisy markers (rigid to a tenth of a mm, like real cluster plates)
    rng = np.random.default_rng(0)
    plate = pts[:, GROUP[:4]] + rng.normal(0.0, 0.1, size=pts[:, GROUP[:4]].shape)
    assert not computed_tracks(np.concatenate([pts[:, :41], plate], axis=1)).any()


def test_computed_frame_origin_with_axes_scaled_per_frame(computed_scene):
    """A computed segment frame: an origin and three orthonormal axis ends around it. Some
    exports scale the axes from frame to frame (130 +- 2 mm): origin and ends are all flagged."""
    pts, knee = computed_scene
    body = pts[:, :41]
    n = body.shape[0]
    time = np.arange(n) / 30.0
    # Near the knee, but not at a fixed offset from it (that alone would flag it).
    origin = body[:, knee] + np.stack([0 * time, 5.0 * np.sin(time), 80.0 + 0 * time], -1)
    length = 130.0 + 2.0 * np.sin(3.0 * time)
    a = 0.5 * np.sin(time)
    rot = np.stack([np.stack([np.cos(a), -np.sin(a), 0 * a], -1), np.stack([np.sin(a), np.cos(a), 0 * a], -1),
                    np.stack([0 * a, 0 * a, 1 + 0 * a], -1)], axis=1)              # (n, 3, 3) about z
    ends = origin[:, None] + length[:, None, None] * np.swapaxes(rot, 1, 2)        # rows: rotated axes
    q = np.concatenate([body, origin[:, None], ends], axis=1)
    np.testing.assert_array_equal(np.flatnonzero(computed_tracks(q)), [41, 42, 43, 44])
    # Three points at equal distances that are not orthonormal axes (on a narrow cone about
    # the vertical, 120 degrees apart) are flagged, but leave the common point alone.
    phi = np.deg2rad([0.0, 120.0, 240.0])
    theta = np.deg2rad(30.0)
    cone = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.full(3, np.cos(theta))], -1)
    tips = origin[:, None] + length[:, None, None] * cone[None]
    got = computed_tracks(np.concatenate([body, origin[:, None], tips], axis=1))
    np.testing.assert_array_equal(np.flatnonzero(got), [42, 43, 44])


def test_computed_tracks_group_with_gaps_and_sizes(computed_scene):
    pts, _ = computed_scene
    q = pts[:, :47].copy()
    q[::3, 42] = NAN                 # gaps do not hide the exact distances
    np.testing.assert_array_equal(np.flatnonzero(computed_tracks(q)), GROUP)
    # three points of the group alone: too few for a group (plates have three or four markers)
    three = computed_tracks(pts[:, :44])
    assert not three[:41].any()
    # coincident group points (< 5 mm apart) do not make a group
    c = pts[:, :47].copy()
    for k, j in enumerate(GROUP[1:]):
        c[:, j] = c[:, 41] + [0.5 * (k + 1), 0, 0]
    assert not computed_tracks(c)[:41].any()
    assert computed_tracks(np.zeros((10, 1, 3))).shape == (1,)
    assert not computed_tracks(np.full((10, 3, 3), NAN)).any()


def test_computed_tracks_point_exact_with_three_of_a_group(computed_scene):
    """A foot model's five points: three exact with each other and with the two others, which
    are each a little looser with one another (cmu_16_07's LTO0 and LTOE1: 0.044 mm between them,
    0.03 mm to the other three). The three have four exact partners and are flagged; the two have
    only three, and are flagged for being exact with three flagged points that are exact with
    each other."""
    pts, _ = computed_scene
    body = pts[:, :41]
    core = pts[:, GROUP[:3]]
    rng = np.random.default_rng(4)
    two = pts[:, GROUP[3:5]] + rng.normal(0.0, 0.032, size=pts[:, GROUP[3:5]].shape)
    q = np.concatenate([body, core, two], axis=1)
    sd = distance_std(q)[0]
    assert sd[44, 41:44].max() < 0.04 and sd[45, 41:44].max() < 0.04 and sd[44, 45] > 0.04
    np.testing.assert_array_equal(np.flatnonzero(computed_tracks(q, std_mm=0.04)), [41, 42, 43, 44, 45])
    # Without the three, the two are a lone pair of marker-like points (not exact): kept
    assert not computed_tracks(np.concatenate([body, two], axis=1), std_mm=0.04).any()


def _equal_distance_ends_plain(q, o, ro, members, size, strict_mm):
    """_equal_distance_ends without its screen: every pair of every group over every frame."""
    out = []
    for g, k in zip(members, size):
        g = g[:k]
        d = np.linalg.norm(q[np.ix_(ro, g)] - q[ro, o][:, None], axis=-1)             # (f, k)
        diff = d[:, :, None] - d[:, None, :]
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            same = (np.nanstd(diff, axis=0) < strict_mm) & (np.abs(np.nanmean(diff, axis=0)) < 0.1)
        np.fill_diagonal(same, True)
        mem = np.flatnonzero(same.sum(axis=1) >= 3)
        if mem.size >= 3:
            out.append((g[mem], d[:, mem]))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_equal_distance_screen_keeps_what_every_frame_keeps(seed):
    """The few-frame screen of computed_tracks' axes test drops no group that the test over
    every frame keeps: points around a common one whose distances differ from a reference by
    nothing, by a constant under and over the 0.1 mm mean limit, by noise under and over the
    std limit, by a single spike (seen or not by the screen), with gaps."""
    from kdlabel.engine.fragments import _equal_distance_ends

    rng = np.random.default_rng(seed)
    f = 120
    o = rng.normal(0.0, 200.0, (f, 3))
    radius = 150.0 + 5.0 * np.sin(np.arange(f) / 9.0)
    offsets = [np.zeros(f), np.zeros(f), np.full(f, 0.05), np.full(f, 0.15),
               rng.normal(0.0, 0.004, f), rng.normal(0.0, 0.03, f), np.zeros(f), np.zeros(f)]
    offsets[6][rng.integers(f)] = 0.5                # a spike in one frame
    offsets[7][::7] = 0.3
    dirs = rng.normal(size=(len(offsets), f, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    pts = o[None] + (radius[None, :, None] + np.array(offsets)[:, :, None]) * dirs
    q = np.concatenate([o[:, None], np.swapaxes(pts, 0, 1)], axis=1)                   # (f, 9, 3)
    q[rng.random(q.shape[:2]) < 0.1] = NAN
    q[:, 0][rng.random(f) < 0.05] = NAN
    ro = np.flatnonzero(~np.isnan(q[:, 0, 0]))
    groups = [rng.permutation(np.arange(1, 9))[:rng.integers(3, 9)] for _ in range(12)]
    size = np.array([len(g) for g in groups])
    members = np.zeros((len(groups), 12), dtype=int)
    for i, g in enumerate(groups):
        members[i, :len(g)] = g
    got = _equal_distance_ends(q, 0, ro, members, size, 0.0125)
    want = _equal_distance_ends_plain(q, 0, ro, members, size, 0.0125)
    assert len(want) > 0
    assert [sorted(e.tolist()) for e, _ in got] == [sorted(e.tolist()) for e, _ in want]
    for (e1, d1), (e2, d2) in zip(got, want):
        np.testing.assert_array_equal(d1[:, np.argsort(e1)], d2[:, np.argsort(e2)])


@pytest.mark.parametrize("seed", range(4))
def test_batched_equal_distance_screen_rejects_only_what_the_test_rejects(seed):
    """computed_tracks screens many common points at once before the axes test: a common
    point it rejects has no group that the test over every frame keeps, and it does reject
    those whose groups all fail (points at unequal distances from it)."""
    from kdlabel.engine.fragments import _screen_equal_distances

    rng = np.random.default_rng(seed)
    f = 150
    n_o = 5
    centres = rng.normal(0.0, 300.0, (n_o, f, 3)) + np.cumsum(rng.normal(0.0, 3.0, (n_o, f, 3)), axis=1)
    cols = [c for c in centres]
    for i in range(n_o):
        radius = 120.0 + 4.0 * np.sin(np.arange(f) / (7.0 + i))
        # Common points 0 and 2: axis ends (equal distances, one off by a constant); the
        # others: points at distances of their own.
        offs = ([np.zeros(f), np.zeros(f), np.full(f, 0.05), np.full(f, 0.4)] if i % 2 == 0 else
                [rng.normal(0.0, 1.0, f) + 3.0 * j for j in range(4)])
        for off in offs:
            d = rng.normal(size=(f, 3))
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            cols.append(centres[i] + (radius + off)[:, None] * d)
    q = np.stack(cols, axis=1)                                                      # (f, n_o + 4 n_o, 3)
    q[rng.random(q.shape[:2]) < 0.08] = NAN
    seen = ~np.isnan(q[..., 0])
    items = []
    for i in range(n_o):
        own = n_o + 4 * i + np.arange(4)
        others = np.setdiff1d(np.arange(n_o, q.shape[1]), own)
        groups = [own, own[:3], np.concatenate([own[:2], rng.choice(others, 2, replace=False)]),
                  rng.choice(others, 4, replace=False)]
        size = np.array([len(g) for g in groups])
        members = np.zeros((len(groups), 12), dtype=int)
        for r, g in enumerate(groups):
            members[r, :len(g)] = g
        items.append((i, members, size))
    may = _screen_equal_distances(q, seen, items, 0.0125)
    kept = [bool(_equal_distance_ends_plain(q, o, np.flatnonzero(seen[:, o]), m, s, 0.0125))
            for o, m, s in items]
    assert kept == [True, False, True, False, True]
    assert all(may[i] for i in range(n_o) if kept[i])
    assert not may[1] and not may[3]
