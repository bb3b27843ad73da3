"""Tests of the C3D edge, kdlabel.replay.c3dio (real shared files + synthetic)."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import textwrap

import ezc3d
import numpy as np
import pytest

from kdlabel.replay.c3dio import (
    C3DError,
    C3DReadError,
    C3DTrial,
    model_output_parameters,
    read_c3d,
    write_c3d,
    write_new_c3d,
)

MODEL_KEYS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS", "MODELED_MARKERS")


def _ezc3d_labels(c3d, group="POINT", name="LABELS"):
    params = c3d["parameters"][group]
    out = list(params[name]["value"])
    k = 2
    while f"{name}{k}" in params:
        out += list(params[f"{name}{k}"]["value"])
        k += 1
    return [s.strip() for s in out]


def _assert_same_points(a: np.ndarray, b: np.ndarray) -> None:
    """Same NaN pattern, equal to float32 precision elsewhere."""
    assert a.shape == b.shape
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    ok = ~np.isnan(a)
    np.testing.assert_allclose(b[ok], a[ok], rtol=2e-7, atol=1e-9)


@pytest.fixture(scope="module")
def cmu_02_05(shared_file):
    return read_c3d(shared_file("cmu_02_05.c3d"))


@pytest.fixture(scope="module")
def cmu_16_07(shared_file):
    return read_c3d(shared_file("cmu_16_07.c3d"))


@pytest.fixture(scope="module")
def pig_motion(shared_file):
    return read_c3d(shared_file("pig_BELT_C_motion.c3d"))


# --------------------------------------------------------------------------
# reading real files
# --------------------------------------------------------------------------


def test_cmu_02_05_shape_prefix_units(cmu_02_05):
    t = cmu_02_05
    assert isinstance(t, C3DTrial)
    assert (t.n_frames, t.n_points) == (1854, 41)
    assert t.points_mm.shape == t.raw_points.shape == (1854, 41, 3)
    assert t.points_mm.dtype == t.raw_points.dtype == np.float64
    assert t.residuals.shape == (1854, 41)
    assert len(t.labels) == len(t.names) == len(t.prefixes) == 41
    assert all(label.startswith("TakeoMonday:") for label in t.labels)
    assert set(t.prefixes) == {"TakeoMonday:"}
    assert [p + n for p, n in zip(t.prefixes, t.names)] == t.labels
    assert not any(":" in n for n in t.names)
    assert {"LFHD", "RFHD", "C7", "RSHN", "LTOE"} <= set(t.names)
    assert t.labels[0] == "TakeoMonday:RBWT"  # file order kept
    assert t.rate_hz == 120.0
    assert t.first_frame == 0  # header stores 1 (1-based)
    assert (t.units, t.scale_to_mm, t.units_guessed) == ("mm", 1.0, False)
    assert t.up_axis == "z"
    assert not t.is_model_output.any()
    np.testing.assert_array_equal(t.points_mm, t.raw_points)
    # Manifest: one 3-frame gap in RSHN, nothing else missing.
    missing = np.isnan(t.raw_points).any(axis=2)
    rshn = t.names.index("RSHN")
    assert missing.sum() == 3 and missing[:, rshn].sum() == 3
    assert np.isnan(t.raw_points[missing]).all()  # all three coordinates
    np.testing.assert_array_equal(t.residuals[missing], -1.0)
    assert (t.residuals[~missing] >= 0).all()


def test_cmu_07_12_zero_gaps_become_nan(shared_file):
    path = shared_file("cmu_07_12.c3d")
    t = read_c3d(path)
    assert (t.n_frames, t.n_points) == (263, 42)
    missing = np.isnan(t.raw_points).any(axis=2)
    rbhd = t.names.index("RBHD")
    assert missing[:, rbhd].any()
    assert not missing[:, rbhd].all()
    for arr in (t.raw_points, t.points_mm):
        assert not (arr == 0.0).all(axis=2).any()  # no (0,0,0) left
        np.testing.assert_array_equal(np.isnan(arr).any(axis=2), missing)
    np.testing.assert_array_equal(t.residuals[missing], -1.0)
    # Exactly the rows ezc3d returns as (0, 0, 0) were turned into gaps,
    # and every other value is unchanged.
    ez = ezc3d.c3d(str(path))["data"]["points"][:3].transpose(2, 1, 0)
    zeros = (ez == 0.0).all(axis=2)
    assert zeros.sum() > 0
    np.testing.assert_array_equal(missing, zeros | np.isnan(ez).any(axis=2))
    np.testing.assert_array_equal(t.raw_points[~missing], ez[~missing])
    # The extra mostly-empty track of the manifest.
    assert "RWRB-1" in t.names
    assert missing[:, t.names.index("RWRB-1")].mean() > 0.9


def test_cmu_16_07_labels_over_labels2(cmu_16_07, shared_file):
    t = cmu_16_07
    assert t.n_points == 330 and t.n_frames == 422
    ez = ezc3d.c3d(str(shared_file("cmu_16_07.c3d")))
    params = ez["parameters"]["POINT"]
    assert len(params["LABELS"]["value"]) == 255
    assert len(params["LABELS2"]["value"]) == 75
    assert t.labels == _ezc3d_labels(ez)
    assert t.labels[0] == "Justin_Nancy:LFHD"
    assert t.labels[255] == params["LABELS2"]["value"][0].strip()
    assert set(t.prefixes) == {"Justin_Nancy:"}
    assert len(set(t.labels)) == 330
    assert t.first_frame == 11  # DEC file, header first frame 12
    assert t.rate_hz == 120.0 and t.units == "mm"
    assert not np.isnan(t.raw_points).any()  # manifest: no gaps


def test_pig_model_outputs_and_analogs(pig_motion, shared_file):
    t = pig_motion
    ez = ezc3d.c3d(str(shared_file("pig_BELT_C_motion.c3d")))
    params = ez["parameters"]["POINT"]
    declared = set()
    for key in MODEL_KEYS:
        if key in params:
            declared |= {v.strip() for v in params[key]["value"]}
    assert len(declared) == 80
    flagged = {n for n, m in zip(t.names, t.is_model_output) if m}
    assert flagged == declared & set(t.names)
    assert t.is_model_output.sum() == 80
    assert "LHipAngles" in flagged and "LKneeMoment" in flagged
    for marker in ("LFHD", "RFHD", "LASI", "RASI", "LTOE", "RHEE"):
        assert not t.is_model_output[t.names.index(marker)]
    # Model segment points (HEDO, LFEO ...) are not declared outputs.
    assert not t.is_model_output[t.names.index("HEDO")]
    assert t.analogs.shape == (38, 3150)
    np.testing.assert_array_equal(t.analogs, ez["data"]["analogs"][0])
    assert np.abs(t.analogs).max() > 0


def test_pycgm_modeled_markers_are_model_outputs(shared_file, tmp_path):
    """pycgm_test_movement declares CentreOfMass and CentreOfMassFloor in
    POINT:MODELED_MARKERS (listed in POINT:TYPE_GROUPS): virtual points, not
    markers. Unflagged, the labeler put LANK on CentreOfMass with the built-in
    template. A write that drops one of them filters the declaration."""
    src = read_c3d(shared_file("pycgm_test_movement.c3d"))
    flagged = {n for n, m in zip(src.names, src.is_model_output) if m}
    assert {"CentreOfMass", "CentreOfMassFloor"} <= flagged
    assert "LHipAngles" in flagged
    for marker in ("LFHD", "LANK", "RHEE", "*115", "PELO"):
        assert marker not in flagged
    keep = [i for i, n in enumerate(src.names)
            if not src.is_model_output[i] or n == "CentreOfMass"]
    labels = [src.labels[i] for i in keep]
    out = tmp_path / "pycgm.c3d"
    write_c3d(out, source=src, labels=labels, raw_points=src.raw_points[:, keep])
    back = read_c3d(out)
    params = back._c3d["parameters"]["POINT"]
    assert [v.strip() for v in params["MODELED_MARKERS"]["value"]] == ["CentreOfMass"]
    np.testing.assert_array_equal(back.is_model_output, src.is_model_output[keep])


def test_model_output_parameters_from_type_groups():
    params = {
        "LABELS": {"value": ["A"]},
        "ANGLES": {"value": ["LHipAngles"]},
        "BONES": {"value": ["PELO"]},
        "TYPE_GROUPS": {"value": ["ANGLES", "ANGLE", "BONES", "BONE", "LABELS",
                                  "MARKER", "MISSING", "X"]},
    }
    # Declared groups that exist; LABELS names markers; MISSING is not a parameter.
    assert model_output_parameters(params) == {"ANGLES", "BONES"}
    assert model_output_parameters({"LABELS": {"value": []}}) == set()


def test_units_empty_guessed_mm(shared_file):
    t = read_c3d(shared_file("aml_kneeltoprone_labelled.c3d"))
    assert t.units == ""
    assert t.units_guessed is True
    assert t.scale_to_mm == 1.0
    assert t.n_points == 62 and t.rate_hz == 240.0
    np.testing.assert_array_equal(t.points_mm, t.raw_points)


def test_units_empty_guessed_metres(shared_file, tmp_path):
    # Same trial rewritten in metres, POINT:UNITS still empty.
    src = shared_file("aml_kneeltoprone_labelled.c3d")
    c = ezc3d.c3d(str(src))
    c["data"]["points"][:3] /= 1000.0
    out = tmp_path / "metres.c3d"
    c.write(str(out))
    mm = read_c3d(src)
    m = read_c3d(out)
    assert m.units == "" and m.units_guessed is True
    assert m.scale_to_mm == 1000.0
    _assert_same_points(mm.points_mm, m.points_mm)
    assert np.nanmax(np.abs(m.raw_points)) < 10.0


def test_declared_units_not_guessed(tmp_path):
    pts = np.random.default_rng(0).normal(size=(20, 3, 3))  # tiny values
    for units, scale in (("m", 1000.0), ("cm", 10.0), ("mm", 1.0)):
        out = tmp_path / f"u_{units}.c3d"
        write_new_c3d(out, labels=["a", "b", "c"], points_mm=pts, rate_hz=50.0,
                      units=units)
        t = read_c3d(out)
        assert (t.units, t.scale_to_mm, t.units_guessed) == (units, scale, False)
        _assert_same_points(pts, t.points_mm)
        _assert_same_points(pts / scale, t.raw_points)


# --------------------------------------------------------------------------
# read errors
# --------------------------------------------------------------------------


def _assert_read_error(path, *fragments):
    with pytest.raises(C3DReadError) as info:
        read_c3d(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ")
    assert "\n" not in msg
    assert "expected" in msg and "got" in msg
    for fragment in fragments:
        assert fragment in msg
    assert isinstance(info.value, C3DError)
    return msg


def test_ezc3d_failure_is_c3d_read_error(shared_file):
    path = shared_file("phoenix_dance_ezc3d_fails.c3d")
    msg = _assert_read_error(path, "ezc3d")
    assert "OFFSET" in msg


def test_truncated_data_block(shared_file, tmp_path):
    data = shared_file("cmu_02_05.c3d").read_bytes()
    out = tmp_path / "cut60.c3d"
    out.write_bytes(data[: len(data) * 6 // 10])
    _assert_read_error(out, "truncated")
    # One byte short of the data block is enough.
    src16 = shared_file("cmu_16_07.c3d").read_bytes()
    out16 = tmp_path / "cut_last_byte.c3d"
    out16.write_bytes(src16[:-1])
    _assert_read_error(out16, "truncated")


def test_not_c3d_missing_empty_and_directory(tmp_path):
    text = tmp_path / "notes.c3d"
    text.write_text("this is not a C3D file\n" * 100)
    _assert_read_error(text, "not a C3D file")
    short = tmp_path / "short.c3d"
    short.write_text("hello")
    _assert_read_error(short, "not a C3D file")
    empty = tmp_path / "empty.c3d"
    empty.write_bytes(b"")
    _assert_read_error(empty)
    _assert_read_error(tmp_path / "does_not_exist.c3d", "cannot open")
    _assert_read_error(tmp_path, "cannot open")


def test_zero_points_is_read_error(tmp_path):
    from ezc3d import ezc3d as swig

    c = swig.c3d()
    rate = swig.Parameter("RATE")
    rate.set(swig.VecDouble([100.0]), [1])
    c.parameter("POINT", rate)
    out = tmp_path / "nopoints.c3d"
    c.write(str(out), swig.WriteOptions(collapseStringMatrices=True,
                                        forceZeroBasedOnFrameCount=False))
    _assert_read_error(out, "no 3D points")


_ROBUSTNESS_SCRIPT = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    from kdlabel.replay.c3dio import read_c3d, C3DReadError
    cases = json.loads(sys.argv[1])
    out = {}
    for src, cut, dst in cases:
        data = Path(src).read_bytes()
        Path(dst).write_bytes(data[:cut] if cut >= 0 else data)
        print("case", dst, flush=True)
        try:
            read_c3d(dst)
            out[dst] = "read"
        except C3DReadError:
            out[dst] = "C3DReadError"
        except Exception as exc:
            out[dst] = "other: %r" % (exc,)
    print("RESULT " + json.dumps(out), flush=True)
    """
)


