"""A second person in the capture volume, moving on their own and apart from the subject.

Before, such a scene stopped the labeling: the far-from-the-body rule (non-positions stored as
points) measured distances from the median of *all* points, which lay between the two people,
and flagged 62 of their 82 markers as model outputs (a LabelingError: 11 of 41 markers found);
with that rule off, the calibration's clusters and matching mixed the two bodies (0 % correct).
"""

from __future__ import annotations

import numpy as np
import pytest

from accuracy import score, unlabeled_input
from kdlabel.engine.builtin import builtin_template
from kdlabel.engine.fragments import computed_tracks
from kdlabel.engine.labeler import LabelingError, label_subjects, label_trial
from kdlabel.engine.markersets import builtin_marker_set
from kdlabel.engine.synthetic import generate_trial


def _trial(seed, motion, height_m):
    return generate_trial(marker_set="cmu41", motion=motion, duration_s=6.0, rate_hz=60.0, height_m=height_m,
                          seed=seed, noise_mm=0.5, soft_tissue_mm=1.0)


def _scene(offset_mm):
    """Subject 0 (range of motion, 1.60 m) and subject 1 (walking past, 1.90 m) side by side,
    ``offset_mm`` apart sideways: points (n_frames, 82, 3), and the marker index of every
    column for each of the two (-1 on the other person's columns)."""
    a, b = _trial(3, "rom", 1.60), _trial(4, "walk", 1.90)
    # 6 m along x: the walk stays >= 3 m from the origin, where angles stored as points sit.
    pts = np.concatenate([a.points_mm, b.points_mm + np.array([0.0, offset_mm, 0.0])], axis=1) + [6000.0, 0, 0]
    n = a.points_mm.shape[1]
    ids = np.arange(n)
    return pts, (np.concatenate([ids, np.full(n, -1)]), np.concatenate([np.full(n, -1), ids])), a.rate_hz


@pytest.mark.parametrize("offset_mm", [1500.0, 3000.0])
def test_a_second_person_takes_no_label(offset_mm):
    """The template is matched on each body and labels the one it fits best; nothing of the
    other person is labeled. Measured: the range of motion is chosen, 99.9-100 % correct, no
    false label, as when it is labeled alone."""
    pts, truths, rate_hz = _scene(offset_mm)
    ms = builtin_marker_set("cmu41")
    # One shuffle and fragmentation for both scorings (the truth per column is carried along).
    x, col = unlabeled_input(pts, np.arange(pts.shape[1]), rate_hz=rate_hz, seed=2)
    res = label_trial(x, builtin_template("cmu41"), rate_hz=rate_hz)
    scores = [score(res.assignment, np.where(col >= 0, t[np.maximum(col, 0)], -1), x, ms) for t in truths]
    chosen = int(np.argmax([s.correct for s in scores]))
    sc = scores[chosen]
    assert sc.correct >= 0.99, f"subject {chosen}: {sc}"
    assert sc.false <= 0.002, f"subject {chosen}: {sc}; {sc.per_marker_false}"
    other = truths[1 - chosen]
    on_other = (res.assignment >= 0) & (other[col[np.maximum(res.assignment, 0)]] >= 0)
    assert not on_other.any(), f"{int(on_other.sum())} labels on the other person's points"


def test_a_second_person_off_to_one_side_is_not_a_model_output():
    """Computed-point rules on the scene: nobody's markers are flagged, while a point far from
    both bodies with nothing around it (an angle stored as a point, see test_fragments) still is."""
    pts, _, rate_hz = _scene(1500.0)
    n = pts.shape[0]
    t = np.arange(n) / rate_hz
    angles = np.stack([30 * np.sin(t), 10 * np.cos(2 * t), 5 * np.sin(3 * t + 1)], -1)[:, None]
    far = np.stack([6000 + 50 * np.sin(t), -4000 + 80 * np.cos(t), 900 + 0 * t], -1)[:, None]  # a lone prop 4 m off
    flagged = computed_tracks(np.concatenate([pts, angles, far], axis=1))
    assert np.flatnonzero(flagged).tolist() == [pts.shape[1], pts.shape[1] + 1]


