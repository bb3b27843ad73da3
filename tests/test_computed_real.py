"""Model points mixed into a real Plug-in Gait export, found without names (real data).

``pig_BELT_C_motion`` carries, beside its 35 markers, the points Nexus
computed from them: segment origins with their axis ends (``LFEO``,
``LFEA`` ...), joint centres at a fixed distance from one marker (the knee
centre 60.5 mm from ``LKNE``), a thorax origin 8 mm behind ``CLAV``.  Cut
into fragments of 0.5-3 s (as the accuracy tests cut them) the columns of
a marker and of its computed partner cover different spans; the detection
must still flag the computed member of every exact pair, never the marker.
"""

from __future__ import annotations

import numpy as np
import pytest

from _shared import shared_path
from accuracy import truth_markers
from kdlabel.engine.fragments import computed_tracks, remove_duplicates
from kdlabel.engine.markersets import builtin_marker_set
from kdlabel.engine.perturb import Perturbed, fragment, shuffle_columns
from kdlabel.replay.c3dio import read_c3d


@pytest.fixture(scope="module")
def belt():
    trial = read_c3d(shared_path("pig_BELT_C_motion.c3d"))
    usable = ~trial.is_model_output
    names = np.array([n for n, u in zip(trial.names, usable) if u])
    marker = truth_markers(list(names), builtin_marker_set("pig")) >= 0
    return trial, trial.points_mm[:, usable], names, marker


@pytest.mark.parametrize("seed", range(10))
def test_no_marker_is_taken_for_a_model_point_in_fragments(belt, seed):
    trial, pts, names, marker = belt
    rng = np.random.default_rng(seed)
    p = Perturbed(points_mm=np.asarray(pts, float), truth=np.arange(pts.shape[1]))
    p = fragment(p, rate_hz=trial.rate_hz, rng=rng, min_fragment_s=0.5, max_fragment_s=3.0, max_gap_s=0.2)
    p = shuffle_columns(p, rng=rng)
    x, _ = remove_duplicates(p.points_mm)
    flagged = computed_tracks(x, std_mm=0.05, max_samples=300, min_count=25)   # as label_trial calls it
    src = p.truth
    seen = ~np.isnan(x[..., 0])
    wrong = sorted({str(names[src[j]]) for j in np.flatnonzero(flagged & marker[src] & seen.any(0))})
    assert not wrong, f"markers flagged as computed: {wrong}"
    # The computed partners of single markers, and the segment origins, are found (all but
    # fragments too short to tell: under a quarter of a second).
    # TRXO, LCLP and RCLP coincide (one point, whichever column kept it). The hand origins'
    # axes are scaled from frame to frame in this export (130 +- 2 mm).
    for group in (["LFEO"], ["RFEO"], ["PELO"], ["TRXO", "LCLP", "RCLP"], ["LHNO"], ["RHNO"]):
        cols = np.flatnonzero(np.isin(names[src], group))
        left = int(seen[:, cols[~flagged[cols]]].sum())
        assert left <= 0.05 * seen[:, cols].sum(), f"{group}: {left} samples not flagged"


@pytest.mark.parametrize("name, expected", [
    ("vicon_athlete_and_bar.c3d", {"BL"}),       # the bar's left end: far from the body
    ("qtm_numbered_labels_JH_01.c3d", set()),
    ("qtm_auc_static.c3d", set()),
])
def test_markers_standing_still_are_not_model_points(name, expected):
    """Markers that do not move keep their distances to camera noise, as their positions do:
    the athlete's feet through the lift (LTOE, LM5, RMALL, RMALM, RHEE, RTOE, RM5, with the bar's
    BR: position std 0.02-0.06 mm), ten still markers of a Qualisys trial and a static trial's
    RHEE were taken for computed points (distance std below 0.04 mm), and left out of labeling
    and replay. Exact now also means well below how much the points move (distance std under 0.2
    of the position std; Nexus' computed points reach 0.023 in static trials too)."""
    trial = read_c3d(shared_path(name))
    keep = np.flatnonzero(~trial.is_model_output)
    got = computed_tracks(trial.points_mm[:, keep], std_mm=0.04, max_samples=300, min_count=25)
    assert {trial.names[keep[i]] for i in np.flatnonzero(got)} == expected


