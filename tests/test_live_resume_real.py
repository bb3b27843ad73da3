"""A labeler resumed from a saved calibration on a real CMU trial (in process).

The labeler calibrates on the first 10 s of ``cmu_02_05`` (rows shuffled,
labels never given), its state is saved, and fresh labelers resume it at
later frames, where the subject stands in poses the calibration window did
not show (at frame 1500 both legs are bent so that their distances to the
upper body are outside what the calibration saw, and the single-frame
re-identification finds only the upper body).  The legs must still be
labeled within a fraction of a second, by relabeling the recent tracks.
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
def test_resume_in_an_unseen_pose_labels_the_whole_body_within_half_a_second(template, trial, saved, start):
    points, truth, rate = trial
    lab = LiveLabeler.from_state_dict(template, saved, background=False)
    stop = min(start + int(4 * rate), points.shape[0])
    got, vis = _push(lab, points, truth, rate, start, stop, np.random.default_rng(start))
    ok = (got == np.arange(M)) | ~vis
    full = np.flatnonzero(ok.all(axis=1))
    assert full.size and full[0] <= int(0.5 * rate), f"first fully labeled frame: {full[:1]} of {len(got)}"
    after = slice(int(0.5 * rate), None)
    correct = ((got[after] == np.arange(M)) & vis[after]).sum() / vis[after].sum()
    given = got != -2
    false = (given & (got != np.arange(M))).sum() / given.sum()
    assert correct >= 0.995, correct
    assert false <= 0.005, false
