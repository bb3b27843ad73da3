"""Tests of kdlabel.engine.template, kdlabel.engine.builtin and kdlabel.engine.subject."""

from __future__ import annotations

import copy
import json
import warnings

import numpy as np
import pytest

from kdlabel.engine.builtin import BUILTIN_TEMPLATES, builtin_template
from kdlabel.engine.markersets import MarkerSetError, builtin_marker_set
from kdlabel.engine.subject import SubjectModel
from kdlabel.engine.synthetic import generate_trial
from kdlabel.engine.template import (
    FORMAT_VERSION,
    Template,
    TemplateError,
    build_template,
    cloud_size_mm,
    vertical_axis,
)

CMU = builtin_marker_set("cmu41")
# Missing markers make numpy warn about empty slices inside the estimators.
quiet = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def _bones(trial):
    placed = trial.subject.marker_offsets_mm[trial.marker_set]
    return [placed[m][0] for m in trial.labels]


@pytest.fixture(scope="module")
def rom_trial():
    kw = dict(marker_set="cmu41", motion="rom", duration_s=5, seed=3, rate_hz=30.0)
    return generate_trial(noise_mm=0.3, **kw), generate_trial(noise_mm=0.0, **kw)


@pytest.fixture(scope="module")
def template(rom_trial):
    noisy, _ = rom_trial
    return build_template(noisy.points_mm, marker_set=CMU, source="synthetic-rom")


# --------------------------------------------------------------------------
# build_template

def test_synthetic_order_is_marker_set_order(rom_trial):
    assert rom_trial[0].labels == CMU.markers


def test_segment_shapes_reproduce_subject_distances(rom_trial, template):
    _, clean = rom_trial
    bones = _bones(clean)
    checked = 0
    for seg in CMU.segments:
        model = template.segments[seg.name]
        assert model.markers == seg.markers
        assert model.shape_mm.shape == (len(seg.markers), 3)
        assert model.present.all()
        np.testing.assert_allclose(model.shape_mm.mean(0), 0.0, atol=1e-6)
        idx = CMU.segment_indices(seg.name)
        for a in range(len(idx)):
            for b in range(a + 1, len(idx)):
                if bones[idx[a]] != bones[idx[b]]:
                    continue     # markers on different bones of one segment are not rigid
                true = np.linalg.norm(clean.points_mm[0, idx[a]] - clean.points_mm[0, idx[b]])
                got = np.linalg.norm(model.shape_mm[a] - model.shape_mm[b])
                assert got == pytest.approx(true, abs=1.0), (seg.name, seg.markers[a], seg.markers[b])
                checked += 1
    assert checked >= 30


def test_template_fields(rom_trial, template):
    noisy, _ = rom_trial
    n = CMU.n_markers
    assert template.markers == CMU.markers
    assert template.present.all()
    assert list(template.segments) == [s.name for s in CMU.segments]
    assert template.body_mean_mm.shape == (n, 3) and template.dist_mean_mm.shape == (n, n)
    assert template.source == "synthetic-rom"
    assert template.n_frames == noisy.points_mm.shape[0]
    # head markers are rigid with each other: their distance std is noise level
    head = list(CMU.segment_indices("head"))
    assert template.dist_std_mm[np.ix_(head, head)].max() < 1.5
    assert template.segments["head"].rigidity_mm < 1.5
    assert template.segments["pelvis"].context is None
    assert template.segments["head"].context == "thorax"
    assert template.size_mm == pytest.approx(cloud_size_mm(noisy.points_mm))
    # z-up trial: the up vector in the root frame is a unit vector
    assert np.linalg.norm(template.up_root) == pytest.approx(1.0)
    d = template.dist_mean_mm
    np.testing.assert_allclose(d, d.T, atol=1e-9)
    i, j = CMU.index("LFHD"), CMU.index("RFHD")
    expected = np.linalg.norm(noisy.points_mm[:, i] - noisy.points_mm[:, j], axis=-1).mean()
    assert d[i, j] == pytest.approx(expected, rel=1e-9)


@pytest.fixture(scope="module")
def missing_template(rom_trial):
    """Template of the rom trial without RBAC and LFIN, and with a gap in LELB."""
    noisy, _ = rom_trial
    p = noisy.points_mm.copy()
    p[:, CMU.index("RBAC")] = np.nan
    p[:, CMU.index("LFIN")] = np.nan
    p[:60, CMU.index("LELB")] = np.nan          # a gap only: still present
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return build_template(p, marker_set=CMU)


