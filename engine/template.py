"""Templates (the paper's topological model with geometry): what the labeler matches against.

A :class:`Template` is estimated from a *labeled* trial of any subject (or
from the built-in synthetic subject). It stores, for every segment of the
marker set:

- the segment's rigid reference shape (generalised Procrustes mean over
  many frames, not one), used for the local k-d tree and for similarity
  verification;
- where the segment's markers sit in the frame of its *context* segment
  (the nearest ancestor with at least three markers), as a per-axis mean
  and spread over the template trial: this is what tells a left arm from a
  right arm, or the front of the head from its back;

and, for the root segment, where every marker of the body sits in the root
frame (used to decide the root's orientation, e.g. which way is up).

This module is pure computation; reading a trial and writing the JSON
file happen at the edge (``kdlabel.replay``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._util import nanmean, nanmedian, quiet_nan

from .markersets import MarkerSet, marker_set_from_dict, mirror_name
from .rigid import apply_transform, fit_transform, procrustes_mean

__all__ = ["TemplateError", "SegmentModel", "Template", "build_template", "FORMAT_VERSION"]

FORMAT_VERSION = 1


class TemplateError(ValueError):
    """A template cannot be built or read (the message says why)."""


@dataclass(frozen=True)
class SegmentModel:
    """Geometry of one segment in a template.

    Attributes
    ----------
    name : str
    markers : tuple of str
    shape_mm : ndarray of shape (m, 3)
        Centred reference shape; NaN rows for markers absent from the template trial.
    context : str or None
        Segment whose frame :attr:`place_mean_mm` is expressed in.
    place_mean_mm, place_std_mm : ndarray of shape (m, 3)
        Per-axis mean and spread of each marker in the context segment's
        reference frame (NaN when unknown).
    rigidity_mm : float
        Largest within-segment distance std over the template trial.
    axis : ndarray of shape (3,)
        Main axis of :attr:`shape_mm` (its first principal direction).
    side_mean_mm, side_std_mm : ndarray of shape (m,)
        Each marker's coordinate along the direction that faces the parent
        segment, perpendicular to :attr:`axis` (mean and spread over the
        template trial). Which side of a segment faces its parent is an
        anatomical constant (e.g. the thumb side of the wrist faces the
        upper arm whenever the elbow is bent), which shape alone cannot
        tell across subjects. NaN when the segment has no parent.
    """

    name: str
    markers: tuple[str, ...]
    shape_mm: np.ndarray
    context: str | None
    place_mean_mm: np.ndarray
    place_std_mm: np.ndarray
    rigidity_mm: float
    axis: np.ndarray = None
    side_mean_mm: np.ndarray = None
    side_std_mm: np.ndarray = None
    reach_mean_mm: np.ndarray = None
    reach_std_mm: np.ndarray = None
    extras_dist_mm: np.ndarray = None

    def __post_init__(self):
        if self.extras_dist_mm is None:
            object.__setattr__(self, "extras_dist_mm", np.zeros((0, len(self.markers))))

    @property
    def present(self) -> np.ndarray:
        """(m,) bool: markers the template has geometry for."""
        return ~np.isnan(self.shape_mm[:, 0])


@dataclass(frozen=True)
class Template:
    """A labeled template for one marker set.

    Attributes
    ----------
    marker_set : MarkerSet
    segments : dict of str to SegmentModel
        In propagation order.
    body_mean_mm, body_std_mm : ndarray of shape (n_markers, 3)
        Every marker's position in the root segment's reference frame
        (per-axis mean and spread over the template trial).
    dist_mean_mm, dist_std_mm : ndarray of shape (n_markers, n_markers)
        Pairwise marker distances over the template trial.
    size_mm : float
        Median distance of the markers to their median point (median over
        frames): a robust subject-size measure for scale ratios (see
        :func:`cloud_size_mm`).
    source : str
        Where the template came from (a file name, or ``builtin:cmu41``).
    up_root : ndarray of shape (3,)
        The template trial's vertical axis expressed in the root frame (for
        the similarity k-d tree baseline, which assumes upright subjects).
    """

    marker_set: MarkerSet
    segments: dict
    body_mean_mm: np.ndarray
    body_std_mm: np.ndarray
    dist_mean_mm: np.ndarray
    dist_std_mm: np.ndarray
    size_mm: float
    source: str = ""
    n_frames: int = 0
    info: dict = field(default_factory=dict)
    up_root: np.ndarray = None

    @property
    def markers(self) -> tuple[str, ...]:
        return self.marker_set.markers

    @property
    def present(self) -> np.ndarray:
        """(n_markers,) bool: markers present in the template trial."""
        return ~np.isnan(self.body_mean_mm[:, 0])

    def to_dict(self) -> dict:
        """JSON-ready description (read back with :meth:`from_dict`)."""
        def arr(a):
            return [[None if not np.isfinite(v) else round(float(v), 4) for v in row]
                    for row in np.atleast_2d(a)]
        return {
            "format": "kdlabel-template",
            "version": FORMAT_VERSION,
            "source": self.source,
            "n_frames": int(self.n_frames),
            "size_mm": float(self.size_mm),
            "marker_set": self.marker_set.to_dict(),
            "body_mean_mm": arr(self.body_mean_mm),
            "body_std_mm": arr(self.body_std_mm),
            "dist_mean_mm": arr(self.dist_mean_mm),
            "dist_std_mm": arr(self.dist_std_mm),
            "segments": [
                {"name": s.name, "markers": list(s.markers), "shape_mm": arr(s.shape_mm),
                 "context": s.context, "place_mean_mm": arr(s.place_mean_mm),
                 "place_std_mm": arr(s.place_std_mm), "rigidity_mm": float(s.rigidity_mm),
                 "axis": arr(s.axis)[0], "side_mean_mm": arr(s.side_mean_mm)[0],
                 "side_std_mm": arr(s.side_std_mm)[0], "reach_mean_mm": arr(s.reach_mean_mm)[0],
                 "reach_std_mm": arr(s.reach_std_mm)[0],
                 **({"extras_dist_mm": arr(s.extras_dist_mm)} if len(s.extras_dist_mm) else {})}
                for s in self.segments.values()
            ],
            "info": self.info,
            "up_root": arr(self.up_root)[0],
        }

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "<template>") -> "Template":
        """Rebuild a template from :meth:`to_dict` output, validating it."""
        if not isinstance(data, dict) or data.get("format") != "kdlabel-template":
            raise TemplateError(f"{source}: not a kdlabel template (expected \"format\": "
                                f"\"kdlabel-template\", got {data.get('format') if isinstance(data, dict) else type(data).__name__!r})")
        if data.get("version") != FORMAT_VERSION:
            raise TemplateError(f"{source}: template format version {data.get('version')!r} is not "
                                f"supported (expected {FORMAT_VERSION})")
        try:
            ms = marker_set_from_dict(data["marker_set"], source=f"{source} marker_set")
            n = ms.n_markers

            def arr(key, shape, d=data):
                a = np.array([[np.nan if v is None else v for v in row] for row in d[key]], dtype=float)
                if a.shape != shape:
                    raise TemplateError(f"{source}: {key!r} has shape {a.shape}, expected {shape}")
                return a

            segs = {}
            by_name = {s["name"]: s for s in data["segments"]}
            for seg in ms.segments:
                if seg.name not in by_name:
                    raise TemplateError(f"{source}: no geometry for segment {seg.name!r}")
                s = by_name[seg.name]
                m = len(seg.markers)
                def vec(key, n_expected, d=s):
                    v = np.array([np.nan if x is None else x for x in d[key]], dtype=float)
                    if v.shape != (n_expected,):
                        raise TemplateError(f"{source}: segment {seg.name!r} {key!r} has {v.size} values, "
                                            f"expected {n_expected}")
                    return v

                segs[seg.name] = SegmentModel(
                    name=seg.name, markers=tuple(s["markers"]), shape_mm=arr("shape_mm", (m, 3), s),
                    context=s["context"], place_mean_mm=arr("place_mean_mm", (m, 3), s),
                    place_std_mm=arr("place_std_mm", (m, 3), s), rigidity_mm=float(s["rigidity_mm"]),
                    axis=vec("axis", 3), side_mean_mm=vec("side_mean_mm", m), side_std_mm=vec("side_std_mm", m),
                    reach_mean_mm=vec("reach_mean_mm", m), reach_std_mm=vec("reach_std_mm", m),
                    extras_dist_mm=_extras_from(s, seg.name, m, source))
                if segs[seg.name].markers != seg.markers:
                    raise TemplateError(f"{source}: segment {seg.name!r} lists markers "
                                        f"{list(segs[seg.name].markers)}, marker set says {list(seg.markers)}")
            return cls(marker_set=ms, segments=segs, body_mean_mm=arr("body_mean_mm", (n, 3)),
                       body_std_mm=arr("body_std_mm", (n, 3)), dist_mean_mm=arr("dist_mean_mm", (n, n)),
                       dist_std_mm=arr("dist_std_mm", (n, n)), size_mm=float(data["size_mm"]),
                       source=str(data.get("source", "")), n_frames=int(data.get("n_frames", 0)),
                       info=dict(data.get("info", {})),
                       up_root=_vec3(data["up_root"], "up_root", source))
        except TemplateError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise TemplateError(f"{source}: malformed template ({type(exc).__name__}: {exc})") from None


def _extras_from(seg_dict, seg_name, m, source):
    """A segment's optional ``extras_dist_mm`` (k, m) from its JSON record (numbers or null)."""
    rows = seg_dict.get("extras_dist_mm", [])
    bad = (not isinstance(rows, list)
           or any(not isinstance(r, list) or len(r) != m
                  or any(v is not None and not isinstance(v, (int, float)) for v in r) for r in rows))
    if bad:
        raise TemplateError(f"{source}: segment {seg_name!r} 'extras_dist_mm' must be a list of rows of {m} "
                            f"numbers (or null), one per marker of the segment")
    if not rows:
        return np.zeros((0, m))
    return np.array([[np.nan if v is None else v for v in r] for r in rows], dtype=float)