def test_parameter_section_cuts_do_not_crash(shared_file, tmp_path):
    # Raw ezc3d 1.7 segfaults or loops forever on these cuts (inside the
    # parameter section); read_c3d must reject them first. Run in a child
    # process so that a regression fails this test instead of killing or
    # hanging the whole run.
    qtm = shared_file("qtm_auc_static.c3d")
    dec = shared_file("cmu_16_07.c3d")
    cuts = [(qtm, n) for n in (518, 553, 581, 616, 3514, 4081, 4760, 5313,
                               6363, 6433)]
    cuts += [(dec, n) for n in (520, 700, 5000, 20000, 24000)]
    cases = [(str(src), n, str(tmp_path / f"cut_{i}.c3d"))
             for i, (src, n) in enumerate(cuts)]
    garbage = tmp_path / "garbage_src.c3d"
    rng = np.random.default_rng(1)
    blob = bytearray(rng.integers(0, 256, size=8192, dtype=np.uint8).tobytes())
    blob[0], blob[1], blob[512 + 3] = 2, 0x50, 84  # plausible header/processor
    garbage.write_bytes(bytes(blob))
    cases.append((str(garbage), -1, str(tmp_path / "garbage.c3d")))
    proc = subprocess.run(
        [sys.executable, "-c", _ROBUSTNESS_SCRIPT, json.dumps(cases)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-2000:],
                                  proc.stderr[-2000:])
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][0]
    result = json.loads(line[len("RESULT "):])
    assert result == {dst: "C3DReadError" for _, _, dst in cases}