def test_present_reflects_missing_markers(missing_template):
    tp = missing_template
    rbac, lfin = CMU.index("RBAC"), CMU.index("LFIN")
    np.testing.assert_array_equal(np.flatnonzero(~tp.present), sorted([rbac, lfin]))
    thorax = tp.segments["thorax"]
    np.testing.assert_array_equal(thorax.present, [m != "RBAC" for m in CMU.segment("thorax").markers])
    assert np.isnan(thorax.shape_mm[4]).all()
    assert np.isnan(tp.body_mean_mm[rbac]).all()
    assert np.isnan(tp.dist_mean_mm[rbac]).all()
    # a 3-marker segment that loses a marker keeps the 2-point shape of the markers it has
    hand = tp.segments["L_hand"]
    np.testing.assert_array_equal(hand.present, [m != "LFIN" for m in CMU.segment("L_hand").markers])
    d = np.linalg.norm(hand.shape_mm[0] - hand.shape_mm[1])
    assert 100.0 < d < 200.0      # the cmu41 wrist bar (~150 mm, scaled with the subject)
    assert tp.segments["L_forearm"].present.all()
    assert tp.segments["L_upper_arm"].present.all()
    assert tp.segments["R_hand"].present.all()


@quiet
def test_build_template_errors(rom_trial):
    noisy, _ = rom_trial
    p = noisy.points_mm[:40]
    with pytest.raises(TemplateError, match=r"expected shape \(n_frames, 41, 3\)"):
        build_template(p[:, :40], marker_set=CMU)
    with pytest.raises(TemplateError, match="expected shape"):
        build_template(p[..., :2], marker_set=CMU)
    with pytest.raises(TemplateError, match="expected shape"):
        build_template(p[0], marker_set=CMU)
    with pytest.raises(TemplateError, match="no sample of any cmu41 marker"):
        build_template(np.full_like(p, np.nan), marker_set=CMU)
    q = p.copy()
    q[:, [CMU.index("LFWT"), CMU.index("RFWT")]] = np.nan
    with pytest.raises(TemplateError, match="root segment 'pelvis' needs at least 3"):
        build_template(q, marker_set=CMU, source="x.c3d")
    with pytest.raises(TemplateError, match="^x.c3d:"):
        build_template(q, marker_set=CMU, source="x.c3d")
    with pytest.raises(TemplateError, match="root segment"):
        build_template(p[:5], marker_set=CMU)     # fewer than min_frames


def test_max_frames_subsamples(rom_trial):
    noisy, _ = rom_trial
    tp = build_template(noisy.points_mm, marker_set=CMU, max_frames=50)
    assert tp.n_frames == 50


# --------------------------------------------------------------------------
# serialisation

def _assert_templates_equal(a, b, atol=1e-4):
    assert a.marker_set == b.marker_set
    assert a.source == b.source and a.n_frames == b.n_frames
    assert a.size_mm == pytest.approx(b.size_mm)
    for name in ("body_mean_mm", "body_std_mm", "dist_mean_mm", "dist_std_mm", "up_root"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), atol=atol, equal_nan=True)
    assert list(a.segments) == list(b.segments)
    for name, sa in a.segments.items():
        sb = b.segments[name]
        assert sa.markers == sb.markers and sa.context == sb.context
        assert sa.rigidity_mm == pytest.approx(sb.rigidity_mm)
        for f in ("shape_mm", "place_mean_mm", "place_std_mm", "axis", "side_mean_mm",
                  "side_std_mm", "reach_mean_mm", "reach_std_mm"):
            np.testing.assert_allclose(getattr(sb, f), getattr(sa, f), atol=atol, equal_nan=True)


def test_to_dict_round_trip(template):
    d = template.to_dict()
    assert d["format"] == "kdlabel-template" and d["version"] == FORMAT_VERSION
    back = Template.from_dict(d)
    _assert_templates_equal(template, back)
    via_json = Template.from_dict(json.loads(json.dumps(d)))
    _assert_templates_equal(template, via_json)
    # a second round trip is exact (values were already rounded)
    assert json.dumps(via_json.to_dict(), sort_keys=True) == json.dumps(d, sort_keys=True)