def _vec3(values, key, source):
    v = np.array([np.nan if x is None else x for x in values], dtype=float)
    if v.shape != (3,):
        raise TemplateError(f"{source}: {key!r} has {v.size} values, expected 3")
    return v


def _context_of(ms: MarkerSet, seg_name: str, shapes: dict) -> str | None:
    """Nearest ancestor whose orientation rests on >= 3 bony (non-variable) markers.

    A frame whose rotation hangs on a variable marker (an upper arm of SHO,
    ELB and a wand) differs from subject to subject, so placements in it
    would not transfer between people.
    """
    seg = ms.segment(seg_name)
    parent = seg.parent
    variable = set(ms.variable)
    while parent is not None:
        pseg = ms.segment(parent)
        ok = ~np.isnan(shapes[parent][:, 0])
        bony = sum(1 for m, o in zip(pseg.markers, ok) if o and m not in variable)
        if bony >= 3:
            return parent
        parent = pseg.parent
    return None


def _frames_of(shape, pts):
    """Per-frame rigid transform of a reference shape onto observed points."""
    r, t, _, _ = fit_transform(np.broadcast_to(shape, pts.shape), pts, compute_rms=False)
    return r, t


def _to_local(r, t, x):
    """World points x (f, k, 3) into the reference frame given by (r, t) per frame."""
    return np.einsum("fji,fkj->fki", r, x - t[:, None, :])


