"""``kdlabel listen``: watch, record and score what the daemon publishes downstream.

Subscribes to the daemon's output (``labels.<subject>``, or every subject
with ``labels.``, plus ``status`` when asked), decodes every message with
:mod:`kdlabel.daemon.protocol` and shows what a downstream client gets.

:class:`Listener`
    The async collector (testable in-process): connects a SUB socket,
    receives until a number of labels messages, a silence timeout or a stop
    event, and returns a :class:`ListenResult`.  :func:`listen` is the
    one-call form.
:func:`record_labels`, :func:`write_recording`
    Turn collected :class:`~kdlabel.daemon.protocol.LabelsOut` messages into
    arrays ``(n_frames, n_markers, 3)`` (model order, NaN missing) and write
    them as a labeled C3D file.
:class:`LiveSummary`, :class:`TruthScorer`
    Pure bookkeeping for the live lines (state, calibration, labeled
    markers, confidence, latencies) and for scoring labels against the
    labeled C3D file that was replayed.
:func:`add_arguments`, :func:`run`
    The command line.

Nothing here prints except :func:`run` (the command line), which writes
one compact line per second and a final summary to stdout.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zmq
import zmq.asyncio

from ._argtypes import int_at_least, positive
from ._signals import stop_on_signals
from kdlabel.daemon.protocol import (
    LABELS_TOPIC_PREFIX,
    STATUS_TOPIC,
    LabelsOut,
    ProtocolError,
    Status,
    check_subject,
    decode_labels,
    decode_status,
)

from .c3dio import C3DError, read_c3d, write_new_c3d

__all__ = [
    "DEFAULT_ENDPOINT",
    "DEFAULT_RCVHWM",
    "DEFAULT_TRUTH_TOL_MM",
    "LabelRecording",
    "ListenError",
    "ListenResult",
    "Listener",
    "LiveSummary",
    "RecordError",
    "TruthScore",
    "TruthScorer",
    "add_arguments",
    "format_status",
    "infer_rate_hz",
    "listen",
    "main",
    "record_labels",
    "run",
    "write_recording",
]

logger = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5561"
"""The daemon's output PUB (bound by the daemon; the listener connects)."""

DEFAULT_RCVHWM = 100_000
"""Receive queue bound, messages.  Large on purpose: the daemon's PUB does
not drop silently but fails its send, and one slow subscriber makes every
subscriber miss that frame."""

DEFAULT_TRUTH_TOL_MM = 5.0
"""A label is correct when it is within this distance of the true marker."""

_BATCH = 256  # messages handled back to back before yielding to the event loop
_MAX_GAP_FILL_FACTOR = 10  # fill missing frame numbers only up to 10x the rows received
_PROG = "kdlabel listen"


class ListenError(Exception):
    """The listener cannot run: the endpoint cannot be connected."""


class RecordError(Exception):
    """The collected messages cannot be turned into a recording (none, or no rate)."""


# ---------------------------------------------------------------------------
# collecting
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ListenResult:
    """What a :class:`Listener` run collected.

    Attributes
    ----------
    labels : tuple of LabelsOut
        The labels messages accepted, in arrival order (empty when the
        listener does not keep them).
    statuses : tuple of Status
        The status messages (with ``status`` enabled and kept).
    n_labels : int
        Labels messages accepted (also counted when not kept).
    n_statuses : int
        Status messages received.
    bad_messages : int
        Messages that did not decode (protocol errors); dropped.
    end : {"count", "timeout", "stopped"}
        Why the run ended: ``count`` labels messages arrived, ``timeout_s``
        passed without one, or ``stop`` was set.
    duration_s : float
        Length of the run, seconds.
    """

    labels: tuple[LabelsOut, ...]
    statuses: tuple[Status, ...]
    n_labels: int
    n_statuses: int
    bad_messages: int
    end: str
    duration_s: float


