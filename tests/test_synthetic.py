"""Tests of the synthetic articulated subject generator."""

import numpy as np
import pytest

from kdlabel.engine import synthetic as syn
from kdlabel.engine.synthetic import (
    SYNTHETIC_MARKER_SETS,
    SYNTHETIC_MOTIONS,
    Subject,
    SyntheticTrial,
    generate_subject,
    generate_trial,
    marker_set_names,
    neutral_pose,
)

CMU41 = (
    "LFHD RFHD LBHD RBHD C7 T10 CLAV STRN RBAC "
    "LSHO LUPA LELB LFRM LWRA LWRB LFIN RSHO RUPA RELB RFRM RWRA RWRB RFIN "
    "LFWT RFWT LBWT RBWT "
    "LTHI LKNE LSHN LANK LHEE LTOE LMT5 RTHI RKNE RSHN RANK RHEE RTOE RMT5"
).split()
PIG = (
    "LFHD RFHD LBHD RBHD C7 T10 CLAV STRN RBAK "
    "LSHO LUPA LELB LFRM LWRA LWRB LFIN RSHO RUPA RELB RFRM RWRA RWRB RFIN "
    "LASI RASI LPSI RPSI "
    "LTHI LKNE LTIB LANK LHEE LTOE RTHI RKNE RTIB RANK RHEE RTOE"
).split()

# pairs of bones joined by a joint, with markers on both (cmu41 and pig)
ADJACENT = [
    ("head", "thorax"), ("thorax", "pelvis"), ("thorax", "clavicle_l"),
    ("clavicle_l", "upperarm_l"), ("upperarm_l", "forearm_l"),
    ("forearm_l", "hand_l"), ("pelvis", "thigh_l"), ("thigh_l", "shank_l"),
    ("shank_l", "foot_l"), ("thorax", "clavicle_r"),
    ("clavicle_r", "upperarm_r"), ("upperarm_r", "forearm_r"),
    ("forearm_r", "hand_r"), ("pelvis", "thigh_r"), ("thigh_r", "shank_r"),
    ("shank_r", "foot_r"),
]


def _col(trial, name):
    return trial.points_mm[:, trial.labels.index(name)]


def _dist(a, b):
    return np.linalg.norm(a - b, axis=-1)


def _bone_of(trial):
    placed = trial.subject.marker_offsets_mm[trial.marker_set]
    return {m: placed[m][0] for m in trial.labels}


@pytest.fixture(scope="module")
def rom_trials():
    return {ms: generate_trial(marker_set=ms, motion="rom", duration_s=9.0,
                               rate_hz=60.0, seed=3)
            for ms in SYNTHETIC_MARKER_SETS}


@pytest.fixture(scope="module")
def walk_trial():
    return generate_trial(motion="walk", duration_s=6.0, rate_hz=100.0, seed=1)


# --------------------------------------------------------------------------
# marker sets

def test_marker_sets_names_and_order():
    assert list(marker_set_names("cmu41")) == CMU41
    assert list(marker_set_names("pig")) == PIG
    assert set(SYNTHETIC_MARKER_SETS) == {"cmu41", "pig"}
    assert len(CMU41) == 41 and len(PIG) == 39
    for names in SYNTHETIC_MARKER_SETS.values():
        assert len(set(names)) == len(names)


def test_marker_set_unknown_raises():
    with pytest.raises(ValueError, match="marker_set must be one of"):
        marker_set_names("plug-in-gait")


def test_marker_attachment_to_bones():
    placed = generate_subject(variation=False).marker_offsets_mm
    cmu = {m: b for m, (b, _) in placed["cmu41"].items()}
    assert {cmu[m] for m in ("LFHD", "RFHD", "LBHD", "RBHD")} == {"head"}
    assert {cmu[m] for m in ("C7", "CLAV", "RBAC")} == {"thorax"}
    assert {cmu[m] for m in ("T10", "STRN")} == {"lower_thorax"}
    assert {cmu[m] for m in ("LFWT", "RFWT", "LBWT", "RBWT")} == {"pelvis"}
    assert cmu["LSHO"] == "clavicle_l" and cmu["RSHO"] == "clavicle_r"
    assert cmu["LUPA"] == cmu["LELB"] == "upperarm_l"
    assert cmu["LFRM"] == cmu["LWRA"] == cmu["LWRB"] == "forearm_l"
    assert cmu["RFIN"] == "hand_r"
    assert cmu["LTHI"] == cmu["LKNE"] == "thigh_l"
    assert cmu["RSHN"] == cmu["RANK"] == "shank_r"
    assert {cmu[m] for m in ("LHEE", "LTOE", "LMT5")} == {"foot_l"}
    pig = {m: b for m, (b, _) in placed["pig"].items()}
    assert {pig[m] for m in ("LASI", "RASI", "LPSI", "RPSI")} == {"pelvis"}
    assert pig["RBAK"] == "thorax" and pig["LTIB"] == "shank_l"
    assert pig["STRN"] == "lower_thorax"


