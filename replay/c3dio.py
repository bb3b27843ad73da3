"""C3D reading and writing: the file-format edge of kdlabel.

Everything that touches C3D files lives here (``engine/`` never does file
I/O). Reading and writing go through `ezc3d`_; this module adds

* a structural pre-check of the file (header, parameter section, data-block
  size) *before* ezc3d sees it: ezc3d 1.7 silently returns fewer frames for a
  file cut in its data block, and crashes the process (SIGSEGV) or loops
  forever on a file cut inside its parameter section;
* the gap conventions of real files (NaN, ``(0, 0, 0)``, negative residual);
* unit handling (``POINT:UNITS``, with a documented guess when it is empty);
* label handling (``LABELS`` + ``LABELS2`` ..., subject prefixes, model
  outputs declared in ``POINT:ANGLES`` etc.);
* a writer that replaces the points of a source file while keeping its
  analog data and its other parameter groups.

All arrays are vectorised numpy; nothing loops in Python over frames or
samples.

The writers build the file with ezc3d's low-level (SWIG) objects rather than
``ezc3d.c3d.write``: that method modifies the object it writes
(``POINT:LABELS`` is extended in place with ``LABELS2``, so a second write of
the same object fails), loses ``POINT:DESCRIPTIONS`` past 255 points, and
adds labels one call at a time (quadratic in the number of points).

Not supported: files with zero bytes before the header (some old Vicon
files, which ezc3d skips), and MIPS (big-endian) data, which ezc3d 1.7 does
not read.

.. _ezc3d: https://github.com/pyomeca/ezc3d
"""

from __future__ import annotations

import logging
import math
import os
import re
import struct
from dataclasses import dataclass, field
from typing import Any

import ezc3d
import numpy as np
from ezc3d import ezc3d as _swig

from kdlabel.engine._util import missing_points

from ._atomic import open_temp_beside

__all__ = [
    "C3DError",
    "C3DReadError",
    "C3DTrial",
    "model_output_parameters",
    "read_c3d",
    "write_c3d",
    "write_new_c3d",
]

logger = logging.getLogger(__name__)

#: Known ``POINT:UNITS`` spellings (lower-cased, stripped) -> factor to mm.
UNIT_SCALE_TO_MM: dict[str, float] = {
    "mm": 1.0,
    "millimeter": 1.0,
    "millimeters": 1.0,
    "millimetre": 1.0,
    "millimetres": 1.0,
    "cm": 10.0,
    "centimeter": 10.0,
    "centimeters": 10.0,
    "centimetre": 10.0,
    "centimetres": 10.0,
    "m": 1000.0,
    "meter": 1000.0,
    "meters": 1000.0,
    "metre": 1000.0,
    "metres": 1000.0,
}

#: ``POINT`` parameters that declare model outputs (not markers). A file may
#: declare more in ``POINT:TYPE_GROUPS`` (see :func:`model_output_parameters`).
MODEL_OUTPUT_PARAMETERS: tuple[str, ...] = (
    "ANGLES",
    "FORCES",
    "MOMENTS",
    "POWERS",
    "SCALARS",
    "REACTIONS",
    "MODELED_MARKERS",
)

#: ``POINT:TYPE_GROUPS`` entries that name the file's markers, not model outputs.
_MARKER_GROUPS = frozenset({"LABELS", "MARKERS", "DESCRIPTIONS"})

#: When ``POINT:UNITS`` is empty or unknown, a robust coordinate spread
#: (largest per-axis 1st-99th percentile range) below this value means the
#: file is in metres, otherwise in millimetres. A human body or a capture
#: volume in metres spans a few metres at most (< 50 m); in millimetres even a
#: hand spans more than 50 mm.
GUESS_METRES_MAX_SPREAD = 50.0

_LABELS_PER_PARAMETER = 255  # a C3D parameter dimension is one byte
_BLOCK = 512
_PROCESSORS = {84: "Intel", 85: "DEC", 86: "MIPS"}
_SCREEN_AXIS = re.compile(r"^\s*[+-]?\s*([XYZ])\s*$", re.IGNORECASE)


class C3DError(Exception):
    """Base error of the C3D edge; the message always names the file."""


class C3DReadError(C3DError):
    """A file cannot be read as a C3D trial with 3D points.

    Raised for a missing, unreadable, truncated or non-C3D file, a file that
    ezc3d rejects, and a file without 3D points. The message is one line:
    ``"<path>: <what is wrong> (expected ..., got ...)"``.
    """


