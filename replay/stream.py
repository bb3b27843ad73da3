"""``kdlabel replay``: publish a C3D file (or a synthetic subject) as a live frame stream.

The stream is what a real-time capture system would send to ``kdlabel
daemon`` (wire protocol v1, ``docs/protocol.md``): one frames message per
frame, **unlabeled** (labels are never sent), the points of each frame in a
fresh random order, and only the points that are visible in that frame
(gaps, NaN and ``(0, 0, 0)`` samples are left out, so the number of points
varies from frame to frame).

Three layers, usable on their own:

:class:`FrameSource`
    Pure computation (no I/O besides reading the file in
    :meth:`FrameSource.from_c3d`): an iterable of :class:`SourceFrame`, one
    per frame, with the optional stress perturbations (occlusion episodes,
    ghost points, noise, tracking ids) applied, reproducible from a seed.
    Every sent row carries its ground truth (the column of the true marker,
    or -1 for a ghost) so that tests and benchmarks can score labels.
:class:`FramePublisher`
    The ZeroMQ side: an XPUB socket (bound or connected) that waits for the
    daemon's subscription (slow joiner), then paces the frames in real time
    (times a speed factor) or sends them as fast as possible without ever
    dropping one (``XPUB_NODROP``, retry while the queue is full; never
    ``CONFLATE``).
:func:`publish`, :func:`replay_frames`
    One-call coroutines around both, for the CLI, tests, benchmarks and
    demos.

Frame numbers and timestamps
----------------------------
``frame`` is, by default, a running index: 0 for the first frame sent, then
1, 2, ... continuing across ``--loop`` passes.  With ``frame_numbers="c3d"``
(``--c3d-frames``) it is the frame's number in the C3D file instead
(0-based like :attr:`~kdlabel.replay.c3dio.C3DTrial.first_frame`, i.e. the
file's header value minus one, plus the frame's position); it then repeats
on every pass.

``t_capture_ns`` follows the capture schedule at the source's rate, whatever
the replay speed: ``t_start_ns + round(k * 1e9 / rate_hz)`` for the k-th
frame sent, where ``t_start_ns`` is ``time.time_ns()`` when the first frame
is sent (see :class:`Schedule`).  So the labeler sees physically correct
time steps, and a recorder can infer the rate from the deltas; the latency
``t_published_ns - t_capture_ns`` that ``kdlabel listen`` shows is only
meaningful at ``speed`` 1.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import sys
import time
from collections.abc import Awaitable, Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zmq
import zmq.asyncio

from ._argtypes import fraction, int_at_least, non_negative, positive
from ._signals import stop_on_signals
from kdlabel.daemon.protocol import FRAMES_TOPIC, DTYPES, ProtocolError, encode_frame
from kdlabel.engine import perturb
from kdlabel.engine._util import missing_points
from kdlabel.engine.synthetic import (
    SYNTHETIC_MARKER_SETS,
    SYNTHETIC_MOTIONS,
    generate_trial,
)

from .c3dio import C3DError, read_c3d

__all__ = [
    "DEFAULT_ENDPOINT",
    "DEFAULT_SNDHWM",
    "DEFAULT_WAIT_SUBSCRIBER_S",
    "FramePublisher",
    "FrameSource",
    "NoSubscriberError",
    "PublishStats",
    "Schedule",
    "SourceFrame",
    "StreamError",
    "add_arguments",
    "main",
    "publish",
    "replay_frames",
    "run",
]

logger = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5560"
"""Where the replay binds by default: the daemon's input SUB connects there."""

DEFAULT_WAIT_SUBSCRIBER_S = 30.0
"""How long to wait for the daemon's subscription before giving up."""

DEFAULT_SNDHWM = 100_000
"""Send high-water mark, frames.  The publisher never drops a frame: when the
queue is full it waits and retries, so this only bounds the memory held."""

DEFAULT_LINGER_S = 2.0
"""How long frames still queued at the end may take to reach the subscriber."""

SYNTHETIC_NOISE_MM = 0.3
"""Default measurement noise of ``--synthetic`` (a perfectly noise-free
subject is unrealistically easy)."""

OCCLUSION_EPISODE_S = (0.05, 0.5)
"""Shortest and longest occlusion episode, seconds."""

GHOST_DURATION_S = (0.05, 0.5)
"""Shortest and longest life of a ghost point, seconds."""

GHOST_MAX_DISTANCE_MM = 200.0
"""Largest distance between a ghost and the marker it appears next to."""

_YIELD_EVERY = 64  # frames sent back to back before yielding to the event loop
_SEND_RETRY_S = (2e-4, 1e-2)  # first and largest wait when the send queue is full
_PROG = "kdlabel replay"


class StreamError(Exception):
    """The frame stream cannot run: a socket cannot be bound or connected.

    The message names the endpoint and what ZeroMQ said.
    """


class NoSubscriberError(StreamError):
    """No subscriber for the frames topic arrived within the waiting time."""


# ---------------------------------------------------------------------------
# the source: pure computation
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SourceFrame:
    """One frame as it is sent, with its ground truth.

    Attributes
    ----------
    index : int
        Position of the frame in the source, 0-based.
    c3d_frame : int
        Frame number in the C3D file (``FrameSource.first_frame + index``).
    points_mm : ndarray of shape (n_points, 3), float64
        The visible points of the frame in millimetres, in random order; no
        NaN, no ``(0, 0, 0)`` row.  ``n_points`` varies from frame to frame.
    truth : ndarray of shape (n_points,), intp
        For each row, the column of the true marker it comes from (an index
        into :attr:`FrameSource.names`), -1 for a ghost point.
    ids : ndarray of shape (n_points,), int32, or None
        Tracking ids (with ``with_ids``): the same id for as long as a
        trajectory stays continuously visible, a new one when it reappears
        after a gap; None otherwise.
    """

    index: int
    c3d_frame: int
    points_mm: np.ndarray
    truth: np.ndarray
    ids: np.ndarray | None = None

    @property
    def n_points(self) -> int:
        """Number of points sent in this frame."""
        return int(self.points_mm.shape[0])


def _real(name: str, value: Any, *, low: float | None = None, low_open: bool = False,
          high: float | None = None, high_open: bool = False) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise TypeError(f"{name}: expected a real number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value}")
    if low is not None and (value < low or (low_open and value == low)):
        raise ValueError(f"{name}: expected a number {'>' if low_open else '>='} {low}, "
                         f"got {value}")
    if high is not None and (value > high or (high_open and value == high)):
        raise ValueError(f"{name}: expected a number {'<' if high_open else '<='} {high}, "
                         f"got {value}")
    return value


def _integer(name: str, value: Any, *, low: int = 0) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name}: expected an integer, got {type(value).__name__}")
    if value < low:
        raise ValueError(f"{name}: expected an integer >= {low}, got {value}")
    return int(value)


