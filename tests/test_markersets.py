"""Tests of kdlabel.engine.markersets: built-in marker sets and the TOML format."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest

from kdlabel.engine.markersets import (
    BUILTIN_MARKER_SETS,
    MarkerSet,
    MarkerSetError,
    Segment,
    builtin_marker_set,
    marker_set_from_dict,
    marker_set_from_toml,
)
from kdlabel.engine.synthetic import SYNTHETIC_MARKER_SETS

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "markersets"

# A small but complete example of the documented format (every optional key used).
VALID = """
[marker_set]
name = "lower"
root = "pelvis"
description = "a lower body"
markers = ["LASI", "RASI", "LPSI", "RPSI", "LTH1", "LTH2", "LKNE", "LTIB", "LANK", "LHEE"]
variable = ["LTH2"]

[aliases]
LFWT = "LASI"
ltib2 = "LTIB"

[[segment]]
name = "pelvis"
markers = ["LASI", "RASI", "LPSI", "RPSI"]

[[segment]]
name = "left_thigh"
parent = "pelvis"
markers = ["LTH1", "LTH2", "LKNE"]

[[segment]]
name = "left_shank"
parent = "left_thigh"
markers = ["LKNE", "LTIB", "LANK"]

[[segment]]
name = "left_foot"
parent = "left_shank"
markers = ["LANK", "LHEE"]
shared = ["LANK"]
"""


def _toml(*segments, head="", tail=""):
    """TOML text of a marker set 't' with the given [[segment]] bodies."""
    text = f'[marker_set]\nname = "t"\n{head}\n'
    for body in segments:
        text += f"\n[[segment]]\n{body}\n"
    return text + "\n" + tail


PELVIS = 'name = "pelvis"\nmarkers = ["A", "B", "C"]'
THIGH = 'name = "thigh"\nparent = "pelvis"\nmarkers = ["C", "D"]'


def _error(text) -> str:
    with pytest.raises(MarkerSetError) as info:
        marker_set_from_toml(text, source="my.toml")
    return str(info.value)


# --------------------------------------------------------------------------
# built-in marker sets

def test_builtin_names_and_counts():
    assert BUILTIN_MARKER_SETS == ("cmu41", "pig")
    assert builtin_marker_set("cmu41").n_markers == 41
    assert builtin_marker_set("pig").n_markers == 39
    assert builtin_marker_set("cmu41").name == "cmu41"
    assert builtin_marker_set("pig").root.name == "pelvis"


@pytest.mark.parametrize("name", BUILTIN_MARKER_SETS)
def test_builtin_structure(name):
    ms = builtin_marker_set(name)
    assert len(set(ms.markers)) == ms.n_markers
    # The synthetic generator lists the same markers in the same order.
    assert ms.markers == SYNTHETIC_MARKER_SETS[name]
    covered = set()
    seen_segments = []
    for i, seg in enumerate(ms.segments):
        assert seg.markers, seg.name
        covered.update(seg.markers)
        if i == 0:
            assert seg.parent is None
        else:
            assert seg.parent in seen_segments, f"{seg.name}: parent {seg.parent} not listed before it"
        # shared markers are on both this segment and its parent
        if seg.shared:
            parent = ms.segment(seg.parent)
            for m in seg.shared:
                assert m in seg.markers and m in parent.markers
        seen_segments.append(seg.name)
    assert covered == set(ms.markers)
    assert len(set(seen_segments)) == len(seen_segments)
    # 3 trunk + 3 per arm + 3 per leg
    assert len(ms.segments) == 15
    for m in ms.variable:
        assert m in ms.markers


def test_builtin_cmu41_specifics():
    ms = builtin_marker_set("cmu41")
    assert ms.segment("L_forearm").shared == ("LELB",)
    assert ms.segment("R_hand").shared == ("RWRA", "RWRB")
    assert ms.segment("L_foot").markers == ("LANK", "LHEE", "LTOE", "LMT5")
    assert ms.segment("head").parent == "thorax"
    assert ms.segments_of("LELB") == ("L_upper_arm", "L_forearm")
    assert ms.segments_of("LFHD") == ("head",)
    assert [s.name for s in ms.children("pelvis")] == ["thorax", "L_thigh", "R_thigh"]
    assert ms.segment_indices("head") == (0, 1, 2, 3)
    with pytest.raises(KeyError, match="no segment 'neck'"):
        ms.segment("neck")


@pytest.mark.parametrize("name", ["cmu41", "pig"])
def test_marker_sets_pickle(name):
    # Live calibrations run in a worker process: the marker set crosses it by pickle.
    import pickle

    ms = builtin_marker_set(name)
    back = pickle.loads(pickle.dumps(ms))
    assert back == ms and back.canonical("Subject:RBAK") == ms.canonical("RBAK")
    with pytest.raises(TypeError):
        back.aliases["X"] = "Y"                                  # still read-only


def test_aliases_and_canonical_names():
    cmu = builtin_marker_set("cmu41")
    pig = builtin_marker_set("pig")
    assert cmu.canonical("RBAK") == "RBAC"
    assert cmu.canonical("RBAC") == "RBAC"
    assert pig.canonical("RBAC") == "RBAK"
    assert cmu.canonical("LASI") == "LFWT"
    assert cmu.index("RBAK") == cmu.markers.index("RBAC") == 8
    # subject prefix and case
    assert cmu.canonical("Subject:LFHD") == "LFHD"
    assert cmu.canonical("John Doe:lfhd") == "LFHD"
    assert cmu.canonical("a:b:rbak") == "RBAC"
    assert cmu.canonical("Rfhd") == "RFHD"
    assert cmu.canonical("  LKNE ") == "LKNE"
    assert cmu.canonical("XYZ") is None
    assert cmu.canonical("Subject:") is None
    with pytest.raises(KeyError):
        cmu.index("NOPE")
    assert cmu.segments_of("subj:rbak") == ("thorax",)


def test_canonical_mixed_case_marker_names():
    ms = marker_set_from_toml(_toml('name = "s"\nmarkers = ["LToe", "RToe", "Mid"]'))
    assert ms.canonical("LToe") == "LToe"
    assert ms.canonical("ltoe") == "LToe"
    assert ms.canonical("S1:LTOE") == "LToe"
    assert ms.index("rtoe") == 1


def test_unknown_builtin_name_suggests():
    with pytest.raises(MarkerSetError, match=r"unknown marker set 'cmu42'.*did you mean 'cmu41'"):
        builtin_marker_set("cmu42")


def test_builtin_to_dict_round_trip():
    for name in BUILTIN_MARKER_SETS:
        ms = builtin_marker_set(name)
        back = marker_set_from_dict(json.loads(json.dumps(ms.to_dict())))
        assert back == ms


# --------------------------------------------------------------------------
# TOML: the valid example

def test_valid_toml_parses():
    ms = marker_set_from_toml(VALID)
    assert ms.name == "lower"
    assert ms.description == "a lower body"
    assert ms.markers[:4] == ("LASI", "RASI", "LPSI", "RPSI")
    assert ms.n_markers == 10
    assert ms.variable == ("LTH2",)
    assert dict(ms.aliases) == {"LFWT": "LASI", "ltib2": "LTIB"}
    assert [s.name for s in ms.segments] == ["pelvis", "left_thigh", "left_shank", "left_foot"]
    assert ms.root.name == "pelvis"
    # shared defaults to the markers in common with the parent
    assert ms.segment("left_thigh").shared == ()
    assert ms.segment("left_shank").shared == ("LKNE",)
    assert ms.segment("left_foot").shared == ("LANK",)
    assert ms.canonical("lfwt") == "LASI"
    assert ms.canonical("P:LTIB2") == "LTIB"


def test_valid_toml_round_trip():
    ms = marker_set_from_toml(VALID)
    d = ms.to_dict()
    back = marker_set_from_dict(d)
    assert back == ms
    assert back.to_dict() == d
    assert marker_set_from_dict(json.loads(json.dumps(d))) == ms


def test_markers_default_to_union_of_segments_in_order():
    ms = marker_set_from_toml(_toml(PELVIS, 'name = "thigh"\nparent = "pelvis"\nmarkers = ["D", "C", "E"]'))
    assert ms.markers == ("A", "B", "C", "D", "E")
    assert ms.segment("thigh").shared == ("C",)


def test_explicit_empty_shared_is_kept():
    ms = marker_set_from_toml(_toml(PELVIS, THIGH + "\nshared = []"))
    assert ms.segment("thigh").shared == ()


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.toml")), ids=lambda p: p.name)
def test_example_files_parse(path):
    ms = marker_set_from_toml(path.read_text(), source=str(path))
    assert ms.name == path.stem
    assert ms.root.name == "pelvis"
    # the round trip holds for the real examples too
    assert marker_set_from_dict(ms.to_dict()) == ms


def test_example_files_exist():
    assert {p.name for p in EXAMPLES.glob("*.toml")} >= {"aml62.toml", "plb4.toml", "auc23.toml", "vicon53.toml", "athlete68.toml"}
    assert marker_set_from_toml((EXAMPLES / "aml62.toml").read_text()).n_markers == 62
    assert marker_set_from_toml((EXAMPLES / "plb4.toml").read_text()).n_markers == 37
    assert marker_set_from_toml((EXAMPLES / "auc23.toml").read_text()).n_markers == 23
    assert marker_set_from_toml((EXAMPLES / "vicon53.toml").read_text()).n_markers == 53
    assert marker_set_from_toml((EXAMPLES / "athlete68.toml").read_text()).n_markers == 68


# --------------------------------------------------------------------------
# TOML: errors

def test_error_unknown_marker_in_segment_with_suggestion():
    msg = _error(_toml(PELVIS, 'name = "thigh"\nparent = "pelvis"\nmarkers = ["LFDH"]',
                       head='markers = ["A", "B", "C", "LFHD"]'))
    assert "my.toml" in msg
    assert "segment #2 ('thigh')" in msg
    assert "unknown marker 'LFDH'" in msg
    assert "did you mean 'LFHD'" in msg


def test_error_segment_without_parent():
    msg = _error(_toml(PELVIS, 'name = "thigh"\nmarkers = ["C", "D"]'))
    assert "segment #2 ('thigh')" in msg
    assert "unreachable" in msg
    assert "pelvis" in msg


def test_error_parent_listed_later():
    msg = _error(_toml(PELVIS, 'name = "shank"\nparent = "thigh"\nmarkers = ["D", "E"]', THIGH))
    assert "segment #2 ('shank')" in msg
    assert "parent 'thigh'" in msg
    assert "listed after their parent" in msg
    assert "unreachable" in msg


def test_error_unknown_parent_with_suggestion():
    msg = _error(_toml(PELVIS, 'name = "thigh"\nparent = "pelvs"\nmarkers = ["C", "D"]'))
    assert "parent 'pelvs'" in msg
    assert "did you mean 'pelvis'" in msg
    assert "unreachable" in msg


def test_error_root_with_parent():
    msg = _error(_toml('name = "pelvis"\nparent = "x"\nmarkers = ["A"]'))
    assert "root (first) segment cannot have a parent" in msg


def test_error_root_not_first_or_unknown():
    assert "must be listed first" in _error(_toml(PELVIS, THIGH, head='root = "thigh"'))
    msg = _error(_toml(PELVIS, THIGH, head='root = "pelvs"'))
    assert "root 'pelvs' is not a segment" in msg and "did you mean 'pelvis'" in msg


def test_error_duplicate_marker_in_markers():
    msg = _error(_toml(PELVIS, head='markers = ["A", "B", "C", "A"]'))
    assert "duplicate marker name 'A'" in msg


def test_error_marker_twice_in_one_segment():
    msg = _error(_toml('name = "pelvis"\nmarkers = ["A", "B", "A"]'))
    assert "marker listed twice: A" in msg


def test_error_duplicate_segment():
    msg = _error(_toml(PELVIS, THIGH, 'name = "thigh"\nparent = "pelvis"\nmarkers = ["D"]'))
    assert "duplicate segment name 'thigh'" in msg
    assert "segment #3" in msg


def test_error_marker_on_no_segment():
    msg = _error(_toml(PELVIS, THIGH, head='markers = ["A", "B", "C", "D", "Z", "Y"]'))
    assert "markers on no segment" in msg
    assert "Z, Y" in msg


@pytest.mark.parametrize("where, text, key, suggestion", [
    ("[[segment]] #2", _toml(PELVIS, 'name = "thigh"\nparnet = "pelvis"\nmarkers = ["C", "D"]'),
     "parnet", "parent"),
    ("[marker_set]", _toml(PELVIS, head='descripton = "x"'), "descripton", "description"),
    ("my.toml", _toml(PELVIS, tail='[alias]\nX = "A"'), "alias", "aliases"),
])
def test_error_unknown_key_with_suggestion(where, text, key, suggestion):
    msg = _error(text)
    assert where in msg
    assert f"unknown key {key!r}" in msg
    assert f"did you mean {suggestion!r}" in msg


@pytest.mark.parametrize("text, fragment", [
    (_toml(PELVIS).replace('name = "t"', "name = 7"), "'name' must be a non-empty string, got 7"),
    (_toml(PELVIS).replace('name = "t"', 'name = ""'), "'name' must be a non-empty string"),
    (_toml(PELVIS, head='markers = "A"'), "markers: expected a list of strings, got 'A'"),
    (_toml('name = "pelvis"\nmarkers = ["A", 5]'), "markers: expected a list of strings"),
    (_toml('name = "pelvis"\nmarkers = "A"'), "markers: expected a list of strings"),
    (_toml('name = 3\nmarkers = ["A"]'), "'name' must be a non-empty string, got 3"),
    (_toml('name = "pelvis"'), "missing 'markers'"),
    (_toml(PELVIS, 'name = "x"\nparent = 3\nmarkers = ["D"]'), "'parent' must be a string, got 3"),
    (_toml(PELVIS, THIGH + '\nshared = "C"'), "shared: expected a list of strings"),
    (_toml(PELVIS, head='variable = "A"'), "variable: expected a list of strings"),
    (_toml(PELVIS, tail="[aliases]\nQ = 1"), "[aliases]: expected a table"),
    (_toml(PELVIS, tail='[aliases]\nQ = ["A"]'), "[aliases]: expected a table"),
    ('marker_set = 1\n[[segment]]\nname = "p"\nmarkers = ["A"]\n', "expected a table, got int"),
    ('[marker_set]\nname = "t"\n', "expected at least one [[segment]] table, got none"),
    ('[marker_set]\nname = "t"\n[segment]\nname = "p"\nmarkers = ["A"]\n',
     "expected at least one [[segment]] table, got dict"),
    ('[[segment]]\nname = "p"\nmarkers = ["A"]\n', "missing [marker_set] table"),
    (_toml('name = "pelvis"\nmarkers = []'), "expected at least 1 marker, got none"),
    (_toml('name = "pelvis"\nmarkers = [" "]'), "marker names must be non-empty strings"),
])
def test_error_bad_types(text, fragment):
    msg = _error(text)
    assert fragment in msg
    assert msg.startswith("my.toml")


def test_error_root_of_wrong_type_is_a_marker_set_error():
    # a non-string root is a bad type like any other; it must not crash difflib
    with pytest.raises(MarkerSetError):
        marker_set_from_toml(_toml(PELVIS, head="root = 5"))


def test_error_invalid_toml():
    msg = _error('[marker_set]\nname = "t\n')
    assert msg.startswith("my.toml: not valid TOML")
    msg = _error("markers = [")
    assert "not valid TOML" in msg


def test_error_variable_unknown_marker():
    msg = _error(_toml(PELVIS, head='variable = ["B", "CC"]'))
    assert "'variable' lists unknown marker 'CC'" in msg
    assert "did you mean 'C'" in msg


def test_error_alias_to_unknown_marker():
    msg = _error(_toml(PELVIS, tail='[aliases]\nQ = "BB"'))
    assert "alias 'Q' points to unknown marker 'BB'" in msg
    assert "did you mean 'B'" in msg


def test_error_alias_that_is_a_marker_name():
    msg = _error(_toml(PELVIS, tail='[aliases]\nA = "B"'))
    assert "alias 'A' is itself a marker name" in msg


def test_error_shared_marker_not_on_parent():
    msg = _error(_toml(PELVIS, 'name = "thigh"\nparent = "pelvis"\nmarkers = ["D", "E"]\nshared = ["E"]'))
    assert "shared marker 'E' must be on both this segment and its parent 'pelvis'" in msg


def test_errors_from_direct_construction():
    with pytest.raises(MarkerSetError, match="at least one"):
        MarkerSet(name="x", markers=("A",), segments=())
    with pytest.raises(MarkerSetError, match="'name' must be a non-empty string"):
        MarkerSet(name="", markers=("A",), segments=(Segment("p", ("A",)),))
    with pytest.raises(MarkerSetError, match="unknown marker 'B'"):
        MarkerSet(name="x", markers=("A",), segments=(Segment("p", ("A", "B")),))
    ms = MarkerSet(name="x", markers=("A", "B"), segments=(Segment("p", ("A",)), Segment("q", ("B",), "p")))
    assert ms.children("p") == (Segment("q", ("B",), "p"),)
    assert dict(ms.aliases) == {}
    # aliases are read-only
    with pytest.raises(TypeError):
        ms.aliases["Z"] = "A"


def test_error_message_names_the_source_once():
    # Every other error names the source once; the 'variable' type error is
    # re-prefixed by the try/except around MarkerSet construction.
    msgs = [_error(_toml(PELVIS, head='markers = "A"')),
            _error(_toml(PELVIS, head='variable = ["Q"]'))]
    for msg in msgs:
        assert len(re.findall(r"my\.toml", msg)) == 1, msg


def test_error_variable_type_names_the_source_once():
    msg = _error(_toml(PELVIS, head='variable = "A"'))
    assert len(re.findall(r"my\.toml", msg)) == 1, msg


def test_marker_set_is_hashable():
    ms = builtin_marker_set("cmu41")
    assert hash(ms) == hash(builtin_marker_set("cmu41"))


def test_valid_toml_is_valid_for_tomllib_and_dict_path_agrees():
    # the dict path and the text path give the same marker set
    assert marker_set_from_dict(tomllib.loads(VALID)) == marker_set_from_toml(VALID)


@pytest.mark.parametrize("name, other", [
    ("L_knee", "R_knee"), ("R_foot", "L_foot"), ("left_arm", "right_arm"), ("RightArm", "LeftArm"),
    ("LeftArm", "RightArm"), ("LASI", "RASI"), ("RKNE", "LKNE"), ("head", None), ("C7", None),
])
def test_mirror_name(name, other):
    from kdlabel.engine.markersets import mirror_name
    assert mirror_name(name) == other
