"""Marker sets and their topological model.

A :class:`MarkerSet` names the markers of a capture protocol, groups them
into rigid *segments* (the paper's rigid bodies), links each segment to a
parent segment (an articulated tree rooted at the pelvis/waist) and records
the markers that neighbouring segments share, through which labels
propagate (Huang & Xia, §3.3).

Two marker sets are built in (``cmu41`` and ``pig``); users describe their
own in TOML (see :func:`marker_set_from_toml` and ``examples/*.toml``)::

    [marker_set]
    name = "my-lower-body"
    root = "pelvis"                       # optional: must be the first segment
    markers = ["LASI", "RASI", ...]       # optional: defaults to the union of the segments
    description = "free text"
    variable = ["LTH1", "RTH1"]           # optional: markers placed differently on every subject

    [aliases]                             # optional: other names for the same marker
    RBAC = "RBAK"

    [[segment]]
    name = "pelvis"
    markers = ["LASI", "RASI", "LPSI", "RPSI"]

    [[segment]]
    name = "left_thigh"
    parent = "pelvis"
    markers = ["LTH1", "LTH2", "LTH3", "LLFC"]
    # shared = [...]  optional; defaults to the markers this segment has in common with its parent

Segments are listed in propagation order: every segment comes after its
parent. A marker may belong to several segments (that is what *shared*
means); every marker must belong to at least one.

This module is pure: it parses TOML *text* and never opens a file.
"""

from __future__ import annotations

import difflib
import tomllib
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping

__all__ = [
    "MarkerSetError",
    "Segment",
    "MarkerSet",
    "builtin_marker_set",
    "BUILTIN_MARKER_SETS",
    "marker_set_from_toml",
    "marker_set_from_dict",
]


class MarkerSetError(ValueError):
    """A marker-set definition is invalid (the message says where and why)."""


@dataclass(frozen=True)
class Segment:
    """One rigid segment of a marker set.

    Parameters
    ----------
    name : str
        Segment name, unique within the marker set.
    markers : tuple of str
        The markers rigidly attached to this segment (at least 1).
    parent : str or None
        The neighbouring segment that is labeled before this one, or None
        for the root.
    shared : tuple of str
        Markers this segment shares with its parent (the paper's "lost"
        points): labels reach the segment through them.
    """

    name: str
    markers: tuple[str, ...]
    parent: str | None = None
    shared: tuple[str, ...] = ()


