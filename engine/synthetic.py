"""Synthetic articulated subjects with exact ground-truth marker trajectories.

A small kinematic skeleton (pelvis root with 6 DOF, three spine joints at
L5/S1, T12/L1 and T7/T8, neck, head, shoulder girdle, arms, legs, feet and
toes) is sized from
anthropometric fractions of stature (Winter 2009, *Biomechanics and Motor
Control of Human Movement*, table 4.1; upper-limb lengths after de Leva 1996)
and carries skin markers placed like the CMU 41-marker set and the Vicon
Plug-in Gait full-body set.  Joint angles are smooth time functions
(standing, gait, range of motion, squat, jump); the root is placed so that
the lowest foot contact point touches the floor and the supporting foot does
not slide.  Everything here is computed; no captured data is used.

Conventions
-----------
Positions are in millimetres.  Internally the body is built in a frame with
x forward, y to the subject's left and z up; every bone frame is parallel to
it in the neutral pose (standing upright, arms hanging with the thumbs
forward, feet parallel and flat).  The output is rotated by ``heading_deg``
about the vertical and, for ``up_axis="y"``, mapped by
``(x, y, z) -> (x, z, -y)`` (a proper rotation, so handedness is kept).
"""

from __future__ import annotations

import functools
import math
import numbers
import zlib
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator

__all__ = [
    "SYNTHETIC_MARKER_SETS",
    "SYNTHETIC_MOTIONS",
    "Subject",
    "SyntheticTrial",
    "generate_subject",
    "generate_trial",
    "marker_set_names",
    "neutral_pose",
]

_REF_HEIGHT_MM = 1750.0

# --------------------------------------------------------------------------
# Anthropometry (fractions of stature).  The vertical chain
# ankle_height + shank + thigh + pelvis_to_lumbar + lumbar + thorax + neck +
# head sums to exactly 1.
_LENGTH_FRACTIONS: dict[str, float] = {
    "ankle_height": 0.039,      # floor to ankle joint centre (Winter)
    "shank": 0.246,             # knee to ankle joint centre (Winter)
    "thigh": 0.245,             # hip to knee joint centre (Winter)
    "pelvis_to_lumbar": 0.058,  # hip joint centres to L5/S1 (vertical)
    "lumbar": 0.100,            # L5/S1 to T12/L1
    "thorax": 0.158,            # T12/L1 to C7/T1
    "neck": 0.064,              # C7/T1 to C0/C1
    "head": 0.090,              # C0/C1 to vertex
    "upper_arm": 0.165,         # glenohumeral to elbow joint centre
    "forearm": 0.150,           # elbow to wrist joint centre
    "hand": 0.050,              # wrist to metacarpo-phalangeal joints
    "foot": 0.152,              # heel to toe tip (Winter)
    "clavicle": 0.092,          # sterno-clavicular joint to acromion
}
_VERTICAL_CHAIN = ("ankle_height", "shank", "thigh", "pelvis_to_lumbar",
                   "lumbar", "thorax", "neck", "head")
_L = {k: v * _REF_HEIGHT_MM for k, v in _LENGTH_FRACTIONS.items()}

# The thorax has a joint at T7/T8 (about half-way from T12/L1 to C7/T1) so
# that the torso markers are slightly non-rigid, as on real people.
_T7 = (-5.0, 0.0, 0.075 * _REF_HEIGHT_MM)


def _above_t7(x, y, z):
    """Offset given relative to T12/L1, re-expressed relative to T7/T8."""
    return (x - _T7[0], y - _T7[1], z - _T7[2])

# Per-subject variation: standard deviations of multiplicative factors.
_LENGTH_SD = {
    "ankle_height": 0.04, "shank": 0.03, "thigh": 0.03,
    "pelvis_to_lumbar": 0.05, "lumbar": 0.05, "thorax": 0.04, "neck": 0.06,
    "head": 0.03, "upper_arm": 0.03, "forearm": 0.03, "hand": 0.04,
    "foot": 0.04, "clavicle": 0.05,
}
# (own sd, loading on a shared "build" factor: heavier people are wider
# and deeper everywhere)
_WIDTH_SD = {
    "pelvis_width": (0.05, 0.03), "pelvis_depth": (0.05, 0.03),
    "trunk_width": (0.04, 0.05), "trunk_depth": (0.05, 0.07),
    "chest_width": (0.04, 0.03), "head_size": (0.03, 0.0),
    "arm_girth": (0.06, 0.08), "leg_girth": (0.06, 0.08),
    "hand_width": (0.04, 0.0), "foot_width": (0.04, 0.0),
}

# --------------------------------------------------------------------------
# Skeleton: bone -> (parent, joint centre in the parent frame at the
# reference height (mm), scale keys of this bone's x, y, z axes).  Offsets
# of children and markers expressed in a bone's frame are multiplied by that
# bone's per-axis scale.  Right-side bones are mirrored from the left ones.
_LEFT_AND_MIDLINE_BONES: dict[str, tuple[str | None, tuple[float, float, float],
                                         tuple[str, str, str]]] = {
    "pelvis": (None, (0.0, 0.0, 0.0),
               ("pelvis_depth", "pelvis_width", "len_pelvis_to_lumbar")),
    "abdomen": ("pelvis", (-45.0, 0.0, _L["pelvis_to_lumbar"]),
                ("trunk_depth", "trunk_width", "len_lumbar")),
    "lower_thorax": ("abdomen", (-5.0, 0.0, _L["lumbar"]),
                     ("trunk_depth", "chest_width", "len_thorax")),
    "thorax": ("lower_thorax", _T7,
               ("trunk_depth", "chest_width", "len_thorax")),
    "neck": ("thorax", _above_t7(10.0, 0.0, _L["thorax"]),
             ("head_size", "head_size", "len_neck")),
    "head": ("neck", (15.0, 0.0, _L["neck"]),
             ("head_size", "head_size", "len_head")),
    "clavicle_l": ("thorax", _above_t7(80.0, 25.0, _L["thorax"] - 66.0),
                   ("len_clavicle", "len_clavicle", "len_clavicle")),
    "upperarm_l": ("clavicle_l", (-55.0, 138.0, -15.0),
                   ("arm_girth", "arm_girth", "len_upper_arm")),
    "forearm_l": ("upperarm_l", (0.0, 0.0, -_L["upper_arm"]),
                  ("arm_girth", "arm_girth", "len_forearm")),
    "hand_l": ("forearm_l", (0.0, 0.0, -_L["forearm"]),
               ("hand_width", "hand_width", "len_hand")),
    "thigh_l": ("pelvis", (0.0, 86.0, 0.0),
                ("leg_girth", "leg_girth", "len_thigh")),
    "shank_l": ("thigh_l", (0.0, -15.0, -_L["thigh"]),
                ("leg_girth", "leg_girth", "len_shank")),
    "foot_l": ("shank_l", (0.0, 0.0, -_L["shank"]),
               ("len_foot", "foot_width", "len_ankle_height")),
    "toes_l": ("foot_l", (140.0, 0.0, 20.0 - _L["ankle_height"]),
               ("len_foot", "foot_width", "len_ankle_height")),
}