# --------------------------------------------------------------------------
# labels inconsistent with the point count
# --------------------------------------------------------------------------


@pytest.mark.parametrize("n_labels, expected", [
    (2, ["x0", "x1", "*2", "*3"]),
    (6, ["x0", "x1", "x2", "x3"]),
])
def test_label_count_mismatch_padded_or_truncated(tmp_path, n_labels, expected):
    from ezc3d import ezc3d as swig

    c = swig.c3d()
    rate = swig.Parameter("RATE")
    rate.set(swig.VecDouble([100.0]), [1])
    c.parameter("POINT", rate)
    for name in "abcd":
        c.point(name)
    pts = np.ones((4, 4, 5))
    pts[:3] = np.arange(60.0).reshape(3, 4, 5) + 1.0
    c.import_numpy_data(pts, np.zeros((1, 4, 5)), np.zeros((7, 4, 5), bool),
                        np.zeros((1, 0, 0)), None)
    labels = swig.Parameter("LABELS")
    labels.set(swig.VecString([f"x{i}" for i in range(n_labels)]), [n_labels])
    c.parameter("POINT", labels)
    out = tmp_path / "mismatch.c3d"
    c.write(str(out), swig.WriteOptions(collapseStringMatrices=True,
                                        forceZeroBasedOnFrameCount=False))
    t = read_c3d(out)
    assert t.n_points == 4
    assert t.labels == expected


