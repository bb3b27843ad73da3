"""Offline labeler on synthetic subjects with exact ground truth (fast)."""

from __future__ import annotations

import numpy as np
import pytest

from accuracy import score, unlabeled_input
from kdlabel.engine.builtin import builtin_template
from kdlabel.engine.labeler import LabelingError, label_trial
from kdlabel.engine.markersets import builtin_marker_set
from kdlabel.engine.perturb import add_ghosts, zero_gaps, Perturbed
from kdlabel.engine.synthetic import generate_trial


def _trial(seed, motion="rom", duration_s=6.0, marker_set="cmu41", height_m=1.75):
    return generate_trial(marker_set=marker_set, motion=motion, duration_s=duration_s, rate_hz=60.0,
                          height_m=height_m, seed=seed, noise_mm=0.5, soft_tissue_mm=1.0)


@pytest.mark.parametrize("seed, height_m", [
    (3, 1.60),
    # The right foot of this subject comes back as four unlabeled fragments at once (each the
    # others' partners): 96.7 % correct before whole segments were matched again.
    (4, 1.90),
])
def test_varied_synthetic_subject_fragmented(seed, height_m):
    tr = _trial(seed, height_m=height_m)
    ms = builtin_marker_set("cmu41")
    x, truth = unlabeled_input(tr.points_mm, np.arange(ms.n_markers), rate_hz=tr.rate_hz, seed=seed)
    res = label_trial(x, builtin_template("cmu41"), rate_hz=tr.rate_hz)
    sc = score(res.assignment, truth, x, ms)
    assert sc.correct >= 0.99, str(sc)
    assert sc.false <= 0.002, str(sc)
    assert res.confidence.shape == res.assignment.shape
    assert np.all((res.confidence >= 0) & (res.confidence <= 1))
    assert np.all(res.confidence[res.assignment < 0] == 0)


def test_marker_absent_from_calibration_window_lends_its_label_to_nobody():
    """On this subject LWRB is cut into fragments none of which covers the calibration window:
    the forearm used to take LFIN for LWRB (the hand then found nothing) and the finger and
    wrist labels stayed swapped over the trial (92.7 % correct, 4.0 % false). A shared marker the
    parent leaves out may be absent from the child too, and a parent whose child finds nothing
    is tried again with their shared markers allowed to be absent."""
    tr = _trial(6)
    ms = builtin_marker_set("cmu41")
    x, truth = unlabeled_input(tr.points_mm, np.arange(ms.n_markers), rate_hz=tr.rate_hz, seed=6)
    res = label_trial(x, builtin_template("cmu41"), rate_hz=tr.rate_hz)
    sc = score(res.assignment, truth, x, ms)
    assert sc.false <= 0.002, str(sc)
    assert sc.correct >= 0.95, str(sc)


# A thigh without its THI keeps its knee alone (without its KNE, its THI); before, the left
# leg took the complete right leg and the right thigh the left shank's SHN (67.6 % correct,
# 32 % false with LTHI absent; 84.8 % and 6.7 % with LKNE absent). Without a bony marker of
# the pelvis, thorax or shoulder the first pass puts other points in its place (LFWT absent:
# the pelvis matched on the shoulders and head, 0 % correct, 80 % false; STRN 49.5 % / 42 %;
# LSHO 74.6 % / 15 %); the second pass, with one marker per segment allowed absent, does not.
# LELB absent put the head on the left hand (75.3 % / 21.4 %) and RANK absent the heel in the
# ankle's place (95.0 % / 2.5 %) until the second pass ran whenever a marker is left out and
# compared an absent shared marker charged once.
# (LELB: 96.7 % correct, the rest of the left arm is found later in some fragments.)
@pytest.mark.parametrize("gone_marker, min_correct", [
    ("LTHI", 0.98), ("RTHI", 0.98), ("LKNE", 0.98), ("LFWT", 0.98), ("STRN", 0.98), ("LSHO", 0.98),
    ("LELB", 0.96), ("RANK", 0.98)])