def test_round_trip_keeps_nan(missing_template):
    tp = missing_template
    d = json.loads(json.dumps(tp.to_dict()))        # NaN is written as null
    assert d["body_mean_mm"][CMU.index("RBAC")] == [None, None, None]
    back = Template.from_dict(d)
    assert not back.present[CMU.index("RBAC")] and back.present.sum() == 39
    _assert_templates_equal(tp, back)


def _bad(template, mutate):
    d = copy.deepcopy(template.to_dict())
    mutate(d)
    return d


@pytest.mark.parametrize("mutate, fragment", [
    (lambda d: d.update(format="something-else"), "not a kdlabel template"),
    (lambda d: d.pop("format"), "not a kdlabel template"),
    (lambda d: d.update(version=FORMAT_VERSION + 1), "version 2 is not supported"),
    (lambda d: d.pop("version"), "version None is not supported"),
    (lambda d: d.pop("segments"), "malformed template"),
    (lambda d: d.pop("size_mm"), "malformed template"),
    (lambda d: d.update(size_mm="big"), "malformed template"),
    (lambda d: d.update(body_mean_mm=d["body_mean_mm"][:-1]), "'body_mean_mm' has shape (40, 3), expected (41, 3)"),
    (lambda d: d.update(dist_std_mm=[r[:-1] for r in d["dist_std_mm"]]), "'dist_std_mm' has shape"),
    (lambda d: d["segments"][2]["shape_mm"].pop(), "'shape_mm' has shape (3, 3), expected (4, 3)"),
    (lambda d: d["segments"].pop(0), "no geometry for segment 'pelvis'"),
    (lambda d: d["segments"][0].update(markers=["LFWT", "RFWT", "RBWT", "LBWT"]),
     "segment 'pelvis' lists markers"),
    (lambda d: d["marker_set"]["segment"][1].update(parent="nope"), "unreachable"),
])
def test_from_dict_rejects(template, mutate, fragment):
    with pytest.raises(TemplateError) as info:
        Template.from_dict(_bad(template, mutate), source="model.json")
    assert fragment in str(info.value)
    assert str(info.value).startswith("model.json")


@pytest.mark.parametrize("mutate", [
    lambda d: d["segments"][0].update(axis=[1.0]),
    lambda d: d["segments"][0].update(side_mean_mm=[1.0]),
    lambda d: d["segments"][2].update(reach_std_mm=[1.0, 2.0]),
    lambda d: d.update(up_root=[0.0, 1.0]),
])
def test_from_dict_rejects_wrong_vector_lengths(template, mutate):
    with pytest.raises(TemplateError, match="values, expected"):
        Template.from_dict(_bad(template, mutate), source="model.json")


def test_vertical_axis():
    kw = dict(marker_set="cmu41", motion="walk", duration_s=2, seed=1, rate_hz=30.0, noise_mm=0.3)
    rom = generate_trial(up_axis="y", **kw)
    assert vertical_axis(rom.points_mm) == 1
    # robust to gaps
    p = generate_trial(up_axis="z", **kw).points_mm.copy()
    p[::2, :20] = np.nan
    assert vertical_axis(p) == 2


@quiet
def test_cloud_size_scales_with_height():
    sizes = {}
    for h in (1.5, 1.75, 2.0):
        tr = generate_trial(marker_set="cmu41", motion="walk", duration_s=2.0, rate_hz=30.0,
                            height_m=h, subject_variation=False)
        sizes[h] = cloud_size_mm(tr.points_mm)
    assert sizes[1.5] < sizes[1.75] < sizes[2.0]
    assert sizes[2.0] / sizes[1.5] == pytest.approx(2.0 / 1.5, rel=0.02)
    assert 300.0 < sizes[1.75] < 550.0
    # exact properties: invariant to translation, proportional to scale
    p = generate_trial(marker_set="pig", motion="static", duration_s=1.0, rate_hz=30.0).points_mm
    s = cloud_size_mm(p)
    assert cloud_size_mm(p + [1e4, -3e3, 50.0]) == pytest.approx(s, rel=1e-9)
    assert cloud_size_mm(2.5 * p) == pytest.approx(2.5 * s, rel=1e-12)
    assert np.isnan(cloud_size_mm(np.full((3, 4, 3), np.nan)))


