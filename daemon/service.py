"""The asyncio labeling daemon: sockets, tasks and bookkeeping around a labeler.

:func:`serve` (or :class:`LabelingService` when the caller also wants to
trigger reloads, as the CLI does on SIGHUP) runs, on one event loop:

``kdlabel-frames``
    receives frames messages on a SUB socket, decodes them
    (:func:`~kdlabel.daemon.protocol.decode_frame`), pushes them through the
    labeler and publishes exactly one labels message per valid frame on the
    PUB socket, without ever blocking on a slow subscriber.
``kdlabel-status``
    publishes a status message every ``status_interval_s``.
``kdlabel-control``
    answers control requests (``status``, ``recalibrate``, ``reload``) on
    the REP socket; every request gets one reply.
``kdlabel-watchdog``
    pings the systemd watchdog at half its interval (only when systemd
    asked for it, ``WATCHDOG_USEC``).

plus short-lived tasks: ``kdlabel-load-model`` (builds the labeler in a
worker thread at start-up), ``kdlabel-save-calibration`` /
``kdlabel-remove-calibration`` (write the labeler's calibration to
``state_dir`` in a worker thread when a calibration completes, remove it on
``recalibrate``) and ``kdlabel-reload`` (started by
:meth:`LabelingService.request_reload`).  Every one of them is cancelled or
awaited before :meth:`LabelingService.run` returns.

Nothing here installs signal handlers or configures logging; that is the
CLI's job (:mod:`kdlabel.daemon.daemon_cli`).  Protocol encoding and
decoding live in :mod:`kdlabel.daemon.protocol`; this module only moves the
bytes.

Delivery
--------
The PUB socket has ``ZMQ_XPUB_NODROP`` set and every send is non-blocking:
when a subscriber's queue is full (``sndhwm`` messages) the send fails with
``zmq.Again``, the labels message is not sent to anyone and the frame is
counted in ``frames_dropped`` instead of ``frames_out``.  So the daemon never
blocks on a slow subscriber and no drop is silent, but one stuck subscriber
makes every subscriber miss those frames.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import multiprocessing
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from pathlib import Path
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Protocol

import numpy as np
import zmq
import zmq.asyncio

from . import sdnotify
from .config import ConfigError, DaemonConfig
from .protocol import (
    FRAMES_TOPIC,
    REASONS,
    STATES,
    CalibrationProgress,
    DriftEvent,
    LabelsEncoder,
    ProtocolError,
    Status,
    decode_frame,
    decode_request,
    encode_reply,
    encode_status,
    error_reply,
)

__all__ = [
    "COUNTED_REASONS",
    "RESTART_FIELDS",
    "DaemonError",
    "LabelerLike",
    "LabelerLoadError",
    "LabelingService",
    "ReloadError",
    "default_labeler_factory",
    "send_nowait",
    "serve",
    "state_path",
    "write_text_atomic",
]

logger = logging.getLogger(__name__)

COUNTED_REASONS = (*REASONS, "labeler_error")
"""Keys of the status's ``bad_messages``: the protocol's reasons plus
``labeler_error`` (a valid frame on which the labeler raised; it is still
answered, with every marker unlabeled)."""

RESTART_FIELDS = ("input", "input_bind", "output", "control", "rcvhwm", "sndhwm")
"""Settings a reload cannot apply (they need new sockets): a reload that
changes them keeps the running values and says so."""

_BATCH = 64  # frames handled back to back before yielding to the event loop
_WARN_INTERVAL_S = 10.0  # at most one labeler warning per this many seconds
_MAX_DRIFT_EVENTS = 100  # drift events carried in a status
_IO_DRAIN_TIMEOUT_S = 10.0  # how long shutdown waits for calibration writes
_PROGRESS_KEYS = ("frames", "needed_frames", "fraction", "motion_ok")


class DaemonError(Exception):
    """The daemon cannot start or had to stop (a socket cannot be bound, a task died).

    Parameters
    ----------
    message : str
        What failed, with the endpoint, file or task concerned.
    """


class LabelerLoadError(DaemonError):
    """The model cannot be loaded or the labeler cannot be built from it.

    Raised by :func:`serve` at start-up (the CLI exits with status 2) and by
    :func:`default_labeler_factory`.
    """


class ReloadError(DaemonError):
    """A reload failed (bad configuration file or model); the daemon goes on unchanged."""


class LabelerLike(Protocol):
    """What the daemon needs of a labeler (``kdlabel.engine.live.LiveLabeler``)."""

    markers: Sequence[str]
    state: str
    calibration_id: str

    def push(
        self,
        points_mm: np.ndarray,
        *,
        ids: np.ndarray | None = None,
        t_capture_ns: int | None = None,
    ) -> Any: ...

    def progress(self) -> Mapping[str, Any]: ...

    def drift_events(self) -> Sequence[Mapping[str, Any]]: ...

    def recalibrate(self) -> None: ...

    def state_dict(self) -> Mapping[str, Any]: ...


LabelerFactory = Callable[..., LabelerLike]
"""``factory(config)`` builds a fresh labeler; ``factory(config, state=data)``
resumes one from a saved :meth:`state_dict` and raises (``ValueError``) when
``data`` does not fit the model."""


def default_labeler_factory(
    config: DaemonConfig, *, state: Mapping[str, Any] | None = None
) -> LabelerLike:
    """Build the real labeler for ``config``: load the model, make a ``LiveLabeler``.

    Parameters
    ----------
    config : DaemonConfig
        Uses ``model``, ``calibration_min_s``, ``calibration_max_s`` and
        ``drift_threshold_mm``.
    state : mapping or None, default=None
        A saved ``state_dict()``: resume from it instead of calibrating.

    Returns
    -------
    kdlabel.engine.live.LiveLabeler

    Raises
    ------
    LabelerLoadError
        If the engine is not installed or the model cannot be loaded.
    ValueError
        If ``state`` does not fit the model (from ``from_state_dict``).
    """
    try:
        from kdlabel.engine.live import LiveLabeler
        from kdlabel.replay.modelio import ModelError, load_model
    except ImportError as exc:
        raise LabelerLoadError(f"the labeling engine is not available: {exc}") from exc
    try:
        template = load_model(config.model)
    except (ModelError, OSError) as exc:
        raise LabelerLoadError(f"model {config.model!r}: {exc}") from exc
    kwargs: dict[str, Any] = dict(
        calibration_max_s=config.calibration_max_s,
        calibration_min_s=config.calibration_min_s,
        drift_threshold_mm=config.drift_threshold_mm,
        defer_checks=True,  # run by _handle_frame after publishing
    )
    if config.worker_process:
        kwargs["executor"] = worker_pool()
    if state is None:
        return LiveLabeler(template, **kwargs)
    return LiveLabeler.from_state_dict(template, state, **kwargs)


_pool_lock = threading.Lock()
_pool: ProcessPoolExecutor | None = None


def _warm_worker() -> bool:
    """Runs first in a new worker process: import the engine before a calibration needs it."""
    import kdlabel.engine.live  # noqa: F401

    return True


def worker_pool() -> ProcessPoolExecutor:
    """The process-wide worker process for calibrations and refits (``worker_process``).

    Started on first use (``spawn``: a fresh interpreter, safe beside ZeroMQ's
    threads), with one job queued that imports the engine; shared by every
    labeler of this process (reloads included).  A worker that dies breaks the
    pool: the labeler then runs its jobs in threads, and the next call here
    starts a new pool.  :func:`shutdown_worker_pool` stops it.

    Returns
    -------
    concurrent.futures.ProcessPoolExecutor
    """
    global _pool
    with _pool_lock:
        if _pool is None or getattr(_pool, "_broken", False):
            _pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
            _pool.submit(_warm_worker)
        return _pool


def shutdown_worker_pool() -> None:
    """Stop the worker process, abandoning queued and running jobs (at exit)."""
    global _pool
    with _pool_lock:
        pool, _pool = _pool, None
    if pool is None:
        return
    processes = list(getattr(pool, "_processes", {}).values())  # to stop a running job now
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        with contextlib.suppress(Exception):
            proc.terminate()
    for proc in processes:
        with contextlib.suppress(Exception):
            proc.join(timeout=5.0)


def state_path(config: DaemonConfig) -> Path:
    """Where the calibration of ``config.subject`` is kept.

    Returns
    -------
    pathlib.Path
        ``<state_dir>/<subject>.calibration.json``.

    Raises
    ------
    ValueError
        If ``config.state_dir`` is None (nothing is kept).
    """
    if config.state_dir is None:
        raise ValueError("state_dir: expected a directory, got None (calibrations are not kept)")
    return Path(config.state_dir) / f"{config.subject}.calibration.json"


def write_text_atomic(path: Path, text: str) -> None:
    """Replace ``path`` by a file holding ``text``, atomically.

    Writes a temporary file in the same directory, flushes it to disk and
    renames it over ``path`` (``os.replace``), so a reader (or a restart after
    a crash) sees either the old file or the new one, never a partial one.
    The directory is created when missing.

    Parameters
    ----------
    path : pathlib.Path
    text : str
        Written as UTF-8.

    Raises
    ------
    OSError
        If the directory or the file cannot be written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename durable (best effort)
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def send_nowait(sock: zmq.Socket, parts: Sequence[bytes]) -> bool:
    """Send a multipart message without blocking.

    Parameters
    ----------
    sock : zmq.Socket
        A synchronous socket (or anything with ``send_multipart(parts,
        flags)`` that raises ``zmq.Again`` when it would block).
    parts : sequence of bytes

    Returns
    -------
    sent : bool
        False when the socket would have blocked (``zmq.Again``): nothing was
        sent.  Other ZeroMQ errors propagate.
    """
    try:
        sock.send_multipart(parts, flags=zmq.NOBLOCK)
    except zmq.Again:
        return False
    return True