# Points that can touch the floor: (bone, offset at reference height).
_LEFT_CONTACT_POINTS = (
    ("foot_l", (-50.0, 0.0, -_L["ankle_height"])),   # heel
    ("foot_l", (110.0, 38.0, -_L["ankle_height"])),  # 5th metatarsal head
    ("toes_l", (0.0, 0.0, -20.0)),                   # 1st/2nd metatarsal head
    ("toes_l", (55.0, 0.0, -14.0)),                  # toe tip
)


def _mirror_name(name: str) -> str:
    if name.endswith("_l"):
        return name[:-2] + "_r"
    return name


def _build_bones():
    bones = {}
    for name, (parent, off, keys) in _LEFT_AND_MIDLINE_BONES.items():
        bones[name] = (parent, off, keys)
    for name, (parent, off, keys) in _LEFT_AND_MIDLINE_BONES.items():
        if name.endswith("_l"):
            bones[_mirror_name(name)] = (
                _mirror_name(parent), (off[0], -off[1], off[2]), keys)
    # topological order: parents before children
    order: list[str] = []
    while len(order) < len(bones):
        for name, (parent, _, _) in bones.items():
            if name not in order and (parent is None or parent in order):
                order.append(name)
    return {name: bones[name] for name in order}


_BONES = _build_bones()
_CONTACT_POINTS = _LEFT_CONTACT_POINTS + tuple(
    (_mirror_name(b), (o[0], -o[1], o[2])) for b, o in _LEFT_CONTACT_POINTS)

# --------------------------------------------------------------------------
# Marker tables: name -> (bone, offset_mm in the bone frame at the reference
# height, placement jitter sd in mm: scalar or per bone axis).  Only the
# left-side ("L...") and midline/asymmetric markers are written; every
# "L"-prefixed entry is mirrored into its "R" counterpart.
_HEAD = {
    # Plug-in Gait's front head markers sit nearer the forehead's middle than the temples: 83-91
    # mm apart on the shared PiG subjects (pig_BELT_C, 1.55 m; pycgm_test), 144 mm here before
    # (100 mm at this 1.9 m reference, so the built-in pig head matched neither).
    "LFHD": ("head", (85.0, 50.0, 62.0), 5.0),
    "LBHD": ("head", (-92.0, 66.0, 42.0), 8.0),
}
_THORAX = {
    "C7": ("thorax", _above_t7(-60.0, 0.0, 268.0), 4.0),
    "T10": ("lower_thorax", (-80.0, 0.0, 45.0), 6.0),
    "CLAV": ("thorax", _above_t7(95.0, 0.0, 212.0), 4.0),
    "STRN": ("lower_thorax", (125.0, 0.0, 55.0), 6.0),
}
_BACK = ("thorax", _above_t7(-90.0, -75.0, 165.0), 15.0)   # right scapula
_ARM = {
    "LSHO": ("clavicle_l", (-60.0, 150.0, 29.0), 5.0),
    "LUPA": ("upperarm_l", (-15.0, 52.0, -160.0), (10.0, 4.0, 25.0)),
    "LELB": ("upperarm_l", (-5.0, 42.0, -_L["upper_arm"]), 4.0),
    "LFRM": ("forearm_l", (0.0, 38.0, -140.0), (10.0, 4.0, 30.0)),
    "LWRA": ("forearm_l", (30.0, 10.0, -_L["forearm"] + 4.0), 3.0),
    "LWRB": ("forearm_l", (-30.0, 10.0, -_L["forearm"] + 4.0), 3.0),
    "LFIN": ("hand_l", (22.0, 18.0, -85.0), (5.0, 3.0, 10.0)),
}
_FOOT = {
    "LANK": ("shank_l", (-5.0, 45.0, -_L["shank"]), 4.0),
    "LHEE": ("foot_l", (-70.0, 2.0, 40.0 - _L["ankle_height"]), 5.0),
    "LTOE": ("foot_l", (150.0, -10.0, 35.0 - _L["ankle_height"]), 8.0),
}

# CMU/Vicon practice: a headband, and a ~150 mm wrist bar (thumb side A, little-finger side B).
_CMU41_HEAD = {
    "LFHD": ("head", (72.0, 80.0, 60.0), 5.0),
    "LBHD": ("head", (-62.0, 55.0, 50.0), 8.0),
}
_CMU41_WRIST = {
    "LWRA": ("forearm_l", (75.0, 10.0, -_L["forearm"] + 4.0), 4.0),
    "LWRB": ("forearm_l", (-75.0, 10.0, -_L["forearm"] + 4.0), 4.0),
    # On CMU subjects the hand marker sits nearer the little-finger end of the bar
    # (WRB–FIN 58–91 mm vs WRA–FIN 107–136 mm on three of four subjects measured).
    "LFIN": ("hand_l", (-25.0, 18.0, -75.0), (5.0, 3.0, 10.0)),
}
_CMU41_TABLE = {
    **_HEAD, **_THORAX, "RBAC": _BACK, **_ARM, **_CMU41_HEAD, **_CMU41_WRIST,
    "LFWT": ("pelvis", (58.0, 122.0, 78.0), 8.0),
    "LBWT": ("pelvis", (-108.0, 60.0, 105.0), 10.0),
    "LTHI": ("thigh_l", (5.0, 75.0, -280.0), (15.0, 5.0, 30.0)),
    "LKNE": ("thigh_l", (0.0, 40.0, -_L["thigh"]), 4.0),
    "LSHN": ("shank_l", (5.0, 52.0, -270.0), (12.0, 5.0, 30.0)),
    **_FOOT,
    "LMT5": ("foot_l", (110.0, 45.0, 22.0 - _L["ankle_height"]), 6.0),
}
_PIG_TABLE = {
    **_HEAD, **_THORAX, "RBAK": _BACK, **_ARM,
    "LASI": ("pelvis", (60.0, 118.0, 72.0), 5.0),
    "LPSI": ("pelvis", (-105.0, 50.0, 98.0), 6.0),
    "LTHI": ("thigh_l", (5.0, 75.0, -280.0), (15.0, 5.0, 30.0)),
    "LKNE": ("thigh_l", (0.0, 40.0, -_L["thigh"]), 4.0),
    "LTIB": ("shank_l", (5.0, 52.0, -270.0), (12.0, 5.0, 30.0)),
    **_FOOT,
}

_MARKER_ORDER = {
    "cmu41": (
        "LFHD", "RFHD", "LBHD", "RBHD", "C7", "T10", "CLAV", "STRN", "RBAC",
        "LSHO", "LUPA", "LELB", "LFRM", "LWRA", "LWRB", "LFIN",
        "RSHO", "RUPA", "RELB", "RFRM", "RWRA", "RWRB", "RFIN",
        "LFWT", "RFWT", "LBWT", "RBWT",
        "LTHI", "LKNE", "LSHN", "LANK", "LHEE", "LTOE", "LMT5",
        "RTHI", "RKNE", "RSHN", "RANK", "RHEE", "RTOE", "RMT5",
    ),
    "pig": (
        "LFHD", "RFHD", "LBHD", "RBHD", "C7", "T10", "CLAV", "STRN", "RBAK",
        "LSHO", "LUPA", "LELB", "LFRM", "LWRA", "LWRB", "LFIN",
        "RSHO", "RUPA", "RELB", "RFRM", "RWRA", "RWRB", "RFIN",
        "LASI", "RASI", "LPSI", "RPSI",
        "LTHI", "LKNE", "LTIB", "LANK", "LHEE", "LTOE",
        "RTHI", "RKNE", "RTIB", "RANK", "RHEE", "RTOE",
    ),
}