@dataclass(eq=False)
class C3DTrial:
    """One C3D trial as read by :func:`read_c3d`.

    Attributes
    ----------
    path : str
        The file that was read.
    points_mm : ndarray of shape (n_frames, n_points, 3), float64
        Point coordinates in millimetres (``raw_points * scale_to_mm``);
        NaN = missing.
    raw_points : ndarray of shape (n_frames, n_points, 3), float64
        Coordinates exactly as stored in the file, in file units
        (``units``); NaN = missing.
    residuals : ndarray of shape (n_frames, n_points), float64
        Residuals as stored in the file; -1 wherever the point is missing.
    labels : list of str, length n_points
        Full labels as in the file (``POINT:LABELS`` + ``LABELS2`` + ...),
        surrounding whitespace stripped.
    names : list of str, length n_points
        Labels with the subject prefix stripped (``'TakeoMonday:LFHD'`` ->
        ``'LFHD'``).
    prefixes : list of str, length n_points
        The stripped prefix including its colon (``'TakeoMonday:'``), ``''``
        if none, so that ``prefixes[i] + names[i] == labels[i]``.
    is_model_output : ndarray of shape (n_points,), bool
        True for points whose name is declared in ``POINT:ANGLES``,
        ``FORCES``, ``MOMENTS``, ``POWERS``, ``SCALARS``, ``REACTIONS``,
        ``MODELED_MARKERS`` or a group the file names in
        ``POINT:TYPE_GROUPS`` (compared after stripping subject prefixes on
        both sides; see :func:`model_output_parameters`).
    rate_hz : float
        Point frame rate (``POINT:RATE``, else the header rate).
    first_frame : int
        Index of the first frame as ezc3d reports it: **0-based**, i.e. the
        1-based value stored in the C3D header minus one (a header value of
        0, which some writers use, also gives 0).
    units : str
        ``POINT:UNITS`` as stored (``'mm'``, ``'m'``, ``''`` ...).
    scale_to_mm : float
        Factor applied to ``raw_points`` to obtain ``points_mm``.
    units_guessed : bool
        True when ``units`` was empty or unknown and ``scale_to_mm`` was
        guessed from the data (see :data:`GUESS_METRES_MAX_SPREAD`).
    up_axis : {'x', 'y', 'z'} or None
        Vertical axis from ``POINT:Y_SCREEN`` (the axis pointing up on the
        default screen view), None when absent or not understood.
    """

    path: str
    points_mm: np.ndarray
    raw_points: np.ndarray
    residuals: np.ndarray
    labels: list[str]
    names: list[str]
    prefixes: list[str]
    is_model_output: np.ndarray
    rate_hz: float
    first_frame: int
    units: str
    scale_to_mm: float
    units_guessed: bool
    up_axis: str | None
    _c3d: Any = field(default=None, repr=False)

    @property
    def n_frames(self) -> int:
        """Number of point frames."""
        return int(self.raw_points.shape[0])

    @property
    def n_points(self) -> int:
        """Number of points (markers, model outputs, unlabelled tracks)."""
        return int(self.raw_points.shape[1])

    def release(self) -> None:
        """Free ezc3d's copy of the file (its C++ object holds every frame: 34 ms to free
        for 1,854 frames of 345 point columns).  Afterwards the trial can no longer be a
        ``write_c3d`` source and ``analogs`` is empty; the arrays stay."""
        self._c3d = None

    @property
    def analogs(self) -> np.ndarray:
        """Analog data of the file, ``(n_channels, n_samples)`` float64.

        As ezc3d returns it (offset removed, scaled); ``n_samples`` is
        ``n_frames`` times the number of analog samples per point frame.
        Empty ``(0, n)`` when the file has no analog channel, ``(0, 0)`` when
        the trial was not read from a file.
        """
        if self._c3d is None:
            return np.zeros((0, 0))
        return self._c3d["data"]["analogs"][0]


# --------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------


