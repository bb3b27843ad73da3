"""Command line of ``kdlabel daemon``: flags, logging, signals, exit status.

The top-level ``kdlabel`` command calls :func:`add_arguments` on its
``daemon`` sub-parser and :func:`run` with the parsed arguments;
:func:`main` does both for standalone use
(``python -m kdlabel.daemon.daemon_cli --model cmu41``).

Every flag is a :class:`~kdlabel.daemon.config.DaemonConfig` field (``-``
for ``_``) and defaults to None, so only the flags actually given override
the configuration file.

Signals: SIGTERM and SIGINT stop the daemon cleanly (exit status 0); SIGHUP
reloads the configuration file and the model (like the control command
``reload``).

Exit status: 0 after a clean stop; 2 for an invalid configuration or a model
that cannot be loaded; 1 when the daemon cannot run (an endpoint cannot be
bound, a task died).  Errors are one line on stderr, without a traceback.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import logging
import os
import signal
import sys
from collections.abc import Sequence

from .config import LOG_LEVELS, ConfigError, DaemonConfig, load_config
from .service import DaemonError, LabelerLoadError, LabelingService, shutdown_worker_pool

__all__ = ["add_arguments", "main", "run"]

logger = logging.getLogger(__name__)

_PROG = "kdlabel daemon"
_SYSLOG_PRIORITY = {
    logging.DEBUG: 7,
    logging.INFO: 6,
    logging.WARNING: 4,
    logging.ERROR: 3,
    logging.CRITICAL: 2,
}


# (group, flags, add_argument keywords); one entry per DaemonConfig field.
_FLAGS: tuple[tuple[str, tuple[str, ...], dict[str, object]], ...] = (
    ("labeling", ("-m", "--model"), dict(
        metavar="MODEL", help="marker model: a built-in name (e.g. cmu41) or a model file")),
    ("labeling", ("--subject",), dict(
        metavar="NAME",
        help="subject name; labels go out on topic labels.<subject> (default: subject)")),
    ("labeling", ("--state-dir",), dict(
        metavar="DIR", help="keep the calibration here across restarts (default: keep nothing)")),
    ("labeling", ("--calibration-min-s",), dict(
        type=float, metavar="S", help="shortest calibration, seconds (default: 2)")),
    ("labeling", ("--calibration-max-s",), dict(
        type=float, metavar="S", help="longest calibration, seconds (default: 10)")),
    ("labeling", ("--drift-threshold-mm",), dict(
        type=float, metavar="MM",
        help="residual reported as a drift event, millimetres (default: 15)")),
    ("labeling", ("--worker-process",), dict(
        action=argparse.BooleanOptionalAction,
        help="calibrate and refit in a worker process, off the labeling thread (default: yes)")),
    ("network", ("--input",), dict(
        metavar="ENDPOINT",
        help="frames source the SUB socket connects to (default: tcp://127.0.0.1:5560)")),
    ("network", ("--input-bind",), dict(
        action=argparse.BooleanOptionalAction,
        help="bind the input socket instead of connecting (sources connect)")),
    ("network", ("--output",), dict(
        metavar="ENDPOINT",
        help="PUB socket for labels and status, bound (default: tcp://127.0.0.1:5561)")),
    ("network", ("--control",), dict(
        metavar="ENDPOINT",
        help="REP socket for control requests, bound (default: tcp://127.0.0.1:5562)")),
    ("network", ("--rcvhwm",), dict(
        type=int, metavar="N",
        help="receive high-water mark of the input socket, messages (default: 10000)")),
    ("network", ("--sndhwm",), dict(
        type=int, metavar="N",
        help="send high-water mark of the output socket, messages (default: 10000)")),
    ("network", ("--max-points",), dict(
        type=int, metavar="N", help="frames with more points are dropped (default: 10000)")),
    ("operation", ("--status-interval-s",), dict(
        type=float, metavar="S", help="seconds between status messages, at most 1 (default: 1)")),
    ("operation", ("--log-level",), dict(
        type=str.upper, choices=LOG_LEVELS, help="level of kdlabel's loggers (default: INFO)")),
)  # fmt: skip

_GROUP_TITLES = {
    "labeling": "labeling",
    "network": "network (ZeroMQ endpoints)",
    "operation": "operation",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the daemon's flags to ``parser``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        E.g. the ``daemon`` sub-parser of the ``kdlabel`` command.  Adds
        ``--config FILE`` and one flag per
        :class:`~kdlabel.daemon.config.DaemonConfig` field, each with default
        None (not given), so only given flags override the file.
    """
    parser.add_argument(
        "--config",
        metavar="FILE",
        default=None,
        help="configuration file (flat TOML, see examples/daemon.toml); flags override it",
    )
    groups: dict[str, argparse._ArgumentGroup] = {}
    for group, flags, kwargs in _FLAGS:
        if group not in groups:
            groups[group] = parser.add_argument_group(_GROUP_TITLES[group])
        groups[group].add_argument(*flags, default=None, **kwargs)