# --------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------


def _assert_round_trip(src: C3DTrial, back: C3DTrial, labels) -> None:
    assert back.labels == [label.strip() for label in labels]
    assert back.n_frames == src.n_frames
    assert back.rate_hz == src.rate_hz
    assert back.first_frame == src.first_frame
    assert back.units == src.units
    assert back.scale_to_mm == src.scale_to_mm


def test_round_trip_cmu_16_07_same_points(cmu_16_07, tmp_path):
    src = cmu_16_07
    out = tmp_path / "rt16.c3d"
    write_c3d(out, source=src, labels=src.labels, raw_points=src.raw_points,
              residuals=src.residuals)
    back = read_c3d(out)
    _assert_round_trip(src, back, src.labels)
    _assert_same_points(src.raw_points, back.raw_points)
    np.testing.assert_allclose(back.residuals, src.residuals, atol=1e-6)
    params = back._c3d["parameters"]["POINT"]
    assert len(params["LABELS"]["value"]) == 255
    assert len(params["LABELS2"]["value"]) == 75
    assert "LABELS3" not in params
    assert int(params["USED"]["value"][0]) == 330
    assert "UNITS2" not in params
    # Non-POINT groups preserved.
    for group in src._c3d["parameters"]:
        if group not in ("POINT", "ANALOG", "ROTATION", "EZC3D"):
            assert group in back._c3d["parameters"], group