@dataclass(frozen=True)
class MarkerSet:
    """A named set of markers with its segment tree.

    Parameters
    ----------
    name : str
        Marker-set name (``"cmu41"``, ``"pig"``, or the user's).
    markers : tuple of str
        All marker names, in canonical (output) order.
    segments : tuple of Segment
        Rigid segments in propagation order (each after its parent).
    aliases : mapping of str to str
        Alternative input names mapped to canonical marker names (e.g.
        ``{"RBAK": "RBAC"}``), used when reading labeled trials.
    description : str
        Free text.
    variable : tuple of str
        Markers whose placement varies a lot between subjects (wands,
        freely placed markers such as UPA, THI, SHN). They weigh less in
        shape comparisons against a template from another subject.
    """

    name: str
    markers: tuple[str, ...]
    segments: tuple[Segment, ...]
    aliases: Mapping[str, str] = field(default_factory=dict, hash=False)
    description: str = ""
    variable: tuple[str, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "aliases", MappingProxyType(dict(self.aliases)))
        object.__setattr__(self, "variable", tuple(self.variable))
        _validate(self)

    def __reduce__(self):
        # The aliases' read-only view does not pickle; rebuild (and revalidate) from the fields.
        return (type(self), (self.name, self.markers, self.segments, dict(self.aliases), self.description,
                             self.variable))

    # -- lookups -----------------------------------------------------------
    @property
    def root(self) -> Segment:
        """The root segment (the first in propagation order)."""
        return self.segments[0]

    @property
    def n_markers(self) -> int:
        return len(self.markers)

    def segment(self, name: str) -> Segment:
        """Return the segment called *name* (KeyError names the known ones)."""
        for seg in self.segments:
            if seg.name == name:
                return seg
        raise KeyError(f"marker set {self.name!r} has no segment {name!r}; "
                       f"segments: {', '.join(s.name for s in self.segments)}")

    def index(self, marker: str) -> int:
        """Index of *marker* (canonical name or alias) in :attr:`markers`."""
        canonical = self.canonical(marker)
        if canonical is None:
            raise KeyError(f"marker set {self.name!r} has no marker {marker!r}")
        return self.markers.index(canonical)

    def canonical(self, name: str) -> str | None:
        """Canonical marker name for an input *name*, or None when it is not a marker of this set.

        Matching ignores case and a subject prefix (``Subject:LFHD``).
        """
        bare = name.rsplit(":", 1)[-1].strip()
        lookup = self._lookup()
        return lookup.get(bare) or lookup.get(bare.upper())

    def _lookup(self) -> dict[str, str]:
        cache = self.__dict__.get("_lookup_cache")
        if cache is None:
            cache = {}
            for m in self.markers:
                cache[m] = m
                cache.setdefault(m.upper(), m)
            for a, m in self.aliases.items():
                cache.setdefault(a, m)
                cache.setdefault(a.upper(), m)
            object.__setattr__(self, "_lookup_cache", cache)
        return cache

    def children(self, name: str) -> tuple[Segment, ...]:
        """Segments whose parent is *name*, in propagation order."""
        return tuple(s for s in self.segments if s.parent == name)

    def segment_indices(self, name: str) -> tuple[int, ...]:
        """Marker indices (into :attr:`markers`) of segment *name*."""
        return tuple(self.markers.index(m) for m in self.segment(name).markers)

    def segments_of(self, marker: str) -> tuple[str, ...]:
        """Names of the segments that contain *marker*."""
        m = self.canonical(marker)
        return tuple(s.name for s in self.segments if m in s.markers)

    def to_dict(self) -> dict:
        """A plain-data description (JSON/TOML-ready) that :func:`marker_set_from_dict` reads back."""
        return {
            "marker_set": {"name": self.name, "markers": list(self.markers),
                           "root": self.root.name, "description": self.description,
                           "variable": list(self.variable)},
            "aliases": dict(self.aliases),
            "segment": [
                {"name": s.name, "markers": list(s.markers),
                 **({"parent": s.parent} if s.parent else {}),
                 **({"shared": list(s.shared)} if s.shared else {})}
                for s in self.segments
            ],
        }