def _frame_count(seconds: float, rate_hz: float) -> int:
    return max(1, int(round(seconds * rate_hz)))


def _run_ids(visible: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Tracking ids (n_frames, n_columns) int32: one new id per visible run, -1 elsewhere.

    Ids start at 1 and are given in order of appearance; runs starting in the
    same frame get theirs in random order, so ids say nothing of columns.
    """
    n_frames, n_cols = visible.shape
    ids = np.full((n_frames, n_cols), -1, dtype=np.int32)
    if visible.size == 0:
        return ids
    starts = visible.copy()
    starts[1:] &= ~visible[:-1]
    frame_idx, col_idx = np.nonzero(starts)
    order = np.lexsort((rng.permutation(n_cols)[col_idx], frame_idx))
    run_id = np.empty(order.size, dtype=np.int64)
    run_id[order] = np.arange(1, order.size + 1)
    if order.size and run_id.max() > np.iinfo(np.int32).max:
        raise ValueError("too many trajectories for int32 tracking ids")
    start_ids = np.zeros((n_frames, n_cols), dtype=np.int64)
    start_ids[frame_idx, col_idx] = run_id
    # Most recent run start at or before each frame, per column.
    last_start = np.where(starts, np.arange(n_frames)[:, None], 0)
    np.maximum.accumulate(last_start, axis=0, out=last_start)
    filled = np.take_along_axis(start_ids, last_start, axis=0)
    ids[visible] = filled[visible]
    return ids


class FrameSource:
    """Unlabeled frames from labeled trajectories, with optional stress perturbations.

    Iterating yields one :class:`SourceFrame` per input frame: the visible
    points of the frame in random order, with their ground truth.  Everything
    random is drawn from ``seed``: the same arguments give the same frames.

    Parameters
    ----------
    points_mm : array-like of shape (n_frames, n_markers, 3)
        Marker trajectories in millimetres.  A sample is missing where a
        coordinate is NaN or infinite, or where it is exactly ``(0, 0, 0)``
        (the gap convention of some C3D files); missing samples are never
        sent.
    rate_hz : float
        Frame rate, > 0.
    names : sequence of str, length n_markers, or None, default=None
        Marker names (without subject prefix); ``"M0"``, ``"M1"``, ... when
        None.
    labels : sequence of str, length n_markers, or None, default=None
        Full labels as in the file (with subject prefixes); ``names`` when
        None.
    first_frame : int, default=0
        C3D frame number of the first frame (0-based).
    occlude : float, default=0.0
        Fraction of the visible marker samples to hide, in [0, 1), in random
        occlusion episodes of :data:`OCCLUSION_EPISODE_S` (0.05 to 0.5 s)
        per marker.  The achieved fraction is close to it for trials much
        longer than an episode (episodes overlap; the episode rate is set
        for that); see :attr:`occluded_fraction`.
    ghosts : float, default=0.0
        Mean number of spurious points per frame, >= 0: short-lived tracks
        (:data:`GHOST_DURATION_S`, 0.05 to 0.5 s) wandering within
        :data:`GHOST_MAX_DISTANCE_MM` of a visible marker, moving with it.
    noise_mm : float, default=0.0
        Standard deviation of the Gaussian noise added to every coordinate
        of every sent point, drawn afresh each frame, mm.
    with_ids : bool, default=False
        Attach tracking ids (see :class:`SourceFrame`), as a real tracker's
        "3D no labels" stream does.
    seed : int, default=0
        Seed of all the randomness, >= 0.

    Attributes
    ----------
    names, labels : tuple of str, length n_markers
    rate_hz : float
    first_frame : int
    markers_mm : ndarray of shape (n_frames, n_markers, 3), float64
        The clean input trajectories (NaN where missing in the input), no
        occlusion, no noise.  Read-only.
    occluded : ndarray of shape (n_frames, n_markers), bool
        Samples present in the input that the occlusion episodes hide.
    columns_mm : ndarray of shape (n_frames, n_columns, 3), float64
        What the frames are cut from: the markers (occluded samples NaN)
        followed by the ghost tracks, without noise.  Read-only.
    column_truth : ndarray of shape (n_columns,), intp
        Marker index of every column, -1 for ghost columns.
    column_ids : ndarray of shape (n_frames, n_columns), int32, or None
        Tracking id of every visible sample, -1 where not visible; None
        without ``with_ids``.
    visible : ndarray of shape (n_frames, n_columns), bool
        Which samples are sent.
    left_out : dict of str to int
        Points of the file not sent, by kind (``"model outputs"``,
        ``"computed points"``; see :meth:`from_c3d`); empty otherwise.

    Raises
    ------
    ValueError, TypeError
        For arguments of the wrong shape, type or range.
    """

    def __init__(
        self,
        points_mm: Any,
        *,
        rate_hz: float,
        names: Sequence[str] | None = None,
        labels: Sequence[str] | None = None,
        first_frame: int = 0,
        occlude: float = 0.0,
        ghosts: float = 0.0,
        noise_mm: float = 0.0,
        with_ids: bool = False,
        seed: int = 0,
    ) -> None:
        points = np.array(points_mm, dtype=np.float64)
        if points.ndim != 3 or points.shape[2] != 3:
            raise ValueError("points_mm: expected shape (n_frames, n_markers, 3), "
                             f"got {points.shape}")
        n_frames, n_markers, _ = points.shape
        self.rate_hz = _real("rate_hz", rate_hz, low=0.0, low_open=True)
        self.first_frame = _integer("first_frame", first_frame)
        self.occlude = _real("occlude", occlude, low=0.0, high=1.0, high_open=True)
        self.ghosts = _real("ghosts", ghosts, low=0.0)
        self.noise_mm = _real("noise_mm", noise_mm, low=0.0)
        self.with_ids = bool(with_ids)
        self.seed = _integer("seed", seed)
        self.left_out: dict[str, int] = {}
        if names is None:
            names = [f"M{i}" for i in range(n_markers)]
        self.names = tuple(str(n) for n in names)
        self.labels = self.names if labels is None else tuple(str(n) for n in labels)
        if len(self.names) != n_markers or len(self.labels) != n_markers:
            raise ValueError(f"names and labels: expected {n_markers} each (one per marker), "
                             f"got {len(self.names)} and {len(self.labels)}")

        missing = ~np.isfinite(points).all(axis=2) | (points == 0.0).all(axis=2)
        points[missing] = np.nan
        points.setflags(write=False)
        self.markers_mm = points

        columns = perturb.Perturbed(points_mm=points, truth=np.arange(n_markers))
        if self.occlude > 0.0 and n_frames:
            lo = _frame_count(OCCLUSION_EPISODE_S[0], self.rate_hz)
            hi = max(lo, int(round(OCCLUSION_EPISODE_S[1] * self.rate_hz)))
            mean_len = 0.5 * (lo + hi)
            # Episodes start as a Poisson process and overlap: a sample is
            # free with probability exp(-rate * mean_len), so this rate hides
            # the fraction `occlude`.
            per_frame = -math.log1p(-self.occlude) / mean_len
            columns = perturb.occlude(
                columns,
                rng=np.random.default_rng([self.seed, 1]),
                rate_hz=self.rate_hz,
                episodes_per_s=per_frame * self.rate_hz,
                min_episode_s=OCCLUSION_EPISODE_S[0],
                max_episode_s=OCCLUSION_EPISODE_S[1],
            )
        self.occluded = ~missing & np.isnan(columns.points_mm[:, :n_markers, 0])
        if self.ghosts > 0.0 and n_frames:
            if missing.all():
                raise ValueError("ghosts: expected at least one visible sample to place "
                                 "ghosts near, got only missing samples")
            lo = _frame_count(GHOST_DURATION_S[0], self.rate_hz)
            hi = max(lo, int(round(GHOST_DURATION_S[1] * self.rate_hz)))
            n_tracks = max(1, int(round(self.ghosts * n_frames / (0.5 * (lo + hi)))))
            columns = perturb.add_ghosts(
                columns,
                rng=np.random.default_rng([self.seed, 2]),
                n_ghosts=n_tracks,
                rate_hz=self.rate_hz,
                min_duration_s=GHOST_DURATION_S[0],
                max_duration_s=GHOST_DURATION_S[1],
                max_distance_mm=GHOST_MAX_DISTANCE_MM,
            )
        self.columns_mm = columns.points_mm
        self.columns_mm.setflags(write=False)
        self.column_truth = columns.truth
        self.visible = ~missing_points(self.columns_mm)
        self.column_ids = (
            _run_ids(self.visible, np.random.default_rng([self.seed, 3]))
            if self.with_ids else None
        )

    # -------------------------------------------------------------- builders

    @classmethod
    def from_c3d(
        cls,
        path: str | os.PathLike,
        *,
        first: int | None = None,
        last: int | None = None,
        include_model_outputs: bool = False,
        rate_hz: float | None = None,
        **perturbations: Any,
    ) -> FrameSource:
        """Frames of a C3D file.

        Parameters
        ----------
        path : str or path-like
            The C3D file, read with :func:`~kdlabel.replay.c3dio.read_c3d`.
        first, last : int or None, default=None
            First and last frame to replay (inclusive), 0-based positions in
            the file (0 is the file's first frame, whatever its C3D number);
            None for the file's first / last frame.
        include_model_outputs : bool, default=False
            Also send the points declared as model outputs (``POINT:ANGLES``
            etc.) and the points computed from the markers (virtual points
            of a modelling package: joint centres, bone surfaces; found as
            the offline labeler finds them,
            :func:`~kdlabel.engine.labeler.computed_columns`), which a
            capture system would never send. How many were left out is in
            :attr:`left_out`.
        rate_hz : float or None, default=None
            Override the file's point rate.
        **perturbations
            ``occlude``, ``ghosts``, ``noise_mm``, ``with_ids``, ``seed``: see
            :class:`FrameSource`.

        Returns
        -------
        FrameSource
            ``names`` without subject prefixes, ``labels`` as in the file,
            ``first_frame`` the C3D number of frame ``first``.

        Raises
        ------
        kdlabel.replay.c3dio.C3DReadError
            If the file cannot be read.
        ValueError
            If ``first``/``last`` are outside the file or ``last < first``, or
            the file has no point to send.
        """
        trial = read_c3d(path)
        n = trial.n_frames
        first = 0 if first is None else _integer("first", first)
        last = n - 1 if last is None else _integer("last", last)
        if first >= n or last >= n or last < first:
            raise ValueError(f"{trial.path}: frames {first}..{last} requested, expected "
                             f"0 <= first <= last <= {n - 1} (the file has {n} frames)")
        keep = np.ones(trial.n_points, dtype=bool)
        left_out = {}
        if not include_model_outputs:
            keep &= ~trial.is_model_output
            left_out["model outputs"] = int(trial.is_model_output.sum())
            if keep.any():
                from kdlabel.engine.labeler import computed_columns  # heavy: only when needed

                cand = np.flatnonzero(keep)
                # Exactness only: a measured point far from the body (a reflection across the
                # room, a barbell's end) is what a capture system sends too.
                computed = computed_columns(trial.points_mm[:, cand], far_from_body=False)
                keep[cand[computed]] = False
                left_out["computed points"] = int(computed.sum())
        if not keep.any():
            raise ValueError(f"{trial.path}: no marker to send (all {trial.n_points} points "
                             "are model outputs or computed points)")
        cols = np.flatnonzero(keep)
        source = cls(
            trial.points_mm[first:last + 1][:, cols],
            rate_hz=trial.rate_hz if rate_hz is None else rate_hz,
            names=[trial.names[c] for c in cols],
            labels=[trial.labels[c] for c in cols],
            first_frame=trial.first_frame + first,
            **perturbations,
        )
        source.left_out = {k: v for k, v in left_out.items() if v}
        return source

    @classmethod
    def synthetic(
        cls,
        *,
        marker_set: str = "cmu41",
        motion: str = "walk",
        duration_s: float = 20.0,
        rate_hz: float = 120.0,
        height_m: float = 1.75,
        soft_tissue_mm: float = 0.0,
        seed: int = 0,
        noise_mm: float = SYNTHETIC_NOISE_MM,
        **perturbations: Any,
    ) -> FrameSource:
        """Frames of a synthetic subject (:func:`kdlabel.engine.synthetic.generate_trial`).

        Parameters
        ----------
        marker_set : {"cmu41", "pig"}, default="cmu41"
        motion : {"static", "walk", "rom", "squat", "jump"}, default="walk"
        duration_s : float, default=20.0
        rate_hz : float, default=120.0
        height_m : float, default=1.75
        soft_tissue_mm : float, default=0.0
            Smooth skin motion of the markers, see ``generate_trial``.
        seed : int, default=0
            Seed of the subject and of the perturbations.
        noise_mm : float, default=0.3
            Per-frame Gaussian noise, mm (:data:`SYNTHETIC_NOISE_MM`).
        **perturbations
            ``occlude``, ``ghosts``, ``with_ids``: see :class:`FrameSource`.

        Returns
        -------
        FrameSource
        """
        trial = generate_trial(
            marker_set=marker_set,
            motion=motion,
            duration_s=duration_s,
            rate_hz=rate_hz,
            height_m=height_m,
            seed=seed,
            soft_tissue_mm=soft_tissue_mm,
        )
        return cls(trial.points_mm, rate_hz=trial.rate_hz, names=trial.labels,
                   seed=seed, noise_mm=noise_mm, **perturbations)

    # -------------------------------------------------------------- access

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return int(self.columns_mm.shape[0])

    @property
    def n_markers(self) -> int:
        """Number of true markers (columns of :attr:`markers_mm`)."""
        return int(self.markers_mm.shape[1])

    @property
    def occluded_fraction(self) -> float:
        """Fraction of the input's present marker samples hidden by occlusion."""
        present = int(np.isfinite(self.markers_mm[..., 0]).sum())
        return float(self.occluded.sum() / present) if present else 0.0

    def __len__(self) -> int:
        return self.n_frames

    def __iter__(self) -> Iterator[SourceFrame]:
        return self.frames()

    def frames(self, *, repeat: int = 0) -> Iterator[SourceFrame]:
        """Iterate over the frames.

        Parameters
        ----------
        repeat : int, default=0
            Pass number (``--loop``): each pass has its own draw of the
            per-frame point order and noise; occlusions, ghosts and ids are
            the same on every pass.

        Yields
        ------
        SourceFrame
        """
        rng = np.random.default_rng([self.seed, 4, _integer("repeat", repeat)])
        noise = self.noise_mm
        columns, visible, truth, ids = (
            self.columns_mm, self.visible, self.column_truth, self.column_ids
        )
        for k in range(self.n_frames):
            cols = np.flatnonzero(visible[k])
            cols = cols[rng.permutation(cols.size)]
            points = columns[k, cols]  # fancy indexing: a fresh array
            if noise > 0.0:
                points += rng.normal(0.0, noise, points.shape)
            yield SourceFrame(
                index=k,
                c3d_frame=self.first_frame + k,
                points_mm=points,
                truth=truth[cols],
                ids=None if ids is None else ids[k, cols],
            )

    def describe(self) -> str:
        """One line: frames, markers, rate and the perturbations in effect."""
        extras = []
        if self.occlude:
            extras.append(f"occlusion {self.occlude:g}")
        if self.ghosts:
            extras.append(f"ghosts {self.ghosts:g}/frame")
        if self.noise_mm:
            extras.append(f"noise {self.noise_mm:g} mm")
        if self.with_ids:
            extras.append("tracking ids")
        text = f"{self.n_frames} frames, {self.n_markers} markers at {self.rate_hz:g} Hz"
        if self.left_out:
            text += " (left out: " + ", ".join(f"{n} {what}" for what, n in self.left_out.items()) + ")"
        return text + (" (" + ", ".join(extras) + ")" if extras else "")


# ---------------------------------------------------------------------------
# pacing
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Schedule:
    """When the k-th frame is captured (source clock) and when it is due (wall clock).

    Attributes
    ----------
    rate_hz : float
        Capture rate, > 0.
    t_start_ns : int
        ``t_capture_ns`` of frame 0 (``time.time_ns()`` at start).
    speed : float, default=1.0
        Replay speed factor, > 0; ``math.inf`` sends as fast as possible.
    """

    rate_hz: float
    t_start_ns: int
    speed: float = 1.0

    def __post_init__(self) -> None:
        _real("rate_hz", self.rate_hz, low=0.0, low_open=True)
        if not (isinstance(self.speed, (int, float)) and self.speed > 0):
            raise ValueError(f"speed: expected a number > 0 (or inf), got {self.speed!r}")

    def t_capture_ns(self, k: int) -> int:
        """Capture time of frame k: ``t_start_ns + round(k * 1e9 / rate_hz)`` ns."""
        return self.t_start_ns + round(k * 1e9 / self.rate_hz)

    def due_s(self, k: int) -> float:
        """Wall-clock offset from the start at which frame k is sent, seconds.

        ``k / (rate_hz * speed)``; 0 for every frame when ``speed`` is inf.
        """
        if math.isinf(self.speed):
            return 0.0
        return k / (self.rate_hz * self.speed)


@dataclass(frozen=True)
class PublishStats:
    """What a replay sent.

    Attributes
    ----------
    frames_sent : int
        Frames messages sent.
    passes : int
        Passes over the source that were started (1 without ``loop``).
    duration_s : float
        Wall time from the first send to the last, seconds (0 for <= 1
        frame).
    t_start_ns : int
        ``t_capture_ns`` of the first frame (``time.time_ns()``); 0 when none
        was sent.
    send_waits : int
        Times a send found the queue full and had to wait (nothing is ever
        dropped; a large count means the subscriber was slower than the
        stream).
    max_lag_s : float
        Largest delay of a send behind its schedule, seconds (0 with
        ``max_rate``).
    stopped : bool
        True when the replay was stopped before the end of the source.
    endpoint : str
        The endpoint actually used (the bound address when binding).
    """

    frames_sent: int
    passes: int
    duration_s: float
    t_start_ns: int
    send_waits: int
    max_lag_s: float
    stopped: bool
    endpoint: str

    @property
    def effective_rate_hz(self) -> float:
        """``(frames_sent - 1) / duration_s``; NaN when undefined (<= 1 frame)."""
        if self.frames_sent < 2 or self.duration_s <= 0.0:
            return math.nan
        return (self.frames_sent - 1) / self.duration_s

    def summary(self) -> str:
        """One line: frames sent, duration, effective rate."""
        rate = self.effective_rate_hz
        rate_text = "-" if math.isnan(rate) else f"{rate:.1f} Hz"
        text = (f"sent {self.frames_sent} frames in {self.duration_s:.2f} s "
                f"(effective rate {rate_text}), {self.passes} pass"
                f"{'' if self.passes == 1 else 'es'}, to {self.endpoint}")
        if self.send_waits:
            text += f", waited {self.send_waits}x for a full queue"
        if self.max_lag_s >= 0.01:
            text += f", max lag {self.max_lag_s * 1000:.0f} ms"
        return text + (" (stopped)" if self.stopped else "")


def _nothing_sent(endpoint: str) -> PublishStats:
    return PublishStats(frames_sent=0, passes=0, duration_s=0.0, t_start_ns=0, send_waits=0,
                        max_lag_s=0.0, stopped=True, endpoint=endpoint)


FrameItem = SourceFrame | np.ndarray | tuple[Any, Any]
"""What :meth:`FramePublisher.stream` accepts per frame: a
:class:`SourceFrame`, an array of shape (n_points, 3) in mm, or a pair
``(points_mm, ids)`` (ids of shape (n_points,) or None)."""


def _unpack_item(item: Any) -> tuple[Any, Any, int | None]:
    if isinstance(item, SourceFrame):
        return item.points_mm, item.ids, item.c3d_frame
    if isinstance(item, tuple):
        if len(item) != 2:
            raise ValueError(f"frame: expected (points_mm, ids), got a tuple of {len(item)}")
        return item[0], item[1], None
    return item, None, None


# ---------------------------------------------------------------------------
# the publisher
# ---------------------------------------------------------------------------


class FramePublisher:
    """An XPUB socket that sends frames messages, waiting for its subscriber first.

    Use as an async context manager (or call :meth:`open` and
    :meth:`close`)::

        async with FramePublisher(endpoint="tcp://127.0.0.1:5560") as pub:
            await pub.wait_for_subscriber(timeout_s=30)
            stats = await pub.stream(FrameSource.from_c3d("trial.c3d"))

    Parameters
    ----------
    endpoint : str, default=DEFAULT_ENDPOINT
        ZeroMQ endpoint; when binding, ``tcp://host:*`` picks a free port
        (see :attr:`endpoint` after :meth:`open`).
    bind : bool, default=True
        Bind (the daemon's SUB connects, its default); False connects (to a
        daemon started with ``--input-bind``).
    topic : bytes, default=b"frames"
        Topic of the frames messages; must start with ``b"frames"``.
    sndhwm : int, default=DEFAULT_SNDHWM
        Send high-water mark, messages (> 0).  Frames are never dropped:
        ``XPUB_NODROP`` is set and a send that finds the queue full waits
        and retries.
    linger_s : float, default=DEFAULT_LINGER_S
        After a completed stream, how long :meth:`close` lets queued frames
        reach the subscriber (0 discards them).  After an error or a
        cancellation the socket is closed at once.
    context : zmq.asyncio.Context or None, default=None
        Context to make the socket in; None makes (and terminates) one.
    clock : callable returning float, default=time.monotonic
        Wall clock for the pacing, seconds (replaceable for tests and
        simulations).
    sleep : callable returning an awaitable, default=asyncio.sleep
        How the pacing waits, ``await sleep(delay_s)``.

    Attributes
    ----------
    endpoint : str
        The endpoint in use: after :meth:`open`, the bound address (with its
        port) when binding.
    """

    def __init__(
        self,
        *,
        endpoint: str = DEFAULT_ENDPOINT,
        bind: bool = True,
        topic: bytes = FRAMES_TOPIC,
        sndhwm: int = DEFAULT_SNDHWM,
        linger_s: float = DEFAULT_LINGER_S,
        context: zmq.asyncio.Context | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[Any]] = asyncio.sleep,
    ) -> None:
        if not isinstance(topic, bytes) or not topic.startswith(FRAMES_TOPIC):
            raise ValueError(f"topic: expected bytes starting with b'frames', got {topic!r}")
        self.endpoint = str(endpoint)
        self.bind = bool(bind)
        self.topic = topic
        self.sndhwm = _integer("sndhwm", sndhwm, low=1)
        self.linger_s = _real("linger_s", linger_s, low=0.0)
        self._context = context
        self._own_context: zmq.asyncio.Context | None = None
        self._sock: zmq.asyncio.Socket | None = None
        self._sync: zmq.Socket | None = None
        self._completed = False
        self.clock = clock
        self.sleep = sleep

    async def __aenter__(self) -> FramePublisher:
        self.open()
        return self

    async def __aexit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        await self.close(linger_s=None if exc_type is None else 0.0)

    def open(self) -> None:
        """Create the socket and bind or connect it.

        Raises
        ------
        StreamError
            If the endpoint cannot be bound or connected (the message says
            why, e.g. address in use).
        """
        if self._sock is not None:
            raise StreamError("the publisher is already open")
        ctx = self._context
        if ctx is None:
            ctx = self._own_context = zmq.asyncio.Context()
        sock = ctx.socket(zmq.XPUB)
        self._sock = sock
        try:
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.SNDHWM, self.sndhwm)
            sock.setsockopt(zmq.XPUB_NODROP, 1)  # full queue -> Again -> wait, never drop
            if self.bind:
                sock.bind(self.endpoint)
                last = sock.getsockopt(zmq.LAST_ENDPOINT)
                if last:
                    self.endpoint = last.decode()
            else:
                sock.connect(self.endpoint)
        except zmq.ZMQError as exc:
            verb = "bind" if self.bind else "connect"
            self._abort()
            raise StreamError(
                f"cannot {verb} the frames socket to {self.endpoint!r}: {exc}"
            ) from exc
        self._sync = zmq.Socket.shadow(sock.underlying)
        logger.debug("frames socket %s %s", "bound to" if self.bind else "connected to",
                     self.endpoint)

    def _abort(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
        self._sock = self._sync = None
        if self._own_context is not None:
            self._own_context.term()
            self._own_context = None

    async def close(self, *, linger_s: float | None = None) -> None:
        """Close the socket (and the context it made).

        Parameters
        ----------
        linger_s : float or None, default=None
            How long queued frames may still be delivered; None uses
            :attr:`linger_s` after a completed :meth:`stream` and 0
            otherwise.  Waits (in a worker thread) at most that long.
        """
        if self._sock is None:
            return
        if linger_s is None:
            linger_s = self.linger_s if self._completed else 0.0
        self._sock.close(linger=int(round(linger_s * 1000)))
        self._sock = self._sync = None
        ctx, self._own_context = self._own_context, None
        if ctx is not None:
            # term() blocks until the queued frames are out or linger expired.
            await asyncio.to_thread(ctx.term)

    def _socket(self) -> zmq.asyncio.Socket:
        if self._sock is None:
            raise StreamError("the publisher is not open; call open() first")
        return self._sock

    async def wait_for_subscriber(self, *, timeout_s: float = DEFAULT_WAIT_SUBSCRIBER_S,
                                  stop: asyncio.Event | None = None) -> bool:
        """Wait until a subscription matching :attr:`topic` reaches the socket.

        Parameters
        ----------
        timeout_s : float, default=DEFAULT_WAIT_SUBSCRIBER_S
            Longest wait, seconds, > 0.
        stop : asyncio.Event or None, default=None
            Give up early when it is set.

        Returns
        -------
        subscribed : bool
            True when a subscriber arrived, False when ``stop`` was set.

        Raises
        ------
        NoSubscriberError
            If none arrived within ``timeout_s``.
        """
        timeout_s = _real("timeout_s", timeout_s, low=0.0, low_open=True)
        sock = self._socket()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        stopper = asyncio.ensure_future(stop.wait()) if stop is not None else None
        try:
            while True:
                remaining = deadline - loop.time()
                if remaining <= 0:
                    raise NoSubscriberError(
                        f"no subscriber for topic {self.topic.decode(errors='replace')!r} on "
                        f"{self.endpoint} within {timeout_s:g} s (is the daemon running, "
                        f"its input {'connecting to' if self.bind else 'bound at'} this "
                        "endpoint?)"
                    )
                recv = asyncio.ensure_future(sock.recv())
                waiting = {recv} if stopper is None else {recv, stopper}
                done, _ = await asyncio.wait(waiting, timeout=remaining,
                                             return_when=asyncio.FIRST_COMPLETED)
                if recv not in done:
                    recv.cancel()
                    await asyncio.gather(recv, return_exceptions=True)
                    if stopper is not None and stopper in done:
                        return False
                    continue
                event = recv.result()
                if event[:1] == b"\x01" and self.topic.startswith(event[1:]):
                    logger.debug("subscriber arrived on %s (%r)", self.endpoint, event[1:])
                    return True
        finally:
            if stopper is not None:
                stopper.cancel()
                await asyncio.gather(stopper, return_exceptions=True)

    def _drain_subscriptions(self) -> None:
        """Read (and log) subscription events so they do not pile up."""
        sync = self._sync
        while sync is not None:
            try:
                event = sync.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            if event[:1] == b"\x00" and self.topic.startswith(event[1:]):
                logger.info("the subscriber on %s unsubscribed", self.endpoint)
            elif event[:1] == b"\x01":
                logger.debug("subscription %r on %s", event[1:], self.endpoint)

    async def _send(self, parts: list[bytes], stop: asyncio.Event | None) -> tuple[bool, int]:
        """Send one message, waiting while the queue is full; (sent, waits)."""
        sync = self._sync
        if sync is None:
            raise StreamError("the publisher is not open; call open() first")
        waits = 0
        delay = _SEND_RETRY_S[0]
        while True:
            try:
                # With XPUB_NODROP the queue check happens on the first part,
                # so a multipart message is either sent whole or not at all.
                sync.send_multipart(parts, flags=zmq.NOBLOCK)
                return True, waits
            except zmq.Again:
                if stop is not None and stop.is_set():
                    return False, waits
                waits += 1
                await asyncio.sleep(delay)
                delay = min(2.0 * delay, _SEND_RETRY_S[1])

    async def stream(
        self,
        source: FrameSource | Iterable[Any],
        *,
        rate_hz: float | None = None,
        speed: float = 1.0,
        max_rate: bool = False,
        loop: bool = False,
        max_frames: int | None = None,
        frame_numbers: str = "index",
        dtype: str = "<f4",
        stop: asyncio.Event | None = None,
    ) -> PublishStats:
        """Send the frames of ``source``, paced by a :class:`Schedule`.

        Parameters
        ----------
        source : FrameSource or iterable
            A :class:`FrameSource`, or any iterable of :data:`FrameItem`
            (``SourceFrame``, ``(n_points, 3)`` arrays in mm, or
            ``(points_mm, ids)`` pairs); it must be re-iterable (a list, not
            an iterator) with ``loop``.
        rate_hz : float or None, default=None
            Capture rate; ``source.rate_hz`` when None (required for other
            iterables).
        speed : float, default=1.0
            Replay speed factor, > 0 (2 sends twice as fast as real time).
        max_rate : bool, default=False
            Send as fast as the subscriber takes them (``speed`` ignored).
        loop : bool, default=False
            Start again at the end, until ``stop`` or ``max_frames``.
        max_frames : int or None, default=None
            Stop after this many frames.
        frame_numbers : {"index", "c3d"}, default="index"
            ``frame`` of each message: a running index from 0 (continuing
            across passes), or the C3D frame number of the source frame
            (``SourceFrame.c3d_frame``; running index for plain arrays).
        dtype : {"<f4", "<f8"}, default="<f4"
            Wire type of the coordinates.
        stop : asyncio.Event or None, default=None
            Stop early (at the next frame) when set.

        Returns
        -------
        PublishStats

        Raises
        ------
        ValueError
            For invalid arguments or a frame of the wrong shape (raised
            before that frame is sent).
        StreamError
            If the publisher is not open.
        """
        self._socket()
        if rate_hz is None:
            rate_hz = getattr(source, "rate_hz", None)
            if rate_hz is None:
                raise ValueError("rate_hz: required unless the source has a rate_hz")
        rate_hz = _real("rate_hz", rate_hz, low=0.0, low_open=True)
        if not max_rate:
            speed = _real("speed", speed, low=0.0, low_open=True)
        if frame_numbers not in ("index", "c3d"):
            raise ValueError(f"frame_numbers: expected 'index' or 'c3d', got {frame_numbers!r}")
        if dtype not in DTYPES:
            raise ValueError(f"dtype: expected one of {', '.join(DTYPES)}, got {dtype!r}")
        if max_frames is not None:
            max_frames = _integer("max_frames", max_frames)
        if loop and not isinstance(source, FrameSource) and iter(source) is source:
            raise ValueError("source: loop needs a re-iterable source (a list or a "
                             "FrameSource), got an iterator")
        clock, sleep = self.clock, self.sleep
        sent = waits = passes = 0
        max_lag = 0.0
        schedule: Schedule | None = None
        t0 = t_first = t_last = 0.0
        self._completed = False

        def done() -> bool:
            return (stop is not None and stop.is_set()) or (
                max_frames is not None and sent >= max_frames)

        while not done():
            passes += 1
            items = (source.frames(repeat=passes - 1) if isinstance(source, FrameSource)
                     else iter(source))
            in_pass = 0
            for item in items:
                if done():
                    break
                points, ids, c3d_frame = _unpack_item(item)
                if schedule is None:
                    t0 = clock()
                    schedule = Schedule(rate_hz=rate_hz, t_start_ns=time.time_ns(),
                                        speed=math.inf if max_rate else speed)
                behind = True
                if not max_rate:
                    due = t0 + schedule.due_s(sent)
                    delay = due - clock()
                    if delay > 0.0:
                        behind = False
                        await sleep(delay)
                        delay = due - clock()  # <= 0 unless the sleep returned early
                    max_lag = max(max_lag, -delay)
                frame = c3d_frame if frame_numbers == "c3d" and c3d_frame is not None else sent
                try:
                    parts = encode_frame(frame=frame, t_capture_ns=schedule.t_capture_ns(sent),
                                         points_mm=points, ids=ids, topic=self.topic,
                                         dtype=dtype)
                except ProtocolError as exc:
                    raise ValueError(f"frame {sent}: {exc}") from exc
                ok, n_waits = await self._send(parts, stop)
                waits += n_waits
                if not ok:  # stop was set while the queue was full
                    break
                t_last = clock()
                if sent == 0:
                    t_first = t_last
                sent += 1
                in_pass += 1
                if sent % _YIELD_EVERY == 0:
                    self._drain_subscriptions()
                    if behind:
                        await asyncio.sleep(0)  # let other tasks run
            if not loop or in_pass == 0:
                break
        stopped = stop is not None and stop.is_set()
        self._completed = True
        return PublishStats(
            frames_sent=sent,
            passes=passes,
            duration_s=max(0.0, t_last - t_first),
            t_start_ns=schedule.t_start_ns if schedule is not None else 0,
            send_waits=waits,
            max_lag_s=max_lag,
            stopped=stopped,
            endpoint=self.endpoint,
        )


async def publish(
    source: FrameSource | Iterable[Any],
    *,
    endpoint: str = DEFAULT_ENDPOINT,
    bind: bool = True,
    wait_subscriber_s: float = DEFAULT_WAIT_SUBSCRIBER_S,
    rate_hz: float | None = None,
    speed: float = 1.0,
    max_rate: bool = False,
    loop: bool = False,
    max_frames: int | None = None,
    frame_numbers: str = "index",
    topic: bytes = FRAMES_TOPIC,
    dtype: str = "<f4",
    sndhwm: int = DEFAULT_SNDHWM,
    linger_s: float = DEFAULT_LINGER_S,
    context: zmq.asyncio.Context | None = None,
    stop: asyncio.Event | None = None,
) -> PublishStats:
    """Publish ``source`` as a frames stream: open, wait for the subscriber, stream, close.

    Parameters
    ----------
    source : FrameSource or iterable
        See :meth:`FramePublisher.stream`.
    endpoint : str, default=DEFAULT_ENDPOINT
    bind : bool, default=True
        Bind (default) or connect, see :class:`FramePublisher`.
    wait_subscriber_s : float, default=DEFAULT_WAIT_SUBSCRIBER_S
        Wait this long for a subscription before the first frame; 0 does not
        wait (frames sent before the daemon subscribed are lost).
    rate_hz, speed, max_rate, loop, max_frames, frame_numbers, dtype, stop
        See :meth:`FramePublisher.stream`.
    topic, sndhwm, linger_s, context
        See :class:`FramePublisher`.

    Returns
    -------
    PublishStats
        ``frames_sent`` 0 and ``stopped`` True when ``stop`` was set while
        waiting.

    Raises
    ------
    StreamError
        If the socket cannot be bound or connected.
    NoSubscriberError
        If no subscriber arrived within ``wait_subscriber_s``.
    ValueError
        For invalid arguments.
    """
    wait_subscriber_s = _real("wait_subscriber_s", wait_subscriber_s, low=0.0)
    async with FramePublisher(endpoint=endpoint, bind=bind, topic=topic, sndhwm=sndhwm,
                              linger_s=linger_s, context=context) as pub:
        if wait_subscriber_s > 0.0:
            if not await pub.wait_for_subscriber(timeout_s=wait_subscriber_s, stop=stop):
                return _nothing_sent(pub.endpoint)
        return await pub.stream(source, rate_hz=rate_hz, speed=speed, max_rate=max_rate,
                                loop=loop, max_frames=max_frames,
                                frame_numbers=frame_numbers, dtype=dtype, stop=stop)


async def replay_frames(
    frames: FrameSource | Iterable[Any],
    *,
    endpoint: str,
    bind: bool = True,
    rate_hz: float | None = None,
    max_rate: bool = True,
    speed: float = 1.0,
    wait_subscriber_s: float = 10.0,
    context: zmq.asyncio.Context | None = None,
    **options: Any,
) -> PublishStats:
    """Send a sequence of frames to a daemon: a convenience for tests, benchmarks and demos.

    Parameters
    ----------
    frames : FrameSource or iterable
        A :class:`FrameSource`, or :data:`FrameItem` items: arrays of shape
        (n_points, 3) in mm, ``(points_mm, ids)`` pairs or ``SourceFrame``.
    endpoint : str
        Where to send: bound by default (the daemon's input connects), or
        connected with ``bind=False`` (a daemon with ``--input-bind``).
    bind : bool, default=True
    rate_hz : float or None, default=None
        Capture rate for ``t_capture_ns``; the source's rate, or 120 Hz for
        plain sequences, when None.
    max_rate : bool, default=True
        As fast as the subscriber takes them (never dropping); False paces
        them in real time times ``speed``.
    speed : float, default=1.0
    wait_subscriber_s : float, default=10.0
        Wait for the subscription first (0: don't).
    context : zmq.asyncio.Context or None, default=None
    **options
        Any other keyword of :func:`publish` (``loop``, ``max_frames``,
        ``frame_numbers``, ``topic``, ``dtype``, ``sndhwm``, ``linger_s``,
        ``stop``).

    Returns
    -------
    PublishStats
    """
    if rate_hz is None:
        rate_hz = getattr(frames, "rate_hz", None) or 120.0
    return await publish(frames, endpoint=endpoint, bind=bind, rate_hz=rate_hz,
                         max_rate=max_rate, speed=speed, wait_subscriber_s=wait_subscriber_s,
                         context=context, **options)


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------










def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the flags of ``kdlabel replay`` to ``parser``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        E.g. the ``replay`` sub-parser of the ``kdlabel`` command.
    """
    parser.add_argument("input", nargs="?", metavar="IN.c3d",
                        help="C3D file to replay (or --synthetic)")
    net = parser.add_argument_group("network")
    net.add_argument("--publish", metavar="ENDPOINT", default=DEFAULT_ENDPOINT,
                     help=f"frames endpoint (default: {DEFAULT_ENDPOINT}, where the daemon's "
                     "input connects)")
    mode = net.add_mutually_exclusive_group()
    mode.add_argument("--bind", dest="bind", action="store_true", default=True,
                      help="bind the endpoint (default; the daemon connects)")
    mode.add_argument("--connect", dest="bind", action="store_false",
                      help="connect to the endpoint (a daemon started with --input-bind)")
    net.add_argument("--wait-subscriber-s", type=non_negative, metavar="S",
                     default=DEFAULT_WAIT_SUBSCRIBER_S,
                     help="wait this long for the daemon's subscription before the first "
                     f"frame; 0 = don't wait (default: {DEFAULT_WAIT_SUBSCRIBER_S:g})")
    net.add_argument("--topic", default=FRAMES_TOPIC.decode(),
                     help="frames topic, must start with 'frames' (default: frames)")
    net.add_argument("--sndhwm", type=int, metavar="N", default=DEFAULT_SNDHWM,
                     help=f"send queue bound, frames; never drops (default: {DEFAULT_SNDHWM})")

    pace = parser.add_argument_group("pacing")
    speed = pace.add_mutually_exclusive_group()
    speed.add_argument("--speed", type=positive, default=1.0, metavar="F",
                       help="replay speed factor (default: 1 = real time)")
    speed.add_argument("--max-rate", action="store_true",
                       help="send as fast as the daemon takes them, without dropping")
    pace.add_argument("--loop", action="store_true", help="start again at the end (Ctrl-C stops)")
    pace.add_argument("--first", type=int_at_least(0), metavar="N",
                      help="first frame to send, 0-based position in the file")
    pace.add_argument("--last", type=int_at_least(0), metavar="M",
                      help="last frame to send (inclusive), 0-based position in the file")
    pace.add_argument("--max-frames", type=int_at_least(0), metavar="N",
                      help="stop after sending N frames")
    pace.add_argument("--c3d-frames", action="store_true",
                      help="send the C3D frame numbers as 'frame' instead of a running "
                      "index from 0")
    pace.add_argument("--rate-hz", type=positive, metavar="HZ",
                      help="capture rate (default: the file's rate; 120 with --synthetic)")

    stress = parser.add_argument_group("stress (perturbations, reproducible with --seed)")
    stress.add_argument("--occlude", type=fraction, default=0.0, metavar="P",
                        help="hide a fraction P of the marker samples in occlusion episodes "
                        "of 0.05-0.5 s")
    stress.add_argument("--ghosts", type=non_negative, default=0.0, metavar="N",
                        help="N spurious points per frame on average, short-lived, near the "
                        "body")
    stress.add_argument("--noise-mm", type=non_negative, default=None, metavar="S",
                        help="Gaussian noise per coordinate and frame, mm (default: 0; "
                        f"{SYNTHETIC_NOISE_MM:g} with --synthetic)")
    stress.add_argument("--with-ids", action="store_true",
                        help="send tracking ids (new id when a trajectory reappears after a "
                        "gap)")
    stress.add_argument("--seed", type=int_at_least(0), default=0, help="seed of all randomness "
                        "(default: 0)")
    stress.add_argument("--include-model-outputs", action="store_true",
                        help="also send the file's model outputs (angles, forces...) and the "
                        "points its model computed from the markers (joint centres, bone "
                        "surfaces)")

    syn = parser.add_argument_group("synthetic subject (instead of a file)")
    syn.add_argument("--synthetic", action="store_true", help="publish a synthetic subject")
    syn.add_argument("--marker-set", choices=sorted(SYNTHETIC_MARKER_SETS), default="cmu41",
                     help="marker placement (default: cmu41)")
    syn.add_argument("--motion", choices=SYNTHETIC_MOTIONS, default="walk",
                     help="movement (default: walk)")
    syn.add_argument("--duration-s", type=positive, default=20.0, metavar="S",
                     help="length, seconds (default: 20)")
    syn.add_argument("--height-m", type=positive, default=1.75, metavar="M",
                     help="stature, metres (default: 1.75)")
    syn.add_argument("--soft-tissue-mm", type=non_negative, default=0.0, metavar="MM",
                     help="smooth skin motion of the markers, mm (default: 0)")


def _fail(message: object) -> None:
    text = " ".join(str(message).split())
    sys.stderr.write(f"{_PROG}: error: {text}\n")
    sys.stderr.flush()


def _configure_logging() -> None:
    """Standalone use only: warnings and errors of kdlabel's loggers on stderr."""
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
    if logging.getLogger("kdlabel").level == logging.NOTSET:
        logging.getLogger("kdlabel").setLevel(logging.WARNING)


def _source_from_args(args: argparse.Namespace) -> FrameSource:
    perturbations = dict(occlude=args.occlude, ghosts=args.ghosts,
                         with_ids=args.with_ids, seed=args.seed)
    if args.synthetic:
        if args.input is not None:
            raise ValueError("give either IN.c3d or --synthetic, not both")
        if args.first is not None or args.last is not None:
            raise ValueError("--first/--last apply to a file; use --duration-s with --synthetic")
        noise = SYNTHETIC_NOISE_MM if args.noise_mm is None else args.noise_mm
        return FrameSource.synthetic(
            marker_set=args.marker_set, motion=args.motion, duration_s=args.duration_s,
            rate_hz=120.0 if args.rate_hz is None else args.rate_hz, height_m=args.height_m,
            soft_tissue_mm=args.soft_tissue_mm, noise_mm=noise, **perturbations)
    if args.input is None:
        raise ValueError("no input: give IN.c3d or --synthetic")
    return FrameSource.from_c3d(
        args.input, first=args.first, last=args.last,
        include_model_outputs=args.include_model_outputs, rate_hz=args.rate_hz,
        noise_mm=0.0 if args.noise_mm is None else args.noise_mm, **perturbations)


async def _run_replay(source: FrameSource, args: argparse.Namespace,
                      topic: bytes) -> PublishStats:
    stop = asyncio.Event()
    with stop_on_signals(stop):
        async with FramePublisher(endpoint=args.publish, bind=args.bind, topic=topic,
                                  sndhwm=args.sndhwm) as pub:
            if args.wait_subscriber_s > 0:
                print(f"{_PROG}: waiting up to {args.wait_subscriber_s:g} s for a subscriber "
                      f"on {pub.endpoint}", flush=True)
                if not await pub.wait_for_subscriber(timeout_s=args.wait_subscriber_s,
                                                     stop=stop):
                    return _nothing_sent(pub.endpoint)
            pace = ("as fast as possible" if args.max_rate
                    else f"at {source.rate_hz * args.speed:g} Hz (speed {args.speed:g})")
            print(f"{_PROG}: publishing {source.describe()} {pace} on {pub.endpoint}",
                  flush=True)
            return await pub.stream(
                source, speed=args.speed, max_rate=args.max_rate, loop=args.loop,
                max_frames=args.max_frames,
                frame_numbers="c3d" if args.c3d_frames else "index", stop=stop)


def run(args: argparse.Namespace) -> int:
    """Run ``kdlabel replay`` with parsed arguments.

    Parameters
    ----------
    args : argparse.Namespace
        From a parser set up by :func:`add_arguments`.

    Returns
    -------
    exit_status : int
        0 after the stream ended (or was stopped by SIGINT/SIGTERM); 2 for
        invalid arguments or an unreadable input file; 1 when the stream
        cannot run (endpoint cannot be bound, no subscriber in time).
        Errors are one line on stderr; the summary is one line on stdout.
    """
    topic = str(args.topic).encode()
    if not topic.startswith(FRAMES_TOPIC):
        _fail(f"--topic: expected a topic starting with 'frames', got {args.topic!r}")
        return 2
    if args.sndhwm < 1:
        _fail(f"--sndhwm: expected an integer >= 1, got {args.sndhwm}")
        return 2
    try:
        source = _source_from_args(args)
    except (C3DError, ValueError, TypeError) as exc:
        _fail(exc)
        return 2
    try:
        stats = asyncio.run(_run_replay(source, args, topic))
    except StreamError as exc:
        _fail(exc)
        return 1
    except KeyboardInterrupt:
        _fail("interrupted")
        return 1
    print(f"{_PROG}: {stats.summary()}", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone entry point: parse ``argv`` and :func:`run`.

    Returns
    -------
    exit_status : int
        See :func:`run`; 2 for a usage error too.
    """
    parser = argparse.ArgumentParser(
        prog=_PROG,
        description="Publish a C3D file (or a synthetic subject) as an unlabeled protocol-v1 "
        "frame stream for kdlabel daemon.")
    add_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    _configure_logging()
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