def test_round_trip_nan_and_more_than_255_labels(cmu_02_05, tmp_path):
    src = cmu_02_05
    rng = np.random.default_rng(7)
    n = 300
    idx = np.arange(n) % src.n_points
    raw = src.raw_points[:, idx, :] + rng.normal(size=(1, n, 3))
    raw[rng.random(raw.shape[:2]) < 0.05] = np.nan  # 5% new gaps
    raw[:, 299, :] = np.nan  # one point never present
    raw[10, 5, 1] = np.nan  # a single NaN coordinate -> whole point missing
    labels = [f"Sub:M{i:03d}" for i in range(n)]
    descriptions = [f"marker {i}" for i in range(n)]
    out = tmp_path / "rt300.c3d"
    write_c3d(out, source=src, labels=labels, raw_points=raw,
              descriptions=descriptions)
    back = read_c3d(out)
    _assert_round_trip(src, back, labels)
    expected = raw.copy()
    expected[np.isnan(raw).any(axis=2)] = np.nan
    _assert_same_points(expected, back.raw_points)
    assert back.names == [f"M{i:03d}" for i in range(n)]
    missing = np.isnan(expected).any(axis=2)
    np.testing.assert_array_equal(back.residuals[missing], -1.0)
    np.testing.assert_array_equal(back.residuals[~missing], 0.0)
    ez = back._c3d
    assert [len(ez["parameters"]["POINT"][k]["value"]) for k in
            ("LABELS", "LABELS2")] == [255, 45]
    assert _ezc3d_labels(ez, name="DESCRIPTIONS") == descriptions
    assert int(ez["parameters"]["POINT"]["USED"]["value"][0]) == n
    assert back.analogs.shape[0] == 0