def read_c3d(path: str | os.PathLike) -> C3DTrial:
    """Read a C3D file.

    Parameters
    ----------
    path : str or path-like
        The C3D file.

    Returns
    -------
    C3DTrial
        Points in file units and in mm, labels, rate, units and the ezc3d
        object (kept for :func:`write_c3d`).

    Raises
    ------
    C3DReadError
        If the file is missing or unreadable, is not a C3D file, is
        truncated, is rejected by ezc3d, or has no 3D points.

    Notes
    -----
    A point is missing (NaN in ``raw_points`` and ``points_mm``, -1 in
    ``residuals``) when the file stores NaN, or exactly ``(0, 0, 0)`` (some
    CMU files store gaps that way, with residual 0), or a negative residual.

    ``POINT:UNITS`` 'mm', 'cm', 'm' (case-insensitive, also spelled out) give
    the scale to mm. When it is empty or unknown, the scale is guessed:
    metres if the largest per-axis 1st-99th percentile range of the present
    coordinates is below :data:`GUESS_METRES_MAX_SPREAD` (50), else
    millimetres; centimetres are never guessed. ``units_guessed`` is then
    True.

    Labels are read from ``POINT:LABELS``, ``LABELS2``, ``LABELS3`` ... . If
    their number differs from the number of points, the list is truncated or
    padded with ``'*<index>'`` and an INFO message is logged.
    """
    path_str = os.fspath(path)
    _precheck_file(path_str)
    try:
        c3d = ezc3d.c3d(path_str)
    except Exception as exc:  # ezc3d raises OSError, ValueError, RuntimeError...
        raise C3DReadError(
            f"{path_str}: ezc3d cannot read the file (expected a readable C3D "
            f"file, got {type(exc).__name__}: {_one_line(exc)})"
        ) from exc

    header = c3d["header"]["points"]
    points = c3d["data"]["points"]  # (4, n_points, n_frames)
    n_points = int(points.shape[1])
    n_frames = int(points.shape[2])
    if n_points == 0:
        raise C3DReadError(
            f"{path_str}: no 3D points (expected at least 1 point, got 0)"
        )
    expected_frames = int(header["last_frame"]) - int(header["first_frame"]) + 1
    # ezc3d stops at the end of the file and drops at most one trailing
    # all-empty frame; anything shorter than that is a truncated file.
    if n_frames < expected_frames - 1 or n_frames == 0:
        raise C3DReadError(
            f"{path_str}: truncated data block (expected {expected_frames} "
            f"frames from the header, got {n_frames})"
        )
    if n_frames != expected_frames:
        logger.debug(
            "%s: header announces %d frames, ezc3d returned %d",
            path_str, expected_frames, n_frames,
        )

    point_params = c3d["parameters"]["POINT"]
    # Gap mask on ezc3d's (xyz, n_points, n_frames) planes: element-wise
    # operations on contiguous planes, no reduction over a length-3 axis.
    x, y, z = points[0], points[1], points[2]
    res_pf = c3d["data"]["meta_points"]["residuals"][0]
    missing = np.isnan(x + y + z)
    missing |= (x == 0.0) & (y == 0.0) & (z == 0.0)
    missing |= res_pf < 0
    missing = missing.T  # (n_frames, n_points)
    raw = np.ascontiguousarray(points[:3].transpose(2, 1, 0), dtype=np.float64)
    residuals = np.ascontiguousarray(res_pf.T, dtype=np.float64)
    np.copyto(raw, np.nan, where=missing[..., None])    # (boolean-mask assignment: 10x slower)
    np.copyto(residuals, -1.0, where=missing)

    labels = _chunked_strings(point_params, "LABELS")
    if len(labels) != n_points:
        logger.info(
            "%s: %d labels for %d points; %s",
            path_str, len(labels), n_points,
            "truncated" if len(labels) > n_points else "padded with '*<index>'",
        )
        labels = labels[:n_points] + [
            f"*{k}" for k in range(len(labels), n_points)
        ]
    prefixes, names = _split_prefixes(labels)

    declared: set[str] = set()
    for key in model_output_parameters(point_params):
        declared.update(_split_prefixes(_strings(point_params[key]))[1])
    declared.discard("")
    is_model_output = np.fromiter(
        (name in declared for name in names), dtype=bool, count=n_points
    )

    rate_hz = _first_float(point_params.get("RATE"))
    if not (rate_hz is not None and math.isfinite(rate_hz) and rate_hz > 0):
        rate_hz = float(header["frame_rate"])
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise C3DReadError(
            f"{path_str}: no point rate (expected POINT:RATE or a header frame "
            f"rate > 0, got {rate_hz})"
        )

    units_list = _strings(point_params["UNITS"]) if "UNITS" in point_params else []
    units = units_list[0] if units_list else ""
    scale = UNIT_SCALE_TO_MM.get(units.strip().lower())
    units_guessed = scale is None
    if scale is None:
        scale = _guess_scale_to_mm(raw, missing)
        logger.info(
            "%s: POINT:UNITS is %r; guessed %s from the data",
            path_str, units, "m" if scale == 1000.0 else "mm",
        )
    points_mm = raw * scale if scale != 1.0 else raw.copy()

    return C3DTrial(
        path=path_str,
        points_mm=points_mm,
        raw_points=raw,
        residuals=residuals,
        labels=labels,
        names=names,
        prefixes=prefixes,
        is_model_output=is_model_output,
        rate_hz=float(rate_hz),
        first_frame=int(header["first_frame"]),
        units=units,
        scale_to_mm=float(scale),
        units_guessed=units_guessed,
        up_axis=_up_axis(point_params),
        _c3d=c3d,
    )


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or "no message"


def _strings(param: dict) -> list[str]:
    value = param.get("value", [])
    if isinstance(value, str):
        value = [value]
    return [str(v).strip() for v in value]


def _chunked_strings(group: dict, name: str) -> list[str]:
    out = _strings(group[name]) if name in group else []
    k = 2
    while f"{name}{k}" in group:
        out.extend(_strings(group[f"{name}{k}"]))
        k += 1
    return out


def _split_prefixes(labels: list[str]) -> tuple[list[str], list[str]]:
    prefixes, names = [], []
    for label in labels:
        head, sep, tail = label.rpartition(":")
        prefixes.append(head + sep)
        names.append(tail)
    return prefixes, names