def test_ghosts_and_zero_gaps_and_missing_marker_stay_unlabeled(gone_marker, min_correct):
    tr = _trial(5)
    ms = builtin_marker_set("cmu41")
    pts = tr.points_mm.copy()
    gone = ms.index(gone_marker)
    pts[:, gone] = np.nan                                     # a marker the trial lacks entirely
    rng = np.random.default_rng(5)
    p = add_ghosts(Perturbed(points_mm=pts, truth=np.arange(ms.n_markers)), rng=rng, n_ghosts=15,
                   rate_hz=tr.rate_hz)
    col_marker = np.where(p.truth >= 0, p.truth, -1)
    x, truth = unlabeled_input(p.points_mm, col_marker, rate_hz=tr.rate_hz, seed=5)
    x = zero_gaps(x)                                          # gaps stored as (0, 0, 0)
    x = np.where((x == 0).all(-1, keepdims=True), np.nan, x)  # as the C3D reader delivers them
    res = label_trial(x, builtin_template("cmu41"), rate_hz=tr.rate_hz)
    sc = score(res.assignment, truth, x, ms)
    assert sc.false <= 0.002, str(sc)
    assert sc.correct >= min_correct, str(sc)
    ghost_cols = np.flatnonzero(truth < 0)
    assert not np.isin(res.assignment, ghost_cols).any(), "a ghost took a marker's label"
    assert (res.assignment[:, gone] < 0).all()


def test_walk_whose_root_fits_worse_than_a_limb_is_found_by_the_whole_body():
    """This synthetic walk's pelvis fits the built-in template's worse than points elsewhere do
    (the three best root hypotheses, each tried with its subtree, were all wrong: 0 % correct,
    76 % false); the root hypothesis within the gap that the rest of the body fits best is
    tried too, and its subtree wins."""
    tr = _trial(55, motion="walk", height_m=1.55)
    ms = builtin_marker_set("cmu41")
    x, truth = unlabeled_input(tr.points_mm, np.arange(ms.n_markers), rate_hz=tr.rate_hz, seed=55)
    sc = score(label_trial(x, builtin_template("cmu41"), rate_hz=tr.rate_hz).assignment, truth, x, ms)
    assert sc.correct >= 0.97, str(sc)
    assert sc.false <= 0.002, str(sc)


def test_ankle_that_is_there_keeps_its_label_when_the_heel_is_left_out():
    """On this synthetic walk the matching leaves RHEE out (no calibration track covers it) and
    labels RANK right; moving the ankle's track to the heel (the shared-marker repair for an
    absent ankle) scores 0.04-0.4 lower, and with no minimum gain it did so (94.9 % correct,
    2.5 % false)."""
    tr = _trial(22, motion="walk", marker_set="pig", height_m=1.85)
    ms = builtin_marker_set("pig")
    x, truth = unlabeled_input(tr.points_mm, np.arange(ms.n_markers), rate_hz=tr.rate_hz, seed=22)
    sc = score(label_trial(x, builtin_template("pig"), rate_hz=tr.rate_hz).assignment, truth, x, ms)
    assert sc.false <= 0.002, str(sc)
    assert sc.correct >= 0.97, str(sc)


def test_head_solved_before_an_arm_that_took_one_of_its_markers():
    """In this synthetic range of motion the right arm, solved before the head (siblings go
    largest subtree first), took LBHD for its elbow; the head, solved last, fitted only
    points of the forearm (score 77; 71.9 % correct, 17.9 % false). A segment that fits that
    badly is now solved before its siblings, and that labeling kept when cheaper in all: the
    head is right (the right arm is still shifted: 83.7 % / 8.8 %)."""
    tr = _trial(22, motion="rom", marker_set="pig", height_m=1.85)
    ms = builtin_marker_set("pig")
    x, truth = unlabeled_input(tr.points_mm, np.arange(ms.n_markers), rate_hz=tr.rate_hz, seed=22)
    sc = score(label_trial(x, builtin_template("pig"), rate_hz=tr.rate_hz).assignment, truth, x, ms)
    head = ("LFHD", "RFHD", "LBHD", "RBHD")
    assert all(sc.per_marker_false.get(m, 0) == 0 for m in head), str(sc.per_marker_false)
    assert all(sc.per_marker_missed.get(m, 0) <= 0.02 * x.shape[0] for m in head), str(sc.per_marker_missed)
    assert sc.false <= 0.10, str(sc)