def test_fewer_labels_removes_stale_labels2(cmu_16_07, tmp_path):
    src = cmu_16_07
    keep = list(range(0, 330, 8))  # 42 points
    labels = [src.labels[i] for i in keep]
    out = tmp_path / "fewer.c3d"
    write_c3d(out, source=src, labels=labels, raw_points=src.raw_points[:, keep])
    back = read_c3d(out)
    _assert_round_trip(src, back, labels)
    _assert_same_points(src.raw_points[:, keep], back.raw_points)
    params = back._c3d["parameters"]["POINT"]
    assert "LABELS2" not in params and "DESCRIPTIONS2" not in params
    assert int(params["USED"]["value"][0]) == len(keep)


def test_pig_write_preserves_analogs_and_filters_declarations(pig_motion,
                                                              tmp_path):
    src = pig_motion
    markers = np.flatnonzero(~src.is_model_output)
    angles = [i for i, n in enumerate(src.names) if n in ("LHipAngles",
                                                          "RKneeAngles")]
    keep = list(markers) + angles
    labels = [src.labels[i] for i in keep]
    out = tmp_path / "pig.c3d"
    write_c3d(out, source=src, labels=labels, raw_points=src.raw_points[:, keep])
    back = read_c3d(out)
    _assert_round_trip(src, back, labels)
    _assert_same_points(src.raw_points[:, keep], back.raw_points)
    # Analog data and labels preserved exactly.
    assert back.analogs.shape == src.analogs.shape == (38, 3150)
    np.testing.assert_array_equal(back.analogs, src.analogs)
    assert (_ezc3d_labels(back._c3d, "ANALOG")
            == _ezc3d_labels(src._c3d, "ANALOG"))
    # Declarations filtered to the written names.
    params = back._c3d["parameters"]["POINT"]
    assert [v.strip() for v in params["ANGLES"]["value"]] == ["LHipAngles",
                                                              "RKneeAngles"]
    for key in ("FORCES", "MOMENTS", "POWERS"):
        assert key not in params
    np.testing.assert_array_equal(back.is_model_output,
                                  src.is_model_output[keep])
    # Other groups preserved.
    for group in ("TRIAL", "SUBJECTS", "FORCE_PLATFORM", "EVENT",
                  "MANUFACTURER", "PROCESSING"):
        assert group in back._c3d["parameters"], group


def test_write_does_not_modify_source(cmu_16_07, tmp_path):
    src = cmu_16_07
    before_labels = _ezc3d_labels(src._c3d)
    before_raw = src.raw_points.copy()
    write_c3d(tmp_path / "a.c3d", source=src, labels=["A", "B"],
              raw_points=src.raw_points[:, :2])
    assert _ezc3d_labels(src._c3d) == before_labels
    np.testing.assert_array_equal(src.raw_points, before_raw)
    # The source is still writable with its own points afterwards.
    write_c3d(tmp_path / "b.c3d", source=src, labels=src.labels,
              raw_points=src.raw_points)
    assert read_c3d(tmp_path / "b.c3d").labels == src.labels


def test_release_frees_ezc3d_copy_and_keeps_the_arrays(shared_file, tmp_path):
    """After release() the trial keeps its arrays and metadata, has no analogs, and cannot be
    a write source any more (a clear C3DError, not a crash)."""
    t = read_c3d(shared_file("pig_BELT_C_motion.c3d"))
    assert t.analogs.shape[0] > 0
    raw = t.raw_points.copy()
    t.release()
    np.testing.assert_array_equal(t.raw_points, raw)
    assert t.n_frames == raw.shape[0] and t.rate_hz > 0 and t.labels
    assert t.analogs.shape == (0, 0)
    with pytest.raises(C3DError, match="source must be a C3DTrial returned by read_c3d"):
        write_c3d(tmp_path / "x.c3d", source=t, labels=["A"], raw_points=raw[:, :1])