def _with_right_side(table):
    """Add the mirrored ``R...`` entry of every ``L...`` entry of a table."""
    full = dict(table)
    for name, (bone, off, jitter) in table.items():
        if name.startswith("L"):
            full["R" + name[1:]] = (_mirror_name(bone),
                                    (off[0], -off[1], off[2]), jitter)
    return full


# To add a marker set: write its table (left-side and midline entries) and
# its canonical order above, and register the table here.
_MARKER_TABLES: dict[str, dict[str, tuple[str, tuple[float, float, float],
                                          float | tuple[float, float, float]]]] = {
    name: {m: _with_right_side(table)[m] for m in _MARKER_ORDER[name]}
    for name, table in {"cmu41": _CMU41_TABLE, "pig": _PIG_TABLE}.items()
}

SYNTHETIC_MARKER_SETS: dict[str, tuple[str, ...]] = {
    name: tuple(table) for name, table in _MARKER_TABLES.items()
}
"""Marker names of every built-in marker set, in canonical order."""


# --------------------------------------------------------------------------
@dataclass(frozen=True)
class Subject:
    """Anthropometrics and marker placement of one synthetic subject.

    Attributes
    ----------
    height_m : float
        Stature in metres (exact: segment lengths are normalised to it).
    seed : int
        Seed the variation was drawn from.
    variation : bool
        False for the generic (mean) subject of this height.
    factors : dict of str to float
        Dimensionless multipliers of segment lengths (``"len_*"``) and
        widths/girths relative to the generic subject of the same height
        (all 1.0 without variation).
    segment_lengths_mm : dict of str to float
        Lengths of the segments (keys as in the anthropometric table, e.g.
        ``"thigh"``, ``"upper_arm"``, ``"foot"``), in mm.
    bone_scale : dict of str to tuple of 3 float
        Per-axis scale of every bone frame relative to the reference
        1.75 m generic skeleton (includes the stature ratio).
    joint_offsets_mm : dict of str to tuple of 3 float
        Joint centre of every bone in its parent's frame, in mm (the root,
        ``"pelvis"``, has zeros).
    marker_offsets_mm : dict of str to dict of str to (str, tuple of 3 float)
        For every marker set, marker name -> (bone, offset in the bone
        frame in mm), placement variation included.
    """

    height_m: float
    seed: int
    variation: bool
    factors: dict[str, float] = field(repr=False)
    segment_lengths_mm: dict[str, float] = field(repr=False)
    bone_scale: dict[str, tuple[float, float, float]] = field(repr=False)
    joint_offsets_mm: dict[str, tuple[float, float, float]] = field(repr=False)
    marker_offsets_mm: dict[str, dict[str, tuple[str, tuple[float, float, float]]]] = (
        field(repr=False))


@dataclass(frozen=True, eq=False)
class SyntheticTrial:
    """A generated trial with exact ground truth.

    Attributes
    ----------
    points_mm : ndarray of shape (n_frames, n_markers, 3)
        Marker positions in mm (NaN = missing; the generator itself
        produces no missing samples).
    labels : tuple of str, length n_markers
        Marker names, in the canonical order of the marker set.
    rate_hz : float
        Frame rate.
    marker_set : str
        Name of the marker set (a key of `SYNTHETIC_MARKER_SETS`).
    motion : str
        Name of the motion (one of `SYNTHETIC_MOTIONS`).
    up_axis : str
        ``"z"`` or ``"y"``: which coordinate is vertical.
    subject : Subject
        The drawn anthropometrics and marker placement.
    """

    points_mm: np.ndarray
    labels: tuple[str, ...]
    rate_hz: float
    marker_set: str
    motion: str
    up_axis: str
    subject: Subject


# --------------------------------------------------------------------------
# validation helpers

def _check_choice(name, value, choices):
    if not isinstance(value, str) or value not in choices:
        raise ValueError(
            f"{name} must be one of {sorted(choices)}, got {value!r}")
    return value


def _check_float(name, value, *, low=None, high=None, low_open=False):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    if low is not None and (value < low or (low_open and value == low)):
        op = ">" if low_open else ">="
        raise ValueError(f"{name} must be {op} {low}, got {value}")
    if high is not None and value > high:
        raise ValueError(f"{name} must be <= {high}, got {value}")
    return value


def _check_seed(seed):
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _check_height(height_m):
    return _check_float("height_m", height_m, low=0.8, high=2.5)


def marker_set_names(marker_set: str) -> tuple[str, ...]:
    """Marker names of a built-in marker set, in canonical order.

    Parameters
    ----------
    marker_set : str
        A key of `SYNTHETIC_MARKER_SETS` (``"cmu41"`` or ``"pig"``).

    Returns
    -------
    tuple of str, length n_markers
    """
    _check_choice("marker_set", marker_set, SYNTHETIC_MARKER_SETS)
    return SYNTHETIC_MARKER_SETS[marker_set]


# --------------------------------------------------------------------------
# subject

def _truncated_normal(rng, sd, size=None):
    return sd * np.clip(rng.standard_normal(size), -2.5, 2.5)