class _RateLimitedWarning:
    """Logs a warning at most once per ``interval_s``, counting what it suppressed."""

    __slots__ = ("_next_s", "_suppressed", "interval_s")

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._next_s = float("-inf")
        self._suppressed = 0

    def __call__(self, message: str, *args: Any, exc_info: Any = None) -> None:
        now = time.monotonic()
        if now < self._next_s:
            self._suppressed += 1
            return
        if self._suppressed:
            message += " (and %d more like it in the last %.0f s)"
            args = (*args, self._suppressed, self.interval_s)
        self._suppressed = 0
        self._next_s = now + self.interval_s
        logger.warning(message, *args, exc_info=exc_info)


class _Generation:
    """Everything the hot path needs that a reload swaps at once."""

    __slots__ = (
        "config",
        "encoder",
        "labeler",
        "last_calibration_id",
        "max_points",
        "none_confidence",
        "none_index",
        "none_positions_mm",
        "state_path",
    )

    def __init__(self, config: DaemonConfig, labeler: LabelerLike) -> None:
        markers = tuple(labeler.markers)
        m = len(markers)
        self.config = config
        self.labeler = labeler
        self.encoder = LabelsEncoder(subject=config.subject, markers=markers)
        self.max_points = config.max_points
        self.state_path = state_path(config) if config.state_dir is not None else None
        self.last_calibration_id = _calibration_id(labeler)
        # "Nothing labeled", published when the labeler fails on a frame.
        self.none_positions_mm = np.full((m, 3), np.nan, dtype=np.float32)
        self.none_index = np.full(m, -1, dtype=np.int32)
        self.none_confidence = np.zeros(m, dtype=np.float32)
        for arr in (self.none_positions_mm, self.none_index, self.none_confidence):
            arr.setflags(write=False)


