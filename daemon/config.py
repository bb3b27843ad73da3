"""Typed configuration of ``kdlabel daemon``, loaded from a flat TOML file.

The file has one ``key = value`` line per setting, no tables; each key is a
field of :class:`DaemonConfig`, and the same names (with ``-`` for ``_``)
are the daemon's command-line flags.  ``examples/daemon.toml`` documents every
key.  Settings come from, lowest priority first: the defaults below, the
file, the command-line flags actually given::

    given = {"subject": args.subject, "output": args.output}   # None = not given
    config = load_config(args.config, overrides=given)

Relative paths (``model``, ``state_dir``) are used as given, i.e. relative to
the daemon's working directory; use absolute paths in a service unit.
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .protocol import ProtocolError, check_subject

__all__ = ["LOG_LEVELS", "ConfigError", "DaemonConfig", "load_config"]

logger = logging.getLogger(__name__)

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
"""Accepted ``log_level`` values (case-insensitive)."""

# tcp://host:port ; host: *, a name, an IPv4 address, [IPv6], or iface;host.
_TCP_RE = re.compile(r"tcp://(?P<host>\*|\[[0-9A-Fa-f:.%\w]+\]|[\w.\-;]+):(?P<port>\*|\d{1,5})")
_OTHER_TRANSPORTS = ("ipc://", "inproc://", "ws://", "wss://", "pgm://", "epgm://", "vmci://")


class ConfigError(ValueError):
    """The daemon configuration is invalid.

    Parameters
    ----------
    message : str
        What is wrong: the key, what was expected and what came.
    key : str or None, default=None
        The offending key, when there is one.
    source : str or None, default=None
        Where the value came from (a file path, or ``"overrides"``); it
        prefixes the message.

    Attributes
    ----------
    key : str or None
    source : str or None
    """

    def __init__(self, message: str, *, key: str | None = None, source: str | None = None) -> None:
        super().__init__(f"{source}: {message}" if source else message)
        self.key = key
        self.source = source


def _tname(value: Any) -> str:
    return type(value).__name__


def _bad(key: str, expected: str, value: Any) -> ConfigError:
    return ConfigError(f"{key}: expected {expected}, got {_tname(value)} {value!r}", key=key)


def _positive_s(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _bad(key, "a number of seconds > 0", value)
    if not (math.isfinite(value) and value > 0):
        raise _bad(key, "a finite number of seconds > 0", value)
    return float(value)


def _int_in(key: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _bad(key, f"an integer in [{lo}, {hi}]", value)
    if not lo <= value <= hi:
        raise _bad(key, f"an integer in [{lo}, {hi}]", value)
    return int(value)


def _endpoint(key: str, value: Any, *, bind: bool) -> str:
    if not isinstance(value, str):
        raise _bad(key, "a ZeroMQ endpoint string such as 'tcp://127.0.0.1:5560'", value)
    m = _TCP_RE.fullmatch(value)
    if m is not None:
        port = m.group("port")
        if port == "*" or m.group("host") == "*":
            if not bind:
                raise _bad(key, "a connect endpoint with a concrete host and port (no '*')", value)
        if port != "*" and not 1 <= int(port) <= 65535:
            raise _bad(key, "a TCP port in [1, 65535]", value)
        return value
    for prefix in _OTHER_TRANSPORTS:
        if value.startswith(prefix) and len(value) > len(prefix):
            return value
    raise _bad(
        key,
        "a ZeroMQ endpoint like 'tcp://127.0.0.1:5560', 'tcp://*:5561' (bind), "
        "'ipc:///run/kdlabel.sock' or 'inproc://name'",
        value,
    )


@dataclass(frozen=True, kw_only=True)
class DaemonConfig:
    """Settings of ``kdlabel daemon``; every field is validated on construction.

    Parameters
    ----------
    model : str
        Marker model: a built-in name (e.g. ``"cmu41"``) or a path to a model
        file.  Required.
    subject : str, default="subject"
        Subject name; labels are published on ``labels.<subject>``.  1 to 64
        characters from ``A-Z a-z 0-9 _ -``.
    input : str, default="tcp://127.0.0.1:5560"
        ZeroMQ endpoint of the frames source; the daemon's SUB socket connects
        to it (binds when ``input_bind``).
    input_bind : bool, default=False
        Bind the input SUB socket instead of connecting.
    output : str, default="tcp://127.0.0.1:5561"
        Endpoint the PUB socket (labels and status) binds.
    control : str, default="tcp://127.0.0.1:5562"
        Endpoint the REP control socket binds.
    state_dir : pathlib.Path or None, default=None
        Where calibrations are kept across restarts; None keeps nothing.
        A string is converted to a Path, ``~`` is expanded.
    calibration_min_s : float, default=2.0
        Shortest calibration, seconds; > 0 and <= ``calibration_max_s``.
    calibration_max_s : float, default=10.0
        Longest calibration, seconds; > 0.
    status_interval_s : float, default=1.0
        Period of the status message, seconds; in (0, 1] because the protocol
        promises at least one status per second.
    max_points : int, default=10000
        Frames announcing more points are dropped as absurd; in [1, 1000000].
    rcvhwm : int, default=10000
        ZeroMQ receive high-water mark of the input socket, messages
        (0 = unlimited); in [0, 10000000].
    sndhwm : int, default=10000
        ZeroMQ send high-water mark of the output socket, messages
        (0 = unlimited); in [0, 10000000].
    drift_threshold_mm : float, default=15.0
        Residual above which a marker is reported as drifting, millimetres;
        > 0.
    worker_process : bool, default=True
        Run calibrations and refits of the subject model in a worker process
        (one per daemon process, started on first use) instead of a thread,
        so that their Python work does not hold up the per-frame labeling;
        false keeps everything in this process.
    log_level : str, default="INFO"
        One of ``DEBUG``, ``INFO``, ``WARNING``, ``ERROR``, ``CRITICAL``
        (any case; stored upper-case).

    Raises
    ------
    ConfigError
        If a value has the wrong type or is out of range (the message names
        the key, what was expected and what came).
    """

    model: str
    subject: str = "subject"
    input: str = "tcp://127.0.0.1:5560"
    input_bind: bool = False
    output: str = "tcp://127.0.0.1:5561"
    control: str = "tcp://127.0.0.1:5562"
    state_dir: Path | None = None
    calibration_min_s: float = 2.0
    calibration_max_s: float = 10.0
    status_interval_s: float = 1.0
    max_points: int = 10_000
    rcvhwm: int = 10_000
    sndhwm: int = 10_000
    drift_threshold_mm: float = 15.0
    worker_process: bool = True
    log_level: str = "INFO"

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        if not isinstance(self.model, str) or not self.model.strip():
            raise _bad(
                "model", "a built-in model name or a model file path (non-empty string)", self.model
            )
        try:
            check_subject(self.subject)
        except ProtocolError:
            raise _bad("subject", "1 to 64 characters from A-Z a-z 0-9 _ -", self.subject) from None
        if not isinstance(self.input_bind, bool):
            raise _bad("input_bind", "true or false", self.input_bind)
        _endpoint("input", self.input, bind=self.input_bind)
        _endpoint("output", self.output, bind=True)
        _endpoint("control", self.control, bind=True)
        if self.output == self.control:
            raise ConfigError(
                f"output and control: expected different endpoints, got {self.output!r} for both",
                key="control",
            )
        if self.input_bind and self.input in (self.output, self.control):
            raise ConfigError(
                f"input: expected an endpoint other than output and control when input_bind "
                f"is true, got {self.input!r}",
                key="input",
            )
        if self.state_dir is not None:
            if not isinstance(self.state_dir, (str, os.PathLike)) or not os.fspath(self.state_dir):
                raise _bad("state_dir", "a directory path or none", self.state_dir)
            put("state_dir", Path(self.state_dir).expanduser())
        put("calibration_min_s", _positive_s("calibration_min_s", self.calibration_min_s))
        put("calibration_max_s", _positive_s("calibration_max_s", self.calibration_max_s))
        if self.calibration_min_s > self.calibration_max_s:
            raise ConfigError(
                f"calibration_min_s: expected at most calibration_max_s "
                f"({self.calibration_max_s}), got {self.calibration_min_s}",
                key="calibration_min_s",
            )
        put("status_interval_s", _positive_s("status_interval_s", self.status_interval_s))
        if self.status_interval_s > 1.0:
            raise _bad(
                "status_interval_s",
                "at most 1.0 s (the protocol promises a status at least once per second)",
                self.status_interval_s,
            )
        put("max_points", _int_in("max_points", self.max_points, 1, 1_000_000))
        put("rcvhwm", _int_in("rcvhwm", self.rcvhwm, 0, 10_000_000))
        put("sndhwm", _int_in("sndhwm", self.sndhwm, 0, 10_000_000))
        threshold = self.drift_threshold_mm
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)):
            raise _bad("drift_threshold_mm", "a number of millimetres > 0", threshold)
        if not (math.isfinite(threshold) and threshold > 0):
            raise _bad("drift_threshold_mm", "a finite number of millimetres > 0", threshold)
        put("drift_threshold_mm", float(threshold))
        if not isinstance(self.worker_process, bool):
            raise _bad("worker_process", "true or false", self.worker_process)
        if not isinstance(self.log_level, str) or self.log_level.upper() not in LOG_LEVELS:
            raise _bad("log_level", f"one of {', '.join(LOG_LEVELS)}", self.log_level)
        put("log_level", self.log_level.upper())

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Every valid key, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def replace(self, **overrides: Any) -> DaemonConfig:
        """A copy with ``overrides`` applied, validated again.

        Parameters
        ----------
        **overrides
            Field values; every key must be a field (``None`` is a value
            here: filter out flags that were not given before calling, or use
            ``load_config(..., overrides=...)`` which does).

        Returns
        -------
        DaemonConfig

        Raises
        ------
        ConfigError
            For an unknown key (with the closest valid one) or an invalid
            value.
        """
        _check_keys(overrides, source=None)
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """The settings as a plain dict (``state_dir`` as a string or None)."""
        d = dataclasses.asdict(self)
        if d["state_dir"] is not None:
            d["state_dir"] = str(d["state_dir"])
        return d


def _check_keys(values: Mapping[str, Any], *, source: str | None) -> None:
    valid = DaemonConfig.field_names()
    for key in values:
        if key not in valid:
            close = difflib.get_close_matches(str(key), valid, n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]!r}?" if close else f"; valid keys: {', '.join(valid)}"
            raise ConfigError(f"unknown key {key!r}{hint}", key=str(key), source=source)


def load_config(
    path: str | os.PathLike[str] | None, *, overrides: Mapping[str, Any] | None = None
) -> DaemonConfig:
    """Load and validate the daemon configuration.

    Parameters
    ----------
    path : str or path-like or None
        A flat TOML file (see ``examples/daemon.toml``); None uses only the
        defaults and ``overrides``.
    overrides : mapping of str to Any or None, default=None
        Command-line values; entries whose value is None (flags not given)
        are skipped, the others win over the file.

    Returns
    -------
    DaemonConfig

    Raises
    ------
    ConfigError
        If the file cannot be read or parsed, has an unknown key (the message
        names the key and the file and suggests the closest valid key), a
        table, a value of the wrong type or out of range, or if ``model`` is
        given nowhere.
    """
    values: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        source = os.fspath(path)
        try:
            with open(path, "rb") as f:
                values = tomllib.load(f)
        except OSError as exc:
            raise ConfigError(
                f"cannot read config file: {exc.strerror or exc}", source=source
            ) from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"invalid TOML: {exc}", source=source) from exc
        for key, value in values.items():
            if isinstance(value, dict):
                raise ConfigError(
                    f"[{key}]: expected a flat file of key = value settings, got a table",
                    key=key,
                    source=source,
                )
        _check_keys(values, source=source)
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    _check_keys(given, source="overrides")
    merged = {**values, **given}
    if "model" not in merged:
        raise ConfigError(
            "missing key 'model': expected a built-in model name or a model file path",
            key="model",
            source=source,
        )
    try:
        config = DaemonConfig(**merged)
    except ConfigError as exc:
        origin = "overrides" if exc.key in given else source
        raise ConfigError(str(exc), key=exc.key, source=origin) from None
    logger.debug("daemon configuration from %s: %s", source, config)
    return config
