"""Tests of kdlabel.replay.modelio and of the example marker sets (examples/markersets)."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from _shared import shared_path
from kdlabel.engine.markersets import marker_set_from_toml
from kdlabel.engine.template import Template
from kdlabel.replay.c3dio import read_c3d
from kdlabel.replay.modelio import (
    ModelError,
    load_marker_set,
    load_model,
    save_model,
    write_json_atomic,
)

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "markersets"


def _one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


# --------------------------------------------------------------------------
# models


def test_load_builtin_model():
    template = load_model("cmu41")
    assert isinstance(template, Template)
    assert template.marker_set.name == "cmu41"
    assert template.present.all()


def test_unknown_model_name_lists_builtins():
    with pytest.raises(ModelError) as exc:
        load_model("cmu42")
    text = _one_line(exc)
    assert "unknown model 'cmu42'" in text and "cmu41" in text and "pig" in text


def test_missing_model_file(tmp_path):
    with pytest.raises(ModelError, match="not found") as exc:
        load_model(str(tmp_path / "nope.json"))
    assert "nope.json" in _one_line(exc)


def test_bad_json_and_not_a_template(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "kdlabel-template", ')
    with pytest.raises(ModelError, match="not valid JSON") as exc:
        load_model(str(bad))
    assert str(bad) in _one_line(exc)
    other = tmp_path / "other.json"
    other.write_text('{"hello": 1}')
    with pytest.raises(ModelError, match="not a kdlabel template") as exc:
        load_model(str(other))
    assert str(other) in _one_line(exc)
    binary = tmp_path / "model.c3d"
    binary.write_bytes(b"\x02\x50" + bytes(range(200, 256)) * 4)
    with pytest.raises(ModelError, match="not a text file"):
        load_model(str(binary))
    with pytest.raises(ModelError, match="folder"):
        load_model(str(tmp_path))


def test_save_and_load_round_trip(tmp_path):
    template = load_model("pig")
    path = tmp_path / "pig.json"
    save_model(template, path)
    assert [p.name for p in tmp_path.iterdir()] == ["pig.json"]  # no temporary file left
    loaded = load_model(str(path))
    assert loaded.marker_set.markers == template.marker_set.markers
    assert loaded.to_dict() == template.to_dict()
    np.testing.assert_allclose(loaded.body_mean_mm, template.body_mean_mm, atol=1e-4)
    data = json.loads(path.read_text())
    assert data["format"] == "kdlabel-template"


def test_save_model_errors(tmp_path):
    with pytest.raises(ModelError, match="no folder"):
        save_model(load_model("cmu41"), tmp_path / "missing" / "m.json")
    with pytest.raises(ModelError, match="expected a Template"):
        save_model({"format": "kdlabel-template"}, tmp_path / "m.json")
    assert not (tmp_path / "m.json").exists()


def test_write_json_atomic_converts_numpy_and_nan(tmp_path):
    path = tmp_path / "r.json"
    write_json_atomic(path, {"a": np.int64(3), "b": np.float32(0.5), "c": np.array([1.0, np.nan]),
                             "d": float("inf"), "e": (1, 2)})
    assert json.loads(path.read_text()) == {"a": 3, "b": 0.5, "c": [1.0, None], "d": None,
                                            "e": [1, 2]}


def test_written_model_gets_the_usual_mode(tmp_path):
    old = os.umask(0o027)
    try:
        save_model(load_model("cmu41"), tmp_path / "m.json")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "m.json").stat().st_mode) == 0o640
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


# --------------------------------------------------------------------------
# marker sets


def test_load_marker_set_builtin_toml_and_model(tmp_path):
    assert load_marker_set("pig").name == "pig"
    ms = load_marker_set(str(EXAMPLES / "plb4.toml"))
    assert ms.name == "plb4"
    save_model(load_model("cmu41"), tmp_path / "m.json")
    assert load_marker_set(str(tmp_path / "m.json")).name == "cmu41"


def test_load_marker_set_errors(tmp_path):
    with pytest.raises(ModelError) as exc:
        load_marker_set("cmu")
    assert "unknown marker set 'cmu'" in _one_line(exc) and "cmu41, pig" in str(exc.value)
    with pytest.raises(ModelError, match="not found"):
        load_marker_set(str(tmp_path / "set.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text('[marker_set]\nname = "x"\n[[segment]]\nname = "a"\nmarkers = ["A", "A"]\n')
    with pytest.raises(ModelError, match="bad.toml") as exc:
        load_marker_set(str(bad))
    assert "twice" in _one_line(exc)
    broken = tmp_path / "broken.toml"
    broken.write_text("[marker_set\n")
    with pytest.raises(ModelError, match="not valid TOML"):
        load_marker_set(str(broken))


# --------------------------------------------------------------------------
# example marker sets against the real labeled data

EXAMPLE_FILES = {
    "plb4.toml": ("vicon_PLB4_walk.c3d", 37),
    "aml62.toml": ("aml_kneeltoprone_labelled.c3d", 62),
    "auc23.toml": ("qtm_auc_dynamic.c3d", 23),
    "vicon53.toml": ("vicon53_squat.c3d", 53),
    "athlete68.toml": ("vicon_athlete_and_bar.c3d", 68),
}
#: Labeled points of the example files that are no marker of the set.
NOT_MARKERS = {"athlete68.toml": {"BL", "BR"}}            # the barbell's ends


def _max_distance_std_mm(points_mm: np.ndarray) -> float:
    d = np.linalg.norm(points_mm[:, :, None] - points_mm[:, None], axis=-1)
    with np.errstate(invalid="ignore"):
        return float(np.nanmax(np.nanstd(d, axis=0)))


@pytest.mark.parametrize("name", sorted(EXAMPLE_FILES))
def test_example_marker_set_is_valid(name):
    text = (EXAMPLES / name).read_text()
    ms = marker_set_from_toml(text, source=name)
    assert ms.n_markers == EXAMPLE_FILES[name][1]
    assert ms.root.name == "pelvis"
    assert len(set(ms.markers)) == ms.n_markers


@pytest.mark.parametrize("name", sorted(EXAMPLE_FILES))
def test_example_marker_set_matches_the_labels_and_is_rigid(name):
    """Every marker is a label of the real file, and every segment is measurably rigid.

    Largest within-segment distance std over the trial: < 15 mm for every
    segment (the labeler's clustering tolerance is 12 mm; the AML upper arms
    with the acromion reach 14.9 mm, the hands 12.1 mm, the vicon53 right
    upper arm with its variable RUPA 14.6 mm); < 7.5 mm for every
    PLB4 segment on the walk. The per-segment values are in the TOML comments.
    """
    ms = load_marker_set(str(EXAMPLES / name))
    trial = read_c3d(shared_path(EXAMPLE_FILES[name][0]))
    names = [n.rsplit(":", 1)[-1] for n in trial.names]      # vicon53: "SehoonVSK35:LFHD"
    labeled = [n for n in names if not n.startswith("*") and n not in NOT_MARKERS.get(name, set())]
    assert sorted(labeled) == sorted(ms.markers)
    worst = {}
    for seg in ms.segments:
        idx = [names.index(m) for m in seg.markers]
        worst[seg.name] = _max_distance_std_mm(trial.points_mm[:, idx])
    too_loose = {k: round(v, 2) for k, v in worst.items() if not v < 15.0}
    assert not too_loose
    if name == "plb4.toml":
        assert max(worst.values()) < 7.5  # every PLB4 segment is rigid to 7 mm on the walk