def test_both_people_labeled_one_template_each():
    """label_subjects: the first template labels the body it fits best, the second the other
    one among the points left. Measured: 100 % / 0 % each (the same template for both)."""
    pts, truths, rate_hz = _scene(1500.0)
    ms = builtin_marker_set("cmu41")
    x, col = unlabeled_input(pts, np.arange(pts.shape[1]), rate_hz=rate_hz, seed=3)
    template = builtin_template("cmu41")
    results = label_subjects(x, [template, template], rate_hz=rate_hz)
    assert len(results) == 2
    taken = np.concatenate([r.assignment for r in results], axis=1)
    for f in range(taken.shape[0]):
        cols = taken[f][taken[f] >= 0]
        assert np.unique(cols).size == cols.size, f"frame {f}: a sample given to both"
    got = []
    for r in results:
        scores = [score(r.assignment, np.where(col >= 0, t[np.maximum(col, 0)], -1), x, ms) for t in truths]
        who = int(np.argmax([s.correct for s in scores]))
        got.append(who)
        assert scores[who].correct >= 0.99, f"subject {who}: {scores[who]}"
        assert scores[who].false <= 0.002, f"subject {who}: {scores[who]}"
    assert sorted(got) == [0, 1]


def test_a_subject_that_cannot_be_labeled_is_named():
    pts, _, rate_hz = _scene(1500.0)
    template = builtin_template("cmu41")
    with pytest.raises(LabelingError, match=r"subject 3 of 3 \(cmu41\): no point is left"):
        label_subjects(pts, [template] * 3, rate_hz=rate_hz)
    with pytest.raises(LabelingError, match=r"subject 2 of 2 \(cmu41\): only \d+ of the 41"):
        label_subjects(pts[:, :50], [template] * 2, rate_hz=rate_hz)      # 9 points of the second


# --------------------------------------------------------------------------
# real trials: two CMU subjects put side by side in one capture


def _real_pair(first, second, offset_mm, marker_sets=(None, None), *, crop=False):
    """Two shared trials (one rate) in one scene: the second's median place moved to the
    first's, then ``offset_mm`` sideways across the first's direction of travel (the shorter
    trial ends early: NaN, or with ``crop`` both end with it; declared model outputs left out,
    undeclared ones kept). Returns the
    points, the marker index of every column in each subject's marker set (-1 on the other's
    columns and on points that are no marker), which trial every column comes from, the rate.
    ``marker_sets``: per trial (default cmu41)."""
    from accuracy import truth_markers
    from kdlabel.replay.c3dio import read_c3d

    from _shared import shared_path

    trials = [read_c3d(shared_path(name)) for name in (first, second)]
    if trials[0].rate_hz != trials[1].rate_hz:
        raise ValueError(f"{first} and {second}: rates differ")
    parts, cols = [], []
    n = (min if crop else max)(t.n_frames for t in trials)
    for t, ms in zip(trials, marker_sets):
        usable = ~t.is_model_output
        p = t.points_mm[:n, usable]
        parts.append(np.concatenate([p, np.full((n - p.shape[0],) + p.shape[1:], np.nan)]))
        cols.append(truth_markers([nm for nm, u in zip(t.names, usable) if u], ms or builtin_marker_set("cmu41")))
    flat = parts[0].reshape(-1, 3)
    shift = np.nanmedian(flat, axis=0) - np.nanmedian(parts[1].reshape(-1, 3), axis=0)
    shift[2] = 0.0                                   # these files: Z up
    shift[1 - int(np.argmax(np.nanstd(flat[:, :2], axis=0)))] += offset_mm
    pts = np.concatenate([parts[0], parts[1] + shift], axis=1)
    own = [np.concatenate([cols[0], np.full(cols[1].size, -1)]), np.concatenate([np.full(cols[0].size, -1), cols[1]])]
    source = np.repeat([0, 1], [cols[0].size, cols[1].size])
    return pts, own, source, trials[0].rate_hz