def test_cloud_size_hand_made():
    # one frame: points at distance 1, 2, 3, 4, 100 from the median point (0, 0, 0)
    p = np.array([[[1.0, 0, 0], [0, -2, 0], [0, 0, 0], [0, 0, 3], [-4, 0, 0], [0, 100, 0]]])
    # median point is (0, 0, 0); distances 1, 2, 0, 3, 4, 100 -> median 2.5
    assert cloud_size_mm(p) == pytest.approx(2.5)


# --------------------------------------------------------------------------
# built-in templates

@pytest.mark.parametrize("name", ["cmu41", "pig"])
def test_builtin_templates(name):
    tp = builtin_template(name)
    ms = builtin_marker_set(name)
    assert tp.marker_set == ms
    assert tp.present.all()
    assert tp.source == f"builtin:{name}"
    for seg in ms.segments:
        assert tp.segments[seg.name].present.all(), seg.name
    # the generic subject is upright (z up) and about 1.75 m tall
    assert tp.up_root.shape == (3,)
    assert 300.0 < tp.size_mm < 550.0
    assert builtin_template(name) is tp        # cached
    assert name in BUILTIN_TEMPLATES


def test_builtin_template_unknown_name():
    with pytest.raises(MarkerSetError, match="unknown marker set 'cmu40'"):
        builtin_template("cmu40")


# --------------------------------------------------------------------------
# subject model

@pytest.fixture(scope="module")
def static_model():
    tr = generate_trial(marker_set="cmu41", motion="static", duration_s=2, noise_mm=0.5,
                        seed=2, rate_hz=30.0)
    # fewer partner candidates than the default 8: the fit is 3x faster (the
    # rom model below uses the defaults)
    return tr, SubjectModel.fit(tr.points_mm, n_candidates=5)


@pytest.fixture(scope="module")
def rom_model():
    tr = generate_trial(marker_set="cmu41", motion="rom", duration_s=6, noise_mm=0.5,
                        seed=2, rate_hz=30.0)
    p = tr.points_mm.copy()
    t10 = CMU.index("T10")
    p[:, t10] = np.nan
    p[50:80, CMU.index("LFHD")] = np.nan            # a gap
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)     # all-NaN column
        model = SubjectModel.fit(p)
    return tr, p, model


def _median_error(model, p):
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        pred = model.predict(p)
        return np.nanmedian(np.linalg.norm(pred - p, axis=-1), axis=0)


def test_subject_model_static_predicts_every_marker(static_model):
    tr, model = static_model
    assert model.n_markers == 41
    assert model.can_predict().all()
    err = _median_error(model, tr.points_mm)
    assert err.max() < 5.0, dict(zip(tr.labels, np.round(err, 1)))
    np.testing.assert_allclose(model.err_mm, err, rtol=1e-9)
    for k, (pk, loc, w) in enumerate(zip(model.partners, model.local_mm, model.weights)):
        assert 3 <= len(model.primary_partners(k)) <= 5
        assert k not in pk and len(set(pk.tolist())) == len(pk)
        assert loc.shape == (len(pk) + 1, 3) and w.shape == (len(pk),)
        # partners first (weight 1), then at most 3 spares
        n_p = len(model.primary_partners(k))
        assert (w[:n_p] == 1.0).all() and (w[n_p:] < 1.0).all() and len(pk) - n_p <= 3


def test_subject_model_rom_rigid_markers(rom_model):
    tr, p, model = rom_model
    err = _median_error(model, p)
    for m in ("LFHD", "RFHD", "LBHD", "RBHD", "LFWT", "RFWT", "LBWT", "RBWT"):
        assert err[CMU.index(m)] < 2.5, m
    # markers on rigid bones predicted from partners on the same bone
    bones = _bones(tr)
    for m in ("LFHD", "LFWT"):
        k = CMU.index(m)
        assert all(bones[j] == bones[k] for j in model.partners[k]), m


def test_subject_model_nan_marker_has_no_predictor(rom_model):
    _, p, model = rom_model
    t10 = CMU.index("T10")
    assert len(model.partners[t10]) == 0
    assert not model.can_predict()[t10]
    assert model.can_predict().sum() == 40
    assert np.isnan(model.err_mm[t10])
    assert all(t10 not in pk for pk in model.partners)
    assert np.isnan(model.predict(p[:5])[:, t10]).all()