def vertical_axis(points_mm: np.ndarray) -> int:
    """Index (0, 1, 2) of the world axis along which a standing body is tallest.

    The per-frame extent of the cloud along each axis, median over frames.
    """
    with np.errstate(invalid="ignore"):
        ext = np.nanmax(points_mm, axis=1) - np.nanmin(points_mm, axis=1)
        med = np.nanmedian(ext, axis=0)
    return int(np.nanargmax(np.where(np.isfinite(med), med, -1)))


def cloud_size_mm(points_mm: np.ndarray) -> float:
    """Robust size of a point cloud: median over frames of the median distance to the median point.

    Parameters
    ----------
    points_mm : ndarray of shape (n_frames, n, 3)
        NaN = missing.
    """
    with np.errstate(invalid="ignore"):
        c = np.nanmedian(points_mm, axis=1, keepdims=True)
        r = np.nanmedian(np.linalg.norm(points_mm - c, axis=-1), axis=1)
    return float(np.nanmedian(r)) if np.isfinite(r).any() else float("nan")


def shape_axis(shape_mm: np.ndarray) -> np.ndarray:
    """First principal direction of a centred shape (NaN rows ignored), shape (3,)."""
    ok = ~np.isnan(shape_mm[:, 0])
    if ok.sum() < 2:
        return np.array([0.0, 0.0, 1.0])
    x = shape_mm[ok] - shape_mm[ok].mean(0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    return vt[0]


def parent_centre(parent_shape_mm: np.ndarray, parent_points_mm: np.ndarray) -> np.ndarray:
    """Per-frame position of the parent's shape centroid, shape (n_frames, 3).

    With >= 3 parent markers seen, the centroid of the fitted template shape
    (robust to a missing marker); otherwise the mean of what is seen.
    """
    ok = ~np.isnan(parent_shape_mm[:, 0])
    if ok.sum() >= 3:
        x = parent_points_mm[:, ok]
        _, t, _, _ = fit_transform(np.broadcast_to(parent_shape_mm[ok], x.shape), x, compute_rms=False)
        if not np.isnan(t).all():
            with np.errstate(invalid="ignore"):
                fallback = np.nanmean(parent_points_mm, axis=1)
            return np.where(np.isnan(t), fallback, t)
    with np.errstate(invalid="ignore"):
        return np.nanmean(parent_points_mm, axis=1)


def _principal_directions(cov):
    """Unit eigenvector of the largest eigenvalue of symmetric positive semi-definite 3x3
    matrices, shape (n, 3, 3) -> (n, 3); up to sign, as ``np.linalg.eigh(cov)[1][..., 2]``
    (to 1e-15 where that eigenvalue is distinct).

    In closed form (the largest root of the characteristic cubic by the trigonometric
    method, then the longest cross product of two rows of ``cov - lambda I``): LAPACK's
    solver costs about four times more on these small matrices. Where that cross product
    is too short to trust (the largest eigenvalue repeated, a zero matrix) LAPACK decides.
    """
    a00, a01, a02 = cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2]
    a11, a12, a22 = cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1) / 6.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02)
               + a02 * (a01 * a12 - b11 * a02))
        r = np.clip(det / (2.0 * p ** 3), -1.0, 1.0)
    lam = q + 2.0 * p * np.cos(np.arccos(np.where(np.isfinite(r), r, 1.0)) / 3.0)
    m00, m11, m22 = a00 - lam, a11 - lam, a22 - lam
    # Rows (m00, a01, a02), (a01, m11, a12), (a02, a12, m22): their three cross products.
    c = np.stack([
        np.stack([a01 * a12 - a02 * m11, a02 * a01 - m00 * a12, m00 * m11 - a01 * a01], -1),
        np.stack([a01 * m22 - a02 * a12, a02 * a02 - m00 * m22, m00 * a12 - a01 * a02], -1),
        np.stack([m11 * m22 - a12 * a12, a12 * a02 - a01 * m22, a01 * a12 - m11 * a02], -1)], 1)  # (n, 3, 3)
    n2 = (c * c).sum(-1)                                            # (n, 3)
    best = np.argmax(n2, axis=1)
    rows = np.arange(cov.shape[0])
    v = c[rows, best]
    top = n2[rows, best]
    f = v / np.sqrt(np.where(top > 0, top, 1.0))[:, None]
    weak = ~(top > 1e-12 * np.maximum(lam, 0.0) ** 4) | ~np.isfinite(top)
    if weak.any():
        f[weak] = np.linalg.eigh(cov[weak])[1][..., :, 2]
    return f