def generate_subject(*, height_m: float = 1.75, seed: int = 0,
                     variation: bool = True) -> Subject:
    """Draw the anthropometrics and marker placement of a synthetic subject.

    Parameters
    ----------
    height_m : float, default 1.75
        Stature in metres, in [0.8, 2.5].
    seed : int, default 0
        Non-negative seed; the same seed always gives the same subject.
    variation : bool, default True
        If True, segment proportions vary by a few percent, widths and
        girths by 5-10 % (partly through a shared "build" factor) and every
        marker is displaced from its nominal place (a few mm for bony
        landmarks, up to ~30 mm along the limb for free markers such as
        UPA, FRM, THI, SHN/TIB).  If False, the generic (mean) subject.

    Returns
    -------
    Subject
    """
    height_m = _check_height(height_m)
    seed = _check_seed(seed)
    variation = bool(variation)
    height_mm = 1000.0 * height_m
    s = height_mm / _REF_HEIGHT_MM

    rng = np.random.default_rng([seed, 0])
    len_factor = {k: 1.0 for k in _LENGTH_FRACTIONS}
    width_factor = {k: 1.0 for k in _WIDTH_SD}
    if variation:
        for k in sorted(_LENGTH_SD):
            len_factor[k] = 1.0 + float(_truncated_normal(rng, _LENGTH_SD[k]))
        build = float(np.clip(rng.standard_normal(), -2.5, 2.5))
        for k in sorted(_WIDTH_SD):
            own, load = _WIDTH_SD[k]
            width_factor[k] = max(0.7, 1.0 + load * build
                                  + float(_truncated_normal(rng, own)))
    lengths = {k: _LENGTH_FRACTIONS[k] * height_mm * len_factor[k]
               for k in _LENGTH_FRACTIONS}
    stature = sum(lengths[k] for k in _VERTICAL_CHAIN)
    for k in _VERTICAL_CHAIN:
        lengths[k] *= height_mm / stature

    factors = {f"len_{k}": lengths[k] / (_LENGTH_FRACTIONS[k] * height_mm)
               for k in lengths}
    factors.update(width_factor)
    absolute = {f"len_{k}": lengths[k] / _L[k] for k in lengths}
    absolute.update({k: s * v for k, v in width_factor.items()})

    bone_scale = {b: tuple(float(absolute[k]) for k in keys)
                  for b, (_, _, keys) in _BONES.items()}
    joint_offsets = {}
    for b, (parent, off, _) in _BONES.items():
        if parent is None:
            joint_offsets[b] = (0.0, 0.0, 0.0)
        else:
            joint_offsets[b] = tuple(float(o * k) for o, k in
                                     zip(off, bone_scale[parent]))

    marker_offsets = {}
    for set_name, table in _MARKER_TABLES.items():
        mrng = np.random.default_rng([seed, 1, zlib.crc32(set_name.encode())])
        placed = {}
        for name, (bone, off, jitter) in table.items():
            pos = np.asarray(off) * np.asarray(bone_scale[bone])
            jit = np.broadcast_to(np.asarray(jitter, dtype=float), (3,))
            draw = _truncated_normal(mrng, 1.0, 3)   # drawn always: stable streams
            if variation:
                pos = pos + draw * jit
            placed[name] = (bone, tuple(float(v) for v in pos))
        marker_offsets[set_name] = placed

    return Subject(
        height_m=height_m, seed=seed, variation=variation,
        factors={k: float(v) for k, v in factors.items()},
        segment_lengths_mm={k: float(v) for k, v in lengths.items()},
        bone_scale=bone_scale, joint_offsets_mm=joint_offsets,
        marker_offsets_mm=marker_offsets)


# --------------------------------------------------------------------------
# rotations and forward kinematics

def _rx(a):
    c, s = np.cos(a), np.sin(a)
    r = np.zeros(a.shape + (3, 3))
    r[..., 0, 0] = 1.0
    r[..., 1, 1], r[..., 1, 2] = c, -s
    r[..., 2, 1], r[..., 2, 2] = s, c
    return r


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    r = np.zeros(a.shape + (3, 3))
    r[..., 1, 1] = 1.0
    r[..., 0, 0], r[..., 0, 2] = c, s
    r[..., 2, 0], r[..., 2, 2] = -s, c
    return r


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    r = np.zeros(a.shape + (3, 3))
    r[..., 2, 2] = 1.0
    r[..., 0, 0], r[..., 0, 1] = c, -s
    r[..., 1, 0], r[..., 1, 1] = s, c
    return r


def _joint_rotation(angles_deg):
    """Ry(ay) @ Rx(ax) @ Rz(az) for angles (n, 3) = (ax, ay, az) in degrees."""
    a = np.deg2rad(angles_deg)
    return _ry(a[:, 1]) @ _rx(a[:, 0]) @ _rz(a[:, 2])


def _rodrigues(rotvec):
    """Rotation matrices (n, 3, 3) of rotation vectors (n, 3)."""
    angle = np.linalg.norm(rotvec, axis=-1)
    safe = np.where(angle > 1e-12, angle, 1.0)
    k = rotvec / safe[:, None]
    kx = np.zeros(rotvec.shape[:-1] + (3, 3))
    kx[:, 0, 1], kx[:, 0, 2] = -k[:, 2], k[:, 1]
    kx[:, 1, 0], kx[:, 1, 2] = k[:, 2], -k[:, 0]
    kx[:, 2, 0], kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)


def _log_rotation(r):
    """Rotation vectors (n, 3) of rotation matrices (n, 3, 3), angle < pi."""
    cos = np.clip((np.trace(r, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    axis = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0],
                     r[:, 1, 0] - r[:, 0, 1]], axis=-1)
    sin = np.sin(angle)
    scale = np.where(sin > 1e-9, angle / (2.0 * np.where(sin > 1e-9, sin, 1.0)), 0.5)
    return axis * scale[:, None]


def _blend_rotations(r_from, r_to, weight):
    """Per-frame geodesic blend (n, 3, 3) from r_from (w=0) to r_to (w=1)."""
    rel = _log_rotation(np.swapaxes(r_from, -1, -2) @ r_to)
    return r_from @ _rodrigues(rel * np.asarray(weight)[:, None])


def _forward_kinematics(subject, angles_deg, root_deg, n, world_yaw=None):
    """Bone rotations (n, 3, 3) and origins (n, 3) with the root at 0.

    `world_yaw` maps bone names to (weight (n,), yaw_deg (n,)): the bone's
    world orientation is blended towards upright (neutral) with that yaw
    about the vertical (left-side convention; mirrored for "_r" bones).
    This is a simple inverse kinematics that keeps a stance foot flat or a
    stance thigh vertical whatever the joints above it do.
    """
    a = np.deg2rad(np.broadcast_to(np.asarray(root_deg, dtype=float), (n, 3)))
    rot = {"pelvis": _rz(a[:, 2]) @ _ry(a[:, 1]) @ _rx(a[:, 0])}
    pos = {"pelvis": np.zeros((n, 3))}
    for b, (parent, _, _) in _BONES.items():
        if parent is None:
            continue
        r_par = rot[parent]
        pos[b] = pos[parent] + r_par @ np.asarray(subject.joint_offsets_mm[b])
        ang = angles_deg.get(b)
        if ang is None:
            rot[b] = r_par
        else:
            ang = np.broadcast_to(np.asarray(ang, dtype=float), (n, 3))
            if b.endswith("_r"):   # mirror the left-side convention
                ang = ang * np.array([-1.0, 1.0, -1.0])
            rot[b] = r_par @ _joint_rotation(ang)
        if world_yaw is not None and b in world_yaw:
            weight, yaw = (np.broadcast_to(np.asarray(v, dtype=float), (n,))
                           for v in world_yaw[b])
            target = _rz(np.deg2rad(-yaw if b.endswith("_r") else yaw))
            rot[b] = _blend_rotations(rot[b], target, weight)
    return rot, pos


def _attach(rot, pos, bones, offsets):
    """Positions (n, k, 3) of points given by bone names and offsets (k, 3)."""
    offsets = np.asarray(offsets, dtype=float)
    out = np.empty((next(iter(pos.values())).shape[0], len(bones), 3))
    names = np.asarray(bones)
    for b in dict.fromkeys(bones):
        idx = np.flatnonzero(names == b)
        out[:, idx] = pos[b][:, None, :] + np.swapaxes(rot[b] @ offsets[idx].T, 1, 2)
    return out