def _calibration_id(labeler: LabelerLike) -> str:
    try:
        value = labeler.calibration_id
    except Exception:
        return ""
    return value if isinstance(value, str) else ""


def _labeler_state(labeler: LabelerLike) -> str:
    try:
        state = labeler.state
    except Exception:
        return "calibrating"
    return state if state in STATES else "calibrating"


async def _wait_forever() -> None:
    await asyncio.get_running_loop().create_future()


async def _await(awaitable: Awaitable[Any]) -> Any:
    return await awaitable


class LabelingService:
    """One labeling daemon: a labeler between a SUB, a PUB and a REP socket.

    Parameters
    ----------
    config : DaemonConfig
        Endpoints, subject, model and limits.
    labeler_factory : callable or None, default=None
        ``factory(config)`` returns a new labeler (see :class:`LabelerLike`);
        ``factory(config, state=data)`` resumes one from a saved
        ``state_dict()`` and raises when it does not fit.  Called in a worker
        thread.  None uses :func:`default_labeler_factory`.
    config_loader : callable or None, default=None
        ``config_loader()`` returns a fresh :class:`DaemonConfig` (re-reading
        the configuration file) on reload; it may raise
        :class:`~kdlabel.daemon.config.ConfigError`.  None reloads only the
        model, with the current configuration.
    on_reload : callable or None, default=None
        ``on_reload(config)`` is called after a successful reload with the new
        configuration (the CLI applies ``log_level`` there).
    context : zmq.asyncio.Context or None, default=None
        Context for the sockets; None creates one and terminates it on exit.

    Attributes
    ----------
    started : asyncio.Event
        Set once every socket is bound and the tasks run.

    Notes
    -----
    One :meth:`run` per instance.  All methods must be called from the
    event loop thread.
    """

    def __init__(
        self,
        config: DaemonConfig,
        *,
        labeler_factory: LabelerFactory | None = None,
        config_loader: Callable[[], DaemonConfig] | None = None,
        on_reload: Callable[[DaemonConfig], None] | None = None,
        context: zmq.asyncio.Context | None = None,
    ) -> None:
        if not isinstance(config, DaemonConfig):
            raise TypeError(f"config: expected a DaemonConfig, got {type(config).__name__}")
        if context is not None and not isinstance(context, zmq.asyncio.Context):
            raise TypeError(
                f"context: expected a zmq.asyncio.Context, got {type(context).__name__}"
            )
        self._initial_config = config
        self._factory = labeler_factory
        self._config_loader = config_loader
        self._on_reload = on_reload
        self._context = context
        self.started = asyncio.Event()
        self._ran = False
        self._gen: _Generation | None = None
        self._endpoints: dict[str, str] = {}
        self._sockets: list[zmq.asyncio.Socket] = []
        self._sub: zmq.asyncio.Socket | None = None
        self._pub: zmq.asyncio.Socket | None = None
        self._rep: zmq.asyncio.Socket | None = None
        self._pub_sync: zmq.Socket | None = None
        self._sub_sync: zmq.Socket | None = None
        self._notifier = sdnotify.Notifier(None)
        self._frames_in = 0
        self._frames_out = 0
        self._frames_dropped = 0
        self._bad = dict.fromkeys(COUNTED_REASONS, 0)
        self._warn_labeler = _RateLimitedWarning(_WARN_INTERVAL_S)
        self._warn_status = _RateLimitedWarning(_WARN_INTERVAL_S)
        self._warn_notify = _RateLimitedWarning(_WARN_INTERVAL_S)
        self._io_tasks: set[asyncio.Task] = set()
        self._reload_tasks: set[asyncio.Task] = set()
        self._io_lock = asyncio.Lock()
        self._reload_lock = asyncio.Lock()
        self._reported_state: tuple[Any, ...] = ()

    # ------------------------------------------------------------------ info

    @property
    def config(self) -> DaemonConfig:
        """The configuration in effect (changes on reload, except :data:`RESTART_FIELDS`)."""
        return self._gen.config if self._gen is not None else self._initial_config

    @property
    def labeler(self) -> LabelerLike:
        """The labeler in use.

        Raises
        ------
        DaemonError
            Before start-up has built it.
        """
        if self._gen is None:
            raise DaemonError("no labeler yet: the service has not started")
        return self._gen.labeler

    @property
    def endpoints(self) -> Mapping[str, str]:
        """Endpoints actually bound or connected: ``input``, ``output``, ``control``.

        With a ``*`` port in the configuration these name the port the system
        chose.

        Raises
        ------
        DaemonError
            Before the sockets are set up.
        """
        if not self._endpoints:
            raise DaemonError("no endpoints yet: the service has not started")
        return dict(self._endpoints)

    def status(self) -> Status:
        """The current status, as published on ``status`` and answered to ``{"cmd": "status"}``.

        Returns
        -------
        Status
            Counters, the labeler's state, calibration progress and recent
            drift events.  Values the labeler reports that do not follow the
            protocol are left out (and logged, rate-limited).

        Raises
        ------
        DaemonError
            Before the labeler is built.
        """
        labeler = self.labeler
        try:
            raw = labeler.progress()
            values = {k: raw[k] for k in _PROGRESS_KEYS}
            values["fraction"] = min(1.0, max(0.0, float(values["fraction"])))
            progress = CalibrationProgress(**values)
        except Exception as exc:
            self._warn_status("labeler progress() is unusable, reporting none: %r", exc)
            progress = CalibrationProgress()
        events: list[DriftEvent] = []
        try:
            raw_events = list(labeler.drift_events())[-_MAX_DRIFT_EVENTS:]
        except Exception as exc:
            self._warn_status("labeler drift_events() failed, reporting none: %r", exc)
            raw_events = []
        for ev in raw_events:
            try:
                events.append(DriftEvent.from_dict(ev))
            except ProtocolError as exc:
                self._warn_status("dropping a malformed drift event from the status: %s", exc)
        return Status(
            state=_labeler_state(labeler),
            subject=self._gen.config.subject,
            t_status_ns=time.time_ns(),
            frames_in=self._frames_in,
            frames_out=self._frames_out,
            frames_dropped=self._frames_dropped,
            bad_messages={k: v for k, v in self._bad.items() if v},
            calibration=progress,
            calibration_id=_calibration_id(labeler),
            drift_events=tuple(events),
        )

    # -------------------------------------------------------------- commands

    def recalibrate(self) -> None:
        """Drop the current calibration and start a new calibration window.

        The saved calibration of the subject (if any) is removed too, so a
        restart during the new window does not resume the dropped one.

        Raises
        ------
        DaemonError
            If the labeler fails to recalibrate (or there is none yet).
        """
        gen = self._gen
        if gen is None:
            raise DaemonError("cannot recalibrate: the service has not started")
        try:
            gen.labeler.recalibrate()
        except Exception as exc:
            raise DaemonError(f"recalibrate failed: {exc!r}") from exc
        logger.info("recalibrating subject %s on request", gen.config.subject)
        gen.last_calibration_id = _calibration_id(gen.labeler)
        if gen.state_path is not None:
            self._spawn_io(self._remove_state(gen.state_path), "kdlabel-remove-calibration")

    async def reload(self) -> tuple[str, ...]:
        """Re-read the configuration and the model; swap in the new labeler if both load.

        The new labeler resumes the subject's saved calibration when it fits,
        else it calibrates afresh.  Frames keep flowing to the old labeler
        while the new one loads (in a worker thread).

        Returns
        -------
        restart_required : tuple of str
            Settings from :data:`RESTART_FIELDS` that changed in the file but
            keep their running values until a restart.

        Raises
        ------
        ReloadError
            If the configuration or the model cannot be loaded; the running
            configuration and labeler are kept.
        """
        if self._gen is None:
            raise ReloadError("cannot reload: the service has not started")
        async with self._reload_lock:
            self._notify("RELOADING=1", f"MONOTONIC_USEC={time.monotonic_ns() // 1000}")
            try:
                return await self._reload_locked()
            finally:
                self._notify("READY=1")

    async def _reload_locked(self) -> tuple[str, ...]:
        old = self._gen.config
        new = old
        if self._config_loader is not None:
            try:
                new = await asyncio.to_thread(self._config_loader)
            except ConfigError as exc:
                raise ReloadError(f"reload: {exc}") from exc
            except Exception as exc:
                raise ReloadError(f"reload: cannot load the configuration: {exc!r}") from exc
            if not isinstance(new, DaemonConfig):
                raise ReloadError(
                    f"reload: config_loader returned {type(new).__name__}, expected DaemonConfig"
                )
        restart = tuple(k for k in RESTART_FIELDS if getattr(new, k) != getattr(old, k))
        if restart:
            try:
                new = new.replace(**{k: getattr(old, k) for k in restart})
            except ConfigError as exc:
                raise ReloadError(f"reload: {exc}") from exc
        try:
            labeler, _ = await asyncio.to_thread(self._build_labeler, new)
            gen = _Generation(new, labeler)
        except (LabelerLoadError, ProtocolError) as exc:
            raise ReloadError(f"reload: {exc}") from exc
        self._gen = gen
        if restart:
            logger.warning(
                "reload: %s changed in the configuration; restart the daemon to apply",
                ", ".join(restart),
            )
        logger.info(
            "reloaded: model %s, subject %s, %d markers, state %s",
            new.model,
            new.subject,
            len(gen.encoder.markers),
            _labeler_state(labeler),
        )
        if self._on_reload is not None:
            try:
                self._on_reload(new)
            except Exception:
                logger.warning("on_reload hook failed", exc_info=True)
        return restart

    def request_reload(self) -> None:
        """Start a reload in the background (for a SIGHUP handler); its outcome is logged.

        Does nothing (but log) when the service is not running.
        """
        if self._gen is None or not self.started.is_set():
            logger.warning("reload requested before the daemon is ready; ignored")
            return
        task = asyncio.get_running_loop().create_task(self._reload_logged(), name="kdlabel-reload")
        self._reload_tasks.add(task)
        task.add_done_callback(self._reload_tasks.discard)

    async def _reload_logged(self) -> None:
        try:
            await self.reload()
        except ReloadError as exc:
            logger.error("%s; keeping the running configuration and model", exc)

    # ------------------------------------------------------------------- run

    async def run(self, *, shutdown_trigger: Callable[[], Awaitable[Any]] | None = None) -> None:
        """Run until ``shutdown_trigger()`` completes (or the task is cancelled).

        Parameters
        ----------
        shutdown_trigger : callable returning an awaitable, or None
            E.g. ``asyncio.Event().wait``; when the awaitable completes the
            daemon stops receiving, cancels and awaits its tasks, waits for
            calibration writes, closes its sockets (linger 0) and returns.
            None runs until cancelled.

        Raises
        ------
        LabelerLoadError
            If the labeler cannot be built at start-up.
        DaemonError
            If a socket cannot be bound or connected, or a background task
            died unexpectedly (the original exception is chained).
        """
        if self._ran:
            raise DaemonError("a LabelingService runs once; make a new one")
        self._ran = True
        trigger = shutdown_trigger if shutdown_trigger is not None else _wait_forever
        stop = asyncio.create_task(_await(trigger()), name="kdlabel-shutdown-trigger")
        tasks: list[asyncio.Task] = []
        build: asyncio.Task | None = None
        own_context = self._context is None
        ctx = zmq.asyncio.Context() if own_context else self._context
        try:
            self._notifier = self._make_notifier()
            build = asyncio.create_task(
                asyncio.to_thread(self._build_labeler, self._initial_config),
                name="kdlabel-load-model",
            )
            await asyncio.wait({build, stop}, return_when=asyncio.FIRST_COMPLETED)
            if not build.done():
                build.cancel()
                await asyncio.gather(build, return_exceptions=True)
                logger.info("stopped during start-up")
                return
            labeler, resumed = build.result()
            try:
                self._gen = _Generation(self._initial_config, labeler)
            except ProtocolError as exc:
                raise LabelerLoadError(f"the labeler's marker names are unusable: {exc}") from exc
            self._open_sockets(ctx, self._initial_config)
            tasks.append(asyncio.create_task(self._frames_loop(), name="kdlabel-frames"))
            tasks.append(asyncio.create_task(self._status_loop(), name="kdlabel-status"))
            tasks.append(asyncio.create_task(self._control_loop(), name="kdlabel-control"))
            watchdog_s = self._watchdog_interval_s()
            if watchdog_s is not None:
                tasks.append(
                    asyncio.create_task(
                        self._watchdog_loop(watchdog_s / 2), name="kdlabel-watchdog"
                    )
                )
            self._log_started(resumed)
            self._reported_state = self._state_key()
            self.started.set()
            self._notify("READY=1", f"STATUS={self._status_line()}")
            done, _ = await asyncio.wait({stop, *tasks}, return_when=asyncio.FIRST_COMPLETED)
            if stop in done:
                stop.result()  # a trigger that raised is re-raised after the clean-up
                logger.info("shutting down")
            else:
                dead = next(t for t in tasks if t in done)
                exc = None if dead.cancelled() else dead.exception()
                raise DaemonError(f"task {dead.get_name()} stopped unexpectedly: {exc!r}") from exc
        finally:
            if self.started.is_set():
                self._notify("STOPPING=1")
            loading = [build] if build is not None else []
            await self._stop_tasks([stop, *loading, *tasks, *self._reload_tasks])
            await self._drain_io()
            for sock in self._sockets:
                sock.close(linger=0)
            self._sockets.clear()
            self._sub = self._pub = self._rep = None
            self._pub_sync = self._sub_sync = None
            if own_context:
                ctx.term()
            self._notifier.close()

    @staticmethod
    async def _stop_tasks(tasks: Sequence[asyncio.Future]) -> None:
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)

    async def _drain_io(self) -> None:
        pending = set(self._io_tasks)
        if not pending:
            return
        _, late = await asyncio.wait(pending, timeout=_IO_DRAIN_TIMEOUT_S)
        if late:
            logger.warning("calibration file writes still running at exit; abandoning them")
            await self._stop_tasks(list(late))

    def _make_notifier(self) -> sdnotify.Notifier:
        try:
            return sdnotify.Notifier.from_environ()
        except sdnotify.SdNotifyError as exc:
            logger.warning("systemd notifications disabled: %s", exc)
            return sdnotify.Notifier(None)

    def _watchdog_interval_s(self) -> float | None:
        if not self._notifier.enabled:
            return None
        try:
            return sdnotify.watchdog_interval_s()
        except ValueError as exc:
            logger.warning("systemd watchdog not pinged: %s", exc)
            return None

    def _notify(self, *assignments: str) -> None:
        if not self._notifier.enabled:
            return
        try:
            self._notifier.notify(*assignments)
        except (sdnotify.SdNotifyError, ValueError) as exc:
            self._warn_notify("systemd notification failed: %s", exc)

    def _status_line(self) -> str:
        gen = self._gen
        state = _labeler_state(gen.labeler)
        cid = _calibration_id(gen.labeler)
        text = f"{state}: subject {gen.config.subject}, model {gen.config.model}"
        return f"{text}, calibration {cid}" if cid else text

    def _log_started(self, resumed: bool) -> None:
        gen = self._gen
        logger.info(
            "kdlabel daemon ready: subject %s, model %s (%d markers), %s; "
            "input %s (%s), output %s, control %s",
            gen.config.subject,
            gen.config.model,
            len(gen.encoder.markers),
            "resumed calibration " + gen.last_calibration_id if resumed else "calibrating",
            self._endpoints["input"],
            "bound" if gen.config.input_bind else "connected",
            self._endpoints["output"],
            self._endpoints["control"],
        )

    # ------------------------------------------------------------- building

    def _build_labeler(self, config: DaemonConfig) -> tuple[LabelerLike, bool]:
        """Resume from the saved calibration when it fits, else build afresh (worker thread)."""
        factory = self._factory or default_labeler_factory
        if config.state_dir is not None:
            path = state_path(config)
            data: Any = None
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
            except FileNotFoundError:
                pass
            except (OSError, ValueError) as exc:
                logger.warning(
                    "cannot read saved calibration %s (%s); calibrating afresh", path, exc
                )
            if data is not None:
                try:
                    labeler = factory(config, state=data)
                except Exception as exc:
                    logger.warning(
                        "cannot resume from saved calibration %s (%s); calibrating afresh",
                        path,
                        exc,
                    )
                else:
                    logger.info("resuming from saved calibration %s", path)
                    return labeler, True
        try:
            return factory(config), False
        except LabelerLoadError:
            raise
        except Exception as exc:
            raise LabelerLoadError(f"model {config.model!r}: {exc}") from exc

    def _open_sockets(self, ctx: zmq.asyncio.Context, config: DaemonConfig) -> None:
        def make(kind: int) -> zmq.asyncio.Socket:
            sock = ctx.socket(kind)
            self._sockets.append(sock)
            sock.setsockopt(zmq.LINGER, 0)
            return sock

        def attach(sock: zmq.asyncio.Socket, name: str, endpoint: str, bind: bool) -> None:
            try:
                if bind:
                    sock.bind(endpoint)
                else:
                    sock.connect(endpoint)
            except zmq.ZMQError as exc:
                verb = "bind" if bind else "connect"
                raise DaemonError(
                    f"cannot {verb} the {name} socket to {endpoint!r}: {exc}"
                ) from exc
            last = sock.getsockopt(zmq.LAST_ENDPOINT)
            self._endpoints[name] = last.decode() if bind and last else endpoint

        sub = make(zmq.SUB)
        sub.setsockopt(zmq.RCVHWM, config.rcvhwm)
        sub.setsockopt(zmq.SUBSCRIBE, FRAMES_TOPIC)
        pub = make(zmq.PUB)
        pub.setsockopt(zmq.SNDHWM, config.sndhwm)
        pub.setsockopt(zmq.XPUB_NODROP, 1)  # full queue -> zmq.Again -> counted, not hidden
        rep = make(zmq.REP)
        attach(pub, "output", config.output, True)
        attach(rep, "control", config.control, True)
        attach(sub, "input", config.input, config.input_bind)
        self._sub, self._pub, self._rep = sub, pub, rep
        # Synchronous views of the same sockets for the hot path: no futures.
        self._sub_sync = zmq.Socket.shadow(sub.underlying)
        self._pub_sync = zmq.Socket.shadow(pub.underlying)

    # ------------------------------------------------------------- hot path

    async def _frames_loop(self) -> None:
        sub = self._sub
        sub_sync = self._sub_sync
        handle = self._handle_frame
        time_ns = time.time_ns
        noblock = zmq.NOBLOCK
        again = zmq.Again
        while True:
            parts = await sub.recv_multipart()
            handle(parts, time_ns())
            for _ in range(_BATCH - 1):
                try:
                    parts = sub_sync.recv_multipart(noblock)
                except again:
                    break
                handle(parts, time_ns())
            # A queued message makes the await above return without yielding:
            # yield explicitly so status, control and the watchdog get their turn.
            await asyncio.sleep(0)

    def _handle_frame(self, parts: list[bytes], t_received_ns: int) -> None:
        """Decode, label, publish one frames message (synchronous: the hot path)."""
        gen = self._gen
        try:
            frame = decode_frame(parts, max_points=gen.max_points)
        except ProtocolError as exc:
            self._bad[exc.reason] = self._bad.get(exc.reason, 0) + 1
            logger.debug("dropped a malformed frames message (%s): %s", exc.reason, exc)
            return
        self._frames_in += 1
        labeler = gen.labeler
        try:
            out = labeler.push(frame.points_mm, ids=frame.ids, t_capture_ns=frame.t_capture_ns)
            calibration_id = labeler.calibration_id
            message = gen.encoder.encode(
                frame=frame.frame,
                t_capture_ns=frame.t_capture_ns,
                t_received_ns=t_received_ns,
                state=out.state,
                calibration=calibration_id,
                positions_mm=out.positions_mm,
                index=out.index,
                confidence=out.confidence,
                n_unlabeled=out.n_unlabeled,
            )
        except Exception as exc:
            calibration_id = None
            message = self._unlabeled_message(gen, frame.frame, frame.t_capture_ns, t_received_ns)
            self._bad["labeler_error"] += 1
            self._warn_labeler(
                "labeler failed on frame %d, published it unlabeled: %r",
                frame.frame,
                exc,
                exc_info=exc,
            )
        if send_nowait(self._pub_sync, message):
            self._frames_out += 1
        else:
            self._frames_dropped += 1
        maintain = getattr(labeler, "maintain", None)
        if maintain is not None:
            # Work the labeler deferred past publishing (kept off the frame's latency).
            try:
                maintain()
            except Exception as exc:
                self._bad["labeler_error"] += 1
                self._warn_labeler("labeler maintenance failed after frame %d: %r", frame.frame, exc,
                                   exc_info=exc)
        if calibration_id is not None and calibration_id != gen.last_calibration_id:
            self._calibration_changed(gen, calibration_id)

    def _unlabeled_message(
        self, gen: _Generation, frame: int, t_capture_ns: int, t_received_ns: int
    ) -> list[bytes]:
        return gen.encoder.encode(
            frame=frame,
            t_capture_ns=t_capture_ns,
            t_received_ns=t_received_ns,
            state=_labeler_state(gen.labeler),
            calibration=_calibration_id(gen.labeler),
            positions_mm=gen.none_positions_mm,
            index=gen.none_index,
            confidence=gen.none_confidence,
        )

    def _calibration_changed(self, gen: _Generation, calibration_id: str) -> None:
        gen.last_calibration_id = calibration_id
        if not calibration_id:
            return
        logger.info("subject %s: calibration %s in use", gen.config.subject, calibration_id)
        if gen.state_path is None:
            return
        try:
            text = json.dumps(gen.labeler.state_dict())  # a consistent snapshot, taken here
        except Exception as exc:
            logger.warning("cannot snapshot calibration %s: %r; not saved", calibration_id, exc)
            return
        self._spawn_io(
            self._save_state(gen.state_path, text, calibration_id), "kdlabel-save-calibration"
        )

    def _spawn_io(self, coro: Awaitable[None], name: str) -> None:
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._io_tasks.add(task)
        task.add_done_callback(self._io_tasks.discard)

    async def _save_state(self, path: Path, text: str, calibration_id: str) -> None:
        async with self._io_lock:  # in order: the latest calibration wins
            try:
                await asyncio.to_thread(write_text_atomic, path, text)
            except OSError as exc:
                logger.warning("cannot save calibration %s to %s: %s", calibration_id, path, exc)
            else:
                logger.info("saved calibration %s to %s", calibration_id, path)

    async def _remove_state(self, path: Path) -> None:
        async with self._io_lock:
            try:
                await asyncio.to_thread(path.unlink, missing_ok=True)
            except OSError as exc:
                logger.warning("cannot remove saved calibration %s: %s", path, exc)

    # ------------------------------------------------------ background tasks

    async def _status_loop(self) -> None:
        loop = asyncio.get_running_loop()
        next_s = loop.time()
        while True:
            self._publish_status()
            next_s += self._gen.config.status_interval_s
            now = loop.time()
            if next_s < now:  # the loop was blocked (a long push): publish again at once
                next_s = now
            await asyncio.sleep(next_s - now)

    def _publish_status(self) -> None:
        status = self.status()
        if not send_nowait(self._pub_sync, encode_status(status)):
            logger.debug("status not published: output queue full")
        key = self._state_key()
        if key != self._reported_state:
            self._reported_state = key
            logger.info("%s", self._status_line())
            self._notify(f"STATUS={self._status_line()}")

    def _state_key(self) -> tuple[str, str, int]:
        labeler = self._gen.labeler
        return (_labeler_state(labeler), _calibration_id(labeler), id(labeler))

    async def _control_loop(self) -> None:
        rep = self._rep
        while True:
            parts = await rep.recv_multipart()
            reply = await self._answer(parts)
            await rep.send(reply)

    async def _answer(self, parts: list[bytes]) -> bytes:
        if len(parts) != 1:
            return error_reply(f"control request: expected 1 part, got {len(parts)}")
        try:
            request = decode_request(parts[0])
        except ProtocolError as exc:
            logger.debug("malformed control request: %s", exc)
            return error_reply(str(exc))
        try:
            if request.cmd == "status":
                return encode_reply(status=self.status().to_dict())
            if request.cmd == "recalibrate":
                self.recalibrate()
                return encode_reply()
            if request.cmd == "reload":
                restart = await self.reload()
                return encode_reply(restart_required=list(restart))
        except DaemonError as exc:  # ReloadError included
            logger.warning("control %s failed: %s", request.cmd, exc)
            return error_reply(str(exc))
        except Exception as exc:
            logger.warning("control %s failed", request.cmd, exc_info=True)
            return error_reply(f"{request.cmd}: internal error: {exc!r}")
        return error_reply(f"control request 'cmd': {request.cmd!r} is not implemented")

    async def _watchdog_loop(self, period_s: float) -> None:
        while True:
            self._notify("WATCHDOG=1")
            await asyncio.sleep(period_s)