def side_coordinates(r, t, parent_centre_mm, axis, points_mm) -> np.ndarray:
    """Coordinates of a segment's points along its parent-facing direction.

    The segment's centre and main axis are taken from the observed points
    themselves (their centroid and first principal direction, oriented like
    the reference axis carried by the pose ``r``), so that a poor shape fit
    across subjects does not tilt the direction.

    Parameters
    ----------
    r : ndarray of shape (n, 3, 3)
        Per-frame pose rotation of the segment's reference shape (only used
        to orient the principal axis).
    t : ndarray of shape (n, 3)
        Unused position of the pose (kept for symmetry with other helpers).
    parent_centre_mm : ndarray of shape (n, 3)
    axis : ndarray of shape (3,)
        Segment main axis in the reference frame.
    points_mm : ndarray of shape (n, k, 3)

    Returns
    -------
    ndarray of shape (n, k)
        NaN where undefined.
    """
    x = np.asarray(points_mm, dtype=float)
    c = nanmean(x, axis=1)                                          # (n, 3)
    d0 = np.where(np.isnan(x), 0.0, x - c[:, None, :])
    cov = np.einsum("nki,nkj->nij", d0, d0)
    f = _principal_directions(cov)                                  # principal direction
    ref = np.einsum("nij,j->ni", r, axis)
    f = f * np.where((f * ref).sum(-1, keepdims=True) < 0, -1.0, 1.0)
    d = parent_centre_mm - c
    perp = d - (d * f).sum(-1, keepdims=True) * f
    norm = np.linalg.norm(perp, axis=-1, keepdims=True)
    perp = perp / np.where(norm > 0, norm, np.nan)
    return np.einsum("nkj,nj->nk", x - c[:, None, :], perp)