@pytest.mark.parametrize("first, second, offset_mm, models", [
    # Subject 07 with a model from another of its trials (cmu_07_12), subject 16 with the built-in.
    ("cmu_07_01.c3d", "cmu_16_07.c3d", 3000.0, ("own:cmu_07_12.c3d", "builtin")),
    # Two built-in templates: the bodies in the order the template fits them.
    ("cmu_07_12.c3d", "cmu_06_01_probable.c3d", 1500.0, ("builtin", "builtin")),
])
def test_two_real_subjects_labeled(first, second, offset_mm, models):
    """Measured: each subject 100 % correct, no false label (labels hidden, columns shuffled,
    trajectories fragmented)."""
    import os
    import tempfile

    from _shared import shared_path
    from kdlabel.replay.offline import build_model

    pts, own, _, rate_hz = _real_pair(first, second, offset_mm)
    ms = builtin_marker_set("cmu41")
    x, col = unlabeled_input(pts, np.arange(pts.shape[1]), rate_hz=rate_hz, seed=0)
    templates = []
    for spec in models:
        if spec == "builtin":
            templates.append(builtin_template("cmu41"))
        else:
            with tempfile.TemporaryDirectory() as tmp:
                templates.append(build_model(shared_path(spec[4:]), marker_set_spec="cmu41",
                                             out_path=os.path.join(tmp, "m.json")).template)
    results = label_subjects(x, templates, rate_hz=rate_hz)
    who = []
    for k, r in enumerate(results):
        scores = [score(r.assignment, np.where(col >= 0, t[np.maximum(col, 0)], -1), x, ms) for t in own]
        w = int(np.argmax([s.correct for s in scores]))
        who.append(w)
        assert scores[w].correct >= 0.995 and scores[w].false <= 0.001, f"result {k} on subject {w}: {scores[w]}"
    assert sorted(who) == [0, 1]
    if models[0] != "builtin":
        assert who[0] == 0, "the subject's own model took the other person"


def test_two_real_subjects_of_different_marker_sets():
    """A Plug-in Gait subject (pig_BELT_C_motion: 35 of its 39 markers, Nexus' model points
    mixed in; built-in pig template) and a lower-body cluster-set subject (vicon_PLB4_walk:
    real gaps, 17 unlabeled tracks; template from its static) walking 3 m apart. Measured: both
    100 % correct; no label on the other person, none on another marker of one's own. As when
    the walk is labeled alone, some PLB4 labels land on the file's own unlabeled tracks, which
    are those markers during their gaps (see test_custom_marker_set_plb4_walk). Before the
    computed-point rules took each person's own centre for "inside the body" (not the median
    of all points, between the two), LKNE went to the export's knee joint centre: 96.7 %."""
    import os
    import tempfile
    from pathlib import Path

    from _shared import shared_path
    from kdlabel.replay.offline import build_model

    toml = str(Path(__file__).resolve().parent.parent / "examples" / "markersets" / "plb4.toml")
    with tempfile.TemporaryDirectory() as tmp:
        plb4 = build_model(shared_path("vicon_PLB4_static.c3d"), marker_set_spec=toml,
                           out_path=os.path.join(tmp, "m.json")).template
    pig = builtin_template("pig")
    pts, own, source, rate_hz = _real_pair("pig_BELT_C_motion.c3d", "vicon_PLB4_walk.c3d", 3000.0,
                                           (pig.marker_set, plb4.marker_set), crop=True)
    x, col = unlabeled_input(pts, np.arange(pts.shape[1]), rate_hz=rate_hz, seed=0)
    results = label_subjects(x, [pig, plb4], rate_hz=rate_hz)
    for k, (r, tmpl) in enumerate(zip(results, (pig, plb4))):
        truth = np.where(col >= 0, own[k][np.maximum(col, 0)], -1)
        sc = score(r.assignment, truth, x, tmpl.marker_set)
        assert sc.correct >= 0.995, f"{tmpl.marker_set.name}: {sc}"
        lab = r.assignment >= 0
        src = source[col[np.maximum(r.assignment, 0)]]
        got = truth[np.maximum(r.assignment, 0)]
        assert not (lab & (src != k)).any(), f"{tmpl.marker_set.name}: labels on the other person"
        wrong = lab & (got >= 0) & (got != np.arange(tmpl.marker_set.n_markers)[None])
        assert wrong.sum() <= 0.001 * lab.sum(), f"{tmpl.marker_set.name}: {int(wrong.sum())} on another marker"
        if k == 0:
            assert sc.false <= 0.001, f"pig: {sc}"
