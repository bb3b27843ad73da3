"""Tests of the ``kdlabel`` command (kdlabel.daemon.cli) and of kdlabel.replay.offline.

End to end on a short synthetic trial written to C3D; output-structure
checks with a stub labeler (exact assignment known) and once with the real
labeler on a real file; error cases; model building on real files.
"""

from __future__ import annotations

import io
import json
import os
import re
from importlib.metadata import version

import numpy as np
import pytest

from _shared import shared_path
from kdlabel.daemon import cli
from kdlabel.engine import labeler
from kdlabel.engine.labeler import METHODS, LabelResult
from kdlabel.engine.markersets import builtin_marker_set
from kdlabel.engine.perturb import make_unlabeled
from kdlabel.engine.synthetic import generate_trial
from kdlabel.replay import offline
from kdlabel.replay.c3dio import read_c3d, write_new_c3d
from kdlabel.replay.modelio import load_model
from kdlabel.replay.progress import StageProgress

RATE_HZ = 60.0


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(err: str, *fragments: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("kdlabel"), err
    assert "error" in lines[0]
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


def _truth_points(points_mm, truth, n_markers):
    out = np.full((points_mm.shape[0], n_markers, 3), np.nan)
    for j in np.flatnonzero(truth >= 0):
        ok = ~np.isnan(points_mm[:, j, 0])
        out[ok, truth[j]] = points_mm[ok, j]
    return out


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A 3 s synthetic walk: unlabeled input (fragments, ghosts) and its truth, as C3D."""
    folder = tmp_path_factory.mktemp("synthetic")
    trial = generate_trial(marker_set="cmu41", motion="walk", duration_s=3.0, rate_hz=RATE_HZ,
                           seed=5, height_m=1.82, noise_mm=0.5, soft_tissue_mm=2.0)
    pert = make_unlabeled(trial.points_mm, rate_hz=RATE_HZ, seed=5, ghosts=2)
    n_cols = pert.points_mm.shape[1]
    unlabeled = folder / "unlabeled.c3d"
    write_new_c3d(unlabeled, labels=[f"P{j}" for j in range(n_cols)], points_mm=pert.points_mm,
                  rate_hz=RATE_HZ, first_frame=7)
    truth = folder / "truth.c3d"
    write_new_c3d(truth, labels=[f"Synth:{m}" for m in trial.labels],
                  points_mm=_truth_points(pert.points_mm, pert.truth, len(trial.labels)),
                  rate_hz=RATE_HZ, first_frame=7)
    return {"folder": folder, "unlabeled": unlabeled, "truth": truth, "perturbed": pert,
            "markers": tuple(trial.labels)}


@pytest.fixture(scope="module")
def labeled(synthetic):
    """``kdlabel label`` of the synthetic input with the built-in cmu41 model (real labeler)."""
    out = synthetic["folder"] / "out.c3d"
    report = synthetic["folder"] / "report.json"
    code = cli.main(["label", str(synthetic["unlabeled"]), "-m", "cmu41", "-o", str(out),
                     "--report", str(report), "--no-progress"])
    return {"code": code, "out": out, "report": report}


def _sorted_rows(points: np.ndarray) -> np.ndarray:
    rows = points[~np.isnan(points[:, 0])]
    return rows[np.lexsort(rows.T[::-1])]


def assert_partition(inp, out, n_markers: int) -> None:
    """OUT's points (markers then *k) hold exactly IN's samples, frame by frame."""
    assert inp.n_frames == out.n_frames
    for f in range(inp.n_frames):
        np.testing.assert_array_equal(_sorted_rows(out.raw_points[f]),
                                      _sorted_rows(inp.raw_points[f].astype(np.float32)))
    assert all(name == f"*{k}" for k, name in enumerate(out.labels[n_markers:]))


# --------------------------------------------------------------------------
# basics


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:  # argparse's version action exits...
        cli.build_parser([]).parse_args(["--version"])
    assert exc.value.code == 0
    capsys.readouterr()
    code, out, _ = run(capsys, "--version")  # ... main() returns the code instead
    assert code == 0
    assert out.strip() == f"kdlabel {version('kdlabel')}"


def test_help_lists_the_commands(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0
    for command in ("model", "label", "eval", "demo", "daemon", "replay", "listen"):
        assert command in out


@pytest.mark.parametrize("argv", [["model", "build", "--help"], ["model", "show", "--help"],
                                  ["label", "--help"], ["eval", "--help"], ["demo", "--help"],
                                  ["daemon", "--help"]])
def test_subcommand_help(capsys, argv):
    code, out, _ = run(capsys, *argv)
    assert code == 0
    assert out.startswith(f"usage: kdlabel {argv[0]}")


def test_no_command_and_usage_errors(capsys):
    code, _, err = run(capsys)
    assert code == 2 and "COMMAND" in err
    code, _, err = run(capsys, "model")
    assert code == 2 and "expected an action" in err
    code, _, err = run(capsys, "label", "x.c3d")  # -m and -o missing
    assert code == 2 and "required" in err
    code, _, err = run(capsys, "label", "x.c3d", "-m", "cmu41", "-o", "y.c3d", "--min-confidence", "1.5")
    assert code == 2 and "expected a number in [0, 1], got 1.5" in err
    code, _, err = run(capsys, "label", "x.c3d", "-m", "cmu41", "-o", "y.c3d", "--method", "nn")
    assert code == 2 and "invalid choice" in err


def test_cli_methods_match_the_engine():
    assert cli.METHODS == METHODS


def test_missing_delegated_module_fails_alone(capsys, monkeypatch):
    monkeypatch.setitem(cli.DELEGATED_COMMANDS, "listen",
                        ("kdlabel.replay.no_such_module", "listen"))
    code, _, err = run(capsys, "listen", "--anything")
    assert code == 1
    assert_one_line_error(err, "not available", "no_such_module")
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "listen" in out


def test_internal_error_is_one_line_with_debug_hint(capsys, monkeypatch, synthetic):
    def boom(*args, **kwargs):
        raise RuntimeError("something broke\ninside")

    monkeypatch.setattr(offline, "label_file", boom)
    argv = ["label", str(synthetic["unlabeled"]), "-m", "cmu41", "-o", "x.c3d"]
    code, _, err = run(capsys, *argv)
    assert code == 1
    assert_one_line_error(err, "internal error", "RuntimeError: something broke inside", "--debug")
    code, _, err = run(capsys, "--debug", *argv)
    assert code == 1 and "Traceback" in err and "boom" in err


# --------------------------------------------------------------------------
# label + eval end to end (synthetic)


def test_label_writes_the_output_and_report(labeled, synthetic):
    assert labeled["code"] == 0
    inp = read_c3d(synthetic["unlabeled"])
    out = read_c3d(labeled["out"])
    markers = builtin_marker_set("cmu41").markers
    assert tuple(out.labels[:len(markers)]) == markers
    assert (out.n_frames, out.first_frame, out.rate_hz, out.units) == (
        inp.n_frames, inp.first_frame, inp.rate_hz, inp.units)
    assert_partition(inp, out, len(markers))

    report = json.loads(labeled["report"].read_text())
    assert report["input"] == str(synthetic["unlabeled"])
    assert report["output"] == str(labeled["out"])
    assert report["marker_set"] == "cmu41" and report["method"] == "local-kdtree"
    assert [m["name"] for m in report["markers"]] == list(markers)
    assert report["n_frames"] == inp.n_frames
    assert report["n_unidentified_points"] == out.n_points - len(markers)
    frames_labeled = (~np.isnan(out.raw_points[:, :len(markers), 0])).sum(axis=0)
    assert [m["frames_labeled"] for m in report["markers"]] == frames_labeled.tolist()
    for stage in ("read", "model", "prepare", "matching", "labeling", "write", "total"):
        assert report["timings_s"][stage] >= 0
    assert report["fps"] > 0
    assert isinstance(report["segments"], list) and report["segments"]
    assert report["info"]["n_columns"] == inp.n_points


def test_eval_scores_the_labels_against_the_truth(labeled, synthetic, capsys):
    code, out, _ = run(capsys, "eval", str(labeled["out"]), "--truth", str(synthetic["truth"]),
                       "-m", "cmu41", "--json")
    assert code == 0
    result = json.loads(out)
    overall = result["overall"]
    n_truth = int((~np.isnan(_truth_points(synthetic["perturbed"].points_mm,
                                           synthetic["perturbed"].truth, 41)[..., 0])).sum())
    assert overall["truth"] == n_truth
    assert overall["correct"] + overall["missed"] == n_truth
    # The labeler's accuracy is tuned elsewhere; this checks the pipeline is wired right
    # (a wrong column mapping or a unit slip would give ~0 % correct).
    assert overall["correct_fraction"] > 0.8
    assert overall["false_fraction"] < 0.05
    assert set(result["markers"]) == set(synthetic["markers"])

    code, out, _ = run(capsys, "eval", str(labeled["out"]), "--truth", str(synthetic["truth"]))
    assert code == 0
    assert "overall" in out and "fully-correct frames" in out


def test_eval_several_files_against_a_truth_folder(labeled, synthetic, capsys, tmp_path):
    import shutil

    (tmp_path / "out").mkdir()
    (tmp_path / "truth").mkdir()
    for name in ("a.c3d", "b.c3d", "c.c3d"):
        shutil.copyfile(labeled["out"], tmp_path / "out" / name)
    for name in ("a.c3d", "b.c3d"):  # no truth for c.c3d
        shutil.copyfile(synthetic["truth"], tmp_path / "truth" / name)
    outs = [str(tmp_path / "out" / n) for n in ("a.c3d", "b.c3d", "c.c3d")]
    code, out, _ = run(capsys, "eval", str(labeled["out"]), "--truth", str(synthetic["truth"]), "-m", "cmu41",
                       "--json")
    one = json.loads(out)["overall"]
    code, out, err = run(capsys, "eval", *outs, "--truth", str(tmp_path / "truth"), "-m", "cmu41", "--json")
    assert code == 2  # c.c3d could not be scored
    assert_one_line_error(err, "c.c3d")
    doc = json.loads(out)
    assert list(doc["files"]) == outs[:2] and doc["failed"] == outs[2:]
    total = doc["total"]["overall"]
    for key in ("truth", "correct", "missed", "false", "fully_correct_frames"):
        assert total[key] == 2 * one[key], key
    assert doc["total"]["n_frames"] == 2 * doc["files"][outs[0]]["n_frames"]
    code, out, err = run(capsys, "eval", *outs[:2], "--truth", str(tmp_path / "truth"))
    assert code == 0 and err == ""
    assert "2 files against" in out and f"{outs[0]}: " in out and "fully-correct frames" in out
    code, _, err = run(capsys, "eval", *outs[:2], "--truth", str(synthetic["truth"]))
    assert code == 2
    assert_one_line_error(err, "expected a folder of truth files")


def test_label_progress_bar(capsys, synthetic, tmp_path, monkeypatch):
    n_frames = read_c3d(synthetic["unlabeled"]).n_frames
    _stub_labeler(monkeypatch, lambda pts: np.full((n_frames, 41), -1))
    code, out, err = run(capsys, "label", str(synthetic["unlabeled"]), "-m", "cmu41", "-o",
                         str(tmp_path / "o.c3d"), "--progress")
    assert code == 0
    assert "[" in err and "done in" in err and "label" in err
    code, out, err = run(capsys, "label", str(synthetic["unlabeled"]), "-m", "cmu41", "-o",
                         str(tmp_path / "o.c3d"))
    assert code == 0 and err == ""  # stderr is not a terminal: no bar


def test_stage_progress_draws_only_when_enabled():
    stream = io.StringIO()
    with StageProgress(("read", "write"), title="job", stream=stream, enabled=True) as bar:
        with bar.stage("read"):
            pass
        with bar.stage("write"):
            pass
    text = stream.getvalue()
    assert "job [" in text and "read" in text and "write" in text and text.endswith("\n")
    assert "done in" in text
    quiet = io.StringIO()
    with StageProgress(("read",), stream=quiet) as bar:  # StringIO is not a TTY
        with bar.stage("read"):
            pass
    assert quiet.getvalue() == ""


# --------------------------------------------------------------------------
# output structure with a stub labeler (exact assignment known)


def _stub_labeler(monkeypatch, make_assignment):
    def fake_label_trial(points_mm, template, *, rate_hz, method="local-kdtree", options=None):
        assign = np.asarray(make_assignment(points_mm), dtype=np.int64)
        n_frames, n_cols = points_mm.shape[:2]
        return LabelResult(markers=template.markers, assignment=assign,
                           confidence=(assign >= 0).astype(np.float32), method=method,
                           segments=[{"name": "pelvis", "markers": [], "score": 0.0,
                                      "margin": None}],
                           timings_s={"prepare": 0.0, "labeling": 0.0},
                           info={"n_frames": n_frames, "n_columns": n_cols})

    monkeypatch.setattr(labeler, "label_trial", fake_label_trial)   # what label_subjects calls


def test_label_file_output_structure_with_known_assignment(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    n_frames, n_cols = 30, 6
    pts = rng.uniform(-500.0, 500.0, (n_frames, n_cols, 3))
    pts[5:9, 2] = np.nan  # a gap
    inp_path = tmp_path / "in.c3d"
    write_new_c3d(inp_path, labels=[f"c{j}" for j in range(n_cols)], points_mm=pts,
                  rate_hz=100.0, first_frame=3, units="m")
    ms = builtin_marker_set("cmu41")
    assign = np.full((n_frames, ms.n_markers), -1)
    assign[:, 0] = 0                  # LFHD = column 0 everywhere
    assign[:15, 1] = 1                # RFHD = column 1, then column 3 (fragments merged)
    assign[15:, 1] = 3
    assign[:, 2] = 2                  # LBHD = column 2 (with its gap)
    _stub_labeler(monkeypatch, lambda p: assign)

    report = offline.label_file(inp_path, model_spec="cmu41", out_path=tmp_path / "out.c3d")
    inp, out = read_c3d(inp_path), read_c3d(tmp_path / "out.c3d")
    n = ms.n_markers
    assert (out.n_frames, out.first_frame, out.rate_hz, out.units) == (30, 3, 100.0, "m")
    # Unidentified: col 1 after frame 15, col 3 before, cols 4 and 5 entirely; not col 0 or 2.
    assert out.labels == list(ms.markers) + ["*0", "*1", "*2", "*3"]
    raw = inp.raw_points
    np.testing.assert_array_equal(out.raw_points[:, 0], raw[:, 0])
    np.testing.assert_array_equal(out.raw_points[:15, 1], raw[:15, 1])
    np.testing.assert_array_equal(out.raw_points[15:, 1], raw[15:, 3])
    np.testing.assert_array_equal(out.raw_points[:, 2], raw[:, 2])  # NaN in the gap
    assert np.isnan(out.raw_points[:, 3:n]).all()
    np.testing.assert_array_equal(out.raw_points[15:, n], raw[15:, 1])
    assert np.isnan(out.raw_points[:15, n]).all()
    np.testing.assert_array_equal(out.raw_points[:15, n + 1], raw[:15, 3])
    assert np.isnan(out.raw_points[15:, n + 1]).all()
    np.testing.assert_array_equal(out.raw_points[:, n + 2:], raw[:, 4:])
    assert report["n_unidentified_points"] == 4
    assert [m["frames_labeled"] for m in report["markers"][:4]] == [30, 30, 30, 0]
    assert report["n_markers_found"] == 3


def test_low_confidence_spans():
    low = np.array([0, 1, 1, 0, 0, 1, 0, 1, 1, 1, 0, 0, 0, 1], bool)
    assert offline.low_confidence_spans(low) == [[1, 2], [5, 9], [13, 13]]
    assert offline.low_confidence_spans(low, merge_gap=2) == [[1, 9], [13, 13]]
    assert offline.low_confidence_spans(low, merge_gap=0) == [[1, 2], [5, 5], [7, 9], [13, 13]]
    assert offline.low_confidence_spans(np.zeros(4, bool)) == []
    assert offline.low_confidence_spans(np.ones(3, bool)) == [[0, 2]]
    with pytest.raises(ValueError, match="expected shape"):
        offline.low_confidence_spans(np.zeros((2, 2), bool))


def test_report_lists_the_low_confidence_frames(tmp_path, monkeypatch):
    n_frames = 100
    pts = np.random.default_rng(1).uniform(-500.0, 500.0, (n_frames, 3, 3))
    inp = tmp_path / "in.c3d"
    write_new_c3d(inp, labels=["a", "b", "c"], points_mm=pts, rate_hz=100.0)
    ms = builtin_marker_set("cmu41")
    assign = np.full((n_frames, ms.n_markers), -1)
    assign[:, 0], assign[:50, 1] = 0, 1
    conf = (assign >= 0).astype(np.float32)
    conf[10:20, 0] = 0.2   # two runs 5 frames apart (< 0.1 s at 100 Hz): one span
    conf[25:30, 0] = 0.3
    conf[60:62, 0] = 0.4   # another, 30 frames on
    conf[60:70, 1] = 0.1   # not labeled there: not listed

    def fake_label_trial(points_mm, template, *, rate_hz, method="local-kdtree", options=None):
        return LabelResult(markers=template.markers, assignment=assign, confidence=conf, method=method,
                           segments=[], timings_s={"labeling": 0.0},
                           info={"n_frames": n_frames, "n_columns": 3})

    monkeypatch.setattr(labeler, "label_trial", fake_label_trial)   # what label_subjects calls
    report = offline.label_file(inp, model_spec="cmu41", out_path=tmp_path / "out.c3d",
                                report_path=tmp_path / "r.json")
    first, second = report["markers"][:2]
    assert first["frames_low_confidence"] == 17
    assert first["low_confidence_spans"] == [[10, 29], [60, 61]]
    assert second["frames_low_confidence"] == 0 and second["low_confidence_spans"] == []
    assert json.loads((tmp_path / "r.json").read_text())["markers"][0]["low_confidence_spans"] == [[10, 29], [60, 61]]

    # --min-confidence 0.35: the labels under it are not written, their samples are unidentified.
    report = offline.label_file(inp, model_spec="cmu41", out_path=tmp_path / "out2.c3d", min_confidence=0.35)
    out = read_c3d(tmp_path / "out2.c3d")
    first = report["markers"][0]
    assert (first["frames_labeled"], first["frames_below_min_confidence"]) == (85, 15)
    assert report["n_labels_below_min_confidence"] == 15 and report["min_confidence"] == 0.35
    assert first["frames_low_confidence"] == 17 and first["low_confidence_spans"] == [[10, 29], [60, 61]]
    gone = np.r_[10:20, 25:30]
    assert np.isnan(out.raw_points[gone, 0, 0]).all()
    np.testing.assert_array_equal(out.raw_points[60:62, 0], read_c3d(inp).raw_points[60:62, 0])
    star = out.labels.index("*0")  # column a's unused samples: exactly the 15 dropped frames
    np.testing.assert_array_equal(np.flatnonzero(~np.isnan(out.raw_points[:, star, 0])), gone)
    with pytest.raises(offline.OfflineError, match="min_confidence"):
        offline.label_file(inp, model_spec="cmu41", out_path=tmp_path / "o3.c3d", min_confidence=1.5)


def test_label_summary_asks_whether_the_model_fits():
    def report(n_low, never):
        markers = [{"name": f"M{k}", "confidence": 0.9, "frames_labeled": 0 if k < never else 100,
                    "frames_low_confidence": n_low if k == never else 0} for k in range(20)]
        return {"output": "o.c3d", "markers": markers, "n_frames": 100, "marker_set": "cmu41",
                "model": "cmu41", "n_markers_found": 20 - never, "n_unidentified_points": 0,
                "n_labeled_marker_frames": 100 * (20 - never), "timings_s": {"total": 1.0}, "fps": None}

    def check(lines):
        return [line for line in lines if line.startswith("  check:")]

    assert check(cli._label_lines(report(n_low=100, never=0), None)) == []      # 5 % unsure
    assert check(cli._label_lines(report(n_low=400, never=0), None)) == [
        "  check: many labels are unsure; is cmu41 this trial's marker set?"]  # 20 %
    assert check(cli._label_lines(report(n_low=0, never=4), None)) == []        # 4 of 20 never
    assert check(cli._label_lines(report(n_low=0, never=6), None)) == [
        "  check: many markers were not found; is cmu41 this trial's marker set?"]


def test_label_file_keeps_analogs_and_leaves_out_model_outputs(tmp_path, monkeypatch):
    src = shared_path("pig_BELT_C_motion.c3d")
    inp = read_c3d(src)
    ms = builtin_marker_set("pig")
    # Stub: label every pig marker with the input point of that name (test only).
    cols = {m: inp.names.index(m) for m in ms.markers if m in inp.names}
    assign = np.full((inp.n_frames, ms.n_markers), -1)
    for k, m in enumerate(ms.markers):
        if m in cols:
            assign[:, k] = cols[m]
    assign[::7, 0] = -1  # some frames without LFHD
    seen_points = {}

    def assignment(points_mm):
        seen_points["p"] = points_mm
        return assign

    _stub_labeler(monkeypatch, assignment)
    offline.label_file(src, model_spec="pig", out_path=tmp_path / "out.c3d")
    out = read_c3d(tmp_path / "out.c3d")
    assert (out.n_frames, out.first_frame, out.rate_hz, out.units) == (
        inp.n_frames, inp.first_frame, inp.rate_hz, inp.units)
    np.testing.assert_array_equal(out.analogs, inp.analogs)
    assert inp.analogs.shape[0] == 38
    # Declared model outputs (angles, forces ...) are not given to the labeler nor written.
    assert np.isnan(seen_points["p"][:, inp.is_model_output]).all()
    assert not out.is_model_output.any()
    n = ms.n_markers
    assert out.labels[:n] == list(ms.markers)
    for k, m in enumerate(ms.markers):
        expect = inp.raw_points[:, cols[m]] if m in cols else np.full((inp.n_frames, 3), np.nan)
        if k == 0:
            expect = expect.copy()
            expect[::7] = np.nan
        np.testing.assert_array_equal(out.raw_points[:, k], expect.astype(np.float32))
        if m in cols:
            labeled = ~np.isnan(expect[:, 0])
            np.testing.assert_allclose(out.residuals[labeled, k],
                                       inp.residuals[labeled, cols[m]], atol=1e-6)
    # The *k points: the LFHD samples not used, then every other non-model-output point.
    n_extra = 1 + int((~inp.is_model_output).sum()) - len(cols)
    assert out.n_points == n + n_extra


# --------------------------------------------------------------------------
# real files: model build, one real labeling


def test_model_build_cmu_with_prefix(tmp_path, capsys):
    model = tmp_path / "cmu.json"
    code, out, err = run(capsys, "model", "build", str(shared_path("cmu_02_05.c3d")),
                         "--marker-set", "cmu41", "-o", str(model))
    assert code == 0, err
    assert "41 of 41 markers found" in out
    template = load_model(str(model))
    assert template.marker_set.name == "cmu41" and template.present.all()
    assert template.source == "cmu_02_05.c3d"


def test_model_build_pig_with_absent_markers(tmp_path, capsys):
    model = tmp_path / "pig.json"
    built = offline.build_model(shared_path("pig_BELT_C_static.c3d"), marker_set_spec="pig",
                                out_path=model)
    assert set(built.markers_missing) == {"LUPA", "RUPA", "LFRM", "RFRM"}
    assert len(built.markers_found) == 35
    assert "HEDO" in built.labels_ignored  # a PiG model output that is not declared
    template = load_model(str(model))
    assert not template.present[list(template.markers).index("LUPA")]
    code, out, _ = run(capsys, "model", "show", str(model))
    assert code == 0 and "LUPA?" in out and "pelvis" in out
    code, out, _ = run(capsys, "model", "show", str(model), "--json")
    assert code == 0 and json.loads(out)["present"]["LUPA"] is False


def test_model_build_needs_the_root_markers(tmp_path, capsys):
    pts = np.random.default_rng(1).uniform(0.0, 1000.0, (20, 3, 3))
    path = tmp_path / "few.c3d"
    write_new_c3d(path, labels=["S:LFWT", "S:RFWT", "S:C7"], points_mm=pts, rate_hz=100.0)
    code, _, err = run(capsys, "model", "build", str(path), "-s", "cmu41", "-o",
                       str(tmp_path / "m.json"))
    assert code == 2
    assert_one_line_error(err, str(path), "root segment 'pelvis'", "markers found: C7, LFWT, RFWT")
    assert not (tmp_path / "m.json").exists()


def test_real_file_label_keeps_analogs(tmp_path, capsys):
    """One real labeling: a pig walk with a model built from the subject's static trial."""
    model = tmp_path / "pig.json"
    offline.build_model(shared_path("pig_BELT_C_static.c3d"), marker_set_spec="pig",
                        out_path=model)
    src = shared_path("pig_BELT_C_motion.c3d")
    code, out, err = run(capsys, "label", str(src), "-m", str(model), "-o",
                         str(tmp_path / "out.c3d"))
    assert code == 0, err
    inp, res = read_c3d(src), read_c3d(tmp_path / "out.c3d")
    np.testing.assert_array_equal(res.analogs, inp.analogs)
    assert (res.n_frames, res.first_frame, res.rate_hz, res.units) == (
        inp.n_frames, inp.first_frame, inp.rate_hz, inp.units)
    usable = inp.raw_points.copy()
    usable[:, inp.is_model_output] = np.nan
    inp.raw_points = usable
    assert_partition(inp, res, builtin_marker_set("pig").n_markers)


# --------------------------------------------------------------------------
# input errors: one line, exit 2


def test_unreadable_files(capsys, tmp_path):
    phoenix = shared_path("phoenix_dance_ezc3d_fails.c3d")
    code, _, err = run(capsys, "label", str(phoenix), "-m", "cmu41", "-o", str(tmp_path / "o.c3d"))
    assert code == 2
    assert_one_line_error(err, str(phoenix))
    text = tmp_path / "notes.c3d"
    text.write_text("this is not a C3D file\n" * 40)
    code, _, err = run(capsys, "label", str(text), "-m", "cmu41", "-o", str(tmp_path / "o.c3d"))
    assert code == 2
    assert_one_line_error(err, str(text))
    code, _, err = run(capsys, "eval", str(text), "--truth", str(phoenix))
    assert code == 2
    assert_one_line_error(err, str(text))
    assert not (tmp_path / "o.c3d").exists()


def test_c3d_without_points(capsys, tmp_path):
    import ezc3d

    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = np.array([100.0])
    c3d["parameters"]["ANALOG"]["RATE"]["value"] = np.array([1000.0])
    c3d["data"]["points"] = np.zeros((4, 0, 10))
    c3d["parameters"]["ANALOG"]["LABELS"]["value"] = ["emg"]
    c3d["data"]["analogs"] = np.zeros((1, 1, 100))
    path = tmp_path / "analog_only.c3d"
    c3d.write(str(path))
    code, _, err = run(capsys, "label", str(path), "-m", "cmu41", "-o", str(tmp_path / "o.c3d"))
    assert code == 2
    assert_one_line_error(err, str(path), "no 3D points")


def test_unknown_model_and_marker_set(capsys, tmp_path, synthetic):
    code, _, err = run(capsys, "label", str(synthetic["unlabeled"]), "-m", "cmu4",
                       "-o", str(tmp_path / "o.c3d"))
    assert code == 2
    assert_one_line_error(err, "unknown model 'cmu4'", "cmu41, pig")
    code, _, err = run(capsys, "model", "build", str(synthetic["truth"]), "-s", "plugin-gait",
                       "-o", str(tmp_path / "m.json"))
    assert code == 2
    assert_one_line_error(err, "unknown marker set 'plugin-gait'", "cmu41, pig")
    code, _, err = run(capsys, "label", str(synthetic["unlabeled"]), "-m", "cmu41",
                       "-o", str(tmp_path / "no" / "o.c3d"))
    assert code == 2
    assert_one_line_error(err, "no folder")


def _write_five_marker_trial(path):
    """A 2 s synthetic walk with only the pelvis markers and C7: too few to label."""
    trial = generate_trial(marker_set="cmu41", motion="walk", duration_s=2.0, rate_hz=RATE_HZ,
                           seed=2, noise_mm=0.5)
    keep = [trial.labels.index(m) for m in ("LFWT", "RFWT", "LBWT", "RBWT", "C7")]
    write_new_c3d(path, labels=[f"*{k}" for k in range(5)], points_mm=trial.points_mm[:, keep],
                  rate_hz=RATE_HZ)
    return path


def test_trial_lacking_most_markers(capsys, tmp_path):
    path = _write_five_marker_trial(tmp_path / "five.c3d")
    code, _, err = run(capsys, "label", str(path), "-m", "cmu41", "-o", str(tmp_path / "o.c3d"))
    assert code == 2
    assert_one_line_error(err)
    assert not (tmp_path / "o.c3d").exists()


def test_label_refuses_to_overwrite_its_input(capsys, synthetic):
    path = str(synthetic["unlabeled"])
    code, _, err = run(capsys, "label", path, "-m", "cmu41", "-o", path)
    assert code == 2
    assert_one_line_error(err, "overwrite")


# --------------------------------------------------------------------------
# label: several files into a folder


@pytest.fixture(scope="module")
def archive(synthetic, tmp_path_factory):
    """Two copies of the synthetic input under other names, a text file and a trial with five
    markers: what an archive of unlabeled trials holds."""
    import shutil

    folder = tmp_path_factory.mktemp("archive")
    good = [folder / "walk_a.c3d", folder / "walk_b.c3d"]
    for path in good:
        shutil.copyfile(synthetic["unlabeled"], path)
    text = folder / "notes.c3d"
    text.write_text("this is not a C3D file\n" * 40)
    five = _write_five_marker_trial(folder / "five.c3d")
    return {"good": good, "bad": [text, five], "all": [good[0], text, good[1], five]}


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_label_several_files_into_a_folder(capsys, archive, labeled, tmp_path, jobs):
    out_dir, rep_dir = tmp_path / "labeled", tmp_path / "reports"
    code, out, err = run(capsys, "label", *map(str, archive["all"]), "-m", "cmu41", "-o", str(out_dir),
                         "--report", str(rep_dir), "-j", jobs, "--no-progress")
    assert code == 2, (out, err)  # two inputs could not be labeled
    # One line per failed file, each naming it; the others labeled all the same.
    errors = err.strip().splitlines()
    assert len(errors) == 2 and all(line.startswith("kdlabel: error: ") for line in errors), err
    for bad in archive["bad"]:
        assert sum(str(bad) in line for line in errors) == 1, err
        assert not (out_dir / bad.name).exists() and not (rep_dir / f"{bad.stem}.json").exists()
    assert "Traceback" not in err
    assert out.strip().splitlines()[-1].startswith("labeled 2 of 4 files, 2 failed (notes.c3d, five.c3d)")
    reference = read_c3d(labeled["out"])
    for good in archive["good"]:
        got = read_c3d(out_dir / good.name)
        assert got.labels == reference.labels
        np.testing.assert_array_equal(got.raw_points, reference.raw_points)
        report = json.loads((rep_dir / f"{good.stem}.json").read_text())
        assert (report["input"], report["output"]) == (str(good), str(out_dir / good.name))
        assert f"{out_dir / good.name}: 41 of 41 cmu41 markers labeled" in out
    # The run's summary, for pipelines: one entry per input, in input order.
    summary = json.loads((rep_dir / "_kdlabel_batch.json").read_text())
    assert (summary["n_files"], summary["n_labeled"], summary["n_failed"], summary["n_skipped"]) == (4, 2, 2, 0)
    assert [f["input"] for f in summary["files"]] == list(map(str, archive["all"]))
    assert [f["status"] for f in summary["files"]] == ["labeled", "failed", "labeled", "failed"]
    assert str(archive["bad"][0]) in summary["files"][1]["error"] and not summary["files"][1]["internal"]
    assert summary["files"][1]["report"] is None and summary["files"][0]["report"] == str(rep_dir / "walk_a.json")
    good_entry = summary["files"][0]
    assert good_entry["n_markers_found"] == 41 and 0.9 < good_entry["fraction_labeled"] <= 1.0
    assert 0.0 <= good_entry["fraction_low_confidence"] < 0.15
    assert out.strip().splitlines()[-1].endswith(f"; summary: {rep_dir / '_kdlabel_batch.json'}")


def test_label_skip_existing_resumes_a_run(capsys, archive, tmp_path):
    out_dir = tmp_path / "labeled"
    first, second = map(str, archive["good"])
    code, out, _ = run(capsys, "label", first, "-m", "cmu41", "-o", f"{out_dir}/")
    assert code == 0 and (out_dir / archive["good"][0].name).exists()  # a name ending in /: a folder
    stamp = (out_dir / archive["good"][0].name).stat().st_mtime_ns
    code, out, _ = run(capsys, "label", first, second, "-m", "cmu41", "-o", str(out_dir), "--skip-existing")
    assert code == 0
    assert "walk_a.c3d: exists, skipped (--skip-existing)" in out
    assert "labeled 1 of 2 files, 1 skipped" in out
    assert (out_dir / archive["good"][0].name).stat().st_mtime_ns == stamp
    assert (out_dir / archive["good"][1].name).exists()


def test_label_several_files_plan_errors(capsys, archive, synthetic, tmp_path):
    a, b = map(str, archive["good"])
    code, _, err = run(capsys, "label", a, str(synthetic["unlabeled"]), "-m", "cmu41",
                       "-o", str(synthetic["folder"]))
    assert code == 2
    assert_one_line_error(err, "would overwrite an input")
    other = tmp_path / "other"
    other.mkdir()
    (other / "walk_a.c3d").write_bytes(archive["good"][0].read_bytes())
    code, _, err = run(capsys, "label", a, str(other / "walk_a.c3d"), "-m", "cmu41", "-o", str(tmp_path / "o"))
    assert code == 2
    assert_one_line_error(err, "both would be written to", "walk_a.c3d")
    code, _, err = run(capsys, "label", a, a, "-m", "cmu41", "-o", str(tmp_path / "o"))
    assert code == 2
    assert_one_line_error(err, "given twice")
    clash = tmp_path / "_kdlabel_batch.c3d"
    clash.write_bytes(archive["good"][0].read_bytes())
    code, _, err = run(capsys, "label", a, str(clash), "-m", "cmu41", "-o", str(tmp_path / "o"),
                       "--report", str(tmp_path / "r"))
    assert code == 2
    assert_one_line_error(err, "would overwrite the run's summary")
    afile = tmp_path / "afile"
    afile.write_text("x")
    code, _, err = run(capsys, "label", a, b, "-m", "cmu41", "-o", str(afile))
    assert code == 2
    assert_one_line_error(err, "expected a folder", "got a file")
    code, _, err = run(capsys, "label", a, b, "-m", "cmu4", "-o", str(tmp_path / "o"))
    assert code == 2
    assert_one_line_error(err, "unknown model 'cmu4'")  # once, before any file
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_label_several_files_interrupted(synthetic, tmp_path):
    """Ctrl-C in the parent (here: raised from the first report) with 2 workers: the file still
    being labeled is finished and reported, no other is started, and the interrupt goes on."""
    import shutil

    from kdlabel.replay.batch import label_files, plan_batch

    inputs = []
    for k in range(4):
        inputs.append(tmp_path / f"t{k}.c3d")
        shutil.copyfile(synthetic["unlabeled"], inputs[-1])
    plans = plan_batch(inputs, tmp_path / "out")
    seen = []

    def on_done(outcome):
        seen.append(outcome)
        if len(seen) == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        label_files(plans, model_spec="cmu41", jobs=2, on_done=on_done)
    assert len(seen) == 2 and all(o.ok for o in seen)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(
        os.path.basename(o.output) for o in seen)
    assert {os.path.basename(o.input) for o in seen} == {"t0.c3d", "t1.c3d"}


def test_inputs_from_folders_and_patterns(capsys, archive, synthetic, tmp_path):
    from kdlabel.replay.batch import expand_inputs
    from kdlabel.replay.offline import OfflineError

    folder = tmp_path / "session"
    (folder / "sub").mkdir(parents=True)
    for name in ("b.c3d", "A.C3D", "notes.txt", "sub/c.c3d"):
        (folder / name).write_bytes(b"")
    assert expand_inputs([folder]) == [str(folder / "A.C3D"), str(folder / "b.c3d")]
    assert expand_inputs([str(folder / "*.c3d")]) == [str(folder / "b.c3d")]  # the pattern's own case
    assert expand_inputs(["missing.c3d"]) == ["missing.c3d"]  # reported when read
    with pytest.raises(OfflineError, match="no file matches"):
        expand_inputs([str(folder / "z*.c3d")])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(OfflineError, match="found no"):
        expand_inputs([empty])
    # A folder on the command line: every trial in it, labeled into the output folder.
    good = tmp_path / "good"
    good.mkdir()
    for p in archive["good"]:
        (good / p.name).write_bytes(p.read_bytes())
    code, out, _ = run(capsys, "label", str(good), "-m", "cmu41", "-o", str(tmp_path / "out"))
    assert code == 0 and "labeled 2 of 2 files" in out
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["walk_a.c3d", "walk_b.c3d"]


def test_label_several_files_internal_error_in_one(capsys, archive, monkeypatch, tmp_path):
    real = offline.label_file

    def flaky(in_path, **kwargs):
        if str(in_path).endswith("walk_a.c3d"):
            raise RuntimeError("something broke")
        return real(in_path, **kwargs)

    monkeypatch.setattr(offline, "label_file", flaky)
    out_dir = tmp_path / "labeled"
    code, out, err = run(capsys, "label", *map(str, archive["good"]), "-m", "cmu41", "-o", str(out_dir))
    assert code == 1
    assert_one_line_error(err, "walk_a.c3d", "internal error: RuntimeError: something broke")
    assert (out_dir / "walk_b.c3d").exists() and not (out_dir / "walk_a.c3d").exists()
    assert "labeled 1 of 2 files, 1 failed (walk_a.c3d)" in out


# --------------------------------------------------------------------------
# demo


def test_demo_runs_and_reports_accuracy(capsys, tmp_path):
    code, out, err = run(capsys, "demo", "--motion", "walk", "--duration-s", "3", "--rate-hz",
                         "60", "--seed", "4", "--save-dir", str(tmp_path))
    assert code == 0, err
    assert "walk: 180 frames at 60 Hz" in out
    assert "correct" in out and "false" in out and "missed" in out
    assert "fully-correct frames" in out and "frames/s" in out
    correct = float(re.search(r"marker-frames: ([0-9.]+) % correct", out).group(1))
    assert correct > 80.0  # wiring check; the labeler's accuracy is tuned elsewhere
    assert (tmp_path / "demo_walk_unlabeled.c3d").is_file()
    truth = read_c3d(tmp_path / "demo_walk_truth.c3d")
    assert tuple(truth.labels) == builtin_marker_set("cmu41").markers


def test_run_demo_scores_with_the_truth():
    # The per-frame baseline is fast; its accuracy on a varied subject is poor by design.
    trials = offline.run_demo(motions=("rom",), duration_s=3.0, rate_hz=RATE_HZ, seed=3,
                              ghosts=1, method="similarity-kdtree")
    (trial,) = trials
    ev = trial.evaluation
    assert trial.n_frames == 180 and trial.motion == "rom"
    assert trial.n_columns > 41  # fragments and a ghost
    assert ev.markers == builtin_marker_set("cmu41").markers
    assert ev.total_correct + ev.total_missed == ev.total_truth > 0.9 * 180 * 41
    assert ev.total_correct > 0
    assert trial.fps > 0
    with pytest.raises(offline.OfflineError, match="method"):
        offline.run_demo(motions=("rom",), method="nearest")


def test_labeled_output_takes_every_assigned_sample_and_keeps_the_rest_unidentified():
    """labeled_output against a plain per-sample loop: marker points and residuals from
    their assigned input samples, every input column with a sample no marker took as one
    unidentified point (only those samples), declared model outputs never."""
    from kdlabel.replay.offline import labeled_output

    rng = np.random.default_rng(3)
    n_frames, n_cols, n_markers = 40, 9, 4
    raw = rng.normal(0.0, 500.0, (n_frames, n_cols, 3))
    raw[rng.random((n_frames, n_cols)) < 0.2] = np.nan
    res = rng.random((n_frames, n_cols))
    usable = np.ones(n_cols, dtype=bool)
    usable[8] = False
    assign = np.full((n_frames, n_markers), -1)
    for f in range(n_frames):
        cols = rng.permutation(np.flatnonzero(~np.isnan(raw[f, :8, 0])))[:n_markers]
        take = rng.random(cols.size) < 0.8
        assign[f, :cols.size] = np.where(take, cols, -1)
    pts, r, extra = labeled_output(raw, res, assign, usable=usable)
    want_extra = [c for c in range(n_cols) if usable[c] and any(
        not np.isnan(raw[f, c, 0]) and c not in assign[f] for f in range(n_frames))]
    assert extra.tolist() == want_extra and 8 not in want_extra
    assert pts.shape == (n_frames, n_markers + len(want_extra), 3)
    for f in range(n_frames):
        for k in range(n_markers):
            c = assign[f, k]
            if c >= 0:
                np.testing.assert_array_equal(pts[f, k], raw[f, c])
                assert r[f, k] == res[f, c]
            else:
                assert np.isnan(pts[f, k]).all() and r[f, k] == -1.0
        for i, c in enumerate(want_extra):
            if not np.isnan(raw[f, c, 0]) and c not in assign[f]:
                np.testing.assert_array_equal(pts[f, n_markers + i], raw[f, c])
                assert r[f, n_markers + i] == res[f, c]
            else:
                assert np.isnan(pts[f, n_markers + i]).all() and r[f, n_markers + i] == -1.0


# --------------------------------------------------------------------------
# several people captured together


def test_label_two_people_each_with_own_model(tmp_path, capsys):
    """Two subjects in one capture, each with a model built from another trial of their own
    (``model build``), labeled with ``-m Bob=bob.json -m Alice=alice.json``: labels
    ``Bob:LFHD`` ..., ``Alice:LFHD`` ..., each model on its own person, and ``kdlabel eval``
    matches them with the truth's by subject. Measured: 98.8 % correct, no false label; all
    that is missed is Alice's RSHO, as when her range of motion is labeled alone with this
    model (from her squat). Before the subject's scale counted (a template of the subject's
    own fits another person only at another scale), both models took Alice: 0 % correct."""
    def trial(seed, motion, height_m, duration_s=5.0):
        return generate_trial(marker_set="cmu41", motion=motion, duration_s=duration_s, rate_hz=RATE_HZ,
                              height_m=height_m, seed=seed, noise_mm=0.5, soft_tissue_mm=1.0)

    alice, bob = trial(3, "rom", 1.60), trial(4, "walk", 1.90)
    for name, tr in (("alice", trial(3, "squat", 1.60)), ("bob", trial(4, "rom", 1.90))):
        write_new_c3d(tmp_path / f"{name}_own.c3d", labels=list(tr.labels), points_mm=tr.points_mm,
                      rate_hz=RATE_HZ)
        code, _, err = run(capsys, "model", "build", str(tmp_path / f"{name}_own.c3d"), "-s", "cmu41",
                           "-o", str(tmp_path / f"{name}.json"))
        assert code == 0, err
    # Bob walks past 1.5 m to Alice's side; the file as a capture system writes it.
    both = np.concatenate([alice.points_mm, bob.points_mm + [0.0, 1500.0, 0.0]], axis=1) + [6000.0, 0, 0]
    names = [f"Alice:{m}" for m in alice.labels] + [f"Bob:{m}" for m in bob.labels]
    order = np.random.default_rng(1).permutation(both.shape[1])
    write_new_c3d(tmp_path / "truth.c3d", labels=names, points_mm=both, rate_hz=RATE_HZ)
    write_new_c3d(tmp_path / "in.c3d", labels=[f"*{k}" for k in range(both.shape[1])],
                  points_mm=both[:, order], rate_hz=RATE_HZ)
    code, out, err = run(capsys, "label", str(tmp_path / "in.c3d"), "-m", f"Bob={tmp_path / 'bob.json'}",
                         "-m", f"Alice={tmp_path / 'alice.json'}", "-o", str(tmp_path / "out.c3d"),
                         "--report", str(tmp_path / "r.json"), "--no-progress")
    assert code == 0, err
    found = re.search(r"(\d+) of 82 cmu41 \+ cmu41 markers labeled", out)
    assert found and int(found.group(1)) >= 81, out
    labeled = read_c3d(tmp_path / "out.c3d")
    assert labeled.labels[:82] == [f"Bob:{m}" for m in bob.labels] + [f"Alice:{m}" for m in alice.labels]
    report = json.loads((tmp_path / "r.json").read_text())
    assert [s["name"] for s in report["subjects"]] == ["Bob", "Alice"]
    assert {s.get("subject") for s in report["segments"]} == {"Bob", "Alice"}
    code, out, err = run(capsys, "eval", str(tmp_path / "out.c3d"), "--truth", str(tmp_path / "truth.c3d"),
                         "--json")
    assert code == 0, err
    result = json.loads(out)
    overall = result["overall"]
    assert overall["truth"] == int((~np.isnan(both[..., 0])).sum())     # every point of both people
    assert overall["correct_fraction"] >= 0.98 and overall["false"] == 0, overall
    assert len(result["markers"]) == 82 and {"Alice:LFHD", "Bob:LFHD"} <= set(result["markers"])


def test_model_build_of_one_subject(tmp_path, capsys):
    """``model build --subject NAME`` in a trial of two labeled people: that person's markers
    (case of the prefix ignored), the other's left out; an unknown name is a one-line error."""
    def trial(seed, height_m):
        return generate_trial(marker_set="cmu41", motion="rom", duration_s=3.0, rate_hz=RATE_HZ,
                              height_m=height_m, seed=seed, noise_mm=0.5, soft_tissue_mm=1.0)

    alice, bob = trial(3, 1.60), trial(4, 1.90)
    both = np.concatenate([alice.points_mm, bob.points_mm + [0.0, 1500.0, 0.0]], axis=1)
    path = tmp_path / "two.c3d"
    write_new_c3d(path, labels=[f"Alice:{m}" for m in alice.labels] + [f"Bob:{m}" for m in bob.labels],
                  points_mm=both, rate_hz=RATE_HZ)
    sizes = {}
    for name in ("alice", "BOB"):
        code, out, err = run(capsys, "model", "build", str(path), "-s", "cmu41", "--subject", name,
                             "-o", str(tmp_path / f"{name}.json"))
        assert code == 0 and f"subject {name}" in out and "warning" not in err, (out, err)
        t = load_model(str(tmp_path / f"{name}.json"))
        head, ankle = t.markers.index("LFHD"), t.markers.index("LANK")
        sizes[name] = float(np.linalg.norm(t.body_mean_mm[head] - t.body_mean_mm[ankle]))
    assert sizes["BOB"] / sizes["alice"] == pytest.approx(1.90 / 1.60, rel=0.05), sizes
    code, _, err = run(capsys, "model", "build", str(path), "-s", "cmu41", "--subject", "Carol",
                       "-o", str(tmp_path / "c.json"))
    assert code == 2
    assert_one_line_error(err, "no subject 'Carol'", "'Alice', 'Bob'")


def test_label_subject_names_checked(tmp_path, capsys):
    code, _, err = run(capsys, "label", "x.c3d", "-m", "A=cmu41", "-m", "a=cmu41", "-o", str(tmp_path / "o.c3d"))
    assert code == 2
    assert_one_line_error(err, "subject name 'a': given twice")