async def serve(
    config: DaemonConfig,
    *,
    shutdown_trigger: Callable[[], Awaitable[Any]] | None = None,
    labeler_factory: LabelerFactory | None = None,
    config_loader: Callable[[], DaemonConfig] | None = None,
    context: zmq.asyncio.Context | None = None,
) -> None:
    """Run the labeling daemon until ``shutdown_trigger()`` completes.

    Parameters
    ----------
    config : DaemonConfig
    shutdown_trigger : callable returning an awaitable, or None, default=None
        Hypercorn style: e.g. ``stop_event.wait``.  None runs until cancelled.
    labeler_factory : callable or None, default=None
        See :class:`LabelingService`; None loads ``config.model`` and builds a
        ``kdlabel.engine.live.LiveLabeler``.
    config_loader : callable or None, default=None
        Re-reads the configuration on ``reload``; see :class:`LabelingService`.
    context : zmq.asyncio.Context or None, default=None
        None creates (and terminates) a private context.

    Raises
    ------
    LabelerLoadError
        If the model cannot be loaded at start-up.
    DaemonError
        If a socket cannot be bound or connected, or a task died.
    """
    service = LabelingService(
        config, labeler_factory=labeler_factory, config_loader=config_loader, context=context
    )
    await service.run(shutdown_trigger=shutdown_trigger)