@pytest.mark.parametrize("name", ["pig_BELT_C_static.c3d", "pycgm_test_static.c3d"])
def test_model_points_of_static_trials_still_found(name):
    """Static trials: the subject hardly moves, but Nexus' points move with the markers they
    are computed from far more than their distances vary (68 of each file, duplicates kept)."""
    trial = read_c3d(shared_path(name))
    keep = np.flatnonzero(~trial.is_model_output)
    got = computed_tracks(trial.points_mm[:, keep], std_mm=0.04, max_samples=300, min_count=25)
    assert got.sum() >= 68
    ms = builtin_marker_set("pig")
    markers = truth_markers([trial.names[i] for i in keep], ms) >= 0
    assert not (got & markers).any()


def test_pycgm_movement_every_segment_point_found():
    """pycgm_test_movement: 19 segments' origins and axis ends (``PELO``, ``RFEA`` ...: 76 points),
    none of the 39 markers nor the 42 unlabeled extra markers (``*115`` ...). The right femur's
    axis ends lie 433 mm from its origin (their distance scaled from frame to frame, +-6 mm),
    among dozens of points 400-450 mm from it: the run of mean distances linked at 3 mm was too
    long to be axes and RFEA and RFEL were kept as markers (a tighter run inside it finds them)."""
    trial = read_c3d(shared_path("pycgm_test_movement.c3d"))
    keep = np.flatnonzero(~trial.is_model_output)
    names = [trial.names[i] for i in keep]
    got = computed_tracks(trial.points_mm[:, keep], std_mm=0.04, max_samples=300, min_count=25)
    flagged = {n for n, g in zip(names, got) if g}
    segments = ["PEL", "HED", "TRX", *(s + g for s in "LR" for g in ("FE", "TI", "FO", "TO", "CL", "HU", "RA", "HN"))]
    segment_points = {g + a for g in segments for a in "OALP"}
    assert segment_points <= set(names)
    assert segment_points <= flagged, f"not flagged: {sorted(segment_points - flagged)}"
    assert flagged == segment_points, f"markers flagged: {sorted(flagged - segment_points)}"


def test_cmu_16_07_foot_model_pieces_all_found():
    """cmu_16_07 carries a foot model (``RTOE1``-``RTOE3``, ``RTO0`` ..., exact with each other)
    beside its markers. Cut into fragments (seed 1 of the accuracy sweeps, LSHN removed), a
    169-frame piece of RTOE3 is exact (0.03 mm) with three flagged pieces of its group, and was
    kept as a marker: those three are flagged by the axis and pair rules, after the rule that
    joins a point to a flagged group, and one pair of them is exact to 0.041 mm only. Taking
    part in the calibration, the piece then took an absent LSHN's or RMT5's label."""
    from kdlabel.engine.perturb import make_unlabeled

    trial = read_c3d(shared_path("cmu_16_07.c3d"))
    p = np.asarray(trial.points_mm, float).copy()
    p[:, trial.is_model_output] = np.nan
    names = list(trial.names)
    u = make_unlabeled(p, rate_hz=trial.rate_hz, seed=1, fragment=True, drop=(names.index("LSHN"),))
    x, _ = remove_duplicates(u.points_mm.copy())
    got = computed_tracks(x, std_mm=0.04, max_samples=300, min_count=25)
    foot = np.isin(np.array(names, dtype=object)[np.maximum(u.truth, 0)], ["RTOE1", "RTOE2", "RTOE3", "RTO0"])
    foot &= u.truth >= 0
    seen = ~np.isnan(x[..., 0]).all(axis=0)
    missed = [(names[u.truth[c]], int((~np.isnan(x[:, c, 0])).sum())) for c in np.flatnonzero(foot & seen & ~got)]
    assert foot.sum() >= 8 and not missed, f"foot-model pieces kept as markers: {missed}"
    markers = truth_markers([names[t] if t >= 0 else "" for t in u.truth], builtin_marker_set("cmu41")) >= 0
    assert not (got & markers).any()
