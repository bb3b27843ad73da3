"""A labeler resumed from a saved calibration on a real CMU trial (in process).

The labeler calibrates on the first 10 s of ``cmu_02_05`` (rows shuffled,
labels never given), its state is saved, and fresh labelers resume it at
later frames, where the subject stands in poses the calibration window did
not show (at frame 1500 both legs are bent so that their distances to the
upper body are outside what the calibration saw, and the single-frame
re-identification finds only the upper body).  The legs must still be
labeled within a sixth of a second, by relabeling the recent tracks.
"""

from __future__ import annotations

import numpy as np
import pytest
from _shared import shared_path

from kdlabel.engine.builtin import builtin_template
from kdlabel.engine.live import LiveLabeler
from kdlabel.replay.c3dio import read_c3d

M = 41


@pytest.fixture(scope="module")
def template():
    return builtin_template("cmu41")


@pytest.fixture(scope="module")
def trial(template):
    tr = read_c3d(shared_path("cmu_02_05.c3d"))
    truth = np.array([template.markers.index(n) if n in template.markers else -1 for n in tr.names])
    return tr.points_mm, truth, tr.rate_hz


def _push(lab, points, truth, rate_hz, start, stop, rng):
    """Push frames [start, stop) with rows shuffled and gaps left out; returns
    (got, visible): (n, M) truth marker of the row each marker got (-2 none), and
    (n, M) bool whether the marker is in the frame."""
    got = np.full((stop - start, M), -2)
    visible = np.zeros((stop - start, M), dtype=bool)
    for i, f in enumerate(range(start, stop)):
        cols = np.flatnonzero(~np.isnan(points[f]).any(axis=1))
        cols = cols[rng.permutation(cols.size)]
        out = lab.push(points[f, cols], t_capture_ns=int(round(f * 1e9 / rate_hz)))
        t = truth[cols]
        has = out.index >= 0
        got[i, has] = t[out.index[has]]
        visible[i, t[t >= 0]] = True
    return got, visible


@pytest.fixture(scope="module")
def saved(template, trial):
    points, truth, rate = trial
    lab = LiveLabeler(template, background=False)
    _push(lab, points, truth, rate, 0, int(10 * rate), np.random.default_rng(0))
    if lab.state == "calibrating":
        pytest.fail("cmu_02_05: no calibration within its first 10 s")
    return lab.state_dict()


@pytest.mark.parametrize("start", [1200, 1500])
def test_resume_in_an_unseen_pose_labels_the_whole_body_within_a_sixth_of_a_second(template, trial, saved, start):
    points, truth, rate = trial
    lab = LiveLabeler.from_state_dict(template, saved, background=False)
    stop = min(start + int(4 * rate), points.shape[0])
    got, vis = _push(lab, points, truth, rate, start, stop, np.random.default_rng(start))
    ok = (got == np.arange(M)) | ~vis
    full = np.flatnonzero(ok.all(axis=1))
    # Measured: from frame 13 (24 while the relabeling waited for half its window, 180-250
    # without it).
    assert full.size and full[0] <= int(rate / 6), f"first fully labeled frame: {full[:1]} of {len(got)}"
    after = slice(int(0.5 * rate), None)
    correct = ((got[after] == np.arange(M)) & vis[after]).sum() / vis[after].sum()
    given = got != -2
    false = (given & (got != np.arange(M))).sum() / given.sum()
    assert correct >= 0.995, correct
    assert false <= 0.005, false



def test_resume_at_the_trial_start_labels_the_whole_body_in_its_first_frame(template, trial, saved):
    """The first frames of cmu_02_05, which the calibration window (chosen by the labeler
    from the first 10 s) did not cover: the left hand is 8 stds from where the window saw it
    relative to the shoulder, the elbow marker 10 mm farther from the wrist than its 1 mm std
    allows, and predictions across the elbow and knee are off by 50-80 mm. The single-frame
    re-identification still labels every marker at once: a segment found on a marker the
    labeling already has is judged by that marker and its own shape, and a marker whose
    whole rigid group fits the group's shape is kept. (Before, both forearms and hands waited
    13 frames for the relabeling of the recent tracks -- 44-60 frames in the daemon, where
    that job runs in a worker while the stream goes on.)"""
    points, truth, rate = trial
    lab = LiveLabeler.from_state_dict(template, saved, background=False)
    got, vis = _push(lab, points, truth, rate, 0, 60, np.random.default_rng(13))
    ok = (got == np.arange(M)) | ~vis
    bad = {template.markers[k]: np.flatnonzero(~ok[:, k])[:5].tolist() for k in range(M) if not ok[:, k].all()}
    assert ok[1:].all(), f"markers not labeled right (frames): {bad}"