def test_similarity_kdtree_baseline_runs_and_is_worse_on_a_moving_subject():
    tr = _trial(6, motion="rom", duration_s=4.0)
    ms = builtin_marker_set("cmu41")
    x, truth = unlabeled_input(tr.points_mm, np.arange(ms.n_markers), rate_hz=tr.rate_hz, seed=6,
                               fragmented=False)
    ours = score(label_trial(x, builtin_template("cmu41"), rate_hz=tr.rate_hz).assignment, truth, x, ms)
    base = score(label_trial(x, builtin_template("cmu41"), rate_hz=tr.rate_hz,
                             method="similarity-kdtree").assignment, truth, x, ms)
    assert ours.correct > base.correct
    assert 0.0 <= base.correct <= 1.0


def test_bad_input_raises_clear_errors():
    tmpl = builtin_template("cmu41")
    with pytest.raises(LabelingError, match="shape"):
        label_trial(np.zeros((10, 3)), tmpl, rate_hz=100.0)
    with pytest.raises(LabelingError, match="no data"):
        label_trial(np.zeros((0, 5, 3)), tmpl, rate_hz=100.0)
    with pytest.raises(LabelingError, match="rate"):
        label_trial(np.zeros((10, 5, 3)), tmpl, rate_hz=0.0)
    with pytest.raises(LabelingError, match="method"):
        label_trial(np.zeros((10, 5, 3)), tmpl, rate_hz=100.0, method="nope")
    tr = _trial(7, duration_s=3.0)
    few = tr.points_mm[:, :5]                                  # a trial lacking most markers
    with pytest.raises(LabelingError):
        label_trial(few, tmpl, rate_hz=tr.rate_hz)


@pytest.mark.parametrize("missing", ["RTOE", "LFIN"])
def test_trial_missing_a_marker_entirely(missing):
    tr = _trial(5)
    ms = builtin_marker_set("cmu41")
    pts = tr.points_mm.copy()
    gone = ms.index(missing)
    pts[:, gone] = np.nan
    rng = np.random.default_rng(5)
    p = add_ghosts(Perturbed(points_mm=pts, truth=np.arange(ms.n_markers)), rng=rng, n_ghosts=10,
                   rate_hz=tr.rate_hz)
    x, truth = unlabeled_input(p.points_mm, np.where(p.truth >= 0, p.truth, -1), rate_hz=tr.rate_hz, seed=5)
    res = label_trial(x, builtin_template("cmu41"), rate_hz=tr.rate_hz)
    sc = score(res.assignment, truth, x, ms)
    assert sc.false <= 0.002, str(sc)
    assert sc.correct >= 0.96, str(sc)
    assert (res.assignment[:, gone] < 0).all()
    assert not np.isin(res.assignment, np.flatnonzero(truth < 0)).any(), "a ghost took a marker's label"


def _lfin_in_two_pieces(a_frac, b_frac):
    """A synthetic cmu41 trial whose LFIN is seen before a_frac and after b_frac of it only, as
    two columns (too far apart to be stitched), columns shuffled: (points, truth, n_seen)."""
    tr = _trial(11, duration_s=4.0)
    ms = builtin_marker_set("cmu41")
    k = ms.index("LFIN")
    n = tr.points_mm.shape[0]
    a, b = int(a_frac * n), int(b_frac * n)
    pts = tr.points_mm.copy()
    first, second = pts[:, k].copy(), pts[:, k].copy()
    first[a:] = np.nan
    second[:b] = np.nan
    pts = np.concatenate([np.delete(pts, k, axis=1), first[:, None], second[:, None]], axis=1)
    truth = np.array([m for m in range(ms.n_markers) if m != k] + [k, k])
    order = np.random.default_rng(0).permutation(pts.shape[1])
    return pts[:, order], truth[order], n - (b - a), tr.rate_hz