# --------------------------------------------------------------------------
# motions.  Angles are written for the left side in anatomical terms and
# converted to the (ax, ay, az) convention of `_joint_rotation`; right-side
# bones receive the same convention and are mirrored in the kinematics.

def _hip(flex, abd=0.0, ext_rot=0.0):
    return _stack(abd, -np.asarray(flex), ext_rot)


def _knee(flex):
    return _stack(0.0, flex, 0.0)


def _ankle(dorsi, inversion=0.0):
    return _stack(-np.asarray(inversion), -np.asarray(dorsi), 0.0)


def _toes(extension):
    return _stack(0.0, -np.asarray(extension), 0.0)


def _shoulder(flex, abd=0.0, ext_rot=0.0):
    return _stack(abd, -np.asarray(flex), ext_rot)


def _elbow(flex, pronation=0.0):
    return _stack(0.0, -np.asarray(flex), -np.asarray(pronation))


def _wrist(flex, radial_dev=0.0):
    return _stack(-np.asarray(flex), -np.asarray(radial_dev), 0.0)


def _clavicle(elevation, protraction=0.0):
    return _stack(elevation, 0.0, -np.asarray(protraction))


def _spine(flex, bend_left=0.0, twist_left=0.0):
    return _stack(-np.asarray(bend_left), flex, twist_left)


def _root(obliquity_left_up=0.0, tilt_anterior=0.0, yaw_left=0.0):
    return _stack(obliquity_left_up, tilt_anterior, yaw_left)


def _stack(ax, ay, az):
    """Angles (..., 3) = (ax, ay, az), broadcast against each other."""
    return np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=float)
                                          for v in (ax, ay, az))), axis=-1)


@dataclass
class _MotionSpec:
    angles_deg: dict[str, np.ndarray]
    root_deg: np.ndarray
    flight_mm: np.ndarray | None = None     # (n,) added root height
    support_left: np.ndarray | None = None  # (n,) share of the left foot
    world_yaw: dict | None = None           # see _forward_kinematics


def _periodic_spline(knots_pct, values):
    """Periodic C2 curve through (phase %, value) knots, phase in [0, 1)."""
    x = np.asarray(knots_pct, dtype=float) / 100.0
    y = np.asarray(values, dtype=float)
    spline = CubicSpline(np.append(x, x[0] + 1.0), np.append(y, y[0]),
                         bc_type="periodic")
    return lambda u: spline(np.mod(u - x[0], 1.0) + x[0])


def _periodic_pchip(knots_pct, values):
    """Periodic shape-preserving C1 curve through (phase %, value) knots."""
    x = np.asarray(knots_pct, dtype=float) / 100.0
    y = np.asarray(values, dtype=float)
    xe = np.concatenate([x - 1.0, x, x + 1.0, [x[0] + 2.0]])
    ye = np.concatenate([y, y, y, [y[0]]])
    interp = PchipInterpolator(xe, ye)
    return lambda u: interp(np.mod(u, 1.0))


def _smooth_noise(t, rng, amp, fmin=0.1, fmax=0.6, k=3):
    """Sum of k random sinusoids with RMS ~ amp (smooth, zero mean)."""
    freqs = rng.uniform(fmin, fmax, k)
    phases = rng.uniform(0.0, 2.0 * np.pi, k)
    a = amp * math.sqrt(2.0 / k)
    return a * np.sin(2.0 * np.pi * freqs[:, None] * t[None, :]
                      + phases[:, None]).sum(axis=0)


def _motion_static(t, rng):
    def sway(amp, fmin=0.1, fmax=0.6):
        return _smooth_noise(t, rng, amp, fmin, fmax)
    angles = {}
    lean = sway(0.4)       # ankle strategy: the whole body leans over the feet
    lateral = sway(0.3)    # hip strategy: pelvis shifts sideways (parallelogram)
    yaw = sway(0.5)
    knee = 3.0 + sway(0.5)
    toe_out = 6.0 + rng.normal(0.0, 1.5)
    for side, sgn in (("_l", 1.0), ("_r", -1.0)):
        angles["thigh" + side] = _hip(0.0, 1.0 + sgn * lateral, 6.0 - sgn * yaw)
        angles["shank" + side] = _knee(knee)
        angles["upperarm" + side] = _shoulder(sway(2.0), 4.0 + sway(1.0), sway(2.0))
        angles["forearm" + side] = _elbow(10.0 + sway(2.0), sway(3.0))
        angles["hand" + side] = _wrist(5.0 + sway(2.0), sway(1.5))
        angles["clavicle" + side] = _clavicle(sway(1.0), sway(1.0))
    breath = 0.6 * np.sin(2.0 * np.pi * t / rng.uniform(3.5, 5.0))
    angles["abdomen"] = _spine(sway(0.5), sway(0.5), sway(0.8))
    angles["lower_thorax"] = _spine(breath + sway(0.3), sway(0.3), sway(0.5))
    angles["thorax"] = _spine(0.5 * breath + sway(0.2), sway(0.1), sway(0.2))
    angles["neck"] = _spine(sway(1.5), sway(1.0), sway(2.0))
    angles["head"] = _spine(sway(2.0, 0.1, 0.8), sway(1.0), sway(3.0, 0.1, 0.8))
    root = _root(0.0, lean, yaw)
    flat = {"foot_l": (1.0, toe_out), "foot_r": (1.0, toe_out)}
    return _MotionSpec(angles, root, world_yaw=flat)


# Normative-like gait curves, phase 0 = left initial contact (% of cycle,
# degrees).  Hip angles are relative to an upright pelvis (thigh angles).
# The knots were adjusted so that the heel of the leading foot reaches the
# floor at initial contact and the swing foot clears the floor by ~15 mm.
_GAIT_KNOTS = {
    "hip_flex": ([0, 10, 20, 30, 38, 50, 55, 62, 72, 85, 92],
                 [21, 18, 10, 1, -7, -19, -20, -12, 7, 25, 25]),
    "knee_flex": ([0, 5, 15, 25, 35, 42, 50, 55, 62, 70, 73, 80, 88, 95],
                  [2, 9, 17, 10, 4, 5, 15, 26, 42, 61, 63, 53, 25, 4]),
    "ankle_dorsi": ([0, 7, 15, 30, 45, 52, 60, 64, 70, 76, 82, 90],
                    [0, -6, 2, 8, 12, 8, -10, -15, -6, 2, 4, 2]),
    "toes_ext": ([0, 10, 40, 50, 58, 64, 72, 90],
                 [10, 0, 5, 20, 35, 25, 10, 15]),
    "hip_abd": ([0, 12, 25, 45, 60, 70, 80, 95],
                [-2, -6, -7, -3, 3, 5, 3, -1]),
}


@functools.lru_cache(maxsize=1)
def _gait_curves():
    return {k: _periodic_spline(x, y) for k, (x, y) in _GAIT_KNOTS.items()}