def _overrides(args: argparse.Namespace) -> dict[str, object]:
    return {name: getattr(args, name, None) for name in DaemonConfig.field_names()}


class _JournalFormatter(logging.Formatter):
    """``<priority>`` prefixes that journald turns into log levels (no timestamps)."""

    def format(self, record: logging.LogRecord) -> str:
        priority = _SYSLOG_PRIORITY.get(record.levelno, 6)
        return f"<{priority}>{super().format(record)}"


def _configure_logging(level: str) -> None:
    """A stderr handler on the root logger (unless one exists), ``level`` on kdlabel's."""
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        if os.environ.get("JOURNAL_STREAM"):
            handler.setFormatter(_JournalFormatter("%(name)s: %(message)s"))
        else:
            handler.setFormatter(
                logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
            )
        root.addHandler(handler)
    logging.getLogger("kdlabel").setLevel(level)


def _apply_reloaded(config: DaemonConfig) -> None:
    logging.getLogger("kdlabel").setLevel(config.log_level)


def _fail(message: object) -> None:
    text = " ".join(str(message).split())  # one line, whatever the message holds
    sys.stderr.write(f"{_PROG}: error: {text}\n")
    sys.stderr.flush()


async def _run_service(config: DaemonConfig, config_loader: functools.partial) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    service = LabelingService(config, config_loader=config_loader, on_reload=_apply_reloaded)

    def on_stop(name: str) -> None:
        if not stop.is_set():
            logger.info("%s received, stopping", name)
        stop.set()

    def on_hup() -> None:
        logger.info("SIGHUP received, reloading")
        service.request_reload()

    installed: list[signal.Signals] = []
    try:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, on_stop, sig.name)
            installed.append(sig)
        loop.add_signal_handler(signal.SIGHUP, on_hup)
        installed.append(signal.SIGHUP)
        await service.run(shutdown_trigger=stop.wait)
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)


_SWITCH_INTERVAL_S = 0.0005


def run(args: argparse.Namespace) -> int:
    """Run the daemon with parsed arguments until SIGTERM or SIGINT.

    Parameters
    ----------
    args : argparse.Namespace
        From a parser set up by :func:`add_arguments`.

    Returns
    -------
    exit_status : int
        0 after a clean stop, 2 for a configuration or model error, 1 when
        the daemon cannot run; errors are one line on stderr.
    """
    config_path = getattr(args, "config", None)
    overrides = _overrides(args)
    try:
        config = load_config(config_path, overrides=overrides)
    except ConfigError as exc:
        _fail(exc)
        return 2
    _configure_logging(config.log_level)
    # Without worker_process calibration and refits run in worker threads; with CPython's
    # default 5 ms switch interval a worker holding the GIL delays a frame by up to 5 ms.
    # 0.5 ms keeps the per-frame labeling on time (the workers' throughput barely changes).
    # Process-wide, so set here, in the daemon's own process, never by the library.
    sys.setswitchinterval(_SWITCH_INTERVAL_S)
    loader = functools.partial(load_config, config_path, overrides=overrides)
    try:
        asyncio.run(_run_service(config, loader))
    except LabelerLoadError as exc:
        _fail(exc)
        return 2
    except DaemonError as exc:
        _fail(exc)
        return 1
    finally:
        shutdown_worker_pool()  # a calibration still running is abandoned, not waited for
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone entry point: parse ``argv`` (default ``sys.argv[1:]``) and :func:`run`.

    Returns
    -------
    exit_status : int
        See :func:`run`; 2 for a usage error too.
    """
    parser = argparse.ArgumentParser(
        prog=_PROG,
        description="Label optical motion-capture markers in real time over ZeroMQ "
        "(protocol: docs/protocol.md).",
    )
    add_arguments(parser)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2), already printed
        return int(exc.code or 0)
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