def test_marker_seen_in_two_short_pieces_is_labeled():
    """LFIN's trajectory comes in two pieces, each under LabelOptions.min_coverage (a quarter)
    of the trial, the calibration window, 2.4 s apart; its hand has only two other markers, so
    neither the subject model nor the template can predict it. The two pieces keep the same
    distances to the same rigid partners and never overlap: they take part in the calibration
    as one track (LabelOptions.merge_pieces), which is LFIN. Without that, no calibration track
    is LFIN, and the tracks too short for calibration that keep the template's distances to
    LWRA and LWRB are LFIN (LabelOptions.late_tracks)."""
    from kdlabel.engine.labeler import LabelOptions

    ms = builtin_marker_set("cmu41")
    tmpl = builtin_template("cmu41")
    pts, truth, n_seen, rate_hz = _lfin_in_two_pieces(0.2, 0.8)
    for opts in (None, LabelOptions(merge_pieces=False)):
        res = label_trial(pts, tmpl, rate_hz=rate_hz, options=opts)
        sc = score(res.assignment, truth, pts, ms)
        assert sc.per_marker_missed.get("LFIN", 0) <= 0.02 * n_seen, (opts, sc)
        assert sc.false == 0.0, (opts, sc)
    # Without both steps LFIN is never labeled.
    off = label_trial(pts, tmpl, rate_hz=rate_hz, options=LabelOptions(late_tracks=False, merge_pieces=False))
    assert score(off.assignment, truth, pts, ms).per_marker_missed.get("LFIN", 0) >= 0.9 * n_seen


def test_second_piece_of_a_calibrated_marker_is_labeled():
    """A synthetic pig range-of-motion trial (fragmented) whose LKNE and LUPA come as two tracks
    each, of about half the trial: both take part in the calibration (a marker that fell off, or
    was put on, during the trial is seen in part of the window; left out, the matching took it
    for absent and put its label on a neighbour). Two tracks that never overlap in time and keep
    the same distances to the same rigid partners are one marker: joined before the matching,
    or labeled after it like the piece it labeled. The subject model could not say so for LUPA
    (and for LKNE, seen with its partners in the second half only, predicted 49 mm off in the
    first, until partners were chosen on their high prediction error)."""
    from kdlabel.engine.labeler import LabelOptions

    ms = builtin_marker_set("pig")
    tr = generate_trial(marker_set="pig", motion="rom", duration_s=6.0, rate_hz=60.0, height_m=1.6,
                        seed=20, noise_mm=0.5, soft_tissue_mm=1.0)
    x, truth = unlabeled_input(tr.points_mm, np.arange(ms.n_markers), rate_hz=tr.rate_hz, seed=20)
    assert LabelOptions().min_coverage <= 0.45
    res = label_trial(x, builtin_template("pig"), rate_hz=tr.rate_hz)
    sc = score(res.assignment, truth, x, ms)
    assert sc.false == 0.0, f"{sc}; false {sc.per_marker_false}"
    assert sc.per_marker_missed.get("LKNE", 0) <= 5 and sc.per_marker_missed.get("LUPA", 0) <= 5, \
        f"{sc}; missed {sc.per_marker_missed}"
    # Without those steps (LabelOptions.merge_pieces and late_tracks) LUPA's pieces stay
    # unlabeled. LKNE's second piece is now found by the subject model: its partners are chosen on
    # their high (90th percentile) prediction error, and the median picked partners that only
    # looked rigid with it (179 frames missed).
    off = label_trial(x, builtin_template("pig"), rate_hz=tr.rate_hz,
                      options=LabelOptions(late_tracks=False, merge_pieces=False))
    missed = score(off.assignment, truth, x, ms).per_marker_missed
    assert missed.get("LUPA", 0) >= 50, missed


def test_elimination_gives_a_contested_track_to_the_segment_whose_template_places_it():
    """A synthetic pig subject whose only unlabeled calibration track is LFRM's (LFIN's track is
    not in the window): it is the only candidate both of the forearm, missing its FRM, and of
    the hand, missing its FIN. It goes to the forearm, whose template (fitted on ELB, WRA, WRB)
    puts FRM on it; the hand has too few labeled markers to place FIN. (Refusing a track two
    segments want left LFRM unlabeled in every frame: 97.4 % correct.)"""
    ms = builtin_marker_set("pig")
    tr = generate_trial(marker_set="pig", motion="rom", duration_s=6.0, rate_hz=60.0, height_m=1.5,
                        seed=40, noise_mm=0.5, soft_tissue_mm=1.0)
    x, truth = unlabeled_input(tr.points_mm, np.arange(ms.n_markers), rate_hz=tr.rate_hz, seed=13)
    res = label_trial(x, builtin_template("pig"), rate_hz=tr.rate_hz)
    sc = score(res.assignment, truth, x, ms)
    assert sc.false == 0.0 and sc.correct >= 0.995, f"{sc}; missed {sc.per_marker_missed}"