def _first_float(param: dict | None) -> float | None:
    if param is None:
        return None
    value = np.asarray(param.get("value", []), dtype=object).ravel()
    if value.size == 0:
        return None
    try:
        return float(value[0])
    except (TypeError, ValueError):
        return None


def model_output_parameters(point_params) -> set[str]:
    """Names of the ``POINT`` parameters that declare model outputs in one file.

    :data:`MODEL_OUTPUT_PARAMETERS`, and the groups a Vicon export lists in
    ``POINT:TYPE_GROUPS``: pairs of (parameter name, type name), such as
    ``['ANGLES', 'ANGLE', 'MODELED_MARKERS', 'MODELED_MARKER']`` (a
    modeled marker is a virtual point such as ``CentreOfMass``).

    Parameters
    ----------
    point_params : mapping
        The file's ``POINT`` group as ezc3d gives it (parameter name ->
        ``{"value": ...}``).
    """
    names = set(point_params)
    out = set(MODEL_OUTPUT_PARAMETERS)
    if "TYPE_GROUPS" in names:
        groups = _strings(point_params["TYPE_GROUPS"])[0::2]
        out.update(g.upper() for g in groups if g and g.upper() not in _MARKER_GROUPS)
    return {k for k in out if k in names}


def _up_axis(point_params: dict) -> str | None:
    if "Y_SCREEN" not in point_params:
        return None
    values = _strings(point_params["Y_SCREEN"])
    match = _SCREEN_AXIS.match(values[0]) if values else None
    if match is None:
        return None
    axis = match.group(1).lower()
    if "X_SCREEN" in point_params:
        x_values = _strings(point_params["X_SCREEN"])
        x_match = _SCREEN_AXIS.match(x_values[0]) if x_values else None
        if x_match is not None and x_match.group(1).lower() == axis:
            return None  # inconsistent screen axes
    return axis