@quiet_nan
def build_template(points_mm: np.ndarray, *, marker_set: MarkerSet, source: str = "",
                   min_frames: int = 10, placement_floor_mm: float = 5.0,
                   max_frames: int = 2000, extra_points_mm: np.ndarray | None = None,
                   extra_reach_mm: float = 150.0, extra_tie_mm: float = 25.0,
                   extra_rigid_mm: float = 10.0, extra_min_seen: float = 0.5) -> Template:
    """Estimate a template from a labeled trial.

    Parameters
    ----------
    points_mm : ndarray of shape (n_frames, n_markers, 3)
        The marker set's markers in :attr:`MarkerSet.markers` order, mm;
        NaN = missing (gaps, or markers the trial lacks).
    marker_set : MarkerSet
    source : str
        Recorded in the template.
    min_frames : int
        Fewest frames a segment needs (with >= 3 of its markers) for its
        shape to be estimated.
    placement_floor_mm : float
        Lower bound on placement spreads.
    max_frames : int
        Frames used at most (evenly spaced).
    extra_points_mm : ndarray of shape (n_frames, n_extra, 3), optional
        The trial's other points that are markers but none of the marker
        set's (unlabeled extra markers; not model outputs), NaN = missing.
        Each is attached to the segments nearest it (within *extra_reach_mm*
        of one of their markers, and within *extra_tie_mm* of the nearest
        segment's distance) whose markers keep their distances to it (std at
        most *extra_rigid_mm*; a static trial cannot tell, and attaches by
        distance alone) and with whose markers it is seen in at least
        *extra_min_seen* of the frames: see :attr:`SegmentModel.extras_dist_mm`.

    Returns
    -------
    Template

    Raises
    ------
    TemplateError
        When the points have the wrong shape, or the root segment cannot be
        estimated.
    """
    p = np.asarray(points_mm, dtype=float)
    n = marker_set.n_markers
    if p.ndim != 3 or p.shape[1:] != (n, 3):
        raise TemplateError(f"points_mm: expected shape (n_frames, {n}, 3) for marker set "
                            f"{marker_set.name!r}, got {p.shape}")
    ex = None
    if extra_points_mm is not None:
        ex = np.asarray(extra_points_mm, dtype=float)
        if ex.ndim != 3 or ex.shape[0] != p.shape[0] or ex.shape[2] != 3:
            raise TemplateError(f"extra_points_mm: expected shape ({p.shape[0]}, n_extra, 3), got {ex.shape}")
    if p.shape[0] > max_frames:
        keep = np.unique(np.linspace(0, p.shape[0] - 1, max_frames).round().astype(int))
        p = p[keep]
        ex = ex[keep] if ex is not None else None
    seen = ~np.isnan(p[..., 0])
    if seen.sum() == 0:
        raise TemplateError(f"{source or 'trial'}: no sample of any {marker_set.name} marker")

    shapes: dict[str, np.ndarray] = {}
    rigidity: dict[str, float] = {}
    for seg in marker_set.segments:
        idx = list(marker_set.segment_indices(seg.name))
        sub = p[:, idx]
        m = len(idx)
        # The markers of the segment that the trial has (a trial may lack some: a 3-marker
        # segment with one absent still has a 2-point shape).
        seen_m = (~np.isnan(sub[..., 0])).sum(0) >= min_frames
        shape = np.full((m, 3), np.nan)
        k = int(seen_m.sum())
        if k >= 2:
            part = sub[:, seen_m]
            enough = (~np.isnan(part[..., 0])).sum(1) >= min(3, k)
            if enough.sum() >= min_frames:
                shape[seen_m] = procrustes_mean(part[enough])
        elif k == 1:
            shape[seen_m] = 0.0
        shapes[seg.name] = shape
        d = np.linalg.norm(sub[:, :, None] - sub[:, None], axis=-1)
        with np.errstate(invalid="ignore"):
            sd = np.nanstd(d, axis=0) if m > 1 else np.zeros((1, 1))
        rigidity[seg.name] = float(np.nanmax(sd)) if np.isfinite(sd).any() else 0.0

    root = marker_set.root.name
    if (~np.isnan(shapes[root][:, 0])).sum() < 3:
        raise TemplateError(f"{source or 'trial'}: the root segment {root!r} needs at least 3 of its "
                            f"markers ({', '.join(marker_set.root.markers)}) in {min_frames}+ frames")

    def frames(seg_name):
        idx = list(marker_set.segment_indices(seg_name))
        return _frames_of(np.nan_to_num(shapes[seg_name], nan=np.nan), p[:, idx])

    def spread(local):
        with np.errstate(invalid="ignore"):
            mean = np.nanmean(local, axis=0)
            std = np.nanstd(local, axis=0)
        return mean, np.maximum(std, placement_floor_mm)

    rr, rt = frames(root)
    okr = ~np.isnan(rr[:, 0, 0])
    body_mean, body_std = spread(_to_local(rr[okr], rt[okr], p[okr]))
    up_world = np.zeros(3)
    up_world[vertical_axis(p)] = 1.0
    up_root = np.einsum("fji,j->fi", rr[okr], up_world).mean(0)
    up_root = up_root / max(np.linalg.norm(up_root), 1e-9)

    extras = _attach_extras(p, ex, marker_set, reach_mm=extra_reach_mm, tie_mm=extra_tie_mm,
                            rigid_mm=extra_rigid_mm, min_seen=extra_min_seen, min_frames=min_frames)
    segments = {}
    for seg in marker_set.segments:
        idx = list(marker_set.segment_indices(seg.name))
        ctx = _context_of(marker_set, seg.name, shapes)
        m = len(idx)
        pm = np.full((m, 3), np.nan)
        ps = np.full((m, 3), np.nan)
        rm = np.full(m, np.nan)
        rs = np.full(m, np.nan)
        if ctx is not None:
            cr, ct = frames(ctx)
            ok = ~np.isnan(cr[:, 0, 0])
            if ok.any():
                local = _to_local(cr[ok], ct[ok], p[ok][:, idx])
                pm, ps = spread(local)
                reach = np.linalg.norm(local, axis=-1)
                with np.errstate(invalid="ignore"):
                    rm = np.nanmean(reach, axis=0)
                    rs = np.maximum(np.nanstd(reach, axis=0), placement_floor_mm)
        else:
            pm, ps = body_mean[idx], body_std[idx]
        axis = shape_axis(shapes[seg.name])
        side_m = np.full(m, np.nan)
        side_s = np.full(m, np.nan)
        if seg.parent is not None and (~np.isnan(shapes[seg.name][:, 0])).sum() >= 3:
            sr, st = frames(seg.name)
            pidx = list(marker_set.segment_indices(seg.parent))
            pc = parent_centre(shapes[seg.parent], p[:, pidx])
            ok = ~np.isnan(sr[:, 0, 0]) & ~np.isnan(pc[:, 0])
            if ok.sum() >= min_frames:
                c = side_coordinates(sr[ok], st[ok], pc[ok], axis, p[ok][:, idx])
                with np.errstate(invalid="ignore"):
                    side_m = np.nanmean(c, axis=0)
                    side_s = np.maximum(np.nanstd(c, axis=0), placement_floor_mm)
        segments[seg.name] = SegmentModel(name=seg.name, markers=seg.markers, shape_mm=shapes[seg.name],
                                          context=ctx, place_mean_mm=pm, place_std_mm=ps,
                                          rigidity_mm=rigidity[seg.name], axis=axis,
                                          side_mean_mm=side_m, side_std_mm=side_s,
                                          reach_mean_mm=rm, reach_std_mm=rs, extras_dist_mm=extras[seg.name])

    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
    with np.errstate(invalid="ignore"):
        dmean = np.nanmean(d, axis=0)
        dstd = np.nanstd(d, axis=0)
    size = cloud_size_mm(p)
    return Template(marker_set=marker_set, segments=segments, body_mean_mm=body_mean, body_std_mm=body_std,
                    dist_mean_mm=dmean, dist_std_mm=dstd, size_mm=size, source=source,
                    n_frames=int(p.shape[0]), up_root=up_root)