def _pelvis_spread(points_mm, ms, factor):
    """The pelvis markers moved away from (factor > 1) or towards their centroid in every
    frame: a rigid pelvis of another shape (markers on a belt or on soft tissue, a narrow
    pelvis), the rest of the body unchanged."""
    p = np.array(points_mm, dtype=float)
    pel = [ms.index(m) for m in ms.segment("pelvis").markers]
    c = p[:, pel].mean(axis=1, keepdims=True)
    p[:, pel] = c + factor * (p[:, pel] - c)
    return p


@pytest.mark.parametrize("marker_set, spread, seed", [
    ("pig", 1.35, 0),     # before: 33.5 % correct, 51.1 % false (subject scale 1.37)
    ("pig", 0.75, 2),     # before: 79.4 % / 10.3 % (0.80)
    ("cmu41", 1.4, 0),    # before: 24.6 % / 58.3 % (1.39)
    ("cmu41", 0.7, 0),    # before: 68.5 % / 19.5 % (0.77)
])
def test_pelvis_wider_or_narrower_than_the_template_keeps_the_body_scale(marker_set, spread, seed):
    """The subject's scale came from the pelvis (with the size of the point cloud): a pelvis
    whose markers sit 1.35 times wider than the template's gave the whole body its size, and
    every limb took points of its neighbours to make up the length. The best root hypothesis
    is now also solved at the cloud's scale, the root's, and the one its labeled limbs say,
    and kept there when clearly better (MatchOptions.scale_alternatives; all four cases fail
    without it)."""
    tr = _trial(seed, motion="walk", marker_set=marker_set)
    ms = builtin_marker_set(marker_set)
    p = _pelvis_spread(tr.points_mm, ms, spread)
    x, truth = unlabeled_input(p, np.arange(ms.n_markers), rate_hz=tr.rate_hz, seed=seed)
    res = label_trial(x, builtin_template(marker_set), rate_hz=tr.rate_hz)
    sc = score(res.assignment, truth, x, ms)
    assert sc.correct >= 0.995, f"{sc}; scale {res.info['scale']:.3f}; false {sc.per_marker_false}"
    assert sc.false <= 0.001, f"{sc}; scale {res.info['scale']:.3f}; false {sc.per_marker_false}"


@pytest.mark.parametrize("marker_set, height_m, seed", [
    ("cmu41", 1.1, 0),    # before: 0.0 % correct, 87.7 % false (scale clipped at 0.65)
    ("pig", 0.9, 0),      # before: 0.0 % / 69.4 %
])
def test_child_is_labeled_with_the_builtin_template(marker_set, height_m, seed):
    """A child against the built-in templates (about 1.9 m at scale 1): the subject scale was
    bounded below at 0.65, so children under about 1.25 m were matched at a scale too large
    and every limb took its neighbour's points; now at 0.45 (MatchOptions.scale_range)."""
    tr = _trial(seed, motion="walk", marker_set=marker_set, height_m=height_m)
    ms = builtin_marker_set(marker_set)
    x, truth = unlabeled_input(tr.points_mm, np.arange(ms.n_markers), rate_hz=tr.rate_hz, seed=seed)
    res = label_trial(x, builtin_template(marker_set), rate_hz=tr.rate_hz)
    sc = score(res.assignment, truth, x, ms)
    assert sc.correct >= 0.995, f"{sc}; scale {res.info['scale']:.3f}; false {sc.per_marker_false}"
    assert sc.false <= 0.001, f"{sc}; scale {res.info['scale']:.3f}; false {sc.per_marker_false}"