def _suggest(name: str, known) -> str:
    close = difflib.get_close_matches(name, list(known), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _validate(ms: MarkerSet) -> None:
    where = f"marker set {ms.name!r}"
    if not ms.name:
        raise MarkerSetError("marker set: 'name' must be a non-empty string")
    if not ms.segments:
        raise MarkerSetError(f"{where}: expected at least one [[segment]], got none")
    seen = set()
    for m in ms.markers:
        if not isinstance(m, str) or not m.strip():
            raise MarkerSetError(f"{where}: marker names must be non-empty strings, got {m!r}")
        if m in seen:
            raise MarkerSetError(f"{where}: duplicate marker name {m!r} in 'markers'")
        seen.add(m)
    names = set()
    in_segment = set()
    for i, seg in enumerate(ms.segments):
        sw = f"{where}, segment #{i + 1} ({seg.name!r})"
        if seg.name in names:
            raise MarkerSetError(f"{sw}: duplicate segment name {seg.name!r}")
        if not seg.markers:
            raise MarkerSetError(f"{sw}: expected at least 1 marker, got none")
        if len(set(seg.markers)) != len(seg.markers):
            dup = sorted({m for m in seg.markers if seg.markers.count(m) > 1})
            raise MarkerSetError(f"{sw}: marker listed twice: {', '.join(dup)}")
        for m in seg.markers:
            if m not in seen:
                raise MarkerSetError(f"{sw}: unknown marker {m!r}{_suggest(m, seen)}; "
                                     f"expected one of the marker set's markers")
            in_segment.add(m)
        if i == 0:
            if seg.parent is not None:
                raise MarkerSetError(f"{sw}: the root (first) segment cannot have a parent, "
                                     f"got parent {seg.parent!r}")
        else:
            if seg.parent is None:
                raise MarkerSetError(
                    f"{sw}: unreachable by propagation: expected a 'parent' among the "
                    f"segments listed before it ({', '.join(sorted(names))}), got none")
            if seg.parent not in names:
                hint = (" (segments must be listed after their parent)"
                        if any(s.name == seg.parent for s in ms.segments) else
                        _suggest(seg.parent, [s.name for s in ms.segments]))
                raise MarkerSetError(f"{sw}: parent {seg.parent!r} is not a segment listed "
                                     f"before it{hint}; this segment is unreachable by propagation")
            parent = next(s for s in ms.segments if s.name == seg.parent)
            for m in seg.shared:
                if m not in seg.markers or m not in parent.markers:
                    raise MarkerSetError(f"{sw}: shared marker {m!r} must be on both this "
                                         f"segment and its parent {parent.name!r}")
        names.add(seg.name)
    missing = [m for m in ms.markers if m not in in_segment]
    if missing:
        raise MarkerSetError(f"{where}: markers on no segment cannot be labeled by "
                             f"propagation: {', '.join(missing)}")
    for m in ms.variable:
        if m not in seen:
            raise MarkerSetError(f"{where}: 'variable' lists unknown marker {m!r}{_suggest(m, seen)}")
    for a, m in ms.aliases.items():
        if m not in seen:
            raise MarkerSetError(f"{where}: alias {a!r} points to unknown marker {m!r}{_suggest(m, seen)}")
        if a in seen and a != m:
            raise MarkerSetError(f"{where}: alias {a!r} is itself a marker name")


_ALLOWED_TOP = {"marker_set", "aliases", "segment"}
_ALLOWED_HEAD = {"name", "markers", "root", "description", "variable"}
_ALLOWED_SEG = {"name", "markers", "parent", "shared"}


def _check_keys(d, allowed, where):
    if not isinstance(d, dict):
        raise MarkerSetError(f"{where}: expected a table, got {type(d).__name__}")
    for k in d:
        if k not in allowed:
            raise MarkerSetError(f"{where}: unknown key {k!r}{_suggest(k, allowed)}; "
                                 f"expected one of {', '.join(sorted(allowed))}")


def _str_list(v, where):
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise MarkerSetError(f"{where}: expected a list of strings, got {v!r}")
    return tuple(x.strip() for x in v)


def marker_set_from_dict(data: Mapping, *, source: str = "<dict>") -> MarkerSet:
    """Build a :class:`MarkerSet` from parsed TOML (or :meth:`MarkerSet.to_dict`) data.

    Parameters
    ----------
    data : mapping
        With keys ``marker_set`` (table), optional ``aliases`` (table) and
        ``segment`` (array of tables).
    source : str
        Where the data came from, used in error messages.

    Raises
    ------
    MarkerSetError
        On unknown keys, wrong types, unknown markers, duplicates, or
        segments unreachable by propagation.
    """
    _check_keys(data, _ALLOWED_TOP, source)
    head = data.get("marker_set")
    if head is None:
        raise MarkerSetError(f"{source}: missing [marker_set] table")
    _check_keys(head, _ALLOWED_HEAD, f"{source} [marker_set]")
    name = head.get("name")
    if not isinstance(name, str) or not name.strip():
        raise MarkerSetError(f"{source} [marker_set]: 'name' must be a non-empty string, got {name!r}")
    segs_raw = data.get("segment")
    if not isinstance(segs_raw, list) or not segs_raw:
        raise MarkerSetError(f"{source}: expected at least one [[segment]] table, got "
                             f"{type(segs_raw).__name__ if segs_raw is not None else 'none'}")
    segs = []
    for i, s in enumerate(segs_raw):
        w = f"{source} [[segment]] #{i + 1}"
        _check_keys(s, _ALLOWED_SEG, w)
        sname = s.get("name")
        if not isinstance(sname, str) or not sname:
            raise MarkerSetError(f"{w}: 'name' must be a non-empty string, got {sname!r}")
        if "markers" not in s:
            raise MarkerSetError(f"{w} ({sname!r}): missing 'markers'")
        segs.append({"name": sname, "markers": _str_list(s["markers"], f"{w} ({sname!r}) markers"),
                     "parent": s.get("parent"),
                     "shared": (_str_list(s["shared"], f"{w} ({sname!r}) shared")
                                if "shared" in s else None)})
        if segs[-1]["parent"] is not None and not isinstance(segs[-1]["parent"], str):
            raise MarkerSetError(f"{w} ({sname!r}): 'parent' must be a string, got {s['parent']!r}")
    root = head.get("root")
    if root is not None and not isinstance(root, str):
        raise MarkerSetError(f"{source} [marker_set]: 'root' must be a segment name (string), got {root!r}")
    if root is not None:
        idx = [i for i, s in enumerate(segs) if s["name"] == root]
        if not idx:
            raise MarkerSetError(f"{source} [marker_set]: root {root!r} is not a segment"
                                 f"{_suggest(root, [s['name'] for s in segs])}")
        if idx[0] != 0:
            raise MarkerSetError(f"{source} [marker_set]: root {root!r} must be listed first "
                                 f"(segments are in propagation order)")
    if "markers" in head:
        markers = _str_list(head["markers"], f"{source} [marker_set] markers")
    else:
        markers = []
        for s in segs:
            for m in s["markers"]:
                if m not in markers:
                    markers.append(m)
        markers = tuple(markers)
    by_name = {s["name"]: s for s in segs}
    segments = []
    for s in segs:
        shared = s["shared"]
        if shared is None:
            parent = by_name.get(s["parent"]) if s["parent"] else None
            shared = tuple(m for m in s["markers"] if parent and m in parent["markers"])
        segments.append(Segment(name=s["name"], markers=s["markers"], parent=s["parent"],
                                shared=shared))
    variable = _str_list(head.get("variable", []), f"{source} [marker_set] variable")
    aliases = data.get("aliases", {})
    if not isinstance(aliases, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                               for k, v in aliases.items()):
        raise MarkerSetError(f"{source} [aliases]: expected a table of name = \"MARKER\" strings")
    try:
        return MarkerSet(name=name.strip(), markers=markers, segments=tuple(segments),
                         aliases=aliases, description=str(head.get("description", "")),
                         variable=variable)
    except MarkerSetError as exc:
        raise MarkerSetError(f"{source}: {exc}") from None


def marker_set_from_toml(text: str, *, source: str = "<toml>") -> MarkerSet:
    """Parse a marker set from TOML *text* (see the module docstring for the format)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MarkerSetError(f"{source}: not valid TOML: {exc}") from None
    return marker_set_from_dict(data, source=source)


def _sided(prefix_markers: str) -> list[str]:
    return [f"{side}{m}" for side in "LR" for m in prefix_markers.split()]


def _cmu41() -> MarkerSet:
    head = "LFHD RFHD LBHD RBHD".split()
    thorax = "C7 T10 CLAV STRN RBAC".split()
    arm = "SHO UPA ELB FRM WRA WRB FIN"
    pelvis = "LFWT RFWT LBWT RBWT".split()
    leg = "THI KNE SHN ANK HEE TOE MT5"
    markers = head + thorax + _sided(arm) + pelvis + _sided(leg)
    segs = [Segment("pelvis", tuple(pelvis)),
            Segment("thorax", tuple(thorax), "pelvis"),
            Segment("head", tuple(head), "thorax")]
    for s in "LR":
        segs += [Segment(f"{s}_upper_arm", (f"{s}SHO", f"{s}UPA", f"{s}ELB"), "thorax"),
                 Segment(f"{s}_forearm", (f"{s}ELB", f"{s}FRM", f"{s}WRA", f"{s}WRB"),
                         f"{s}_upper_arm", (f"{s}ELB",)),
                 Segment(f"{s}_hand", (f"{s}WRA", f"{s}WRB", f"{s}FIN"), f"{s}_forearm",
                         (f"{s}WRA", f"{s}WRB"))]
    for s in "LR":
        segs += [Segment(f"{s}_thigh", (f"{s}THI", f"{s}KNE"), "pelvis"),
                 Segment(f"{s}_shank", (f"{s}KNE", f"{s}SHN", f"{s}ANK"), f"{s}_thigh", (f"{s}KNE",)),
                 Segment(f"{s}_foot", (f"{s}ANK", f"{s}HEE", f"{s}TOE", f"{s}MT5"), f"{s}_shank",
                         (f"{s}ANK",))]
    return MarkerSet(
        name="cmu41", markers=tuple(markers), segments=tuple(segs),
        aliases={"RBAK": "RBAC", "LASI": "LFWT", "RASI": "RFWT", "LPSI": "LBWT", "RPSI": "RBWT",
                 "LTIB": "LSHN", "RTIB": "RSHN"},
        description="CMU Graphics Lab / Vicon 41-marker full body",
        variable=("RBAC", *_sided("UPA FRM FIN THI SHN TOE")))


def _pig() -> MarkerSet:
    head = "LFHD RFHD LBHD RBHD".split()
    thorax = "C7 T10 CLAV STRN RBAK".split()
    arm = "SHO UPA ELB FRM WRA WRB FIN"
    pelvis = "LASI RASI LPSI RPSI".split()
    leg = "THI KNE TIB ANK HEE TOE"
    markers = head + thorax + _sided(arm) + pelvis + _sided(leg)
    segs = [Segment("pelvis", tuple(pelvis)),
            Segment("thorax", tuple(thorax), "pelvis"),
            Segment("head", tuple(head), "thorax")]
    for s in "LR":
        segs += [Segment(f"{s}_upper_arm", (f"{s}SHO", f"{s}UPA", f"{s}ELB"), "thorax"),
                 Segment(f"{s}_forearm", (f"{s}ELB", f"{s}FRM", f"{s}WRA", f"{s}WRB"),
                         f"{s}_upper_arm", (f"{s}ELB",)),
                 Segment(f"{s}_hand", (f"{s}WRA", f"{s}WRB", f"{s}FIN"), f"{s}_forearm",
                         (f"{s}WRA", f"{s}WRB"))]
    for s in "LR":
        segs += [Segment(f"{s}_thigh", (f"{s}THI", f"{s}KNE"), "pelvis"),
                 Segment(f"{s}_shank", (f"{s}KNE", f"{s}TIB", f"{s}ANK"), f"{s}_thigh", (f"{s}KNE",)),
                 Segment(f"{s}_foot", (f"{s}ANK", f"{s}HEE", f"{s}TOE"), f"{s}_shank", (f"{s}ANK",))]
    return MarkerSet(
        name="pig", markers=tuple(markers), segments=tuple(segs),
        aliases={"RBAC": "RBAK", "LFWT": "LASI", "RFWT": "RASI", "LBWT": "LPSI", "RBWT": "RPSI",
                 "LSHN": "LTIB", "RSHN": "RTIB"},
        description="Vicon Plug-in Gait full body (39 markers)",
        variable=("RBAK", *_sided("UPA FRM FIN THI TIB")))


_BUILDERS = {"cmu41": _cmu41, "pig": _pig}
BUILTIN_MARKER_SETS = tuple(_BUILDERS)


def mirror_name(name: str) -> str | None:
    """The left/right counterpart of a segment or marker name by its prefix (``L_knee`` ->
    ``R_knee``, ``LeftArm`` -> ``RightArm``, ``LASI`` -> ``RASI``), None without one."""
    for a, b in (("L_", "R_"), ("R_", "L_"), ("left_", "right_"), ("right_", "left_"),
                 ("Left", "Right"), ("Right", "Left"), ("L", "R"), ("R", "L")):
        if name.startswith(a):
            return b + name[len(a):]
    return None


def builtin_marker_set(name: str) -> MarkerSet:
    """Return a built-in marker set by name (``"cmu41"`` or ``"pig"``).

    Raises
    ------
    MarkerSetError
        When *name* is not a built-in marker set.
    """
    try:
        return _BUILDERS[name]()
    except KeyError:
        raise MarkerSetError(f"unknown marker set {name!r}{_suggest(name, _BUILDERS)}; "
                             f"built-in marker sets: {', '.join(_BUILDERS)}") from None