def _guess_scale_to_mm(raw: np.ndarray, missing: np.ndarray) -> float:
    """Guess metres (1000) or millimetres (1) from the coordinate spread."""
    step = max(1, raw.shape[0] // 256)
    sample = raw[::step][~missing[::step]]  # (k, 3)
    if sample.shape[0] < 2:
        return 1.0
    low, high = np.percentile(sample, [1.0, 99.0], axis=0)
    spread = float(np.max(high - low))
    return 1000.0 if spread < GUESS_METRES_MAX_SPREAD else 1.0


# --------------------------------------------------------------------------
# structural pre-check (before ezc3d: it can crash or hang on bad files)
# --------------------------------------------------------------------------


def _precheck_file(path: str) -> None:
    """Validate header, parameter section and data-block size of a C3D file.

    Raises C3DReadError; returns nothing when the structure is sound enough
    for ezc3d to parse without running past the end of the file.
    """
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            head = fh.read(_BLOCK)
            if size < _BLOCK:
                raise C3DReadError(
                    f"{path}: not a C3D file (expected at least a {_BLOCK}-byte "
                    f"header, got {size} bytes)"
                )
            if head[1] != 0x50:
                raise C3DReadError(
                    f"{path}: not a C3D file (expected key byte 0x50 at offset "
                    f"1, got 0x{head[1]:02x})"
                )
            param_block = head[0]
            param_offset = (param_block - 1) * _BLOCK
            if param_block < 2 or param_offset + 4 > size:
                raise C3DReadError(
                    f"{path}: truncated or corrupt file (expected a parameter "
                    f"section at block {param_block}, got a file of {size} bytes)"
                )
            fh.seek(param_offset)
            # The parameter section proper; records may spill past the
            # announced block count, so read up to the data start as well.
            pheader = fh.read(4)
            n_param_blocks, processor = pheader[2], pheader[3]
            if processor not in _PROCESSORS:
                raise C3DReadError(
                    f"{path}: not a C3D file (expected processor type 84, 85 "
                    f"or 86 in the parameter section, got {processor})"
                )
            endian = ">" if processor == 86 else "<"
            words = struct.unpack(endian + "12H", head[:24])
            data_start_block = words[8]
            read_end = max(
                param_offset + n_param_blocks * _BLOCK,
                (data_start_block - 1) * _BLOCK,
            )
            fh.seek(0)
            buf = fh.read(min(size, max(read_end, param_offset + _BLOCK)))
    except OSError as exc:
        raise C3DReadError(
            f"{path}: cannot open the file (expected a readable C3D file, got "
            f"{type(exc).__name__}: {exc.strerror or _one_line(exc)})"
        ) from exc

    param_end = _walk_parameters(path, buf, size, param_offset, endian)

    # Data block: header counts, as ezc3d uses them.
    n_points, analog_total = words[1], words[2]
    first, last = words[3], words[4]
    first = first - 1 if first else 0
    last = last - 1 if last else 0
    analog_per_frame = words[9]
    n_analog_words = (
        (analog_total // analog_per_frame) * analog_per_frame
        if analog_per_frame
        else 0
    )
    is_float = _header_scale(head[12:16], processor) < 0
    word_bytes = 4 if is_float else 2
    if data_start_block < 1:
        raise C3DReadError(
            f"{path}: corrupt header (expected a data start block >= 1, got "
            f"{data_start_block})"
        )
    data_offset = (data_start_block - 1) * _BLOCK
    if data_offset < param_end and (n_points or n_analog_words):
        raise C3DReadError(
            f"{path}: corrupt file (expected the data block after the "
            f"parameter section ending at byte {param_end}, got data start "
            f"block {data_start_block} = byte {data_offset})"
        )
    n_frames = max(0, last - first + 1) if (n_points or n_analog_words) else 0
    frame_bytes = (4 * n_points + n_analog_words) * word_bytes
    needed = data_offset + n_frames * frame_bytes
    if size < needed:
        raise C3DReadError(
            f"{path}: truncated file (expected at least {needed} bytes for "
            f"{n_frames} frames of {n_points} points and {n_analog_words} "
            f"analog samples, got {size} bytes)"
        )


def _walk_parameters(
    path: str, buf: bytes, size: int, param_offset: int, endian: str
) -> int:
    """Follow the parameter records; return the byte offset after the last one."""

    def need(end: int, what: str) -> None:
        if end > len(buf):
            if end > size:
                raise C3DReadError(
                    f"{path}: truncated parameter section (expected {what} up "
                    f"to byte {end}, got a file of {size} bytes)"
                )
            raise C3DReadError(
                f"{path}: corrupt parameter section (expected {what} before "
                f"the data block at byte {len(buf)}, got a record ending at "
                f"byte {end})"
            )

    u16 = struct.Struct(endian + "H")
    # First record right after the 4-byte section header (ezc3d rejects any
    # other layout itself; Qualisys writes 0, 0 in the first two bytes).
    pos = param_offset + 4
    end = pos
    for _ in range(1 << 16):
        need(pos + 1, "a parameter record")
        n_chars = struct.unpack_from("b", buf, pos)[0]
        if n_chars == 0:
            return pos + 1
        need(pos + 2, "a parameter record")
        group_id = struct.unpack_from("b", buf, pos + 1)[0]
        if group_id == 0:
            raise C3DReadError(
                f"{path}: corrupt parameter section (expected a non-zero group "
                f"id at byte {pos + 1}, got 0)"
            )
        name_end = pos + 2 + abs(n_chars)
        need(name_end + 2, "a parameter name")
        offset_next = u16.unpack_from(buf, name_end)[0]
        body = name_end + 2
        if group_id < 0:  # group: description length + description
            need(body + 1, "a group description")
            end = body + 1 + buf[body]
        else:  # parameter: type, dims, data, description
            need(body + 2, "a parameter type")
            ptype = struct.unpack_from("b", buf, body)[0]
            if ptype not in (-1, 1, 2, 4):
                raise C3DReadError(
                    f"{path}: corrupt parameter section (expected a parameter "
                    f"type -1, 1, 2 or 4 at byte {body}, got {ptype})"
                )
            n_dims = buf[body + 1]
            need(body + 2 + n_dims, "parameter dimensions")
            count = 1
            for d in buf[body + 2 : body + 2 + n_dims]:
                count *= d
            data_end = body + 2 + n_dims + abs(ptype) * count
            need(data_end + 1, "parameter data")
            end = data_end + 1 + buf[data_end]
        need(end, "a parameter description")
        if offset_next == 0:
            return end
        nxt = name_end + offset_next
        if nxt <= pos:
            raise C3DReadError(
                f"{path}: corrupt parameter section (expected the next record "
                f"after byte {pos}, got a pointer to byte {nxt})"
            )
        need(nxt, "the next parameter record")
        pos = nxt
    raise C3DReadError(
        f"{path}: corrupt parameter section (expected an end marker, got more "
        f"than {1 << 16} records)"
    )


def _header_scale(raw4: bytes, processor: int) -> float:
    if processor == 86:
        return struct.unpack(">f", raw4)[0]
    if processor == 85:  # DEC F-float: swap 16-bit words, IEEE value * 4
        return struct.unpack("<f", raw4[2:4] + raw4[0:2])[0] / 4.0
    return struct.unpack("<f", raw4)[0]


# --------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------

# Parameters that the writer recomputes or that ezc3d manages itself.
_POINT_SKIP = re.compile(r"^(USED|FRAMES|DATA_START|LABELS\d*|DESCRIPTIONS\d*)$")
_ANALOG_SKIP = {"USED", "LABELS", "OFFSET", "RATE"}


def write_c3d(
    path: str | os.PathLike,
    *,
    source: C3DTrial,
    labels: list[str],
    raw_points: np.ndarray,
    residuals: np.ndarray | None = None,
    descriptions: list[str] | None = None,
) -> None:
    """Write a C3D file with new points, keeping everything else of a source.

    Parameters
    ----------
    path : str or path-like
        Output file (written as given; no extension is added).
    source : C3DTrial
        The trial the points belong to, as returned by :func:`read_c3d`.
        Its frame count, first frame, point rate, ``POINT:UNITS`` and
        ``POINT:SCALE``, its analog data, and all its parameter groups other
        than ``POINT`` are written unchanged.
    labels : list of str, length n_labels
        Labels of the written points (written as given; :func:`read_c3d`
        strips surrounding whitespace). More than 255 labels go to
        ``POINT:LABELS2``, ``LABELS3`` ...
    raw_points : array-like of shape (source.n_frames, n_labels, 3)
        Coordinates in the source's file units (``source.units``); NaN =
        missing.
    residuals : array-like of shape (source.n_frames, n_labels), optional
        Residuals to store; default 0 for present points. A negative or
        NaN residual also marks the point missing. ezc3d stores residuals as
        integer multiples of ``|POINT:SCALE|``.
    descriptions : list of str, length n_labels, optional
        ``POINT:DESCRIPTIONS`` (default empty strings).

    Raises
    ------
    C3DError
        On wrong shapes or types, or when the file cannot be written.

    Notes
    -----
    Missing points are written with the C3D convention: coordinates 0 and
    residual -1 (which :func:`read_c3d` reads back as NaN). Points are
    written in floating-point format (ezc3d's only output format), so
    coordinates round-trip to float32 precision. ``POINT:LABELS*`` and
    ``DESCRIPTIONS*`` are rewritten (stale ``LABELS2`` ... removed),
    ``POINT:USED`` and ``FRAMES`` updated. ``POINT:ANGLES``, ``FORCES``,
    ``MOMENTS``, ``POWERS``, ``SCALARS``, ``REACTIONS``, ``MODELED_MARKERS``
    and the groups named in ``POINT:TYPE_GROUPS`` are filtered:
    entries whose name (prefix-insensitive) is no longer a written label are
    dropped, and a parameter left empty is removed. Camera masks are written
    as zero. Header events are not kept (the ``EVENT`` group is).
    """
    path_str = os.fspath(path)
    if not isinstance(source, C3DTrial) or source._c3d is None:
        raise C3DError(
            f"{path_str}: source must be a C3DTrial returned by read_c3d "
            f"(expected an ezc3d-backed trial, got {type(source).__name__})"
        )
    labels = _check_labels(path_str, labels)
    n_labels = len(labels)
    raw, residual_arr = _check_points(
        path_str, raw_points, residuals, source.n_frames, n_labels, "raw_points"
    )
    descriptions = _check_descriptions(path_str, descriptions, n_labels)
    _check_out_folder(path_str)

    src = source._c3d
    src_swig = src.c3d_swig
    new = _swig.c3d()
    new.options = _swig.Options(False, keepParametersTrailingSpaces=False)
    new.header().firstFrame(int(source.first_frame))

    analogs = src["data"]["analogs"]
    n_analogs = int(analogs.shape[1])
    analog_labels = _chunked_strings(src["parameters"]["ANALOG"], "LABELS")
    analog_labels += [f"*{k}" for k in range(len(analog_labels), n_analogs)]
    new.point(_swig.VecString(labels))  # one call: per-label calls are O(n^2)
    if n_analogs:
        new.analog(_swig.VecString(analog_labels[:n_analogs]))

    written_names = set(_split_prefixes(labels)[1])
    point_rate = source.rate_hz
    n_subframes = (
        int(analogs.shape[2] // source.n_frames) if source.n_frames else 0
    )
    rotations = src["data"]["rotations"] if "rotations" in src["data"] else None
    if rotations is not None and (rotations.ndim != 4 or rotations.shape[2] == 0):
        rotations = None
    outputs = model_output_parameters(src["parameters"]["POINT"])
    try:
        for group in src_swig.parameters().groups():
            gname = group.name()
            if not new.parameters().isGroup(gname):
                new.parameters().group(_swig.Group(gname))
            new.setGroupMetadata(gname, group.description(), group.isLocked())
            for param in group.parameters():
                pname = param.name()
                if gname == "POINT":
                    if _POINT_SKIP.match(pname):
                        continue
                    if pname in outputs:
                        kept = [
                            v for v in param.valuesAsString()
                            if v.strip().rpartition(":")[2] in written_names
                        ]
                        if kept:
                            new.parameter(gname, _char_param(pname, kept, param))
                        continue
                elif gname == "ANALOG":
                    if pname in _ANALOG_SKIP:
                        continue
                    if re.match(r"^(SCALE|UNITS|DESCRIPTIONS)$", pname) and (
                        _param_len(param) != n_analogs
                    ):
                        continue
                if param.type() == _swig.CHAR and 0 in list(param.dimension()):
                    # A blank text parameter saved with a zero dimension (ezc3d writes
                    # [''] that way) crashes ezc3d's writer when copied: write one blank.
                    new.parameter(gname, _char_param(pname, [""], param))
                    continue
                new.parameter(gname, param)
        if not any(g.name() == "POINT" and g.isParameter("UNITS2")
                   for g in src_swig.parameters().groups()):
            if new.parameters().group("POINT").isParameter("UNITS2"):
                new.remove("POINT", "UNITS2")
        _set_point_strings(new, "LABELS", labels)
        _set_point_strings(new, "DESCRIPTIONS", descriptions)
        rate = _swig.Parameter("RATE")
        rate.set(_swig.VecDouble([float(n_subframes * point_rate)]), [1])
        new.parameter("ANALOG", rate)
        if rotations is not None:
            ratio = _swig.Parameter("RATIO")
            ratio.set(
                _swig.VecInt([int(rotations.shape[3] // max(source.n_frames, 1))]),
                [1],
            )
            new.parameter("ROTATION", ratio)
        _import_and_write(new, path_str, raw, residual_arr, analogs, rotations)
    except C3DError:
        raise
    except Exception as exc:
        raise C3DError(
            f"{path_str}: cannot write the C3D file (expected a writable path "
            f"and consistent data, got {type(exc).__name__}: {_one_line(exc)})"
        ) from exc


def write_new_c3d(
    path: str | os.PathLike,
    *,
    labels: list[str],
    points_mm: np.ndarray,
    rate_hz: float,
    first_frame: int = 0,
    units: str = "mm",
) -> None:
    """Write a minimal C3D file from points (no source file, no analogs).

    Parameters
    ----------
    path : str or path-like
        Output file (written as given).
    labels : list of str, length n_points
        Point labels (>255 go to ``POINT:LABELS2`` ...).
    points_mm : array-like of shape (n_frames, n_points, 3)
        Coordinates in millimetres; NaN = missing.
    rate_hz : float
        Point frame rate, > 0.
    first_frame : int, default 0
        First frame index, **0-based** like :attr:`C3DTrial.first_frame`
        (the header stores ``first_frame + 1``).
    units : {'mm', 'cm', 'm'}, default 'mm'
        ``POINT:UNITS`` of the file; coordinates are converted from mm.

    Raises
    ------
    C3DError
        On invalid arguments or when the file cannot be written.
    """
    path_str = os.fspath(path)
    labels = _check_labels(path_str, labels)
    arr = np.asarray(points_mm, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (len(labels), 3) or arr.shape[0] < 1:
        raise C3DError(
            f"{path_str}: points_mm has a wrong shape (expected (n_frames >= 1, "
            f"{len(labels)}, 3), got {arr.shape})"
        )
    if not isinstance(units, str) or units.strip().lower() not in UNIT_SCALE_TO_MM:
        raise C3DError(
            f"{path_str}: unknown units (expected 'mm', 'cm' or 'm', got {units!r})"
        )
    try:
        rate = float(rate_hz)
    except (TypeError, ValueError):
        rate = float("nan")
    if not (math.isfinite(rate) and rate > 0):
        raise C3DError(
            f"{path_str}: invalid rate_hz (expected a finite rate > 0, got "
            f"{rate_hz!r})"
        )
    if (
        isinstance(first_frame, bool)
        or not isinstance(first_frame, (int, np.integer))
        or not 0 <= first_frame
    ):
        raise C3DError(
            f"{path_str}: invalid first_frame (expected an int >= 0, got "
            f"{first_frame!r})"
        )
    raw = arr / UNIT_SCALE_TO_MM[units.strip().lower()]
    raw, residual_arr = _check_points(
        path_str, raw, None, arr.shape[0], len(labels), "points_mm"
    )
    _check_out_folder(path_str)
    new = _swig.c3d()
    new.options = _swig.Options(False, keepParametersTrailingSpaces=False)
    new.header().firstFrame(int(first_frame))
    new.point(_swig.VecString(labels))
    try:
        if new.parameters().group("POINT").isParameter("UNITS2"):
            new.remove("POINT", "UNITS2")
        p = _swig.Parameter("RATE")
        p.set(_swig.VecDouble([rate]), [1])
        new.parameter("POINT", p)
        new.parameter("POINT", _char_param("UNITS", [units]))
        _set_point_strings(new, "LABELS", labels)
        _set_point_strings(new, "DESCRIPTIONS", [""] * len(labels))
        _import_and_write(
            new, path_str, raw, residual_arr, np.zeros((1, 0, 0)), None
        )
    except C3DError:
        raise
    except Exception as exc:
        raise C3DError(
            f"{path_str}: cannot write the C3D file (expected a writable path, "
            f"got {type(exc).__name__}: {_one_line(exc)})"
        ) from exc


def _check_labels(path: str, labels: Any) -> list[str]:
    if isinstance(labels, str) or not hasattr(labels, "__len__"):
        raise C3DError(
            f"{path}: labels must be a list of str (got {type(labels).__name__})"
        )
    labels = list(labels)
    bad = [type(v).__name__ for v in labels if not isinstance(v, str)]
    if bad:
        raise C3DError(
            f"{path}: labels must be str (expected str, got {bad[0]})"
        )
    if not labels:
        raise C3DError(f"{path}: no labels (expected at least 1 label, got 0)")
    return labels


def _check_descriptions(path: str, descriptions: Any, n_labels: int) -> list[str]:
    if descriptions is None:
        return [""] * n_labels
    descriptions = list(descriptions)
    if len(descriptions) != n_labels or not all(
        isinstance(d, str) for d in descriptions
    ):
        raise C3DError(
            f"{path}: descriptions must be {n_labels} str, one per label (got "
            f"{len(descriptions)} items)"
        )
    return descriptions


def _check_points(
    path: str,
    raw_points: Any,
    residuals: Any,
    n_frames: int,
    n_labels: int,
    name: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Validate and convert to ezc3d layout: (4, n, f) points, (1, n, f) residuals."""
    try:
        raw = np.asarray(raw_points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise C3DError(
            f"{path}: {name} is not numeric (expected a float array, got "
            f"{type(raw_points).__name__})"
        ) from exc
    if raw.shape != (n_frames, n_labels, 3):
        raise C3DError(
            f"{path}: {name} has a wrong shape (expected ({n_frames}, "
            f"{n_labels}, 3) = (n_frames, n_labels, 3), got {raw.shape})"
        )
    if np.isinf(raw).any():
        raise C3DError(
            f"{path}: {name} contains infinite values (expected finite "
            f"coordinates or NaN for missing)"
        )
    missing = missing_points(raw)
    if residuals is None:
        res = np.zeros((n_frames, n_labels))
    else:
        try:
            res = np.array(residuals, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise C3DError(
                f"{path}: residuals is not numeric (expected a float array, "
                f"got {type(residuals).__name__})"
            ) from exc
        if res.shape != (n_frames, n_labels):
            raise C3DError(
                f"{path}: residuals has a wrong shape (expected ({n_frames}, "
                f"{n_labels}) = (n_frames, n_labels), got {res.shape})"
            )
        res[~np.isfinite(res)] = -1.0
        missing |= res < 0
    res[missing] = -1.0
    points4 = np.empty((4, n_labels, n_frames))
    points4[:3] = raw.transpose(2, 1, 0)
    points4[3] = 1.0
    points4[:3, missing.T] = 0.0
    return points4, res.T[np.newaxis].copy()


def _param_len(param: Any) -> int:
    dims = list(param.dimension())
    if param.type() == _swig.CHAR:
        return int(dims[1]) if len(dims) > 1 else (1 if dims and dims[0] else 0)
    return int(np.prod(dims)) if dims else 0


def _char_param(name: str, values: list[str], like: Any = None) -> Any:
    param = _swig.Parameter(name, like.description() if like is not None else "")
    param.set(_swig.VecString(list(values)), [len(values)])
    if like is not None and like.isLocked():
        param.lock()
    return param


def _set_point_strings(new: Any, name: str, values: list[str]) -> None:
    """Write POINT:<name>, <name>2 ... in chunks of 255; drop extra chunks."""
    group = new.parameters().group("POINT")
    n_chunks = max(1, math.ceil(len(values) / _LABELS_PER_PARAMETER))
    for k in range(n_chunks):
        chunk = values[k * _LABELS_PER_PARAMETER:(k + 1) * _LABELS_PER_PARAMETER]
        new.parameter("POINT", _char_param(name if k == 0 else f"{name}{k + 1}", chunk))
    k = n_chunks + 1
    while group.isParameter(f"{name}{k}"):
        new.remove("POINT", f"{name}{k}")
        k += 1


def _check_out_folder(path: str) -> str:
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise C3DError(
            f"{path}: cannot write the C3D file (expected an existing folder, "
            f"got no folder {folder})"
        )
    return folder


def _import_and_write(
    new: Any,
    path: str,
    points4: np.ndarray,
    residuals: np.ndarray,
    analogs: np.ndarray,
    rotations: np.ndarray | None,
) -> None:
    n_labels, n_frames = points4.shape[1], points4.shape[2]
    masks = np.zeros((7, n_labels, n_frames), dtype=bool)
    new.import_numpy_data(
        points4,
        residuals,
        masks,
        np.ascontiguousarray(analogs, dtype=np.float64),
        rotations,
    )
    folder = _check_out_folder(path)
    # Write next to the target, then rename: ezc3d may fail without raising,
    # and a failed write must not leave a half file or an old one in place.
    fd, tmp = open_temp_beside(path, folder)
    os.close(fd)
    try:
        new.write(
            tmp,
            _swig.WriteOptions(
                collapseStringMatrices=True, forceZeroBasedOnFrameCount=False
            ),
        )
        if not os.path.isfile(tmp) or os.path.getsize(tmp) < _BLOCK:
            raise C3DError(
                f"{path}: cannot write the C3D file (expected ezc3d to write "
                f"it, got no file)"
            )
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
