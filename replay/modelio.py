"""Loading and saving marker models and marker sets: the file edge of templates.

A *model* is what the labeler matches against (a
:class:`~kdlabel.engine.template.Template`): either a built-in name
(``"cmu41"``, ``"pig"``: generated from the project's synthetic subject) or a
JSON file written by :func:`save_model` (``kdlabel model build``).

A *marker set* is a built-in name or a TOML file in the format described in
:mod:`kdlabel.engine.markersets` (see ``examples/markersets/``).

Every failure raises :class:`ModelError` with a one-line message that names
the file or the name.
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from kdlabel.engine.builtin import BUILTIN_TEMPLATES, builtin_template
from kdlabel.engine.markersets import (
    BUILTIN_MARKER_SETS,
    MarkerSet,
    MarkerSetError,
    builtin_marker_set,
    marker_set_from_toml,
)
from kdlabel.engine.template import Template, TemplateError

from ._atomic import open_temp_beside

__all__ = [
    "ModelError",
    "is_builtin_name",
    "load_marker_set",
    "load_model",
    "save_model",
    "write_json_atomic",
]

logger = logging.getLogger(__name__)


class ModelError(Exception):
    """A model or marker set cannot be loaded or saved (one-line message naming it)."""


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def is_builtin_name(spec: str) -> bool:
    """Whether ``spec`` names a built-in model / marker set (``"cmu41"``, ``"pig"``)."""
    return spec in BUILTIN_TEMPLATES or spec in BUILTIN_MARKER_SETS


def _looks_like_name(spec: str) -> bool:
    """A bare word (no folder, no file suffix): meant as a built-in name."""
    return os.sep not in spec and "/" not in spec and not Path(spec).suffix


def _read_text(path: str, *, what: str, builtins: tuple[str, ...]) -> str:
    if not os.path.exists(path):
        if _looks_like_name(path):
            raise ModelError(
                f"unknown {what} {path!r} (built-in {what}s: {', '.join(builtins)}; "
                f"or give a file path)"
            )
        raise ModelError(f"{path}: {what} file not found")
    if os.path.isdir(path):
        raise ModelError(f"{path}: is a folder (expected a {what} file)")
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise ModelError(f"{path}: cannot read the {what} file ({exc.strerror or exc})") from exc
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelError(
            f"{path}: not a text file (expected a {what} file in UTF-8, got binary data "
            f"at byte {exc.start})"
        ) from exc


def load_model(spec: str) -> Template:
    """Load a model: a built-in name or a model JSON file.

    Parameters
    ----------
    spec : str
        ``"cmu41"`` or ``"pig"`` (the built-in generic templates), or the
        path of a JSON file written by :func:`save_model`.

    Returns
    -------
    Template

    Raises
    ------
    ModelError
        For an unknown name (the message lists the built-ins), a missing or
        unreadable file, a file that is not JSON, or JSON that is not a
        kdlabel template.
    """
    if not isinstance(spec, (str, os.PathLike)) or not os.fspath(spec).strip():
        raise ModelError(f"model: expected a built-in name or a file path, got {spec!r}")
    spec = os.fspath(spec)
    if spec in BUILTIN_TEMPLATES:
        try:
            return builtin_template(spec)
        except (MarkerSetError, TemplateError) as exc:
            raise ModelError(f"built-in model {spec!r}: {_one_line(exc)}") from exc
    text = _read_text(spec, what="model", builtins=BUILTIN_TEMPLATES)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelError(
            f"{spec}: not valid JSON (line {exc.lineno} column {exc.colno}: {exc.msg}); "
            f"expected a model file from 'kdlabel model build'"
        ) from exc
    try:
        template = Template.from_dict(data, source=spec)
    except (TemplateError, MarkerSetError) as exc:
        raise ModelError(_one_line(exc)) from exc
    logger.debug("loaded model %s (%s, %d markers)", spec, template.marker_set.name,
                 template.marker_set.n_markers)
    return template


def _json_default(value: Any) -> Any:
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _finite(value: Any) -> Any:
    """Replace non-finite floats by None, recursively (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def write_json_atomic(path: str | os.PathLike, data: Any, *, what: str = "JSON") -> None:
    """Write ``data`` as JSON to ``path`` atomically (temporary file + rename).

    Numpy scalars and arrays are converted; NaN and infinities become null.

    Raises
    ------
    ModelError
        When the folder does not exist or the file cannot be written.
    """
    path_str = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path_str))
    if not os.path.isdir(folder):
        raise ModelError(f"{path_str}: cannot write the {what} file (no folder {folder})")
    try:
        text = json.dumps(_finite(json.loads(json.dumps(data, default=_json_default))),
                          indent=1, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{path_str}: cannot encode the {what} file ({_one_line(exc)})") from exc
    tmp = None
    try:
        fd, tmp = open_temp_beside(path_str, folder)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.write("\n")
        os.replace(tmp, path_str)
        tmp = None
    except OSError as exc:
        raise ModelError(
            f"{path_str}: cannot write the {what} file ({exc.strerror or exc})"
        ) from exc
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.remove(tmp)


def save_model(template: Template, path: str | os.PathLike) -> None:
    """Save a model as JSON (atomically), to be read back by :func:`load_model`.

    Parameters
    ----------
    template : Template
    path : str or path-like
        Output file (written as given).

    Raises
    ------
    ModelError
        When ``template`` is not a Template or the file cannot be written.
    """
    if not isinstance(template, Template):
        raise ModelError(
            f"{os.fspath(path)}: expected a Template to save, got {type(template).__name__}"
        )
    write_json_atomic(path, template.to_dict(), what="model")


def load_marker_set(spec: str) -> MarkerSet:
    """Load a marker set: a built-in name, a TOML file, or the marker set of a model JSON.

    Parameters
    ----------
    spec : str
        ``"cmu41"`` or ``"pig"``; the path of a marker-set TOML file (format:
        :mod:`kdlabel.engine.markersets`); or the path of a model JSON file
        (suffix ``.json``), whose marker set is returned.

    Returns
    -------
    MarkerSet

    Raises
    ------
    ModelError
        For an unknown name (the message lists the built-ins), a missing or
        unreadable file, or an invalid marker-set definition.
    """
    if not isinstance(spec, (str, os.PathLike)) or not os.fspath(spec).strip():
        raise ModelError(f"marker set: expected a built-in name or a file path, got {spec!r}")
    spec = os.fspath(spec)
    if spec in BUILTIN_MARKER_SETS:
        return builtin_marker_set(spec)
    if Path(spec).suffix.lower() == ".json":
        return load_model(spec).marker_set
    text = _read_text(spec, what="marker set", builtins=BUILTIN_MARKER_SETS)
    try:
        return marker_set_from_toml(text, source=spec)
    except MarkerSetError as exc:
        raise ModelError(_one_line(exc)) from exc