def _motion_walk(t, rng):
    period = 1.12 * (1.0 + _truncated_normal(rng, 0.04))
    a_leg = 1.0 + _truncated_normal(rng, 0.04)
    a_arm = 1.0 + _truncated_normal(rng, 0.15)
    a_pelvis = 1.0 + _truncated_normal(rng, 0.1)
    phase0 = rng.uniform()
    gait = _gait_curves()
    u = t / period + phase0
    w = 2.0 * np.pi * u
    angles = {}
    for side, shift in (("_l", 0.0), ("_r", 0.5)):
        v = u + shift
        ws = 2.0 * np.pi * v
        angles["thigh" + side] = _hip(2.0 + a_leg * gait["hip_flex"](v),
                                      gait["hip_abd"](v),
                                      5.0 + 4.0 * np.sin(ws))
        angles["shank" + side] = _knee(a_leg * gait["knee_flex"](v))
        angles["foot" + side] = _ankle(a_leg * gait["ankle_dorsi"](v),
                                       2.0 * np.sin(ws))
        angles["toes" + side] = _toes(gait["toes_ext"](v))
        # arm swings opposite to the ipsilateral leg, slightly lagging
        arm = np.cos(ws - 0.3)
        angles["upperarm" + side] = _shoulder(5.0 - 17.0 * a_arm * arm,
                                              8.0 + 1.5 * np.cos(2.0 * ws), 0.0)
        angles["forearm" + side] = _elbow(22.0 - 8.0 * a_arm * np.cos(ws - 0.6), 0.0)
        angles["hand" + side] = _wrist(6.0 - 3.0 * np.cos(ws - 0.8), 0.0)
        angles["clavicle" + side] = _clavicle(1.0 * np.cos(2.0 * ws),
                                              -3.0 * a_arm * arm)
    twist = 4.0 * a_pelvis * np.cos(w)
    obliquity = 4.0 * a_pelvis * np.sin(w + 0.5)
    angles["abdomen"] = _spine(2.0 + 1.0 * np.cos(2.0 * w), -0.5 * obliquity, twist)
    angles["lower_thorax"] = _spine(1.5, -0.2 * obliquity, 0.7 * twist)
    angles["thorax"] = _spine(0.5 + 0.5 * np.cos(2.0 * w), -0.1 * obliquity, 0.3 * twist)
    angles["neck"] = _spine(-1.0, 0.2 * obliquity, -1.5 * twist)
    angles["head"] = _spine(-1.0 - 1.0 * np.cos(2.0 * w - 0.5), 0.0, -1.0 * twist)
    root = _root(obliquity, 1.0 + 1.5 * np.cos(2.0 * w + 0.6),
                 -5.0 * a_pelvis * np.cos(w))
    support_left = _gait_support(u)
    return _MotionSpec(angles, root, support_left=support_left)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _gait_support(u, double_support=0.1, toe_off=0.6):
    """Share (n,) of the left foot in the support; phase 0 = left contact."""
    v = np.mod(u, 1.0)
    on = _smoothstep(v / double_support)
    off = 1.0 - _smoothstep((v - (toe_off - double_support)) / double_support)
    return np.where(v < toe_off - double_support, on, off)


def _motion_rom(t, rng):
    """Clinical-calibration-like range of motion.

    All joints move continuously in combination (periods 1-3.5 s, so every
    segment moves relative to its neighbours in any ~3 s window); a slow
    16 s modulation emphasises the arms, the forearms/hands, the trunk/head
    and the legs in turn.
    """
    def osc(period):
        p = period * (1.0 + _truncated_normal(rng, 0.05))
        return np.sin(2.0 * np.pi * t / p + rng.uniform(0.0, 2.0 * np.pi))

    slow = 16.0
    t0 = rng.uniform(0.0, slow)
    m = [0.75 + 0.25 * np.cos(2.0 * np.pi * ((t + t0) / slow - k / 4.0))
         for k in range(4)]
    m_arm, m_fore, m_trunk, m_leg = m
    angles = {}
    leg_period = 2.8 * (1.0 + _truncated_normal(rng, 0.05))
    leg_phase = rng.uniform(0.0, 2.0 * np.pi)
    lift = np.sin(2.0 * np.pi * t / leg_period + leg_phase)
    mix = 0.5 + 0.5 * osc(6.0)          # flexion- vs abduction-dominated lifts
    flat = {}
    lifted = {}
    for side, sgn in (("_l", 1.0), ("_r", -1.0)):
        abd = 75.0 + 75.0 * m_arm * osc(2.6)
        flex = 35.0 + 55.0 * m_arm * osc(3.0)
        angles["upperarm" + side] = _shoulder(flex, abd, 35.0 * m_arm * osc(1.9))
        angles["clavicle" + side] = _clavicle(
            2.0 + 0.12 * abd + 5.0 * osc(2.9), 0.12 * flex + 8.0 * osc(3.3))
        angles["forearm" + side] = _elbow(65.0 + 55.0 * m_fore * osc(1.7),
                                          45.0 * m_fore * osc(2.3))
        angles["hand" + side] = _wrist(40.0 * m_fore * osc(1.3),
                                       15.0 * m_fore * osc(2.1))
        # this leg lifted (0..1); both feet are down while abs(lift) < 0.3
        g = np.clip((sgn * lift - 0.3) / 0.7, 0.0, None) ** 1.5
        angles["thigh" + side] = _hip(
            (75.0 * mix * m_leg + 10.0) * g + 2.0,
            (35.0 * (1.0 - mix) * m_leg + 5.0) * g,
            5.0 + 25.0 * g * osc(1.9))
        angles["shank" + side] = _knee(3.0 + 97.0 * m_leg * g)
        angles["foot" + side] = _ankle(2.0 + 25.0 * g * osc(1.1),
                                       15.0 * g * osc(1.6))
        angles["toes" + side] = _toes(20.0 * g * (0.5 + 0.5 * osc(1.4)))
        lifted[side] = _smoothstep(g / 0.05)
        stance = 1.0 - _smoothstep(g / 0.15)
        flat["thigh" + side] = (stance, 4.0)     # stance leg stays upright
        flat["foot" + side] = (stance, 7.0)      # and its foot flat
    angles["abdomen"] = _spine(12.0 + 15.0 * m_trunk * osc(3.4),
                               10.0 * m_trunk * osc(2.7), 15.0 * m_trunk * osc(2.4))
    angles["lower_thorax"] = _spine(4.0 + 6.0 * m_trunk * osc(3.1),
                                    5.0 * m_trunk * osc(2.2), 9.0 * m_trunk * osc(2.9))
    angles["thorax"] = _spine(1.0 + 2.0 * m_trunk * osc(2.6),
                              1.5 * m_trunk * osc(3.5), 3.0 * m_trunk * osc(2.1))
    angles["neck"] = _spine(10.0 * m_trunk * osc(2.5), 8.0 * m_trunk * osc(3.2),
                            20.0 * m_trunk * osc(2.8))
    angles["head"] = _spine(20.0 * m_trunk * osc(2.2), 12.0 * m_trunk * osc(3.1),
                            35.0 * m_trunk * osc(2.8))
    root = _root(3.0 * osc(3.3), 4.0 * osc(2.9), 6.0 * osc(3.7))
    support_left = 0.5 + 0.5 * (lifted["_r"] - lifted["_l"])
    return _MotionSpec(angles, root, support_left=support_left, world_yaw=flat)