# --------------------------------------------------------------------------
# API, determinism, validation

def test_trial_structure():
    tr = generate_trial(marker_set="pig", motion="static", duration_s=0.5,
                        rate_hz=100.0, seed=2)
    assert isinstance(tr, SyntheticTrial)
    assert tr.points_mm.shape == (50, 39, 3)
    assert tr.points_mm.dtype == np.float64
    assert np.isfinite(tr.points_mm).all()
    assert tr.labels == SYNTHETIC_MARKER_SETS["pig"]
    assert (tr.rate_hz, tr.marker_set, tr.motion, tr.up_axis) == (
        100.0, "pig", "static", "z")
    assert isinstance(tr.subject, Subject)
    assert tr.subject == generate_subject(seed=2)


@pytest.mark.parametrize("motion", SYNTHETIC_MOTIONS)
def test_every_motion_is_finite_and_deterministic(motion):
    kw = dict(motion=motion, duration_s=3.0, rate_hz=50.0, seed=7,
              noise_mm=0.5, soft_tissue_mm=2.0)
    a = generate_trial(**kw)
    b = generate_trial(**kw)
    assert a.points_mm.shape == (150, 41, 3)
    assert np.isfinite(a.points_mm).all()
    np.testing.assert_array_equal(a.points_mm, b.points_mm)
    c = generate_trial(**{**kw, "seed": 8})
    assert np.abs(a.points_mm - c.points_mm).max() > 10.0


def test_subject_determinism_and_variation():
    assert generate_subject(seed=4) == generate_subject(seed=4)
    assert generate_subject(seed=4) != generate_subject(seed=5)
    generic = generate_subject(seed=4, variation=False)
    other = generate_subject(seed=99, variation=False)
    assert generic.marker_offsets_mm == other.marker_offsets_mm
    assert generic.joint_offsets_mm == other.joint_offsets_mm
    assert all(v == 1.0 for v in generic.factors.values())
    # the drawn proportions vary by a few percent, stature stays exact
    thighs = [generate_subject(seed=s).segment_lengths_mm["thigh"] for s in range(30)]
    assert 0.01 < np.std(thighs) / np.mean(thighs) < 0.06
    for s in range(5):
        lengths = generate_subject(seed=s, height_m=1.8).segment_lengths_mm
        stature = sum(lengths[k] for k in syn._VERTICAL_CHAIN)
        assert stature == pytest.approx(1800.0)


