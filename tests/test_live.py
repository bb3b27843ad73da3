"""Tests for kdlabel.engine.live (the per-frame labeler the daemon runs).

Streams are pushed frame by frame with the rows of every frame shuffled; the
ground truth of every input row is known, so each output label is scored:
*correct* when the row it points to holds that marker, *false* when it holds
another marker or a ghost.  Rates are over visible marker-frames (correct)
and over labels given (false), after calibration.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from kdlabel.engine.builtin import builtin_template
from kdlabel.engine.live import FrameLabels, LiveLabeler
from kdlabel.engine.perturb import add_ghosts, occlude
from kdlabel.engine.synthetic import generate_trial

RATE = 120.0
M = 41


@pytest.fixture(scope="module")
def template():
    return builtin_template("cmu41")


@dataclass
class Run:
    states: list
    got: np.ndarray        # (n_frames, m): truth marker of the row each marker got; -1 ghost, -2 none
    visible: np.ndarray    # (n_frames, m) bool: the marker is in the frame
    ghost_rows: int        # ghost points pushed (after calibration)
    ghost_labeled: int     # ... that received a label
    last: FrameLabels | None

    @property
    def labeling(self) -> np.ndarray:
        return np.array([s != "calibrating" for s in self.states])

    def rates(self, start: int = 0) -> tuple[float, float]:
        sel = self.labeling.copy()
        sel[:start] = False
        got, vis = self.got[sel], self.visible[sel]
        correct = (got == np.arange(M)[None]) & vis
        given = got != -2
        false = given & (got != np.arange(M)[None])
        return correct.sum() / max(vis.sum(), 1), false.sum() / max(given.sum(), 1)


def stream(lab, points, truth, *, rng, frame0=0, ids=None) -> Run:
    """Push (n_frames, n_columns, 3) frames, rows shuffled.

    truth : (n_columns,) or (n_frames, n_columns) marker of every column, -1 ghost.
    ids : None, or (n_columns,) / (n_frames, n_columns) source ids.
    """
    n_frames, n_cols = points.shape[:2]
    truth = np.broadcast_to(truth, (n_frames, n_cols))
    if ids is not None:
        ids = np.broadcast_to(ids, (n_frames, n_cols))
    got = np.full((n_frames, M), -2, dtype=np.int64)
    visible = np.zeros((n_frames, M), dtype=bool)
    states, ghost_rows, ghost_labeled, out = [], 0, 0, None
    for f in range(n_frames):
        perm = rng.permutation(n_cols)
        x, tr = points[f, perm], truth[f, perm]
        out = lab.push(x, ids=None if ids is None else ids[f, perm],
                       t_capture_ns=int(round((frame0 + f) * 1e9 / RATE)))
        if lab.options.defer_checks:
            lab.maintain()                      # as the daemon does, after using the labels
        states.append(out.state)
        assert out.state == lab.state
        valid = ~np.isnan(x).any(axis=1)
        visible[f, tr[valid & (tr >= 0)]] = True
        has = out.index >= 0
        got[f, has] = tr[out.index[has]]
        if out.state != "calibrating":
            ghost = valid & (tr < 0)
            ghost_rows += int(ghost.sum())
            ghost_labeled += int(np.isin(np.flatnonzero(ghost), out.index).sum())
    return Run(states, got, visible, ghost_rows, ghost_labeled, out)


# ---------------------------------------------------------------------------
# a synthetic session: calibration, labeling with occlusions and ghosts
# ---------------------------------------------------------------------------

SEED = 3


@pytest.fixture(scope="module")
def trial():
    # 20 s of range of motion of a varied synthetic subject: the first 14 s are the main
    # stream, the rest is kept for the resume tests.
    return generate_trial(motion="rom", duration_s=20.0, rate_hz=RATE, seed=SEED, noise_mm=0.5,
                          soft_tissue_mm=1.0)


@pytest.fixture(scope="module")
def session(template, trial):
    rng = np.random.default_rng(SEED)
    main = trial.points_mm[: int(14 * RATE)]
    p = occlude(main, rng=rng, rate_hz=RATE, episodes_per_s=0.1, min_episode_s=0.05, max_episode_s=0.5)
    p = add_ghosts(p, rng=rng, n_ghosts=25, rate_hz=RATE, max_duration_s=1.0)
    lab = LiveLabeler(template, background=False)
    progress = []
    orig_push = lab.push

    def push(*args, **kwargs):
        out = orig_push(*args, **kwargs)
        progress.append(lab.progress())
        return out

    lab.push = push
    run = stream(lab, p.points_mm, p.truth, rng=rng)
    del lab.push
    return lab, run, p, progress


def test_calibration_completes_within_10_s_of_stream(session):
    lab, run, _, progress = session
    n_cal = int((~run.labeling).sum())
    assert 0 < n_cal <= 10 * RATE
    assert not run.labeling[:n_cal].any() and run.labeling[n_cal:].all()
    assert lab.calibration_id and lab.state in ("labeling", "rematching")
    # Progress grew while calibrating and is complete afterwards.
    fr = [p["fraction"] for p in progress[:n_cal]]
    assert fr == sorted(fr) and progress[n_cal - 2]["fraction"] < 1.0
    assert progress[n_cal]["fraction"] == 1.0 and progress[n_cal]["motion_ok"] is True
    assert all(set(p) == {"frames", "needed_frames", "fraction", "motion_ok"} for p in progress)


def test_accuracy_after_calibration(session):
    _, run, _, _ = session
    correct, false = run.rates()
    assert correct >= 0.99, correct
    assert false <= 0.005, false


def test_ghosts_stay_unlabeled(session):
    _, run, _, _ = session
    assert run.ghost_rows > 1000
    assert run.ghost_labeled / run.ghost_rows <= 0.005


def test_reappearing_markers_get_their_label_back(session):
    _, run, _, _ = session
    lab_on = run.labeling
    back, total = 0, 0
    vis = run.visible
    for k in range(M):
        # Starts of visibility after a gap of at least 5 frames, well after calibration.
        starts = np.flatnonzero(vis[1:, k] & ~vis[:-1, k]) + 1
        for s in starts:
            if s < 5 or s + 6 > vis.shape[0] or not lab_on[s - 5] or vis[s - 5:s, k].any():
                continue
            if not vis[s:s + 6, k].all():
                continue
            total += 1
            back += bool((run.got[s + 2:s + 6, k] == k).all())   # labeled again within 2 frames
    assert total >= 20
    assert back / total >= 0.9, (back, total)


def test_frame_labels_layout(session, template):
    lab, run, _, _ = session
    out = run.last
    assert lab.markers == template.markers
    assert out.positions_mm.shape == (M, 3) and out.positions_mm.dtype == np.float32
    assert out.index.shape == (M,) and out.index.dtype == np.int32
    assert out.confidence.shape == (M,) and out.confidence.dtype == np.float32
    assert ((out.confidence >= 0) & (out.confidence <= 1)).all()
    seen = out.index >= 0
    assert np.isnan(out.positions_mm[~seen]).all() and not np.isnan(out.positions_mm[seen]).any()
    assert (out.confidence[~seen] == 0).all() and (out.confidence[seen] > 0).all()
    assert isinstance(out.n_unlabeled, int) and out.n_unlabeled >= 0


def test_state_dict_is_plain_json(session):
    lab, _, _, _ = session
    data = lab.state_dict()
    text = json.dumps(data, allow_nan=False)
    back = json.loads(text)
    assert back["calibration_id"] == lab.calibration_id
    assert back["markers"] == list(lab.markers)
    assert back["rate_hz"] == pytest.approx(RATE)
    json.dumps(lab.drift_events(), allow_nan=False)


def test_events_are_well_formed(session):
    lab, _, _, _ = session
    for ev in lab.drift_events():
        assert set(ev) == {"frame", "segment", "markers", "kind", "residual_mm"}
        assert isinstance(ev["frame"], int) and ev["frame"] >= 0
        assert all(name in lab.markers for name in ev["markers"])
        assert math.isfinite(ev["residual_mm"]) and ev["residual_mm"] >= 0


# ---------------------------------------------------------------------------
# resuming a saved calibration; re-identification; forced swaps
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def saved(session):
    lab, _, _, _ = session
    return json.loads(json.dumps(lab.state_dict()))


def test_resume_from_state_dict_labels_within_a_few_frames(template, trial, saved):
    lab = LiveLabeler.from_state_dict(template, saved, background=False)
    assert lab.state == "rematching" and lab.calibration_id == saved["calibration_id"]
    rest = trial.points_mm[int(14 * RATE):]
    run = stream(lab, rest, np.arange(M), rng=np.random.default_rng(7), frame0=int(14 * RATE))
    assert "calibrating" not in run.states
    first = int(np.argmax((run.got >= 0).sum(axis=1) >= 20))
    assert (run.got[first] >= 0).sum() >= 20 and first <= 5
    correct, false = run.rates(start=first)
    assert correct >= 0.97, correct
    assert false <= 0.005, false


def test_tracker_reset_is_relinked_without_losing_labels(template, trial, saved):
    # The source restarts its ids (all new at once) while the subject keeps moving.
    lab = LiveLabeler.from_state_dict(template, saved, background=False)
    rest = trial.points_mm[int(14 * RATE): int(17 * RATE)]
    ids = np.broadcast_to(np.arange(M) + 1000, rest.shape[:2]).copy()
    ids[180:] += 5000
    run = stream(lab, rest, np.arange(M), rng=np.random.default_rng(8), frame0=int(14 * RATE), ids=ids)
    assert (run.got[175:180] == np.arange(M)).all(axis=1).mean() > 0.5
    n_before = (run.got[179] == np.arange(M)).sum()
    assert (run.got[180] == np.arange(M)).sum() >= n_before - 1
    correct, false = run.rates(start=20)
    assert correct >= 0.97 and false <= 0.005


@pytest.mark.parametrize("defer_checks", [False, True])
def test_forced_swap_is_detected_and_repaired(template, trial, saved, defer_checks):
    lab = LiveLabeler.from_state_dict(template, saved, background=False, defer_checks=defer_checks)
    rest = trial.points_mm[int(14 * RATE): int(17 * RATE)]
    a, b = template.markers.index("LWRA"), template.markers.index("LWRB")
    ids = np.broadcast_to(np.arange(M) + 100, rest.shape[:2]).copy()
    swap_at = 200
    ids[swap_at:, a], ids[swap_at:, b] = ids[0, b], ids[0, a]       # the source swaps two ids
    run = stream(lab, rest, np.arange(M), rng=np.random.default_rng(9), frame0=int(14 * RATE), ids=ids)
    assert (run.got[swap_at - 10:swap_at, [a, b]] == [a, b]).all()
    events = [ev for ev in lab.drift_events() if ev["frame"] >= swap_at]
    assert any({"LWRA", "LWRB"} <= set(ev["markers"]) for ev in events if ev["frame"] <= swap_at + 3)
    # Never both wrong for more than 3 frames, and right from then on.
    wrong = (run.got[swap_at:, a] == b) | (run.got[swap_at:, b] == a)
    assert wrong[3:].sum() == 0
    assert (run.got[swap_at + 3:, [a, b]] == [a, b]).mean() >= 0.99


@pytest.mark.parametrize("defer_checks", [False, True])
def test_crossing_markers_are_never_swapped_for_long(template, trial, saved, defer_checks):
    # Without source ids: two markers' trajectories exchange positions smoothly (crossing each
    # other halfway); afterwards each label must follow its physical marker.  With
    # defer_checks the periodic rigid check runs in maintain(), after each frame was used.
    lab = LiveLabeler.from_state_dict(template, saved, background=False, defer_checks=defer_checks)
    rest = trial.points_mm[int(14 * RATE): int(17 * RATE)].copy()
    a, b = template.markers.index("LANK"), template.markers.index("LHEE")
    t0, blend = 150, 40
    w = np.clip((np.arange(rest.shape[0]) - t0) / blend, 0, 1)[:, None]
    pa, pb = rest[:, a].copy(), rest[:, b].copy()
    rest[:, a], rest[:, b] = (1 - w) * pa + w * pb, (1 - w) * pb + w * pa
    truth = np.broadcast_to(np.arange(M), rest.shape[:2]).copy()
    truth[t0 + blend:, a], truth[t0 + blend:, b] = b, a
    run = stream(lab, rest, truth, rng=np.random.default_rng(10), frame0=int(14 * RATE))
    after = run.got[t0 + blend + 3:]
    assert (after[:, [a, b]] == [a, b]).mean() >= 0.99
    assert ((after[:, a] == b) | (after[:, b] == a)).sum() == 0


@pytest.mark.parametrize("change, match", [
    (lambda d: d.update(markers=d["markers"][::-1]), "markers"),
    (lambda d: d.update(format="something else"), "format"),
    (lambda d: d.update(version=99), "version"),
    (lambda d: d.update(calibration_id=""), "calibration_id"),
    (lambda d: d.pop("subject_model"), "subject_model"),
    (lambda d: d.update(rate_hz=-1.0), "rate_hz"),
    (lambda d: d["predictor"]["partners"].pop(), "predictor"),
    (lambda d: d.update(threshold_mm=[1.0, 2.0]), "threshold_mm"),
    (lambda d: d["subject_model"].update(n_markers=3), "subject"),
])
def test_bad_state_is_rejected(template, saved, change, match):
    data = json.loads(json.dumps(saved))
    change(data)
    with pytest.raises(ValueError, match=match):
        LiveLabeler.from_state_dict(template, data)


def test_state_of_another_marker_set_is_rejected(saved):
    with pytest.raises(ValueError, match="markers"):
        LiveLabeler.from_state_dict(builtin_template("pig"), saved)
    with pytest.raises(ValueError, match="mapping"):
        LiveLabeler.from_state_dict(builtin_template("cmu41"), [1, 2])


# ---------------------------------------------------------------------------
# calibration details
# ---------------------------------------------------------------------------


def test_calibrating_frames_and_recalibrate(template, trial, saved):
    lab = LiveLabeler.from_state_dict(template, saved, background=False)
    lab.recalibrate()
    assert lab.state == "calibrating" and lab.calibration_id == ""
    with pytest.raises(ValueError, match="no calibration"):
        lab.state_dict()
    out = lab.push(trial.points_mm[0], t_capture_ns=0)
    assert out.state == "calibrating" and out.n_unlabeled == M
    assert (out.index == -1).all() and np.isnan(out.positions_mm).all() and (out.confidence == 0).all()
    assert lab.progress()["frames"] == 1 and lab.progress()["fraction"] < 1.0


def test_failed_calibration_slides_and_retries(template):
    # Points that are no body: every attempt fails, the buffer stays bounded.
    rng = np.random.default_rng(0)
    lab = LiveLabeler(template, background=False, calibration_min_s=0.5, calibration_max_s=1.0, retry_s=1.0)
    base = rng.uniform(-1000, 1000, (12, 3))
    for f in range(int(4 * RATE)):
        out = lab.push(base + rng.normal(0, 20, (12, 3)), t_capture_ns=int(f * 1e9 / RATE))
        assert out.state == "calibrating"
        assert len(lab._buffer) <= int(RATE)
    p = lab.progress()
    assert p["frames"] <= p["needed_frames"] and p["motion_ok"] is False


def test_rate_is_inferred_from_capture_times(template):
    lab = LiveLabeler(template, background=False)
    x = generate_trial(motion="walk", duration_s=0.3, rate_hz=250.0, seed=1, noise_mm=0.5).points_mm
    for f in range(x.shape[0]):
        lab.push(x[f], t_capture_ns=10**12 + int(f * 4e6))
    assert lab.rate_hz_ == pytest.approx(250.0)
    # 10 s at 250 Hz exceed the 1500 buffered frames: every second frame is kept.
    assert lab.progress()["needed_frames"] == round(10.0 * 250.0 / 2)


def test_background_calibration(template, trial, session, monkeypatch):
    # The worker-thread path: push() keeps answering "calibrating" while an attempt runs and
    # installs its result on the next frame.  The offline labeling itself is exercised by the
    # synchronous tests; here the worker returns the session's calibration after a pause, so
    # that this test stays fast and independent of the machine's speed.
    import threading

    from kdlabel.engine import live

    release = threading.Event()
    calls = []

    def slow_calibration(*args):
        calls.append(threading.current_thread().name)
        release.wait(30.0)
        return session[0]._cal

    monkeypatch.setattr(live, "_run_calibration", slow_calibration)
    lab = LiveLabeler(template, calibration_min_s=2.0)
    f = 0
    while lab._job is None:
        assert lab.push(trial.points_mm[f], t_capture_ns=int(f * 1e9 / RATE)).state == "calibrating"
        f += 1
    for _ in range(500):                                           # the worker starts
        if calls:
            break
        release.wait(0.01)
    assert calls == ["kdlabel-live-calibration"]                   # in its own thread
    for _ in range(5):                                             # answered while it runs
        out = lab.push(trial.points_mm[f], t_capture_ns=int(f * 1e9 / RATE))
        assert out.state == "calibrating" and lab.progress()["fraction"] <= 0.99
        f += 1
    assert not lab.wait_calibration(timeout_s=0.01)
    release.set()
    assert lab.wait_calibration(timeout_s=30.0)
    run = stream(lab, trial.points_mm[f:f + 60], np.arange(M), rng=np.random.default_rng(11), frame0=f)
    assert lab.calibration_id and "calibrating" not in run.states
    assert (run.got[-1] == np.arange(M)).sum() >= 35


def test_marker_hidden_during_calibration_is_found_when_it_shows_up(template, trial):
    # RHEE is not seen until after calibration: its predictor comes from the template's foot
    # (placed on the subject's own ANK/TOE/MT5), so it is labeled when it appears.
    k = template.markers.index("RHEE")
    p = trial.points_mm[: int(16 * RATE)].copy()
    hidden = int(10 * RATE)
    p[:hidden, k] = np.nan
    lab = LiveLabeler(template, background=False, refine=False)
    run = stream(lab, p, np.arange(M), rng=np.random.default_rng(5))
    assert run.labeling[hidden - 1]                             # calibrated without RHEE
    after = slice(hidden + int(0.5 * RATE), None)
    assert run.visible[after, k].all()
    assert (run.got[after, k] == k).mean() >= 0.95
    assert ((run.got[after] >= 0) & (run.got[after] != np.arange(M))).sum() == 0


@pytest.mark.parametrize("gone", ["LFWT", "LTHI"])
def test_marker_absent_from_the_whole_stream_takes_nobody_else(template, trial, gone):
    # A marker that fell off before the session: the calibration labels the others, and the
    # absent one's label goes to no other point. Before the matching's second pass (LFWT) and
    # the thigh kept with its knee alone (LTHI): 0 % correct / 67.5 % false, 67.5 % / 32.5 %.
    k = template.markers.index(gone)
    p = trial.points_mm[: int(14 * RATE)].copy()
    p[:, k] = np.nan
    lab = LiveLabeler(template, background=False)
    run = stream(lab, p, np.arange(M), rng=np.random.default_rng(7))
    assert run.labeling.any(), "no calibration within 14 s"
    correct, false = run.rates()
    assert correct >= 0.99 and false <= 0.001, (correct, false)


def _calibrate_on(lab, trial, *, max_frames):
    f = 0
    while lab.state == "calibrating" and f < max_frames:
        lab.push(trial.points_mm[f], t_capture_ns=int(f * 1e9 / RATE))
        if lab._job is not None:
            assert lab.wait_calibration(timeout_s=120.0)
        f += 1
    return f


def test_background_jobs_run_in_a_worker_process(template, trial):
    # The daemon's worker_process setting: calibration pickled to a spawned interpreter and
    # back (the template, the buffer, the options and the result all cross the boundary).
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        lab = LiveLabeler(template, executor=pool, refine=False)
        f = _calibrate_on(lab, trial, max_frames=int(12 * RATE))
        assert lab.state != "calibrating" and lab.calibration_id
    run = stream(lab, trial.points_mm[f:f + 60], np.arange(M), rng=np.random.default_rng(3), frame0=f)
    assert (run.got[-1] == np.arange(M)).sum() >= 38


class _CountingExecutor:
    """Runs jobs on a thread pool, counting them; ``broken`` makes them fail as a dead
    worker process would (or, with ``"submit"``, refuses them)."""

    def __init__(self, broken=None):
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1)
        self.submitted = []
        self.broken = broken

    def submit(self, fn, *args):
        from concurrent.futures import BrokenExecutor, Future

        self.submitted.append(fn.__name__)
        if self.broken == "submit":
            raise BrokenExecutor("the pool is broken")
        if self.broken == "future":
            fut = Future()
            fut.set_exception(BrokenExecutor("a worker died"))
            return fut
        return self._pool.submit(fn, *args)


@pytest.mark.parametrize("broken", [None, "submit", "future"])
def test_background_jobs_use_the_executor_or_fall_back_to_a_thread(template, trial, broken, caplog):
    ex = _CountingExecutor(broken)
    lab = LiveLabeler(template, executor=ex, refine_first_s=0.5, refine_count=1)
    f = _calibrate_on(lab, trial, max_frames=int(12 * RATE))
    assert lab.state != "calibrating"
    assert ex.submitted[0] == "_run_calibration"
    if broken:
        assert "thread" in caplog.text                       # said so, and calibrated anyway
        assert lab._executor is None                          # and stopped using it
    first = lab.calibration_id
    for g in range(f, f + int(2 * RATE)):                        # the refit goes the same way
        lab.push(trial.points_mm[g], t_capture_ns=int(g * 1e9 / RATE))
        if lab._refine_job is not None:
            lab._refine_job.wait(60.0)
    assert lab.calibration_id != first
    assert ("_run_refit" in ex.submitted) == (broken is None)


def test_executor_is_validated(template):
    with pytest.raises(TypeError, match="executor"):
        LiveLabeler(template, executor="pool")


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"calibration_min_s": 0.0}, ValueError, "calibration_min_s"),
    ({"calibration_min_s": 5.0, "calibration_max_s": 4.0}, ValueError, "calibration_min_s"),
    ({"drift_threshold_mm": float("nan")}, ValueError, "drift_threshold_mm"),
    ({"no_such_option": 1}, TypeError, "no_such_option"),
    ({"drift_frames": 0}, ValueError, "drift_frames"),
    ({"background": "yes"}, ValueError, "background"),
])
def test_constructor_validates(template, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        LiveLabeler(template, **kwargs)


@pytest.mark.parametrize("defer_checks", [False, True])
def test_periodic_checks_run_in_push_or_in_maintain(template, trial, saved, defer_checks,
                                                         monkeypatch):
    lab = LiveLabeler.from_state_dict(template, saved, background=False, defer_checks=defer_checks)
    calls, where = [], {"in": "nowhere"}
    orig = lab._verify_rigid

    def spy(*args, **kwargs):
        calls.append((where["in"], args[6]))          # args[6]: the frame checked
        return orig(*args, **kwargs)

    searches = []
    orig_extend = lab._extend

    def spy_extend(*args, **kwargs):
        searches.append(where["in"])
        return orig_extend(*args, **kwargs)

    monkeypatch.setattr(lab, "_verify_rigid", spy)
    monkeypatch.setattr(lab, "_extend", spy_extend)
    rest = trial.points_mm[int(14 * RATE): int(14 * RATE) + 100].copy()
    # From frame 50: three markers hidden and five far-away extra points, so that missing
    # segments are looked for among unlabeled points.
    hide = [template.markers.index(n) for n in ("LWRA", "LWRB", "LFIN")]
    rest[50:, hide] = np.nan
    extra = np.random.default_rng(2).uniform(-3000.0, 3000.0, size=(5, 3))
    for f, x in enumerate(rest):
        if f >= 50:
            x = np.vstack([x, extra + f])
        where["in"] = "push"
        lab.push(x, t_capture_ns=int(round((int(14 * RATE) + f) * 1e9 / RATE)))
        where["in"] = "maintain"
        lab.maintain()
    every = lab.options.verify_every_frames
    checked = [frame for _, frame in calls]
    assert checked and all(frame % every == 0 for frame in checked)
    expected = {"maintain" if defer_checks else "push"}
    assert {place for place, _ in calls} == expected
    assert searches and set(searches) == expected


def test_maintain_without_pending_work_is_a_no_op(template, saved):
    lab = LiveLabeler.from_state_dict(template, saved, background=False, defer_checks=True)
    before = lab._marker_track.copy()
    lab.maintain()
    lab.maintain()
    assert (lab._marker_track == before).all() and lab.drift_events() == []
    calibrating = LiveLabeler(template, background=False, defer_checks=True)
    calibrating.maintain()
    assert calibrating.state == "calibrating"


def test_push_validates(template):
    lab = LiveLabeler(template, background=False)
    with pytest.raises(ValueError, match=r"points_mm: expected shape \(n_points, 3\)"):
        lab.push(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="ids"):
        lab.push(np.zeros((4, 3)), ids=np.arange(3))
    with pytest.raises(ValueError, match="ids"):
        lab.push(np.zeros((4, 3)), ids=np.zeros(4))
    assert lab.push(np.zeros((0, 3))).n_unlabeled == 0


# ---------------------------------------------------------------------------
# real data
# ---------------------------------------------------------------------------


def test_real_cmu_02_05_replay(template):
    from _shared import shared_path

    from kdlabel.replay.c3dio import read_c3d

    trial = read_c3d(shared_path("cmu_02_05.c3d"))
    cols = [trial.names.index(name) for name in template.markers]
    points = trial.points_mm[:, cols]
    lab = LiveLabeler(template, background=False)
    run = stream(lab, points, np.arange(M), rng=np.random.default_rng(0))
    n_cal = int((~run.labeling).sum())
    assert n_cal <= 10 * trial.rate_hz
    correct, false = run.rates()
    assert correct >= 0.995, correct
    assert false <= 0.001, false


def _kabsch_reference(src, dst, weight):
    """The textbook weighted Kabsch fit (LAPACK SVD, reflection fixed), one batch at a time."""
    out = []
    for s, d, w in zip(src, dst, weight):
        use = w > 0
        s, d, w = s[use], d[use], w[use]
        cs = (w[:, None] * s).sum(0) / w.sum()
        cd = (w[:, None] * d).sum(0) / w.sum()
        h = ((s - cs) * w[:, None]).T @ (d - cd)
        u, _, vt = np.linalg.svd(h)
        fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
        out.append((vt.T @ fix @ u.T, cs, cd))
    return out


@pytest.mark.parametrize("case", ["general", "three_points", "coplanar", "mirrored"])
def test_kabsch_matches_the_textbook_fit_and_is_a_proper_rotation(case):
    from kdlabel.engine.live import _kabsch

    rng = np.random.default_rng(7)
    b, k = 12, 6
    src = rng.normal(0.0, 100.0, (b, k, 3))
    if case == "coplanar":
        src[..., 2] = 0.0
    q, _ = np.linalg.qr(rng.normal(size=(b, 3, 3)))
    q *= np.sign(np.linalg.det(q))[:, None, None]                 # proper rotations
    if case == "mirrored":
        q[:, :, 0] *= -1.0                                        # a reflection: no rotation fits exactly
    dst = src @ np.swapaxes(q, 1, 2) + rng.normal(0.0, 500.0, (b, 1, 3)) + rng.normal(0.0, 1.0, (b, k, 3))
    weight = rng.uniform(0.5, 2.0, (b, k))
    if case == "three_points":
        weight[:, 3:] = 0.0
        dst[:, 3:] = np.nan                                       # unused points may be missing
    r, cs, cd, n = _kabsch(src, dst, weight)
    np.testing.assert_array_equal(n, 3 if case == "three_points" else k)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    for i, (r_ref, cs_ref, cd_ref) in enumerate(_kabsch_reference(src, dst, weight)):
        np.testing.assert_allclose(r[i], r_ref, atol=1e-9)
        np.testing.assert_allclose(cs[i], cs_ref, atol=1e-9)
        np.testing.assert_allclose(cd[i], cd_ref, atol=1e-9)
    if case == "general":
        # Exact data: the fit recovers the rotation.
        exact = src @ np.swapaxes(q, 1, 2)
        r2, *_ = _kabsch(src, exact, weight)
        np.testing.assert_allclose(r2, q, atol=1e-9)


def test_reappearing_markers_are_matched_from_the_fit_made_after_the_last_frame(template, trial, saved,
                                                                                monkeypatch):
    """With defer_checks, maintain() fits the partners of the missing markers so that a marker
    reappearing in the next frame needs no fit on that frame's latency: its prediction stays
    within a few mm of the full fit, the labels are those of the full fit, and a fit is only
    used on the very next frame, by the predictor that made it."""
    from kdlabel.engine.live import LiveLabeler as Live

    rest = trial.points_mm[int(14 * RATE):int(20 * RATE)]
    rng = np.random.default_rng(11)
    p = occlude(rest, rng=rng, rate_hz=RATE, episodes_per_s=0.3, min_episode_s=0.05, max_episode_s=0.3)
    used, gaps = [], []
    orig = Live._predict_missing

    def spy(self, pos_ext, markers, frame):
        got = orig(self, pos_ext, markers, frame)
        if self._fits is not None and self._fits[0] == frame - 1 and self._fits[1] is self._pred:
            full = self._pred.predict(pos_ext, markers)
            used.append(markers.size)
            gaps.append(np.nanmax(np.linalg.norm(got - full, axis=1)))
        return got

    runs = {}
    for prefit in (400.0, 0.0):
        monkeypatch.setattr(Live, "_predict_missing", spy)
        lab = Live.from_state_dict(template, saved, background=False, defer_checks=True, prefit_below_hz=prefit)
        runs[prefit] = stream(lab, p.points_mm, p.truth, rng=np.random.default_rng(5), frame0=int(14 * RATE))
        if prefit:
            n_used, worst = len(used), max(gaps, default=0.0)
        else:
            assert len(used) == n_used, "fits used with prefit_below_hz=0"
    assert n_used >= 5, f"only {n_used} matches used a fit from the frame before"
    assert worst < 2.0, f"prediction {worst:.1f} mm from the full fit"
    on, off = runs[400.0], runs[0.0]
    same = (on.got == off.got).mean()
    assert same >= 0.999, f"labels differ from the full fit's in {100 * (1 - same):.2f} % of marker-frames"
    correct, false = on.rates(start=5)
    assert correct >= 0.97 and false <= 0.005, (correct, false)


def test_carried_prediction_refuses_partners_that_did_not_move_rigidly(template, trial, saved):
    """predict_moved gives the full fit's prediction for a rigid motion between two frames,
    and NaN (a full fit instead) when a partner changed points in between."""
    lab = LiveLabeler.from_state_dict(template, saved, background=False)
    pred = lab._pred
    f = int(15 * RATE)
    before, now = (np.concatenate([trial.points_mm[g], np.full((1, 3), np.nan)]) for g in (f, f + 1))
    k = int(np.flatnonzero(pred.can)[0])
    mk = np.array([k])
    r, cs, cd, w, n = pred.fit_frame(before, mk)
    at = cd + (r @ (pred.own[mk] - cs)[:, :, None])[:, :, 0]
    got = pred.predict_moved(now, mk, before, at, cd, w)
    np.testing.assert_allclose(got, pred.predict(now, mk), atol=0.5)
    # One of its weighted partners takes another marker's point in the new frame.
    j = pred.partners[k][np.flatnonzero(w[0] > 0)[0]]
    other = next(i for i in range(M) if i != j and i != k and i not in pred.partners[k])
    moved = now.copy()
    moved[j] = now[other]
    assert np.isnan(pred.predict_moved(moved, mk, before, at, cd, w)).all()


def test_whole_body_jump_every_marker_back_within_a_quarter_second(template, trial, saved):
    # The subject vanishes and reappears elsewhere in another pose (range of motion, then
    # walking, as the demo's looped stream does): every track breaks at once. Those
    # markers the single-frame re-identification leaves out are found by relabeling the
    # recent tracks, which must not be the tracks from before the jump (that relabeling
    # labels the old tracks, agrees with nothing in use, and backs off for 0.8 s).
    lab = LiveLabeler.from_state_dict(template, saved, background=False)
    walk = generate_trial(motion="walk", duration_s=2.0, rate_hz=RATE, seed=SEED, noise_mm=0.5,
                          soft_tissue_mm=1.0)
    before = trial.points_mm[int(14 * RATE): int(17 * RATE)]
    points = np.concatenate([before, walk.points_mm])
    run = stream(lab, points, np.arange(M), rng=np.random.default_rng(11), frame0=int(14 * RATE))
    jump = before.shape[0]
    assert (run.got[jump - 1] == np.arange(M)).all()
    back = (run.got[jump:] == np.arange(M)).all(axis=1)
    assert back.any()
    first = int(np.argmax(back))
    assert first <= 0.25 * RATE, f"whole body back {first} frames after the jump"
    assert back[first:].all()
    got = run.got[jump:]
    false = (got != -2) & (got != np.arange(M))
    assert not false.any(), f"{false.sum()} false labels after the jump"


def test_ghost_beside_an_occluded_poorly_predicted_marker_takes_no_label(template, trial, saved):
    # LUPA (an upper-arm marker: one rigid partner, LELB) is predicted tens of mm off, so a
    # point beyond its gate is taken when it is the only one near (the wide gate). A ghost
    # 45-60 mm from it while it is hidden must not be: it breaks LUPA's steady distance to
    # LELB by tens of mm. The marker itself, back after the occlusion, gets its label.
    k = template.marker_set.index("LUPA")
    elb = template.marker_set.index("LELB")
    rest = trial.points_mm[int(14 * RATE): int(17 * RATE)]
    n = rest.shape[0]
    points = np.concatenate([rest, np.full((n, 1, 3), np.nan)], axis=1)
    hidden = slice(120, 160)
    away = rest[hidden, k] - rest[hidden, elb]
    away /= np.linalg.norm(away, axis=1, keepdims=True)          # along the upper arm
    points[hidden, M] = rest[hidden, k] + np.linspace(45.0, 60.0, 40)[:, None] * away
    points[hidden, k] = np.nan
    truth = np.append(np.arange(M), -1)
    lab = LiveLabeler.from_state_dict(template, saved, background=False)
    run = stream(lab, points, truth, rng=np.random.default_rng(5), frame0=int(14 * RATE))
    assert (run.got[:120, k] == k).mean() > 0.9
    assert not (run.got[:, k] == -1).any(), f"the ghost took LUPA in {(run.got[:, k] == -1).sum()} frames"
    assert (run.got[170:, k] == k).all()


def test_a_second_person_in_the_volume(template, trial):
    """A second person walking past 2 m away through the whole stream: the daemon labels one of
    the two (the one its calibration's template fits best; measured: the walker, 100 % correct,
    no false label) and gives the other no label. Before calibration told bodies apart, it never
    calibrated (the whole 14 s spent calibrating)."""
    other = generate_trial(motion="walk", duration_s=14.0, rate_hz=RATE, seed=4, height_m=1.9, noise_mm=0.5,
                           soft_tissue_mm=1.0)
    n = int(14 * RATE)
    pts = np.concatenate([trial.points_mm[:n], other.points_mm[:n] + [0.0, 2000.0, 0.0]], axis=1)
    runs = []
    for k in range(2):          # scored as each person in turn (the other's rows as ghosts)
        truth = np.full(2 * M, -1)
        truth[k * M:(k + 1) * M] = np.arange(M)
        runs.append(stream(LiveLabeler(template, background=False), pts, truth, rng=np.random.default_rng(0)))
    rates = [r.rates() for r in runs]
    who = int(np.argmax([c for c, _ in rates]))
    correct, false = rates[who]
    assert correct >= 0.99 and false <= 0.005, rates
    assert runs[who].ghost_labeled <= 0.005 * runs[who].ghost_rows, (runs[who].ghost_labeled, runs[who].ghost_rows)