def test_subject_model_predict_ignores_own_position_and_subsets(static_model):
    tr, model = static_model
    frame = tr.points_mm[30].copy()
    k = CMU.index("LFHD")
    pred = model.predict(frame)
    assert pred.shape == (41, 3)
    moved = frame.copy()
    moved[k] += 500.0
    np.testing.assert_allclose(model.predict(moved)[k], pred[k])
    assert np.linalg.norm(pred[k] - frame[k]) < 5.0
    only = model.predict(tr.points_mm[:3], markers=[k])
    assert np.isnan(np.delete(only, k, axis=1)).all()
    np.testing.assert_allclose(only[1, k], model.predict(tr.points_mm[1])[k])
    # with its partners and spares hidden a marker cannot be predicted
    hidden = frame.copy()
    hidden[model.partners[k][:len(model.partners[k]) - 2]] = np.nan
    assert np.isnan(model.predict(hidden)[k]).all()


def test_subject_model_spares_stand_in_for_a_hidden_partner(rom_model):
    tr, p, model = rom_model
    plain = SubjectModel.fit(p, n_spares=0)
    # (RANK, not RHEE: chosen on their high prediction error, the heel's four partners leave no spare)
    for name in ("CLAV", "LKNE", "RANK"):
        k = CMU.index(name)
        prim = model.primary_partners(k)
        np.testing.assert_array_equal(prim, plain.partners[k])
        assert len(model.partners[k]) > len(prim), name            # it has spares
        frames = p[::7]
        # three or more partners seen: the spares take no part
        d = np.linalg.norm(model.predict(frames, markers=[k])[:, k] - plain.predict(frames, markers=[k])[:, k],
                           axis=-1)
        assert np.nanmax(d) < 1e-6, name
        # a partner hidden, down to two: only the spares give a prediction, near the marker
        hidden = frames.copy()
        hidden[:, prim[:len(prim) - 2]] = np.nan
        assert np.isnan(plain.predict(hidden, markers=[k])[:, k]).all()
        got = model.predict(hidden, markers=[k])[:, k]
        ok = ~np.isnan(got[:, 0])
        assert ok.mean() > 0.9, name
        err = np.linalg.norm(got[ok] - tr.points_mm[::7][ok, k], axis=-1)
        assert np.median(err) < 6.0, (name, np.median(err))


def test_subject_model_predict_update_equals_a_full_prediction(rom_model):
    # predict_update redoes only the predictions whose partners moved, appeared or vanished:
    # the result must be predict()'s, everywhere (spares included: partners hidden to two).
    tr, p, model = rom_model
    rng = np.random.default_rng(3)
    before = p.copy()
    before[rng.random(before.shape[:2]) < 0.2] = np.nan
    now = before.copy()
    flip = rng.random(now.shape[:2]) < 0.05
    now[flip] = np.where(np.isnan(before[flip]), p[flip], np.nan)        # samples labeled / unlabeled
    now[10:20, CMU.index("LKNE")] += 40.0                                 # a partner moved
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        pred_before = model.predict(before)
        got = model.predict_update(now, before, pred_before)
        want = model.predict(now)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(want)], want[~np.isnan(want)], atol=1e-8)
    assert not np.allclose(np.nan_to_num(pred_before), np.nan_to_num(want))   # something did change
    # nothing changed: the old prediction comes back as it was
    np.testing.assert_array_equal(model.predict_update(before, before, pred_before), pred_before)
    with pytest.raises(ValueError, match="expected one shape"):
        model.predict_update(now[:5], before, pred_before)


def test_subject_model_fallback_and_small_input():
    tr = generate_trial(marker_set="cmu41", motion="static", duration_s=1, rate_hz=30.0, noise_mm=0.5)
    p = tr.points_mm[:, :9].copy()          # head and thorax markers only
    p[:, 8] = np.nan
    calls = []

    def fallback(k, candidates):
        calls.append(k)
        return [0, 1, 2], np.zeros((4, 3))

    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)     # all-NaN column
        model = SubjectModel.fit(p, fallback=fallback)
    assert calls == [8]
    np.testing.assert_array_equal(model.partners[8], [0, 1, 2])
    assert model.can_predict().all()
    with pytest.raises(ValueError, match="expected shape"):
        SubjectModel.fit(p[0])