def _attach_extras(p, ex, marker_set, *, reach_mm, tie_mm, rigid_mm, min_seen, min_frames, dup_mm=10.0):
    """Per segment, the (k, m) mean distances from the extra points on it to its markers."""
    out = {seg.name: np.zeros((0, len(seg.markers))) for seg in marker_set.segments}
    if ex is None or ex.shape[1] == 0:
        return out
    # (n_extra, n_markers) statistics of the distance of every extra point to every marker,
    # one extra point at a time (a trial may carry hundreds of them).
    shape = (ex.shape[1], p.shape[1])
    dmean, dstd, dmed = np.full(shape, np.nan), np.full(shape, np.nan), np.full(shape, np.nan)
    count = np.zeros(shape, dtype=int)
    for e in range(ex.shape[1]):
        d = np.linalg.norm(ex[:, e, None] - p, axis=-1)                      # (f, n_markers)
        with np.errstate(invalid="ignore"):
            dmean[e], dstd[e] = np.nanmean(d, axis=0), np.nanstd(d, axis=0)
        count[e] = (~np.isnan(d)).sum(axis=0)
        dmed[e] = nanmedian(d, axis=0)
    seg_d = np.full((ex.shape[1], len(marker_set.segments)), np.inf)
    for a, seg in enumerate(marker_set.segments):
        sub = dmed[:, list(marker_set.segment_indices(seg.name))]
        seg_d[:, a] = np.where(np.isnan(sub), np.inf, sub).min(axis=1)
    best = seg_d.min(axis=1)
    # A point on top of a marker is that marker seen twice, not an extra one.
    best = np.where(best < dup_mm, np.inf, best)
    for a, seg in enumerate(marker_set.segments):
        idx = list(marker_set.segment_indices(seg.name))
        seen_seg = (~np.isnan(p[:, idx, 0])).sum(axis=1) >= min(2, len(idx))
        need = max(min_frames, min_seen * seen_seg.sum())
        near = ((seg_d[:, a] <= reach_mm) & (seg_d[:, a] <= best + tie_mm) & np.isfinite(best))
        known = count[:, idx] >= need
        # Rigid with every marker of the segment it is seen with (a static trial cannot
        # tell, and attaches by distance alone).
        rigid = np.where(known, dstd[:, idx] <= rigid_mm, True).all(axis=1)
        ok = near & rigid & (known.sum(axis=1) >= min(2, len(idx)))
        out[seg.name] = np.where(known[ok], dmean[ok][:, idx], np.nan)
    return out