def test_write_c3d_rejects_bad_input(cmu_02_05, tmp_path):
    src = cmu_02_05
    out = tmp_path / "bad.c3d"
    good = src.raw_points[:, :2]
    cases = [
        dict(labels=["a", "b"], raw_points=good[:-1]),  # frames
        dict(labels=["a", "b", "c"], raw_points=good),  # point count
        dict(labels=["a", "b"], raw_points=good[..., :2]),  # xyz
        dict(labels=["a", "b"], raw_points=good,
             residuals=np.zeros((src.n_frames, 3))),
        dict(labels=["a", "b"], raw_points=good, descriptions=["x"]),
        dict(labels=["a", 2], raw_points=good),
        dict(labels="ab", raw_points=good),
        dict(labels=[], raw_points=good[:, :0]),
        dict(labels=["a", "b"], raw_points=np.full_like(good, np.inf)),
    ]
    for kwargs in cases:
        with pytest.raises(C3DError) as info:
            write_c3d(out, source=src, **kwargs)
        assert str(info.value).startswith(f"{out}: ")
    with pytest.raises(C3DError, match="expected"):
        write_c3d(out, source="not a trial", labels=["a"], raw_points=good[:, :1])
    with pytest.raises(C3DError, match="cannot write"):
        write_c3d(tmp_path / "no_such_dir" / "x.c3d", source=src,
                  labels=["a", "b"], raw_points=good)
    assert not out.exists()


def test_write_new_c3d_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    n_frames, labels = 57, ["LFHD", "RFHD", "Sub:C7", "*3"]
    pts = rng.normal(scale=500.0, size=(n_frames, 4, 3))
    pts[rng.random((n_frames, 4)) < 0.1] = np.nan
    out = tmp_path / "new.c3d"
    write_new_c3d(out, labels=labels, points_mm=pts, rate_hz=250.0,
                  first_frame=5)
    t = read_c3d(out)
    assert t.labels == labels
    assert t.names == ["LFHD", "RFHD", "C7", "*3"]
    assert (t.n_frames, t.rate_hz, t.first_frame) == (n_frames, 250.0, 5)
    assert (t.units, t.scale_to_mm, t.units_guessed) == ("mm", 1.0, False)
    _assert_same_points(pts, t.points_mm)
    assert t.analogs.shape[0] == 0
    assert not t.is_model_output.any()
    # Default first frame is 0 (ezc3d's 0-based convention).
    write_new_c3d(out, labels=labels, points_mm=pts, rate_hz=100.0)
    assert read_c3d(out).first_frame == 0


def test_written_files_get_the_usual_mode_and_no_temporary_is_left(tmp_path):
    # Written beside the target and renamed: the file gets 0666 less the
    # umask, like open(path, "w"), not mkstemp's 0600.
    pts = np.zeros((3, 1, 3))
    for mask in (0o022, 0o077):
        old = os.umask(mask)
        try:
            out = tmp_path / f"m{mask:o}.c3d"
            write_new_c3d(out, labels=["A"], points_mm=pts, rate_hz=100.0)
        finally:
            os.umask(old)
        assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~mask
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m22.c3d", "m77.c3d"]


def test_write_new_c3d_many_labels_and_metres(tmp_path):
    rng = np.random.default_rng(4)
    labels = [f"P{i}" for i in range(600)]
    pts = rng.uniform(-2000, 2000, size=(9, 600, 3))
    pts[:, 550] = np.nan
    out = tmp_path / "many.c3d"
    write_new_c3d(out, labels=labels, points_mm=pts, rate_hz=60.0, units="m")
    t = read_c3d(out)
    assert t.labels == labels
    assert (t.units, t.scale_to_mm) == ("m", 1000.0)
    _assert_same_points(pts, t.points_mm)
    params = t._c3d["parameters"]["POINT"]
    assert [len(params[k]["value"]) for k in ("LABELS", "LABELS2", "LABELS3")] \
        == [255, 255, 90]