def test_subject_model_dict_round_trip(static_model):
    tr, model = static_model
    d = json.loads(json.dumps(model.to_dict()))
    back = SubjectModel.from_dict(d)
    assert back.n_markers == model.n_markers
    for a, b in zip(model.partners, back.partners):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(model.local_mm, back.local_mm):
        np.testing.assert_allclose(a, b, atol=1e-4)
    np.testing.assert_allclose(back.err_mm, model.err_mm, equal_nan=True)
    for a, b in zip(model.weights, back.weights):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(back.predict(tr.points_mm[:10]), model.predict(tr.points_mm[:10]), atol=1e-3)
    # a model saved before spares existed (no weights): every partner at weight 1
    d.pop("weights")
    old = SubjectModel.from_dict(d)
    assert all((w == 1.0).all() and w.shape == pk.shape for w, pk in zip(old.weights, old.partners))


def test_subject_model_dict_round_trip_with_empty_predictor(rom_model):
    _, p, model = rom_model
    back = SubjectModel.from_dict(json.loads(json.dumps(model.to_dict())))
    t10 = CMU.index("T10")
    assert len(back.partners[t10]) == 0 and np.isnan(back.err_mm[t10])
    assert back.can_predict().sum() == 40


@pytest.mark.parametrize("mutate, fragment", [
    (lambda d: d["partners"].pop(), "expected 41 predictors"),
    (lambda d: d["local_mm"].pop(), "expected 41 predictors"),
    (lambda d: d.update(n_markers=42), "expected 42 predictors"),
    (lambda d: d["local_mm"].__setitem__(3, d["local_mm"][3][:-1]), "predictor of marker 3 is inconsistent"),
    (lambda d: d["partners"].__setitem__(4, d["partners"][4][:-1]), "predictor of marker 4 is inconsistent"),
    (lambda d: d["partners"][5].__setitem__(0, 41), "predictor of marker 5 is inconsistent"),
    (lambda d: d["partners"][6].__setitem__(0, -1), "predictor of marker 6 is inconsistent"),
    (lambda d: d["weights"].__setitem__(7, d["weights"][7][:-1]), "one non-negative weight per partner"),
    (lambda d: d["weights"][8].__setitem__(0, -1.0), "one non-negative weight per partner"),
    (lambda d: d["weights"].pop(), "one non-negative weight per partner"),
])
def test_subject_model_from_dict_rejects(static_model, mutate, fragment):
    _, model = static_model
    d = json.loads(json.dumps(model.to_dict()))
    mutate(d)
    with pytest.raises(ValueError, match=fragment):
        SubjectModel.from_dict(d)


def test_subject_model_from_dict_rejects_err_length(static_model):
    _, model = static_model
    d = json.loads(json.dumps(model.to_dict()))
    d["err_mm"] = d["err_mm"][:-1]
    with pytest.raises(ValueError):
        SubjectModel.from_dict(d)


def test_batched_procrustes_means_equal_one_set_at_a_time():
    # SubjectModel.fit aligns every marker's partner set in one padded batch; each set must
    # come out as procrustes_mean of that set alone (frames: the marker and >= 3 partners seen).
    from kdlabel.engine.rigid import procrustes_mean
    from kdlabel.engine.subject import _procrustes_means

    rng = np.random.default_rng(7)
    shape = rng.normal(size=(9, 3)) * 60
    f = 150
    q = np.empty((f, 9, 3))
    for i in range(f):
        a = rng.normal(size=3)
        rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        rot *= np.sign(np.linalg.det(rot))
        q[i] = shape @ rot.T + a * 200 + rng.normal(size=(9, 3))
    q[rng.random((f, 9)) < 0.25] = np.nan
    sets = [np.array([0, 1, 2, 3]), np.array([4, 5, 6, 7, 8, 0]), np.array([8, 2, 5, 7, 1])]
    for n_iter in (2, 3):      # 2: what SubjectModel.fit uses
        got = _procrustes_means(q, sets, n_iter=n_iter)
        for st, g in zip(sets, got):
            sub = q[:, st]
            both = ~np.isnan(sub[:, 0, 0]) & ((~np.isnan(sub[:, 1:, 0])).sum(1) >= 3)
            np.testing.assert_allclose(g, procrustes_mean(sub[both], n_iter=n_iter), atol=1e-8)


# --------------------------------------------------------------------------
# extra points of the template trial (markers the marker set does not name)