def find_swapped_labels(template: Template, *, reference: Template | None = None,
                        min_offset_mm: float = 15.0) -> list[tuple[str, str]]:
    """Pairs of markers whose labels look swapped in the trial a template was built from.

    Which of a segment's markers face its parent segment is anatomy (the
    thumb side of the wrist faces the bent elbow, for instance), the same on
    the left and on the right. For two markers of a segment on opposite
    sides (parent-facing coordinates of opposite sign, both at least
    *min_offset_mm* off the axis), the mirror segment must have them the same
    way round. When it does not, the side that disagrees with *reference*
    (e.g. the built-in template of the marker set) is reported.

    Returns
    -------
    list of (str, str)
        Marker name pairs, e.g. ``[("LWRA", "LWRB")]``.
    """
    ms = template.marker_set
    names = {s.name for s in ms.segments}
    out = []
    for seg in ms.segments:
        other = mirror_name(seg.name)
        if other is None or other not in names or seg.name > other:
            continue
        for this, that in ((seg.name, other), (other, seg.name)):
            a, b = template.segments[this], template.segments[that]
            ref = reference.segments.get(this) if reference is not None else None
            if a.side_mean_mm is None or b.side_mean_mm is None or ref is None or ref.side_mean_mm is None:
                continue
            for i, mi in enumerate(a.markers):
                for j, mj in enumerate(a.markers):
                    if j <= i:
                        continue
                    mi2, mj2 = mirror_name(mi), mirror_name(mj)
                    if mi2 not in b.markers or mj2 not in b.markers:
                        continue
                    ii, jj = b.markers.index(mi2), b.markers.index(mj2)
                    sa = (a.side_mean_mm[i], a.side_mean_mm[j])
                    sb = (b.side_mean_mm[ii], b.side_mean_mm[jj])
                    sr = (ref.side_mean_mm[i], ref.side_mean_mm[j])
                    vals = np.array(sa + sb + sr)
                    if not np.isfinite(vals).all() or (np.abs(vals) < min_offset_mm).any():
                        continue
                    opposite = lambda s: np.sign(s[0]) != np.sign(s[1])
                    if not (opposite(sa) and opposite(sb) and opposite(sr)):
                        continue
                    this_ok = np.sign(sa[0]) == np.sign(sr[0])
                    mirror_ok = np.sign(sb[0]) == np.sign(sr[0])
                    if not this_ok and mirror_ok:
                        out.append((mi, mj))
    return out