def test_write_new_c3d_rejects_bad_input(tmp_path):
    out = tmp_path / "bad.c3d"
    pts = np.zeros((3, 2, 3))
    for kwargs in (
        dict(labels=["a"], points_mm=pts, rate_hz=100.0),
        dict(labels=["a", "b"], points_mm=pts, rate_hz=0.0),
        dict(labels=["a", "b"], points_mm=pts, rate_hz=float("nan")),
        dict(labels=["a", "b"], points_mm=pts, rate_hz=100.0, units="inch"),
        dict(labels=["a", "b"], points_mm=pts, rate_hz=100.0, first_frame=-1),
        dict(labels=["a", "b"], points_mm=pts[:0], rate_hz=100.0),
    ):
        with pytest.raises(C3DError) as info:
            write_new_c3d(out, **kwargs)
        assert str(info.value).startswith(f"{out}: ")
        assert "expected" in str(info.value)
    assert not out.exists()


# --------------------------------------------------------------------------
# the shared-data locator itself
# --------------------------------------------------------------------------


def test_shared_locator_skips_or_fails(monkeypatch, tmp_path):
    import _shared

    monkeypatch.setattr(_shared, "SHARED_C3D_DIR", tmp_path / "absent")
    monkeypatch.delenv(_shared.REQUIRE_ENV, raising=False)
    with pytest.raises(pytest.skip.Exception, match="real-data tests skipped"):
        _shared.shared_dir()
    monkeypatch.setenv(_shared.REQUIRE_ENV, "1")
    with pytest.raises(pytest.fail.Exception, match=str(tmp_path / "absent")):
        _shared.shared_path("cmu_02_05.c3d")
    # Folder present, file missing.
    present = tmp_path / "c3d"
    present.mkdir()
    monkeypatch.setattr(_shared, "SHARED_C3D_DIR", present)
    with pytest.raises(pytest.fail.Exception, match="cmu_02_05.c3d"):
        _shared.shared_path("cmu_02_05.c3d")
    monkeypatch.setenv(_shared.REQUIRE_ENV, "0")
    with pytest.raises(pytest.skip.Exception, match="cmu_02_05.c3d"):
        _shared.shared_path("cmu_02_05.c3d")
    (present / "cmu_02_05.c3d").write_bytes(b"x")
    assert _shared.shared_path("cmu_02_05.c3d") == present / "cmu_02_05.c3d"


def test_shared_folder_fixture_points_next_to_repo(shared_c3d):
    assert shared_c3d.name == "c3d"
    assert shared_c3d.parent.parent.parent == _repo_root().parent
    assert (shared_c3d / "MANIFEST.tsv").is_file()


def _repo_root():
    from pathlib import Path

    return Path(__file__).resolve().parent.parent


def test_rewrite_of_a_written_file_does_not_crash(tmp_path, shared_file):
    """A file written by write_c3d can be read and written again (blank text parameters such as
    SUBJECTS:MODELS = [''] are saved with a zero dimension; copying them used to crash ezc3d)."""
    import subprocess
    import sys
    src = shared_file("cmu_07_01.c3d")
    code = f"""
import numpy as np
from kdlabel.replay.c3dio import read_c3d, write_c3d
t = read_c3d({str(src)!r})
write_c3d({str(tmp_path / 'a.c3d')!r}, source=t, labels=list(t.labels), raw_points=t.raw_points)
a = read_c3d({str(tmp_path / 'a.c3d')!r})
write_c3d({str(tmp_path / 'b.c3d')!r}, source=a, labels=list(a.labels), raw_points=a.raw_points)
b = read_c3d({str(tmp_path / 'b.c3d')!r})
assert b.labels == t.labels
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