@pytest.fixture(scope="module")
def saved_06(template):
    tr = read_c3d(shared_path("cmu_06_01_probable.c3d"))
    truth = np.array([template.markers.index(n) if n in template.markers else -1 for n in tr.names])
    lab = LiveLabeler(template, background=False)
    _push(lab, tr.points_mm, truth, tr.rate_hz, 0, tr.points_mm.shape[0], np.random.default_rng(0))
    if lab.state == "calibrating":
        pytest.fail("cmu_06_01_probable: no calibration over the trial")
    return lab.state_dict(), (tr.points_mm, truth, tr.rate_hz)


@pytest.mark.parametrize("start", [0, 60, 180, 420])
def test_resume_in_another_subject_labels_at_once_and_never_turns_a_foot(template, saved_06, start):
    """cmu_06_01_probable (another subject, a shorter trial) resumed at several frames: the
    whole body labeled within 2 frames, nothing false. Measured: from frame 0, 1, 1, 0 (13, 13,
    7, 13 before the re-identification judged anchored segments by their anchors). At frame
    180 the right foot's four points also fit the foot's shape turned end for end (ankle on
    MT5, heel on toe): keeping a marker because its whole group fits the group's shape is
    only allowed when no other order of the same points fits, else that foot stayed turned
    for good (240 false marker-frames of 240)."""
    state, (points, truth, rate) = saved_06
    lab = LiveLabeler.from_state_dict(template, state, background=False)
    got, vis = _push(lab, points, truth, rate, start, start + 60, np.random.default_rng(start + 1))
    ok = (got == np.arange(M)) | ~vis
    false = (got >= 0) & (got != np.arange(M))
    wrong = {template.markers[k]: int(false[:, k].sum()) for k in range(M) if false[:, k].any()}
    assert not wrong, f"false marker-frames per marker: {wrong}"
    full = np.flatnonzero(ok.all(axis=1))
    assert full.size and full[0] <= 2, f"first fully labeled frame: {full[:1]} of {len(got)}"

class _LateExecutor:
    """Runs each job at once but reports it done only some frames later (``tick`` per
    frame): calibrations after ``calibration_frames``, other jobs after 10, as a worker
    process does in wall time while the stream goes on."""

    def __init__(self, calibration_frames: int) -> None:
        self.calibration_frames = calibration_frames
        self.frame = 0
        self.pending = []

    def submit(self, fn, *args):
        from concurrent.futures import Future

        future = Future()
        try:
            outcome = (fn(*args), None)
        except Exception as exc:  # handed to the labeler like a worker's failure
            outcome = (None, exc)
        delay = self.calibration_frames if fn.__name__ == "_run_calibration" else 10
        self.pending.append((self.frame + delay, future, outcome))
        return future

    def tick(self) -> None:
        self.frame += 1
        due = [p for p in self.pending if p[0] <= self.frame]
        self.pending = [p for p in self.pending if p[0] > self.frame]
        for _, future, (result, error) in due:
            if error is None:
                future.set_result(result)
            else:
                future.set_exception(error)


def test_calibration_installed_after_both_foot_tracks_broke(template):
    """cmu_07_12 (the end-to-end test's stream: back and forth, 1 % occluded, seed 21) with
    the calibration taking 134 frames to come back: by then LTOE's and LMT5's calibration
    tracks have ended, and matching the new ones put LTOE on LMT5's point, where the loose
    toe fits its partners, for the rest of the run (95.8 % correct, 2.1 % false).  The
    relabeling of the recent tracks, tried also when a single marker stays missing beside a
    single unlabeled point, moves them back."""
    from kdlabel.replay.stream import FrameSource

    plain = FrameSource.from_c3d(shared_path("cmu_07_12.c3d"))
    p = plain.markers_mm
    src = FrameSource(np.concatenate([p, p[-2:0:-1]]), rate_hz=plain.rate_hz, names=plain.names,
                      occlude=0.01, seed=21)
    frames = [fr for rep in range(4) for fr in src.frames(repeat=rep)]
    marker_of = np.array([template.markers.index(n) if n in template.markers else -1 for n in src.names])
    ex = _LateExecutor(134)
    lab = LiveLabeler(template, executor=ex, defer_checks=True)
    k = 0
    while lab.state == "calibrating" and k < 1500:
        lab.push(frames[k].points_mm, t_capture_ns=int(k * 1e9 / src.rate_hz))
        lab.maintain()
        ex.tick()
        k += 1
    assert lab.state != "calibrating"
    ok = false = seen = 0
    for j in range(k, k + 600):
        fr = frames[j % len(frames)]
        out = lab.push(fr.points_mm, t_capture_ns=int(j * 1e9 / src.rate_hz))
        lab.maintain()
        ex.tick()
        has = np.flatnonzero(out.index >= 0)
        got = marker_of[fr.truth[out.index[has]]]
        ok += int((got == has).sum())
        false += int((got != has).sum())
        seen += int((marker_of[fr.truth] >= 0).sum())
    assert ok >= 0.995 * seen and false <= 0.002 * seen, (ok / seen, false / seen)