class Listener:
    """Collects the daemon's labels (and status) messages.

    Use as an async context manager, or :meth:`open` / :meth:`close`::

        async with Listener(subject="bob") as listener:
            result = await listener.run(count=1000, timeout_s=5)

    Parameters
    ----------
    endpoint : str, default=DEFAULT_ENDPOINT
        The daemon's output endpoint; the SUB socket connects to it.
    subject : str or None, default=None
        Only this subject's labels (topic ``labels.<subject>``, and the
        header's subject checked since topics match by prefix); None takes
        every subject (topic ``labels.``).
    status : bool, default=False
        Also subscribe to ``status``.
    keep : bool, default=True
        Keep the messages in :class:`ListenResult` (False only counts them,
        for long live sessions; callbacks still see them).
    rcvhwm : int, default=DEFAULT_RCVHWM
        Receive high-water mark, messages.
    context : zmq.asyncio.Context or None, default=None
        None makes (and terminates) a context.
    on_labels : callable or None, default=None
        ``on_labels(message)`` for every accepted ``LabelsOut``.
    on_status : callable or None, default=None
        ``on_status(status)`` for every ``Status``.

    Raises
    ------
    kdlabel.daemon.protocol.ProtocolError
        If ``subject`` is not a valid subject name.
    """

    def __init__(
        self,
        *,
        endpoint: str = DEFAULT_ENDPOINT,
        subject: str | None = None,
        status: bool = False,
        keep: bool = True,
        rcvhwm: int = DEFAULT_RCVHWM,
        context: zmq.asyncio.Context | None = None,
        on_labels: Callable[[LabelsOut], Any] | None = None,
        on_status: Callable[[Status], Any] | None = None,
    ) -> None:
        self.endpoint = str(endpoint)
        self.subject = None if subject is None else check_subject(subject)
        self.status = bool(status)
        self.keep = bool(keep)
        if isinstance(rcvhwm, bool) or not isinstance(rcvhwm, int) or rcvhwm < 0:
            raise ValueError(f"rcvhwm: expected an integer >= 0, got {rcvhwm!r}")
        self.rcvhwm = rcvhwm
        self.on_labels = on_labels
        self.on_status = on_status
        self._context = context
        self._own_context: zmq.asyncio.Context | None = None
        self._sock: zmq.asyncio.Socket | None = None
        self._sync: zmq.Socket | None = None
        self._warned_bad = False
        self._bad = 0

    @property
    def topics(self) -> tuple[bytes, ...]:
        """The subscriptions: ``labels.<subject>`` (or ``labels.``), and ``status``."""
        labels = LABELS_TOPIC_PREFIX + (self.subject or "").encode("ascii")
        return (labels, STATUS_TOPIC) if self.status else (labels,)

    async def __aenter__(self) -> Listener:
        self.open()
        return self

    async def __aexit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.close()

    def open(self) -> None:
        """Create the SUB socket, connect and subscribe.

        Raises
        ------
        ListenError
            If the endpoint is invalid.
        """
        if self._sock is not None:
            raise ListenError("the listener is already open")
        ctx = self._context
        if ctx is None:
            ctx = self._own_context = zmq.asyncio.Context()
        sock = ctx.socket(zmq.SUB)
        self._sock = sock
        try:
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.RCVHWM, self.rcvhwm)
            for topic in self.topics:
                sock.setsockopt(zmq.SUBSCRIBE, topic)
            sock.connect(self.endpoint)
        except zmq.ZMQError as exc:
            self.close()
            raise ListenError(f"cannot connect to {self.endpoint!r}: {exc}") from exc
        self._sync = zmq.Socket.shadow(sock.underlying)

    def close(self) -> None:
        """Close the socket (linger 0) and the context this listener made."""
        if self._sock is not None:
            self._sock.close(linger=0)
        self._sock = self._sync = None
        ctx, self._own_context = self._own_context, None
        if ctx is not None:
            ctx.term()

    def _handle(self, parts: list[bytes], labels: list[LabelsOut],
                statuses: list[Status]) -> str | None:
        """Decode one message; returns "labels", "status" or None (ignored/bad)."""
        topic = parts[0] if parts else b""
        try:
            if topic == STATUS_TOPIC:
                if not self.status:
                    return None
                status = decode_status(parts)
                if self.keep:
                    statuses.append(status)
                if self.on_status is not None:
                    self.on_status(status)
                return "status"
            msg = decode_labels(parts)
        except ProtocolError as exc:
            self._bad += 1
            if not self._warned_bad:
                self._warned_bad = True
                logger.warning("dropping an undecodable message on %s (%s); further ones "
                               "are logged at DEBUG", self.endpoint, exc)
            else:
                logger.debug("dropping an undecodable message: %s", exc)
            return None
        if self.subject is not None and msg.subject != self.subject:
            return None  # prefix match: labels.bobby arrives for labels.bob
        if self.keep:
            labels.append(msg)
        if self.on_labels is not None:
            self.on_labels(msg)
        return "labels"

    async def run(
        self,
        *,
        count: int | None = None,
        timeout_s: float | None = None,
        stop: asyncio.Event | None = None,
    ) -> ListenResult:
        """Receive until ``count`` labels messages, ``timeout_s`` of silence, or ``stop``.

        Parameters
        ----------
        count : int or None, default=None
            Stop after this many accepted labels messages (>= 1).
        timeout_s : float or None, default=None
            Stop when no labels message has arrived for this long, seconds
            (> 0), counted from the start and then from the last one; status
            messages do not count.
        stop : asyncio.Event or None, default=None
            Stop when set.

        Returns
        -------
        ListenResult

        Raises
        ------
        ValueError
            If no end condition at all is given, or one is out of range.
        ListenError
            If the listener is not open.
        """
        if count is not None and (isinstance(count, bool) or not isinstance(count, int)
                                  or count < 1):
            raise ValueError(f"count: expected an integer >= 1, got {count!r}")
        if timeout_s is not None and not (isinstance(timeout_s, (int, float))
                                          and math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s: expected a number > 0, got {timeout_s!r}")
        if count is None and timeout_s is None and stop is None:
            raise ValueError("expected an end condition: count, timeout_s or stop")
        sock, sync = self._sock, self._sync
        if sock is None or sync is None:
            raise ListenError("the listener is not open; call open() first")
        self._bad = 0
        labels: list[LabelsOut] = []
        statuses: list[Status] = []
        n_labels = n_statuses = 0
        loop = asyncio.get_running_loop()
        t_start = loop.time()
        t_last = t_start
        end = ""
        stopper = asyncio.ensure_future(stop.wait()) if stop is not None else None
        try:
            while not end:
                for _ in range(_BATCH):
                    try:
                        parts = sync.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    kind = self._handle(parts, labels, statuses)
                    if kind == "labels":
                        n_labels += 1
                        t_last = loop.time()
                        if count is not None and n_labels >= count:
                            end = "count"
                            break
                    elif kind == "status":
                        n_statuses += 1
                else:  # a long backlog: let other tasks run, then go on draining
                    if stop is not None and stop.is_set():
                        end = "stopped"
                        break
                    await asyncio.sleep(0)
                    continue
                if end:
                    break
                if stop is not None and stop.is_set():
                    end = "stopped"
                    break
                wait_s = None
                if timeout_s is not None:
                    wait_s = t_last + timeout_s - loop.time()
                    if wait_s <= 0:
                        end = "timeout"
                        break
                poll = asyncio.ensure_future(
                    sock.poll(None if wait_s is None else max(1, math.ceil(wait_s * 1000)),
                              zmq.POLLIN))
                waiting = {poll} if stopper is None else {poll, stopper}
                await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
                if not poll.done():
                    poll.cancel()
                    await asyncio.gather(poll, return_exceptions=True)
        finally:
            if stopper is not None:
                stopper.cancel()
                await asyncio.gather(stopper, return_exceptions=True)
        return ListenResult(
            labels=tuple(labels),
            statuses=tuple(statuses),
            n_labels=n_labels,
            n_statuses=n_statuses,
            bad_messages=self._bad,
            end=end,
            duration_s=loop.time() - t_start,
        )


async def listen(
    *,
    endpoint: str = DEFAULT_ENDPOINT,
    subject: str | None = None,
    status: bool = False,
    count: int | None = None,
    timeout_s: float | None = None,
    stop: asyncio.Event | None = None,
    keep: bool = True,
    context: zmq.asyncio.Context | None = None,
    on_labels: Callable[[LabelsOut], Any] | None = None,
    on_status: Callable[[Status], Any] | None = None,
) -> ListenResult:
    """Connect, collect until an end condition, close: :class:`Listener` in one call.

    Parameters
    ----------
    endpoint, subject, status, keep, context, on_labels, on_status
        See :class:`Listener`.
    count, timeout_s, stop
        See :meth:`Listener.run`.

    Returns
    -------
    ListenResult
    """
    async with Listener(endpoint=endpoint, subject=subject, status=status, keep=keep,
                        context=context, on_labels=on_labels, on_status=on_status) as lst:
        return await lst.run(count=count, timeout_s=timeout_s, stop=stop)


# ---------------------------------------------------------------------------
# recording
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LabelRecording:
    """A labels stream as arrays, ready for a C3D file.

    Attributes
    ----------
    labels : tuple of str, length n_columns
        Point labels for the file: the marker names, prefixed
        ``"<subject>:"`` when several subjects are recorded.
    subjects : tuple of str, length n_columns
        Subject of each column.
    markers : tuple of str, length n_columns
        Marker name of each column, in each subject's model order.
    positions_mm : ndarray of shape (n_frames, n_columns, 3), float64
        Labeled positions, millimetres; NaN where the marker was not
        labeled, or for a frame with no message.
    confidence : ndarray of shape (n_frames, n_columns), float32
        Label confidence, 0 where not labeled.
    frames : ndarray of shape (n_frames,), int64
        Frame number of each row (-1 for a row filled in for a missing
        frame number).
    t_capture_ns : ndarray of shape (n_frames,), int64
        Capture time of each row (-1 for a filled row).
    states : tuple of str, length n_frames
        Labeler state of each row (of the first subject that has it; ``""``
        for a filled row).
    rate_hz : float
        Frame rate of the file.
    first_frame : int
        First frame number for the file (0-based): the first row's frame
        number when rows are placed by frame number, else 0.
    skipped : int
        Messages left out: a marker list other than the subject's first one
        (the model changed), or a repeated frame.
    """

    labels: tuple[str, ...]
    subjects: tuple[str, ...]
    markers: tuple[str, ...]
    positions_mm: np.ndarray
    confidence: np.ndarray
    frames: np.ndarray
    t_capture_ns: np.ndarray
    states: tuple[str, ...]
    rate_hz: float
    first_frame: int
    skipped: int = 0

    @property
    def n_frames(self) -> int:
        """Number of rows."""
        return int(self.positions_mm.shape[0])


def infer_rate_hz(*, frames: Any, t_capture_ns: Any) -> float:
    """Frame rate from capture times: ``1e9 / median(dt_ns / d_frame)``.

    Parameters
    ----------
    frames : array-like of shape (n,), int
        Frame number (or row position) of each sample, in order.
    t_capture_ns : array-like of shape (n,), int
        Capture time of each sample, nanoseconds.

    Returns
    -------
    rate_hz : float

    Raises
    ------
    RecordError
        With fewer than two samples, or no pair with increasing frame and
        time.
    """
    f = np.asarray(frames, dtype=np.int64)
    t = np.asarray(t_capture_ns, dtype=np.int64)
    if f.shape != t.shape or f.ndim != 1:
        raise ValueError(f"frames and t_capture_ns: expected two arrays of shape (n,), "
                         f"got {f.shape} and {t.shape}")
    df = np.diff(f).astype(np.float64)
    dt = np.diff(t).astype(np.float64)
    ok = (df > 0) & (dt > 0)
    if not ok.any():
        raise RecordError("cannot infer the frame rate from t_capture_ns (expected at "
                          f"least two frames with increasing times, got {f.size} frames); "
                          "give the rate")
    period_ns = float(np.median(dt[ok] / df[ok]))
    return 1e9 / period_ns


def record_labels(
    messages: Iterable[LabelsOut],
    *,
    subject: str | None = None,
    rate_hz: float | None = None,
    fill_gaps: bool = True,
    prefix_subject: bool | None = None,
) -> LabelRecording:
    """Turn labels messages into arrays ``(n_frames, n_markers, 3)``.

    Rows are the distinct input frames (``frame``, ``t_capture_ns``) in order
    of arrival; each subject's columns are its markers in model order, taken
    from its first message.

    Parameters
    ----------
    messages : iterable of LabelsOut
        In arrival order, e.g. ``ListenResult.labels``.
    subject : str or None, default=None
        Record only this subject; None records every subject seen.
    rate_hz : float or None, default=None
        The file's rate; None infers it from the ``t_capture_ns`` deltas
        (:func:`infer_rate_hz`).
    fill_gaps : bool, default=True
        When the frame numbers strictly increase, place rows by frame number
        and fill the numbers that never arrived (frames the daemon dropped)
        with NaN rows, so that the file's time axis stays uniform (only up
        to 10 times as many rows as received; else arrival order). When
        frame numbers repeat (a file replayed in a loop with
        ``--c3d-frames``), only the last message of each number is kept
        and rows follow the frame numbers, so that the recording lines up
        with the file.
    prefix_subject : bool or None, default=None
        Prefix the labels with ``"<subject>:"``; None does so only when
        several subjects are recorded.

    Returns
    -------
    LabelRecording

    Raises
    ------
    RecordError
        If there is no message (of ``subject``), or the rate cannot be
        inferred.
    """
    rows: dict[tuple[int, int], int] = {}
    row_frames: list[int] = []
    row_times: list[int] = []
    per_subject: dict[str, tuple[tuple[str, ...], list[tuple[int, LabelsOut]]]] = {}
    skipped = 0
    seen: set[tuple[str, int]] = set()
    warned: set[str] = set()
    for msg in messages:
        if subject is not None and msg.subject != subject:
            continue
        key = (msg.frame, msg.t_capture_ns)
        row = rows.get(key)
        if row is None:
            row = rows[key] = len(row_frames)
            row_frames.append(msg.frame)
            row_times.append(msg.t_capture_ns)
        entry = per_subject.get(msg.subject)
        if entry is None:
            entry = per_subject[msg.subject] = (msg.markers, [])
        if msg.markers != entry[0] or (msg.subject, row) in seen:
            skipped += 1
            if msg.markers != entry[0] and msg.subject not in warned:
                warned.add(msg.subject)
                logger.warning("subject %s: the marker list changed at frame %d; recording "
                               "only the first one", msg.subject, msg.frame)
            continue
        seen.add((msg.subject, row))
        entry[1].append((row, msg))
    if not per_subject:
        what = f"subject {subject!r}" if subject is not None else "any subject"
        raise RecordError(f"no labels messages of {what} to record")

    n_rows = len(row_frames)
    frames_in = np.asarray(row_frames, dtype=np.int64)
    times_in = np.asarray(row_times, dtype=np.int64)
    if fill_gaps and n_rows > 1 and not (np.diff(frames_in) > 0).all():
        # Frame numbers that come again (a file replayed in a loop with its own
        # frame numbers): keep each number's last arrival, in frame order.
        order = np.argsort(frames_in, kind="stable")
        last = np.ones(n_rows, dtype=bool)
        last[:-1] = frames_in[order[1:]] != frames_in[order[:-1]]
        keep = order[last]
        if keep.size < n_rows:
            logger.info("frame numbers repeat (%d messages for %d frame numbers); recording "
                        "the last message of each", n_rows, keep.size)
            new_row = np.full(n_rows, -1, dtype=np.intp)
            new_row[keep] = np.arange(keep.size)
            for name, (markers, entries) in per_subject.items():
                kept = [(int(new_row[r]), m) for r, m in entries if new_row[r] >= 0]
                skipped += len(entries) - len(kept)
                per_subject[name] = (markers, kept)
            frames_in, times_in = frames_in[keep], times_in[keep]
            n_rows = keep.size
    placement = np.arange(n_rows)
    n_out = n_rows
    by_frame = False
    if fill_gaps and n_rows > 1 and (np.diff(frames_in) > 0).all():
        span = int(frames_in[-1] - frames_in[0]) + 1
        if span <= _MAX_GAP_FILL_FACTOR * n_rows:
            by_frame = True
            placement = frames_in - frames_in[0]
            n_out = span
        else:
            logger.info("frame numbers span %d frames for %d received; recording in "
                        "arrival order", span, n_rows)
    if rate_hz is None:
        rate_hz = infer_rate_hz(frames=frames_in if by_frame else np.arange(n_rows),
                                t_capture_ns=times_in)
    elif not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz: expected a number > 0, got {rate_hz!r}")

    subjects = list(per_subject)
    if prefix_subject is None:
        prefix_subject = len(subjects) > 1
    col_subjects: list[str] = []
    col_markers: list[str] = []
    offsets: dict[str, int] = {}
    for name in subjects:
        offsets[name] = len(col_markers)
        markers = per_subject[name][0]
        col_subjects.extend([name] * len(markers))
        col_markers.extend(markers)
    n_cols = len(col_markers)
    positions = np.full((n_out, n_cols, 3), np.nan)
    confidence = np.zeros((n_out, n_cols), dtype=np.float32)
    frames_out = np.full(n_out, -1, dtype=np.int64)
    times_out = np.full(n_out, -1, dtype=np.int64)
    frames_out[placement] = frames_in
    times_out[placement] = times_in
    states = [""] * n_out
    for name in subjects:
        markers, entries = per_subject[name]
        lo, hi = offsets[name], offsets[name] + len(markers)
        for row, msg in entries:
            out = placement[row]
            labeled = msg.index >= 0
            pos = np.where(labeled[:, None], msg.positions_mm, np.nan)
            positions[out, lo:hi] = pos
            confidence[out, lo:hi] = np.where(labeled, msg.confidence, 0.0)
            if not states[out]:
                states[out] = msg.state
    # A labeled marker always has a finite position; anything else is missing.
    positions[~np.isfinite(positions).all(axis=2)] = np.nan
    labels = tuple(f"{s}:{m}" if prefix_subject else m
                   for s, m in zip(col_subjects, col_markers))
    return LabelRecording(
        labels=labels,
        subjects=tuple(col_subjects),
        markers=tuple(col_markers),
        positions_mm=positions,
        confidence=confidence,
        frames=frames_out,
        t_capture_ns=times_out,
        states=tuple(states),
        rate_hz=float(rate_hz),
        first_frame=int(frames_in[0]) if by_frame and frames_in[0] >= 0 else 0,
        skipped=skipped,
    )


def write_recording(path: str | os.PathLike, recording: LabelRecording) -> None:
    """Write a recording as a labeled C3D file (points only, mm).

    Parameters
    ----------
    path : str or path-like
    recording : LabelRecording

    Raises
    ------
    kdlabel.replay.c3dio.C3DError
        If the file cannot be written.
    """
    write_new_c3d(path, labels=list(recording.labels), points_mm=recording.positions_mm,
                  rate_hz=recording.rate_hz, first_frame=recording.first_frame)


# ---------------------------------------------------------------------------
# scoring against the truth and live lines (pure)
# ---------------------------------------------------------------------------


@dataclass
class TruthScore:
    """Counts of marker-frames compared with the truth.

    Attributes
    ----------
    correct : int
        Labeled within the tolerance of the true marker.
    wrong : int
        Labeled, but away from the true marker (or the marker is not there).
    missed : int
        The true marker is there (in the truth file) but was not labeled;
        includes samples the replay hid (``--occlude``).
    frames : int
        Labels messages scored.
    """

    correct: int = 0
    wrong: int = 0
    missed: int = 0
    frames: int = 0

    @property
    def total(self) -> int:
        """``correct + wrong + missed``."""
        return self.correct + self.wrong + self.missed

    def add(self, other: TruthScore) -> None:
        """Accumulate ``other`` into this score."""
        self.correct += other.correct
        self.wrong += other.wrong
        self.missed += other.missed
        self.frames += other.frames

    def text(self) -> str:
        """E.g. ``"99.1% correct, 0.2% wrong, 0.7% missed of 12300"``."""
        total = self.total
        if not total:
            return "nothing scored"
        pct = [100.0 * v / total for v in (self.correct, self.wrong, self.missed)]
        return (f"{pct[0]:.1f}% correct, {pct[1]:.1f}% wrong, {pct[2]:.1f}% missed "
                f"of {total}")


class TruthScorer:
    """Scores labels against the labeled trajectories that were replayed.

    Stream frame ``f`` is compared with truth row ``(f - frame_offset) % n_rows``
    (``frame_offset`` 0: replay's default running frame index, ``--loop``
    included; the file's first C3D frame number for ``--c3d-frames``, see
    :meth:`from_c3d`); markers are matched
    by name and a label is correct when it lies within ``tol_mm`` of the
    true position.  Frames in state ``calibrating`` are not scored.

    Parameters
    ----------
    names : sequence of str, length n_markers
        Marker names of the truth columns (without subject prefix).
    points_mm : array-like of shape (n_rows, n_markers, 3)
        True positions, mm, NaN where missing.
    tol_mm : float, default=DEFAULT_TRUTH_TOL_MM
        Largest distance of a correct label, mm (> 0).
    frame_offset : int, default=0
        The stream's frame number of truth row 0.
    """

    def __init__(self, *, names: Sequence[str], points_mm: Any,
                 tol_mm: float = DEFAULT_TRUTH_TOL_MM, frame_offset: int = 0) -> None:
        points = np.asarray(points_mm, dtype=np.float64)
        if points.ndim != 3 or points.shape[2] != 3 or points.shape[0] < 1:
            raise ValueError("points_mm: expected shape (n_rows >= 1, n_markers, 3), got "
                             f"{points.shape}")
        if len(names) != points.shape[1]:
            raise ValueError(f"names: expected {points.shape[1]} names, got {len(names)}")
        if not (isinstance(tol_mm, (int, float)) and math.isfinite(tol_mm) and tol_mm > 0):
            raise ValueError(f"tol_mm: expected a number > 0, got {tol_mm!r}")
        if isinstance(frame_offset, bool) or not isinstance(frame_offset, (int, np.integer)):
            raise ValueError(f"frame_offset: expected an integer, got {frame_offset!r}")
        self.points_mm = points
        self.tol_mm = float(tol_mm)
        self.frame_offset = int(frame_offset)
        self._column: dict[str, int] = {}
        for i, name in enumerate(names):
            self._column.setdefault(str(name), i)
        self._maps: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def from_c3d(cls, path: str | os.PathLike, *, first: int | None = None,
                 last: int | None = None, tol_mm: float = DEFAULT_TRUTH_TOL_MM,
                 c3d_frames: bool = False) -> TruthScorer:
        """Truth from the labeled C3D file that was replayed.

        Parameters
        ----------
        path : str or path-like
        first, last : int or None, default=None
            The frames that were replayed (``kdlabel replay --first/--last``),
            0-based positions in the file, inclusive.
        tol_mm : float, default=DEFAULT_TRUTH_TOL_MM
        c3d_frames : bool, default=False
            The stream's frame numbers are the file's own (``kdlabel replay
            --c3d-frames``: 0-based like
            :attr:`~kdlabel.replay.c3dio.C3DTrial.first_frame`) instead of a
            running index from 0.

        Raises
        ------
        kdlabel.replay.c3dio.C3DReadError
            If the file cannot be read.
        ValueError
            If ``first``/``last`` are outside the file.
        """
        trial = read_c3d(path)
        n = trial.n_frames
        first = 0 if first is None else int(first)
        last = n - 1 if last is None else int(last)
        if not 0 <= first <= last < n:
            raise ValueError(f"{trial.path}: frames {first}..{last} requested, expected "
                             f"0 <= first <= last <= {n - 1}")
        return cls(names=trial.names, points_mm=trial.points_mm[first:last + 1], tol_mm=tol_mm,
                   frame_offset=trial.first_frame + first if c3d_frames else 0)

    def _map(self, markers: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        cached = self._maps.get(markers)
        if cached is None:
            cols = np.array([self._column.get(m, -1) for m in markers], dtype=np.intp)
            cached = self._maps[markers] = (np.flatnonzero(cols >= 0), cols[cols >= 0])
        return cached

    def score(self, msg: LabelsOut) -> TruthScore:
        """Score one labels message (an empty score while calibrating)."""
        if msg.state == "calibrating":
            return TruthScore()
        model_idx, truth_cols = self._map(msg.markers)
        true = self.points_mm[(msg.frame - self.frame_offset) % self.points_mm.shape[0], truth_cols]
        got = msg.positions_mm[model_idx].astype(np.float64)
        labeled = (msg.index[model_idx] >= 0) & np.isfinite(got).all(axis=1)
        present = np.isfinite(true).all(axis=1)
        dist = np.linalg.norm(got - true, axis=1)
        close = labeled & present & (dist <= self.tol_mm)
        return TruthScore(
            correct=int(close.sum()),
            wrong=int((labeled & ~close).sum()),
            missed=int((present & ~labeled).sum()),
            frames=1,
        )


@dataclass
class _Window:
    messages: int = 0
    labeled: int = 0
    markers: int = 0
    conf_sum: float = 0.0
    daemon_ns: int = 0
    capture_ns: int = 0
    score: TruthScore = field(default_factory=TruthScore)


class LiveSummary:
    """Accumulates labels messages into compact live lines (pure bookkeeping).

    Parameters
    ----------
    truth : TruthScorer or None, default=None
        Also score the labels (shown as ``truth 99.1%``).

    Attributes
    ----------
    n_messages : int
        Messages added in total.
    score : TruthScore
        Total score against the truth (zeros without one).
    """

    def __init__(self, *, truth: TruthScorer | None = None) -> None:
        self.truth = truth
        self.n_messages = 0
        self.score = TruthScore()
        self._windows: dict[str, _Window] = {}
        self._last: dict[str, LabelsOut] = {}

    def add(self, msg: LabelsOut) -> None:
        """Count one labels message."""
        w = self._windows.get(msg.subject)
        if w is None:
            w = self._windows[msg.subject] = _Window()
        labeled = msg.index >= 0
        n_labeled = int(labeled.sum())
        w.messages += 1
        w.labeled += n_labeled
        w.markers += len(msg.markers)
        if n_labeled:
            w.conf_sum += float(msg.confidence[labeled].sum())
        w.daemon_ns += msg.t_published_ns - msg.t_received_ns
        w.capture_ns += msg.t_published_ns - msg.t_capture_ns
        if self.truth is not None:
            s = self.truth.score(msg)
            w.score.add(s)
            self.score.add(s)
        self._last[msg.subject] = msg
        self.n_messages += 1

    def lines(self, *, interval_s: float) -> list[str]:
        """One line per subject for the messages since the last call, then reset.

        Parameters
        ----------
        interval_s : float
            Seconds the window covered (for the message rate).

        Returns
        -------
        list of str
            E.g. ``"bob labeling cal c1 | frame 1234 | 120/s | labeled 40.8/41 |
            conf 0.97 | daemon 0.35 ms | capture->pub 1.20 ms"``; empty when
            nothing arrived.
        """
        out = []
        for subject, w in self._windows.items():
            if not w.messages:
                continue
            last = self._last[subject]
            n = w.messages
            conf = w.conf_sum / w.labeled if w.labeled else 0.0
            text = (f"{subject} {last.state} cal {last.calibration or '-'} | "
                    f"frame {last.frame} | {n / max(interval_s, 1e-9):.0f}/s | "
                    f"labeled {w.labeled / n:.1f}/{w.markers / n:.0f} | conf {conf:.2f} | "
                    f"daemon {w.daemon_ns / n / 1e6:.2f} ms | "
                    f"capture->pub {w.capture_ns / n / 1e6:.2f} ms")
            if self.truth is not None and w.score.total:
                text += f" | truth {100.0 * w.score.correct / w.score.total:.1f}%"
            out.append(text)
        self._windows = {s: _Window() for s in self._windows}
        return out


def format_status(status: Status) -> str:
    """One line for a status message."""
    cal = status.calibration
    text = (f"status {status.subject} {status.state} | in {status.frames_in} "
            f"out {status.frames_out} dropped {status.frames_dropped} "
            f"bad {status.bad_messages_total} | calibration "
            f"{status.calibration_id or f'{100.0 * cal.fraction:.0f}%'}")
    if status.drift_events:
        last = status.drift_events[-1]
        text += (f" | {len(status.drift_events)} drift events, last {last.kind} "
                 f"{last.segment} at frame {last.frame}")
    return text


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------








def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the flags of ``kdlabel listen`` to ``parser``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        E.g. the ``listen`` sub-parser of the ``kdlabel`` command.
    """
    parser.add_argument("--connect", metavar="ENDPOINT", default=DEFAULT_ENDPOINT,
                        help=f"the daemon's output (default: {DEFAULT_ENDPOINT})")
    parser.add_argument("--subject", metavar="NAME",
                        help="only this subject's labels (default: every subject)")
    parser.add_argument("--status", action="store_true", help="also show status messages")
    parser.add_argument("-o", "--output", metavar="OUT.c3d",
                        help="record the labels to a labeled C3D file when the stream ends")
    parser.add_argument("--rate-hz", type=positive, metavar="HZ",
                        help="rate of the recorded file (default: from the t_capture_ns "
                        "deltas)")
    parser.add_argument("--count", type=int_at_least(1), metavar="N",
                        help="stop after N labels messages")
    parser.add_argument("--timeout-s", type=positive, metavar="T",
                        help="stop after T seconds without a labels message")
    parser.add_argument("--interval-s", type=positive, default=1.0, metavar="S",
                        help="seconds between live lines (default: 1)")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no live lines, only the final summary")
    truth = parser.add_argument_group("scoring against the replayed file")
    truth.add_argument("--truth", metavar="IN.c3d",
                       help="the labeled C3D file that kdlabel replay sends: score the labels "
                       "(stream frame k = file frame k, replay's default numbering)")
    truth.add_argument("--c3d-frames", action="store_true",
                       help="the stream's frame numbers are the file's (replay --c3d-frames)")
    truth.add_argument("--truth-first", type=int_at_least(0), metavar="N",
                       help="replay's --first, if it was given")
    truth.add_argument("--truth-last", type=int_at_least(0), metavar="M",
                       help="replay's --last, if it was given")
    truth.add_argument("--truth-tol-mm", type=positive, default=DEFAULT_TRUTH_TOL_MM,
                       metavar="MM", help="largest distance of a correct label "
                       f"(default: {DEFAULT_TRUTH_TOL_MM:g})")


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


async def _run_listen(args: argparse.Namespace, summary: LiveSummary) -> ListenResult:
    stop = asyncio.Event()
    interval_s = float(args.interval_s)
    next_line = [time.monotonic() + interval_s]
    window_start = [time.monotonic()]

    def on_labels(msg: LabelsOut) -> None:
        summary.add(msg)
        now = time.monotonic()
        if now >= next_line[0]:
            lines = summary.lines(interval_s=now - window_start[0])
            window_start[0] = now
            next_line[0] = now + interval_s
            if not args.quiet:
                for line in lines:
                    print(line, flush=True)

    def on_status(status: Status) -> None:
        if not args.quiet:
            print(format_status(status), flush=True)

    with stop_on_signals(stop):
        async with Listener(endpoint=args.connect, subject=args.subject, status=args.status,
                            keep=args.output is not None, on_labels=on_labels,
                            on_status=on_status) as listener:
            return await listener.run(count=args.count, timeout_s=args.timeout_s, stop=stop)


def run(args: argparse.Namespace) -> int:
    """Run ``kdlabel listen`` with parsed arguments.

    Parameters
    ----------
    args : argparse.Namespace
        From a parser set up by :func:`add_arguments`.

    Returns
    -------
    exit_status : int
        0 after the stream ended (``--count``, ``--timeout-s``, SIGINT or
        SIGTERM) and the recording, if any, was written; 2 for invalid
        arguments (bad subject, unreadable ``--truth`` file, no folder for
        ``-o``); 1 when the endpoint cannot be used or nothing could be
        recorded.  Errors are one line on stderr.
    """
    try:
        if args.subject is not None:
            check_subject(args.subject)
        truth = None
        if args.truth is not None:
            truth = TruthScorer.from_c3d(args.truth, first=args.truth_first,
                                         last=args.truth_last, tol_mm=args.truth_tol_mm,
                                         c3d_frames=args.c3d_frames)
        if args.output is not None:
            folder = os.path.dirname(os.path.abspath(args.output))
            if not os.path.isdir(folder):
                raise ValueError(f"-o {args.output}: no folder {folder}")
    except (ProtocolError, C3DError, ValueError) as exc:
        _fail(exc)
        return 2
    summary = LiveSummary(truth=truth)
    try:
        result = asyncio.run(_run_listen(args, summary))
    except ListenError as exc:
        _fail(exc)
        return 1
    except KeyboardInterrupt:
        _fail("interrupted")
        return 1
    end = {"count": f"{args.count} messages", "timeout": f"{args.timeout_s:g} s of silence",
           "stopped": "interrupted"}.get(result.end, result.end)
    text = (f"{_PROG}: received {result.n_labels} labels messages in "
            f"{result.duration_s:.1f} s ({end})")
    if result.bad_messages:
        text += f", {result.bad_messages} undecodable"
    if truth is not None:
        text += f"; truth: {summary.score.text()}"
    print(text, flush=True)
    if args.output is not None:
        try:
            recording = record_labels(result.labels, subject=args.subject,
                                      rate_hz=args.rate_hz)
            write_recording(args.output, recording)
        except (RecordError, C3DError) as exc:
            _fail(f"{args.output}: nothing written: {exc}")
            return 1
        print(f"{_PROG}: wrote {args.output}: {recording.n_frames} frames, "
              f"{len(recording.labels)} markers at {recording.rate_hz:.6g} Hz", flush=True)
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
        description="Show, record and score the labels kdlabel daemon publishes.")
    add_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    _configure_logging()
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