def _motion_squat(t, rng):
    period = 3.2 * (1.0 + _truncated_normal(rng, 0.05))
    depth = 0.5 - 0.5 * np.cos(2.0 * np.pi * (t / period + rng.uniform()))
    depth = depth * (0.9 + _truncated_normal(rng, 0.05))
    toe_out = 10.0 + rng.normal(0.0, 2.0)
    angles = {}
    for side in ("_l", "_r"):
        # flexion in the sagittal plane only, so both feet stay planted
        angles["thigh" + side] = _hip(2.0 + 103.0 * depth)
        angles["shank" + side] = _knee(3.0 + 115.0 * depth)
        angles["upperarm" + side] = _shoulder(85.0 * depth, 6.0 + 4.0 * depth)
        angles["forearm" + side] = _elbow(10.0 + 15.0 * depth)
        angles["hand" + side] = _wrist(5.0 + 5.0 * depth)
        angles["clavicle" + side] = _clavicle(3.0 * depth, 8.0 * depth)
    angles["abdomen"] = _spine(10.0 * depth)
    angles["lower_thorax"] = _spine(7.0 * depth)
    angles["thorax"] = _spine(3.0 * depth)
    angles["neck"] = _spine(-12.0 * depth)
    angles["head"] = _spine(-8.0 * depth)
    root = _root(0.0, 20.0 * depth, 0.0)
    flat = {"foot_l": (1.0, toe_out), "foot_r": (1.0, toe_out)}
    return _MotionSpec(angles, root, world_yaw=flat)


_JUMP_KNOTS = [0, 15, 35, 44, 50, 59, 68, 73, 85]
_FLIGHT = (0.50, 0.68)     # take-off and landing, fraction of the cycle


def _motion_jump(t, rng):
    period = 2.2 * (1.0 + _truncated_normal(rng, 0.04))
    u = t / period + rng.uniform()
    crouch = _periodic_pchip(_JUMP_KNOTS, [0, 0, 1, 0.45, 0, 0, 0.1, 0.5, 0.1])(u)
    plantar = _periodic_pchip(_JUMP_KNOTS, [0, 0, 0, 0.4, 1, 0.6, 0.8, 0, 0])(u)
    arms = _periodic_pchip(_JUMP_KNOTS, [0, 0, -45, 60, 150, 160, 80, 30, 5])(u)
    angles = {}
    for side in ("_l", "_r"):
        # thigh, shank and foot stay in the sagittal plane (feet planted);
        # the ankle keeps the foot flat whenever it is not plantar-flexed
        angles["thigh" + side] = _hip(2.0 + 80.0 * crouch)
        angles["shank" + side] = _knee(3.0 + 87.0 * crouch)
        angles["foot" + side] = _ankle(1.0 + 27.0 * crouch - 35.0 * plantar)
        angles["toes" + side] = _toes(25.0 * plantar * (1.0 - plantar) * 4.0)
        angles["upperarm" + side] = _shoulder(arms, 8.0)
        angles["forearm" + side] = _elbow(15.0 + 0.1 * np.abs(arms))
        angles["clavicle" + side] = _clavicle(0.06 * np.clip(arms, 0, None))
    angles["abdomen"] = _spine(8.0 * crouch)
    angles["lower_thorax"] = _spine(8.0 * crouch)
    angles["thorax"] = _spine(4.0 * crouch)
    angles["neck"] = _spine(-10.0 * crouch)
    root = _root(0.0, 20.0 * crouch, 0.0)
    ph = np.mod(u, 1.0)
    tau = (ph - _FLIGHT[0]) * period
    t_flight = (_FLIGHT[1] - _FLIGHT[0]) * period
    in_flight = (tau > 0.0) & (tau < t_flight)
    flight = np.where(in_flight, 0.5 * 9810.0 * tau * (t_flight - tau), 0.0)
    return _MotionSpec(angles, root, flight)


_MOTIONS: dict[str, Callable[[np.ndarray, np.random.Generator], _MotionSpec]] = {
    "static": _motion_static,
    "walk": _motion_walk,
    "rom": _motion_rom,
    "squat": _motion_squat,
    "jump": _motion_jump,
}
SYNTHETIC_MOTIONS: tuple[str, ...] = tuple(_MOTIONS)
"""Names of the built-in motions."""


def _evaluate_motion(motion, t, rng):
    return _MOTIONS[motion](t, rng)


# --------------------------------------------------------------------------
# simulation

_CONTACT_TAU_MM = 4.0


def _contact_offsets(subject):
    bones = [b for b, _ in _CONTACT_POINTS]
    offs = np.array([np.asarray(o) * np.asarray(subject.bone_scale[b])
                     for b, o in _CONTACT_POINTS])
    return bones, offs


def _softmin_weights(z):
    w = np.exp(-(z - z.min(axis=1, keepdims=True)) / _CONTACT_TAU_MM)
    return w / w.sum(axis=1, keepdims=True)


def _place_on_floor(subject, rot, pos, rate_hz, flight_mm, support_left=None):
    """Root translation (n, 3) that keeps the support foot on the floor.

    The support is a soft-min over the foot contact points (weights
    softmax(-z / tau)); the root moves so that the weighted support height
    is 0 and the weighted support does not slide horizontally.  With
    `support_left` (gait), the horizontal support is shared between the
    feet by that schedule instead (soft-min within each foot).
    """
    bones, offs = _contact_offsets(subject)
    contact = _attach(rot, pos, bones, offs)            # (n, c, 3)
    z = contact[..., 2]
    w = _softmin_weights(z)
    n = z.shape[0]
    root = np.zeros((n, 3))
    root[:, 2] = -(w * z).sum(axis=1)
    if support_left is not None:
        half = z.shape[1] // 2                           # left points first
        share = np.asarray(support_left)[:, None]
        w = np.concatenate([share * _softmin_weights(z[:, :half]),
                            (1.0 - share) * _softmin_weights(z[:, half:])], axis=1)
    if n > 1:
        vel = np.gradient(contact[..., :2], 1.0 / rate_hz, axis=0)
        v_root = -(w[..., None] * vel).sum(axis=1)
        step = 0.5 * (v_root[1:] + v_root[:-1]) / rate_hz
        root[1:, :2] = np.cumsum(step, axis=0)
        root[:, :2] -= root[:, :2].mean(axis=0)
    if flight_mm is not None:
        root[:, 2] += flight_mm
    return root


def _simulate(subject, motion, n_frames, rate_hz, rng_motion):
    """Bone rotations and world origins, before heading/up-axis mapping."""
    t = np.arange(n_frames) / rate_hz
    spec = _evaluate_motion(motion, t, rng_motion)
    rot, pos = _forward_kinematics(subject, spec.angles_deg, spec.root_deg,
                                   n_frames, spec.world_yaw)
    root = _place_on_floor(subject, rot, pos, rate_hz, spec.flight_mm,
                           spec.support_left)
    pos = {b: p + root for b, p in pos.items()}
    return rot, pos


