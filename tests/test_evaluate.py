"""Tests of kdlabel.replay.evaluate: counting on hand-made arrays, and on small C3D files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kdlabel.engine.markersets import builtin_marker_set
from kdlabel.replay.c3dio import write_new_c3d
from kdlabel.replay.evaluate import (
    EvaluationError,
    compare_labels,
    evaluate_files,
    format_eval_table,
)

NAN = np.nan


def _truth() -> np.ndarray:
    """4 frames, 3 markers A B C at distinct positions; C absent in frame 3."""
    t = np.arange(4 * 3 * 3, dtype=float).reshape(4, 3, 3) * 10.0
    t[3, 2] = NAN
    return t


def test_perfect_labels_are_all_correct():
    truth = _truth()
    r = compare_labels(truth.copy(), truth, markers=("A", "B", "C"))
    assert r.total_truth == 11
    assert (r.total_correct, r.total_missed, r.total_false) == (11, 0, 0)
    assert r.correct_fraction == 1.0
    assert r.n_fully_correct_frames == 4
    assert r.fully_correct_fraction == 1.0


def test_counts_missed_false_and_wrong_labels():
    truth = _truth()
    out = truth.copy()
    out[0, 0] = NAN                       # A missed at frame 0
    out[1, 1] = truth[1, 2]               # B labeled on C's point at frame 1: B missed + false
    out[3, 2] = [1.0, 2.0, 3.0]           # C labeled where truth has none: false
    out[2, 0] = truth[2, 0] + [0.3, 0.0, 0.0]  # within 0.5 mm: correct
    r = compare_labels(out, truth, markers=("A", "B", "C"))
    np.testing.assert_array_equal(r.n_truth, [4, 4, 3])
    np.testing.assert_array_equal(r.n_correct, [3, 3, 3])
    np.testing.assert_array_equal(r.n_missed, [1, 1, 0])
    np.testing.assert_array_equal(r.n_false, [0, 1, 1])
    assert r.total_correct + r.total_missed == r.total_truth
    np.testing.assert_array_equal(r.frame_fully_correct, [False, False, True, False])
    assert r.missed_fraction == pytest.approx(2 / 11)
    assert r.false_fraction == pytest.approx(2 / 11)


def test_tolerance_is_a_distance_in_mm():
    truth = _truth()
    out = truth.copy()
    out[0, 0] += [0.4, 0.4, 0.0]  # 0.566 mm away
    r = compare_labels(out, truth, markers=("A", "B", "C"))
    assert (r.n_correct[0], r.n_missed[0], r.n_false[0]) == (3, 1, 1)
    r = compare_labels(out, truth, markers=("A", "B", "C"), tolerance_mm=0.6)
    assert (r.n_correct[0], r.n_missed[0], r.n_false[0]) == (4, 0, 0)


def test_empty_truth_frame_is_fully_correct_only_without_labels():
    truth = np.full((2, 1, 3), NAN)
    out = truth.copy()
    out[1, 0] = [1.0, 1.0, 1.0]
    r = compare_labels(out, truth, markers=("A",))
    np.testing.assert_array_equal(r.frame_fully_correct, [True, False])
    assert not r.frame_has_truth.any()
    assert np.isnan(r.correct_fraction)
    json.dumps(r.to_dict(), allow_nan=False)  # NaN fractions become null


def test_compare_labels_rejects_bad_input():
    truth = _truth()
    with pytest.raises(EvaluationError, match="same shape"):
        compare_labels(truth[:, :2], truth, markers=("A", "B"))
    with pytest.raises(EvaluationError, match="marker names"):
        compare_labels(truth, truth, markers=("A", "B"))
    with pytest.raises(EvaluationError, match="tolerance"):
        compare_labels(truth, truth, markers=("A", "B", "C"), tolerance_mm=-1.0)


def test_result_dict_and_table():
    truth = _truth()
    out = truth.copy()
    out[0, 0] = NAN
    r = compare_labels(out, truth, markers=("A", "B", "C"))
    d = json.loads(json.dumps(r.to_dict(), allow_nan=False))
    assert d["overall"]["truth"] == 11 and d["overall"]["missed"] == 1
    assert d["overall"]["fully_correct_frames"] == 3
    assert d["markers"]["A"] == {"truth": 4, "correct": 3, "missed": 1, "false": 0,
                                 "correct_fraction": 0.75}
    table = format_eval_table(r)
    assert "overall" in table and "fully-correct frames: 3 / 4" in table
    assert len(table.splitlines()) == 3 + 3 + 4


# --------------------------------------------------------------------------
# files


def _pts(n_frames: int, n_points: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-800.0, 800.0, (n_frames, n_points, 3)) + [0.0, 0.0, 1000.0]


def test_evaluate_files_prefixes_units_extras_and_frame_offset(tmp_path, caplog):
    ms = builtin_marker_set("cmu41")
    names = ["LFWT", "RFWT", "LBWT", "RBWT", "C7"]
    truth_pts = _pts(20, 5)
    truth_path = tmp_path / "truth.c3d"
    # Truth: subject prefix, metres, frames 10..29.
    write_new_c3d(truth_path, labels=[f"Subj:{n}" for n in names], points_mm=truth_pts,
                  rate_hz=100.0, first_frame=10, units="m")
    # OUT: frames 15..29, other order, lower case for one, a *0 point, a wrong label.
    out_pts = truth_pts[5:, [4, 0, 1, 2, 3]].copy()
    out_pts[:3, 1] = NAN                          # LFWT missed in 3 frames
    out_pts[4, 2] = truth_pts[9, 3]               # RFWT wrong at frame 4 (RBWT's point)
    extra = truth_pts[5:, :1] + 500.0
    out_path = tmp_path / "out.c3d"
    write_new_c3d(out_path, labels=["C7", "lfwt", "RFWT", "LBWT", "RBWT", "*0"],
                  points_mm=np.concatenate([out_pts, extra], axis=1), rate_hz=100.0,
                  first_frame=15)

    with caplog.at_level("WARNING", logger="kdlabel.replay.evaluate"):
        r = evaluate_files(out_path, truth_path=truth_path, marker_set=ms)
    assert "cover different frames (15-29 vs 10-29); comparing the 15 frames" in caplog.text
    assert "--c3d-frames" in caplog.text
    assert r.markers == ("C7", "LFWT", "RFWT", "LBWT", "RBWT")  # marker-set order
    assert r.n_frames == 15
    np.testing.assert_array_equal(r.n_truth, [15] * 5)
    np.testing.assert_array_equal(r.n_missed, [0, 3, 1, 0, 0])
    np.testing.assert_array_equal(r.n_false, [0, 0, 1, 0, 0])
    assert r.n_fully_correct_frames == 15 - 4
    assert r.info["frames"] == [15, 29]

    # Without a marker set: names match after prefix stripping, case-insensitively.
    r2 = evaluate_files(out_path, truth_path=truth_path)
    assert set(r2.markers) == {"C7", "lfwt", "RFWT", "LBWT", "RBWT"}
    assert r2.total_missed == 4 and r2.total_false == 1


def test_evaluate_files_alias_and_markers_absent_from_truth(tmp_path):
    ms = builtin_marker_set("pig")
    pts = _pts(10, 3, seed=1)
    write_new_c3d(tmp_path / "truth.c3d", labels=["LFWT", "RFWT", "HEDO"], points_mm=pts,
                  rate_hz=50.0)
    out = np.concatenate([pts[:, :2], pts[:, :1] + 1.0], axis=1)
    write_new_c3d(tmp_path / "out.c3d", labels=["LASI", "RASI", "LPSI"], points_mm=out,
                  rate_hz=50.0)
    r = evaluate_files(tmp_path / "out.c3d", truth_path=tmp_path / "truth.c3d", marker_set=ms)
    assert r.markers == ("LASI", "RASI", "LPSI")
    np.testing.assert_array_equal(r.n_correct, [10, 10, 0])
    np.testing.assert_array_equal(r.n_false, [0, 0, 10])  # LPSI: truth has no such point
    assert r.info["markers_absent_from_truth"] == ["LPSI"]
    assert r.info["truth_labels_ignored"] == ["HEDO"]


def test_evaluate_files_errors(tmp_path):
    pts = _pts(5, 2)
    write_new_c3d(tmp_path / "a.c3d", labels=["A", "B"], points_mm=pts, rate_hz=100.0)
    write_new_c3d(tmp_path / "b.c3d", labels=["X", "Y"], points_mm=pts, rate_hz=100.0)
    write_new_c3d(tmp_path / "c.c3d", labels=["A", "B"], points_mm=pts, rate_hz=120.0)
    write_new_c3d(tmp_path / "d.c3d", labels=["A", "B"], points_mm=pts, rate_hz=100.0,
                  first_frame=100)
    write_new_c3d(tmp_path / "e.c3d", labels=["*0", "*1"], points_mm=pts, rate_hz=100.0)
    with pytest.raises(EvaluationError, match="no marker in common"):
        evaluate_files(tmp_path / "a.c3d", truth_path=tmp_path / "b.c3d")
    with pytest.raises(EvaluationError, match="rate"):
        evaluate_files(tmp_path / "a.c3d", truth_path=tmp_path / "c.c3d")
    with pytest.raises(EvaluationError, match="no frame in common"):
        evaluate_files(tmp_path / "a.c3d", truth_path=tmp_path / "d.c3d")
    with pytest.raises(EvaluationError, match="no labeled marker"):
        evaluate_files(tmp_path / "e.c3d", truth_path=tmp_path / "a.c3d")


def test_combine_results_sums_per_marker_over_files():
    from kdlabel.replay.evaluate import EvalResult, EvaluationError, combine_results

    def result(markers, truth, correct, frames_ok, tol=0.5):
        n = np.asarray(truth)
        c = np.asarray(correct)
        return EvalResult(markers=tuple(markers), n_truth=n, n_correct=c, n_missed=n - c,
                          n_false=np.zeros_like(n), frame_fully_correct=np.asarray(frames_ok, bool),
                          frame_has_truth=np.ones(len(frames_ok), bool), tolerance_mm=tol)

    a = result(["A", "B"], [10, 10], [10, 5], [True, False])
    b = result(["B", "C"], [4, 6], [4, 0], [True, True, False])
    total = combine_results([a, b], info={"files": ["a", "b"]})
    assert total.markers == ("A", "B", "C")
    np.testing.assert_array_equal(total.n_truth, [10, 14, 6])
    np.testing.assert_array_equal(total.n_correct, [10, 9, 0])
    assert (total.n_frames, total.n_fully_correct_frames) == (5, 3)
    assert total.correct_fraction == 19 / 30 and total.info == {"files": ["a", "b"]}
    with pytest.raises(EvaluationError, match="one tolerance"):
        combine_results([a, result(["A"], [1], [1], [True], tol=1.0)])
    with pytest.raises(EvaluationError, match="at least one"):
        combine_results([])