@pytest.fixture(scope="module")
def extras_case(rom_trial):
    """A range-of-motion trial with four extra points: one rigid on the left shank (beside the
    knee, off the shank's plane), one sliding to and fro beside the knee (not rigid), one on top of LANK (a
    duplicate) and one 2 m away."""
    _, clean = rom_trial
    p = clean.points_mm
    kne, shn, ank = (p[:, CMU.index(m)] for m in ("LKNE", "LSHN", "LANK"))
    n = np.cross(shn - kne, ank - kne)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    on_shank = 0.8 * kne + 0.2 * ank + 60.0 * n
    t = np.arange(p.shape[0]) / 30.0
    sliding = kne + np.stack([80.0 + 60.0 * np.sin(2 * t), np.zeros_like(t), np.zeros_like(t)], axis=1)
    duplicate = ank + 1.0
    far = np.nanmean(p, axis=1) + 2000.0
    extra = np.stack([on_shank, sliding, duplicate, far], axis=1)
    return p, extra, on_shank


def test_extras_attached_to_their_segment_only(extras_case):
    p, extra, on_shank = extras_case
    tp = build_template(p, marker_set=CMU, extra_points_mm=extra)
    got = {name: s.extras_dist_mm for name, s in tp.segments.items() if len(s.extras_dist_mm)}
    # The knee bends in this trial: the point is rigid with the shank, not with the thigh.
    assert list(got) == ["L_shank"]
    shank = CMU.segment("L_shank").markers
    expected = [np.linalg.norm(on_shank - p[:, CMU.index(m)], axis=1).mean() for m in shank]
    np.testing.assert_allclose(got["L_shank"], [expected], atol=0.5)
    # Without extras, nothing changes and every segment has none.
    plain = build_template(p, marker_set=CMU)
    assert all(s.extras_dist_mm.shape == (0, len(s.markers)) for s in plain.segments.values())
    np.testing.assert_allclose(plain.segments["L_shank"].shape_mm, tp.segments["L_shank"].shape_mm)


def test_extras_round_trip_and_validation(extras_case):
    p, extra, _ = extras_case
    tp = build_template(p, marker_set=CMU, extra_points_mm=extra)
    d = json.loads(json.dumps(tp.to_dict()))
    back = Template.from_dict(d)
    np.testing.assert_allclose(back.segments["L_shank"].extras_dist_mm, tp.segments["L_shank"].extras_dist_mm,
                               atol=1e-3)
    assert "extras_dist_mm" not in d["segments"][0]          # only written where there are some
    k = [s["name"] for s in d["segments"]].index("L_shank")
    for bad in ([[1.0, 2.0]], [["a", 1.0, 2.0]], "far"):
        d2 = copy.deepcopy(d)
        d2["segments"][k]["extras_dist_mm"] = bad
        with pytest.raises(TemplateError, match="segment 'L_shank' 'extras_dist_mm' must be a list of rows of 3"):
            Template.from_dict(d2, source="model.json")
    with pytest.raises(TemplateError, match=r"extra_points_mm: expected shape \(150, n_extra, 3\)"):
        build_template(p, marker_set=CMU, extra_points_mm=extra[:-1])


def test_principal_directions_match_lapack():
    """side_coordinates' closed-form principal direction agrees with LAPACK's eigh (up to
    sign) on spread, flat, collinear, two-point, single-point and coincident point sets."""
    from kdlabel.engine.template import _principal_directions

    rng = np.random.default_rng(5)
    n = 4000
    x = rng.normal(size=(n, 4, 3)) * rng.uniform(0.1, 100.0, (n, 1, 3))
    x[::7, 3] = 0.0
    x[::11, 2:] = 0.0
    x[::13, 1:] = 0.0
    x[::17] = x[::17, :1]
    x[::19, :, 2] = 0.0
    x[::23] = x[::23, :, :1] * np.array([1.0, 2.0, -0.5])        # collinear
    d0 = x - x.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", d0, d0)
    got = _principal_directions(cov)
    w, v = np.linalg.eigh(cov)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)
    distinct = (w[:, 2] - w[:, 1]) > 1e-6 * np.maximum(w[:, 2], 1e-300)
    assert distinct.sum() > 0.9 * n
    np.testing.assert_allclose(np.abs((got * v[..., 2]).sum(-1))[distinct], 1.0, atol=1e-9)
    # Where the largest eigenvalue is repeated (a zero matrix: one point), LAPACK's answer.
    zero = ~cov.reshape(n, -1).any(axis=1)
    assert zero.any()
    np.testing.assert_array_equal(got[zero], v[zero][..., 2])