def _output_transform(heading_deg, up_axis):
    h = math.radians(heading_deg)
    c, s = math.cos(h), math.sin(h)
    m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    if up_axis == "y":
        m = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]) @ m
    return m


def _soft_tissue(rng, t, n_markers, amp_mm):
    """Smooth per-marker wobble (n, k, 3) in the bone frame, RMS |d| ~ amp."""
    k = 3
    freqs = rng.uniform(0.5, 3.0, (n_markers, k))
    phases = rng.uniform(0.0, 2.0 * np.pi, (n_markers, k))
    dirs = rng.standard_normal((n_markers, k, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    a = amp_mm * math.sqrt(2.0 / k)
    waves = np.sin(2.0 * np.pi * freqs[None] * t[:, None, None] + phases[None])
    return a * np.einsum("nmk,mkd->nmd", waves, dirs)


def generate_trial(*, marker_set: str = "cmu41", motion: str = "walk",
                   duration_s: float = 5.0, rate_hz: float = 120.0,
                   height_m: float = 1.75, seed: int = 0,
                   subject_variation: bool = True, noise_mm: float = 0.0,
                   soft_tissue_mm: float = 0.0, up_axis: str = "z",
                   heading_deg: float = 0.0) -> SyntheticTrial:
    """Generate marker trajectories of a synthetic subject with ground truth.

    Parameters
    ----------
    marker_set : {"cmu41", "pig"}, default "cmu41"
        Marker set (see `SYNTHETIC_MARKER_SETS`).
    motion : {"static", "walk", "rom", "squat", "jump"}, default "walk"
        ``"static"``: quiet standing with small sway; ``"walk"``: level gait
        (cycle ~1.05 s, ~1.3 m/s, arm swing, pelvis rotation/obliquity);
        ``"rom"``: range-of-motion calibration (large shoulder, elbow,
        wrist, hip, knee, ankle, trunk and head motion, every segment moving
        relative to its neighbours within any ~3 s window); ``"squat"``:
        repeated deep squats; ``"jump"``: repeated countermovement jumps.
    duration_s : float, default 5.0
        Trial length; ``round(duration_s * rate_hz)`` frames (at least 1).
    rate_hz : float, default 120.0
        Frame rate.
    height_m : float, default 1.75
        Stature in metres.
    seed : int, default 0
        Non-negative seed for the subject, the motion's small variations,
        the soft-tissue wobble and the noise.  Same arguments, same output.
    subject_variation : bool, default True
        False gives the generic (mean) subject of `generate_subject`.
    noise_mm : float, default 0.0
        Standard deviation of white measurement noise per coordinate, mm.
    soft_tissue_mm : float, default 0.0
        RMS amplitude of a smooth (0.5-3 Hz) per-marker displacement in the
        bone frame, so that markers on one bone are only nearly rigid.
    up_axis : {"z", "y"}, default "z"
        Vertical coordinate of the output.
    heading_deg : float, default 0.0
        Initial facing direction, counter-clockwise about the vertical from
        the +x axis (for ``up_axis="y"``: from +x towards -z).

    Returns
    -------
    SyntheticTrial
        ``points_mm`` has shape ``(n_frames, n_markers, 3)``, no NaN.
    """
    _check_choice("marker_set", marker_set, SYNTHETIC_MARKER_SETS)
    _check_choice("motion", motion, _MOTIONS)
    _check_choice("up_axis", up_axis, ("z", "y"))
    duration_s = _check_float("duration_s", duration_s, low=0.0, low_open=True)
    rate_hz = _check_float("rate_hz", rate_hz, low=0.0, low_open=True)
    noise_mm = _check_float("noise_mm", noise_mm, low=0.0)
    soft_tissue_mm = _check_float("soft_tissue_mm", soft_tissue_mm, low=0.0)
    heading_deg = _check_float("heading_deg", heading_deg)
    seed = _check_seed(seed)
    n_frames = max(1, int(round(duration_s * rate_hz)))

    subject = generate_subject(height_m=height_m, seed=seed,
                               variation=subject_variation)
    rot, pos = _simulate(subject, motion, n_frames, rate_hz,
                         np.random.default_rng([seed, 2]))
    labels = SYNTHETIC_MARKER_SETS[marker_set]
    placed = subject.marker_offsets_mm[marker_set]
    bones = [placed[m][0] for m in labels]
    offsets = np.array([placed[m][1] for m in labels])
    if soft_tissue_mm > 0.0:
        t = np.arange(n_frames) / rate_hz
        wobble = _soft_tissue(np.random.default_rng([seed, 3]), t,
                              len(labels), soft_tissue_mm)
        points = np.empty((n_frames, len(labels), 3))
        names = np.asarray(bones)
        for b in dict.fromkeys(bones):
            idx = np.flatnonzero(names == b)
            local = offsets[idx][None] + wobble[:, idx]
            points[:, idx] = pos[b][:, None] + local @ np.swapaxes(rot[b], 1, 2)
    else:
        points = _attach(rot, pos, bones, offsets)
    points = points @ _output_transform(heading_deg, up_axis).T
    if noise_mm > 0.0:
        points += noise_mm * np.random.default_rng([seed, 4]).standard_normal(points.shape)
    return SyntheticTrial(points_mm=points, labels=labels, rate_hz=rate_hz,
                          marker_set=marker_set, motion=motion, up_axis=up_axis,
                          subject=subject)


def neutral_pose(*, marker_set: str = "cmu41", subject: Subject | None = None,
                 up_axis: str = "z") -> np.ndarray:
    """Marker positions in the neutral pose, standing on the floor.

    The neutral pose has every joint angle at zero: upright, arms hanging
    with the thumbs forward, feet parallel and flat, facing +x.  The pelvis
    (mid-point of the hip joint centres) is above the origin.

    Parameters
    ----------
    marker_set : {"cmu41", "pig"}, default "cmu41"
    subject : Subject, optional
        Defaults to the generic 1.75 m subject
        (``generate_subject(variation=False)``).
    up_axis : {"z", "y"}, default "z"

    Returns
    -------
    ndarray of shape (n_markers, 3)
        Positions in mm, in the canonical order of `marker_set_names`.
    """
    _check_choice("marker_set", marker_set, SYNTHETIC_MARKER_SETS)
    _check_choice("up_axis", up_axis, ("z", "y"))
    if subject is None:
        subject = generate_subject(variation=False)
    elif not isinstance(subject, Subject):
        raise TypeError(f"subject must be a Subject, got {type(subject).__name__}")
    rot, pos = _forward_kinematics(subject, {}, np.zeros((1, 3)), 1)
    root = _place_on_floor(subject, rot, pos, 1.0, None)
    pos = {b: p + root for b, p in pos.items()}
    labels = SYNTHETIC_MARKER_SETS[marker_set]
    placed = subject.marker_offsets_mm[marker_set]
    points = _attach(rot, pos, [placed[m][0] for m in labels],
                     [placed[m][1] for m in labels])[0]
    return points @ _output_transform(0.0, up_axis).T