def test_placement_variation_larger_for_free_markers():
    def placement(name):
        """Marker offsets minus their nominal place on each subject's bone."""
        out = []
        for s in range(40):
            subject = generate_subject(seed=s)
            bone, offset = subject.marker_offsets_mm["cmu41"][name]
            nominal = (np.asarray(syn._MARKER_TABLES["cmu41"][name][1])
                       * subject.bone_scale[bone])
            out.append(np.asarray(offset) - nominal)
        return np.array(out)
    # free (wand) marker: tens of mm along the thigh; bony landmark: a few mm
    assert np.std(placement("LTHI")[:, 2]) > 15.0
    assert 1.0 < np.std(placement("LKNE")[:, 2]) < 6.0
    assert 1.0 < np.std(placement("RWRA"), axis=0).max() < 5.0


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(marker_set="vicon"), ValueError, "marker_set must be one of"),
    (dict(motion="run"), ValueError, "motion must be one of"),
    (dict(up_axis="x"), ValueError, "up_axis must be one of"),
    (dict(duration_s=0.0), ValueError, "duration_s must be > 0"),
    (dict(rate_hz=-1.0), ValueError, "rate_hz must be > 0"),
    (dict(noise_mm=-0.1), ValueError, "noise_mm must be >= 0"),
    (dict(soft_tissue_mm=float("nan")), ValueError, "soft_tissue_mm must be finite"),
    (dict(height_m=17.5), ValueError, "height_m must be <= 2.5"),
    (dict(seed=-1), ValueError, "seed must be a non-negative integer"),
    (dict(seed=1.5), ValueError, "seed must be a non-negative integer"),
    (dict(heading_deg="north"), TypeError, "heading_deg must be a real number"),
])
def test_generate_trial_validation(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        generate_trial(duration_s=kwargs.pop("duration_s", 0.1), **kwargs)


def test_neutral_pose_validation():
    with pytest.raises(TypeError, match="subject must be a Subject"):
        neutral_pose(subject={"height_m": 1.7})


# --------------------------------------------------------------------------
# rigidity and articulation

def test_bone_lengths_constant_over_time():
    subject = generate_subject(seed=11)
    n, rate = 300, 60.0
    rot, pos = syn._simulate(subject, "rom", n, rate, np.random.default_rng(0))
    for bone, (parent, _, _) in syn._BONES.items():
        if parent is None:
            continue
        length = _dist(pos[bone], pos[parent])
        expected = np.linalg.norm(subject.joint_offsets_mm[bone])
        np.testing.assert_allclose(length, expected, atol=1e-9)
        # rotations stay orthonormal
        np.testing.assert_allclose(np.swapaxes(rot[bone], 1, 2) @ rot[bone],
                                   np.broadcast_to(np.eye(3), (n, 3, 3)), atol=1e-12)
    # and the joints really move: the knee angle varies a lot
    thigh = pos["shank_l"] - pos["thigh_l"]
    shank = pos["foot_l"] - pos["shank_l"]
    cos = np.sum(thigh * shank, axis=1) / _dist(thigh, 0) / _dist(shank, 0)
    knee_deg = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    assert knee_deg.max() - knee_deg.min() > 60.0


@pytest.mark.parametrize("motion", SYNTHETIC_MOTIONS)
def test_markers_rigid_within_each_bone(motion):
    tr = generate_trial(marker_set="cmu41", motion=motion, duration_s=3.0,
                        rate_hz=50.0, seed=5, heading_deg=37.0)
    bone = _bone_of(tr)
    pairs = 0
    for b in set(bone.values()):
        idx = [i for i, m in enumerate(tr.labels) if bone[m] == b]
        for i in idx:
            for j in idx:
                if i < j:
                    d = _dist(tr.points_mm[:, i], tr.points_mm[:, j])
                    assert d.std() < 1e-6, (motion, tr.labels[i], tr.labels[j])
                    pairs += 1
    assert pairs > 30


def test_rom_moves_every_joint_within_any_3s_window(rom_trials):
    for ms, tr in rom_trials.items():
        bone = _bone_of(tr)
        win = int(3.0 * tr.rate_hz)
        for a, b in ADJACENT:
            ia = [i for i, m in enumerate(tr.labels) if bone[m] == a]
            ib = [i for i, m in enumerate(tr.labels) if bone[m] == b]
            d = _dist(tr.points_mm[:, ia, None], tr.points_mm[:, None, ib])
            worst = min(d[s:s + win].std(axis=0).max()
                        for s in range(0, len(d) - win + 1, 15))
            floor = 3.0 if "hand" in b or "clavicle" in b else 7.0
            assert worst > floor, (ms, a, b, worst)


def test_rom_large_relative_motion_across_major_joints(rom_trials):
    tr = rom_trials["cmu41"]
    p = {m: _col(tr, m) for m in tr.labels}
    # elbow, knee and shoulder: distance std across the joint is tens of mm
    assert _dist(p["LUPA"], p["LWRA"]).std() > 30.0
    assert _dist(p["RUPA"], p["RFIN"]).std() > 30.0
    assert _dist(p["LTHI"], p["LANK"]).std() > 15.0
    assert _dist(p["RKNE"], p["RTOE"]).std() > 15.0
    assert _dist(p["CLAV"], p["LELB"]).std() > 30.0
    assert _dist(p["RFWT"], p["RKNE"]).std() > 15.0
    # shoulder abduction lifts the elbow well above the acromion
    assert (p["LELB"][:, 2] - p["LSHO"][:, 2]).max() > 150.0
    # arms and legs abduct outwards on both sides (the right side is mirrored)
    mid = p["CLAV"][:, 1]
    assert (p["LELB"][:, 1] - mid).max() > 350.0 and (p["RELB"][:, 1] - mid).min() < -350.0
    assert (p["LKNE"][:, 1] - mid).max() > 250.0 and (p["RKNE"][:, 1] - mid).min() < -250.0


def test_torso_is_only_slightly_non_rigid(rom_trials):
    tr = rom_trials["pig"]
    d = _dist(_col(tr, "C7"), _col(tr, "STRN"))
    assert 0.2 < d.std() < 5.0
    assert _dist(_col(tr, "C7"), _col(tr, "CLAV")).std() < 1e-6
    assert _dist(_col(tr, "C7"), _col(tr, "LASI")).std() > 10.0


def test_rom_feet_stay_in_place(rom_trials):
    tr = rom_trials["cmu41"]
    pelvis = tr.points_mm[:, [tr.labels.index(m)
                              for m in ("LFWT", "RFWT", "LBWT", "RBWT")]].mean(axis=1)
    assert np.ptp(pelvis[:, 0]) < 150.0 and np.ptp(pelvis[:, 1]) < 150.0
    feet = tr.points_mm[:, [tr.labels.index(m) for m in ("LHEE", "RHEE", "LMT5", "RMT5")]]
    assert feet[..., 2].min(axis=1).max() < 60.0   # always a foot on the floor
    assert feet[..., 2].max() > 200.0              # legs are lifted high


# --------------------------------------------------------------------------
# geometry of the generic subject

def test_neutral_pose_left_right_mirror_symmetric():
    for ms in SYNTHETIC_MARKER_SETS:
        pose = neutral_pose(marker_set=ms)
        names = list(marker_set_names(ms))
        checked = 0
        for i, name in enumerate(names):
            if name.startswith("L"):
                j = names.index("R" + name[1:])
                np.testing.assert_allclose(pose[j], pose[i] * [1, -1, 1], atol=1e-9)
                checked += 1
            elif name in ("RBAC", "RBAK"):
                assert pose[i, 1] < -40.0       # on the right scapula
            elif not name.startswith("R"):
                assert abs(pose[i, 1]) < 1e-9   # midline
        assert checked >= 16


def test_neutral_pose_varied_subject_is_asymmetric():
    pose = neutral_pose(subject=generate_subject(seed=1))
    names = list(marker_set_names("cmu41"))
    i, j = names.index("LTHI"), names.index("RTHI")
    assert np.abs(pose[j] - pose[i] * [1, -1, 1]).max() > 2.0


def _landmarks(pose, names):
    p = dict(zip(names, pose))
    return p


@pytest.mark.parametrize("ms, front, back", [("cmu41", ("LFWT", "RFWT"), ("LBWT", "RBWT")),
                                             ("pig", ("LASI", "RASI"), ("LPSI", "RPSI"))])
def test_generic_segment_geometry_matches_practice(ms, front, back):
    p = _landmarks(neutral_pose(marker_set=ms), marker_set_names(ms))
    assert 220.0 <= _dist(p[front[0]], p[front[1]]) <= 260.0
    assert 90.0 <= _dist(p[back[0]], p[back[1]]) <= 150.0
    depth = _dist((p[front[0]] + p[front[1]]) / 2, (p[back[0]] + p[back[1]]) / 2)
    assert 150.0 <= depth <= 190.0
    # CMU uses a ~150 mm wrist bar, Plug-in Gait markers on the styloids.
    wrist = (140.0, 160.0) if ms == "cmu41" else (50.0, 70.0)
    for s in "LR":
        assert wrist[0] <= _dist(p[s + "WRA"], p[s + "WRB"]) <= wrist[1]
        assert 60.0 <= p[s + "ANK"][2] <= 80.0
        assert 30.0 <= p[s + "HEE"][2] <= 50.0
        assert p[s + "HEE"][0] < p[s + "ANK"][0] - 40.0           # heel at the back
        assert 150.0 <= p[s + "TOE"][0] - p[s + "ANK"][0] <= 200.0
        assert 0.0 <= p[s + "TOE"][2] <= 50.0
    # A CMU headband puts the front head markers on the temples; Plug-in Gait's sit nearer the
    # forehead's middle (83-91 mm apart on pig_BELT_C and pycgm_test, 1.55-1.75 m subjects).
    front_hd = (130.0, 180.0) if ms == "cmu41" else (80.0, 120.0)
    assert front_hd[0] <= _dist(p["LFHD"], p["RFHD"]) <= front_hd[1]
    assert 120.0 <= _dist(p["LFHD"], p["LBHD"]) <= 200.0
    assert 300.0 <= _dist(p["LSHO"], p["RSHO"]) <= 420.0
    assert 130.0 <= _dist(p["C7"], p["CLAV"]) <= 200.0
    # vertical order of landmarks of a standing person
    z = {k: v[2] for k, v in p.items()}
    assert z["LFHD"] > z["C7"] > z["CLAV"] > z["STRN"] > z[front[0]] > z["LKNE"] > z["LANK"]
    assert 0.92 * 1750 < z["LFHD"] < 0.97 * 1750


def test_varied_subjects_mostly_within_practice_ranges():
    ok = []
    for seed in range(30):
        p = _landmarks(neutral_pose(subject=generate_subject(seed=seed)),
                       marker_set_names("cmu41"))
        ok.append([
            210.0 <= _dist(p["LFWT"], p["RFWT"]) <= 275.0,
            80.0 <= _dist(p["LBWT"], p["RBWT"]) <= 160.0,
            135.0 <= _dist(p["LWRA"], p["LWRB"]) <= 165.0,
            55.0 <= p["RANK"][2] <= 85.0,
            25.0 <= p["LHEE"][2] <= 55.0,
            140.0 <= p["RTOE"][0] - p["RANK"][0] <= 210.0,
        ])
    assert np.mean(ok) > 0.9


def test_height_scaling():
    small = neutral_pose(subject=generate_subject(height_m=1.55, variation=False))
    tall = neutral_pose(subject=generate_subject(height_m=1.95, variation=False))
    iu = np.triu_indices(len(small), 1)
    ds = _dist(small[:, None], small[None])[iu]
    dt = _dist(tall[:, None], tall[None])[iu]
    np.testing.assert_allclose(dt / ds, 1.95 / 1.55, rtol=1e-6)
    assert tall[:, 2].max() / small[:, 2].max() == pytest.approx(1.95 / 1.55, rel=0.02)


# --------------------------------------------------------------------------
# motions

def test_static_stands_on_the_floor():
    tr = generate_trial(motion="static", duration_s=4.0, rate_hz=50.0, seed=3)
    z = tr.points_mm[..., 2]
    assert 0.0 <= z.min() <= 60.0
    assert 1550.0 < z.max() < 1750.0
    # small sway only
    c7 = _col(tr, "C7")
    assert 2.0 < np.ptp(c7[:, 0]) < 60.0
    assert np.ptp(_col(tr, "LHEE"), axis=0).max() < 10.0   # feet planted


def test_walk_progresses_with_alternating_feet(walk_trial):
    tr = walk_trial
    waist = [tr.labels.index(m) for m in ("LFWT", "RFWT", "LBWT", "RBWT")]
    pelvis = tr.points_mm[:, waist].mean(axis=1)
    duration = (len(pelvis) - 1) / tr.rate_hz
    speed = (pelvis[-1] - pelvis[0]) / duration
    assert 1100.0 < speed[0] < 1600.0            # forward along +x
    assert abs(speed[1]) < 50.0 and abs(speed[2]) < 20.0
    lhee, rhee = _col(tr, "LHEE")[:, 2], _col(tr, "RHEE")[:, 2]
    assert np.corrcoef(lhee, rhee)[0, 1] < -0.3  # feet alternate
    assert lhee.max() > 150.0 and rhee.max() > 150.0
    feet = tr.points_mm[:, [tr.labels.index(m) for m in
                            ("LHEE", "RHEE", "LTOE", "RTOE", "LMT5", "RMT5")]]
    assert feet[..., 2].min() > 0.0
    assert feet[..., 2].min(axis=1).max() < 60.0   # a foot is always near the floor
    # a stance foot does not slide: LTOE is still for a good part of the cycle
    v = np.linalg.norm(np.diff(_col(tr, "LTOE"), axis=0), axis=1) * tr.rate_hz
    assert np.mean(v < 150.0) > 0.3
    # cycle period ~1.1 s: heel height autocorrelation peaks there
    x = lhee - lhee.mean()
    ac = np.correlate(x, x, "full")[len(x) - 1:]
    lag = (np.argmax(ac[int(0.8 * tr.rate_hz):int(1.4 * tr.rate_hz)]) + int(0.8 * tr.rate_hz))
    assert 0.95 < lag / tr.rate_hz < 1.3


def test_walk_has_little_elbow_motion(walk_trial):
    d = _dist(_col(walk_trial, "LUPA"), _col(walk_trial, "LFRM"))
    assert 0.2 < d.std() < 10.0
    # but the arm swings
    swing = _col(walk_trial, "LWRA")[:, 0] - _col(walk_trial, "LSHO")[:, 0]
    assert np.ptp(swing) > 150.0


def test_heading_rotates_the_walk():
    kw = dict(motion="walk", duration_s=2.0, rate_hz=50.0, seed=2)
    a = generate_trial(**kw)
    b = generate_trial(**kw, heading_deg=90.0)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(b.points_mm, a.points_mm @ rot.T, atol=1e-9)
    i = b.labels.index("CLAV")
    assert b.points_mm[-1, i, 1] - b.points_mm[0, i, 1] > 1500.0


def test_up_axis_y():
    kw = dict(motion="squat", duration_s=1.0, rate_hz=50.0, seed=4, heading_deg=20.0)
    z_up = generate_trial(**kw).points_mm
    tr = generate_trial(**kw, up_axis="y")
    assert tr.up_axis == "y"
    y_up = tr.points_mm
    np.testing.assert_allclose(y_up[..., 0], z_up[..., 0])
    np.testing.assert_allclose(y_up[..., 1], z_up[..., 2])
    np.testing.assert_allclose(y_up[..., 2], -z_up[..., 1])
    head = tr.labels.index("LFHD")
    assert y_up[:, head, 1].min() > 1000.0
    pose = neutral_pose(up_axis="y")
    assert pose[:, 1].max() > 1600.0 and np.abs(pose[:, 2]).max() < 300.0


def test_squat_and_jump_amplitudes():
    squat = generate_trial(motion="squat", duration_s=4.0, rate_hz=50.0, seed=0)
    pelvis_z = _col(squat, "LFWT")[:, 2]
    assert np.ptp(pelvis_z) > 300.0
    assert np.ptp(_col(squat, "LHEE"), axis=0).max() < 1.0   # feet planted
    jump = generate_trial(motion="jump", duration_s=4.0, rate_hz=100.0, seed=0)
    feet_z = jump.points_mm[:, [jump.labels.index(m) for m in ("LTOE", "RTOE")], 2]
    assert feet_z.min(axis=1).max() > 100.0                 # airborne at times
    assert feet_z.min() < 50.0


# --------------------------------------------------------------------------
# imperfections

def test_noise_and_soft_tissue_break_rigidity_by_the_requested_amount():
    kw = dict(motion="walk", duration_s=4.0, rate_hz=50.0, seed=6)
    clean = generate_trial(**kw)
    noisy = generate_trial(**kw, noise_mm=1.0)
    resid = noisy.points_mm - clean.points_mm
    assert resid.std() == pytest.approx(1.0, rel=0.05)
    assert abs(resid.mean()) < 0.05
    soft = generate_trial(**kw, soft_tissue_mm=5.0)
    disp = _dist(soft.points_mm, clean.points_mm)
    rms = np.sqrt(np.mean(disp ** 2))
    assert 3.0 < rms < 7.0
    assert disp.max() < 5.0 * 5.0
    # smooth: frame-to-frame change much smaller than the amplitude
    step = _dist(np.diff(soft.points_mm - clean.points_mm, axis=0), 0)
    assert np.mean(step) < 0.3 * rms
    d = _dist(_col(soft, "LFHD"), _col(soft, "RBHD"))
    assert 1.0 < d.std() < 15.0
