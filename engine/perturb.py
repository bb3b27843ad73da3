"""Turn clean labelled trajectories into realistic unlabelled capture data.

Every function takes either a `Perturbed` or a plain array of shape
``(n_frames, n_markers, 3)`` (then ``truth = arange(n_markers)``) and
returns a new `Perturbed`; inputs are never modified.  A sample is missing
when any of its coordinates is NaN.  All randomness comes from the
``numpy.random.Generator`` passed in, so results are reproducible.

Columns are pure: an output column only ever holds samples of the marker
named by its ``truth`` entry (or of one ghost, ``truth == -1``), taken
unchanged from the input at the same frame.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from ._util import missing_points

__all__ = [
    "Perturbed",
    "add_ghosts",
    "drop_markers",
    "fragment",
    "make_unlabeled",
    "occlude",
    "shuffle_columns",
    "zero_gaps",
]


@dataclass(frozen=True, eq=False)
class Perturbed:
    """Unlabelled point columns with their ground truth.

    Attributes
    ----------
    points_mm : ndarray of shape (n_frames, n_columns, 3)
        Point positions in mm, NaN = missing.
    truth : ndarray of shape (n_columns,), int
        Index of the true marker (a column of the original input) of every
        column, -1 for ghost/extra columns.
    """

    points_mm: np.ndarray
    truth: np.ndarray

    def __post_init__(self):
        points = np.asarray(self.points_mm, dtype=float)
        if points.ndim != 3 or points.shape[2] != 3:
            raise ValueError("points_mm must have shape (n_frames, n_columns, 3), "
                             f"got shape {points.shape}")
        truth = np.asarray(self.truth)
        if truth.ndim != 1 or truth.shape[0] != points.shape[1]:
            raise ValueError(f"truth must have shape ({points.shape[1]},), "
                             f"got shape {truth.shape}")
        if truth.size and not np.issubdtype(truth.dtype, np.integer):
            raise ValueError(f"truth must be integers, got dtype {truth.dtype}")
        if truth.size and truth.min() < -1:
            raise ValueError(f"truth entries must be >= -1, got {truth.min()}")
        object.__setattr__(self, "points_mm", points)
        object.__setattr__(self, "truth", truth.astype(np.intp, copy=False))


# --------------------------------------------------------------------------
# validation helpers

def _as_perturbed(p, name="p") -> Perturbed:
    if isinstance(p, Perturbed):
        return p
    points = np.asarray(p, dtype=float)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"{name} must be a Perturbed or an array of shape "
                         f"(n_frames, n_markers, 3), got shape {points.shape}")
    return Perturbed(points_mm=points, truth=np.arange(points.shape[1]))


def _check_rng(rng):
    if not isinstance(rng, np.random.Generator):
        raise TypeError("rng must be a numpy.random.Generator (e.g. "
                        f"numpy.random.default_rng(0)), got {type(rng).__name__}")
    return rng


def _check_float(name, value, *, low=None, low_open=False):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    if low is not None and (value < low or (low_open and value == low)):
        op = ">" if low_open else ">="
        raise ValueError(f"{name} must be {op} {low}, got {value}")
    return value


def _check_int(name, value, *, low=0):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _frames(seconds, rate_hz):
    """Whole number of frames (at least 1) closest to a duration."""
    return max(1, int(round(seconds * rate_hz)))


def _valid(points):
    """(n_frames, n_columns) bool: sample present (no NaN coordinate)."""
    return ~missing_points(points)


def _runs(mask):
    """Start and stop (exclusive) frames of the runs of True in a 1-D mask."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


# --------------------------------------------------------------------------

def fragment(p_or_points, *, rate_hz: float, rng: np.random.Generator,
             min_fragment_s: float = 0.5, max_fragment_s: float = 3.0,
             max_gap_s: float = 0.2) -> Perturbed:
    """Cut every trajectory into fragments, each in a column of its own.

    Each run of present samples of a column is cut into fragments of
    ``min_fragment_s`` to ``max_fragment_s`` separated by gaps of 1 frame
    to ``max_gap_s`` (the gap samples are dropped), as when a capture
    system loses and re-acquires a marker under a new point id.  A gap
    already present in the input ends a fragment.  A fragment is shorter
    than ``min_fragment_s`` only where the run of present samples it comes
    from ends earlier (at the end of the trial or at an input gap) and the
    rest of the run is too short to be split.

    Parameters
    ----------
    p_or_points : Perturbed or ndarray of shape (n_frames, n_markers, 3)
    rate_hz : float
        Frame rate, used to convert the durations to frames.
    rng : numpy.random.Generator
    min_fragment_s, max_fragment_s : float, default 0.5 and 3.0
        Bounds of the fragment lengths (uniform in frames).
    max_gap_s : float, default 0.2
        Longest gap between two fragments (at least 1 frame).

    Returns
    -------
    Perturbed
        One column per fragment, ordered by input column then time;
        ``truth`` is inherited from the input column.
    """
    p = _as_perturbed(p_or_points, "p_or_points")
    rng = _check_rng(rng)
    rate_hz = _check_float("rate_hz", rate_hz, low=0.0, low_open=True)
    min_fragment_s = _check_float("min_fragment_s", min_fragment_s, low=0.0, low_open=True)
    max_fragment_s = _check_float("max_fragment_s", max_fragment_s, low=0.0, low_open=True)
    max_gap_s = _check_float("max_gap_s", max_gap_s, low=0.0)
    if max_fragment_s < min_fragment_s:
        raise ValueError("max_fragment_s must be >= min_fragment_s, got "
                         f"{max_fragment_s} < {min_fragment_s}")
    lo = _frames(min_fragment_s, rate_hz)
    hi = max(lo, int(round(max_fragment_s * rate_hz)))
    max_gap = _frames(max_gap_s, rate_hz)

    valid = _valid(p.points_mm)
    pieces = []          # (input column, start, stop)
    for col in range(p.points_mm.shape[1]):
        starts, stops = _runs(valid[:, col])
        for a, b in zip(starts, stops):
            pos = int(a)
            while pos < b:
                rest = b - pos
                if rest <= hi:
                    pieces.append((col, pos, int(b)))
                    break
                length = int(rng.integers(lo, hi + 1))
                gap = int(rng.integers(1, max_gap + 1))
                tail = rest - length - gap
                if 0 < tail < lo:
                    # avoid a short last fragment: shorten this one if allowed
                    length = max(lo, rest - gap - lo)
                pieces.append((col, pos, pos + length))
                pos += length + gap
    n_frames = p.points_mm.shape[0]
    out = np.full((n_frames, len(pieces), 3), np.nan)
    truth = np.empty(len(pieces), dtype=np.intp)
    for k, (col, a, b) in enumerate(pieces):
        out[a:b, k] = p.points_mm[a:b, col]
        truth[k] = p.truth[col]
    return Perturbed(points_mm=out, truth=truth)


def shuffle_columns(p: Perturbed, *, rng: np.random.Generator) -> Perturbed:
    """Randomly permute the columns (and their truth accordingly).

    Parameters
    ----------
    p : Perturbed or ndarray of shape (n_frames, n_columns, 3)
    rng : numpy.random.Generator

    Returns
    -------
    Perturbed
        ``points_mm[:, k] == p.points_mm[:, perm[k]]`` and
        ``truth[k] == p.truth[perm[k]]`` for a random permutation ``perm``.
    """
    p = _as_perturbed(p)
    perm = _check_rng(rng).permutation(p.points_mm.shape[1])
    return Perturbed(points_mm=p.points_mm[:, perm], truth=p.truth[perm])


def add_ghosts(p: Perturbed, *, rng: np.random.Generator, n_ghosts: int,
               rate_hz: float, min_duration_s: float = 0.05,
               max_duration_s: float = 1.0, max_distance_mm: float = 300.0,
               diffusion_mm: float = 80.0, follow_body: bool = True) -> Perturbed:
    """Append short spurious tracks (reflections, merged markers) near the body.

    Each ghost is a new column (``truth == -1``) present during one random
    interval of ``min_duration_s`` to ``max_duration_s``.  It starts at a
    random point within ``max_distance_mm`` of a randomly chosen visible
    marker (the anchor), moves as a random walk, and never gets farther than
    ``max_distance_mm`` from the anchor's position.

    Parameters
    ----------
    p : Perturbed or ndarray of shape (n_frames, n_columns, 3)
    rng : numpy.random.Generator
    n_ghosts : int
        Number of ghost tracks to add (>= 0).
    rate_hz : float
        Frame rate.
    min_duration_s, max_duration_s : float, default 0.05 and 1.0
        Bounds of the ghost durations (uniform in frames); a ghost is cut
        at the end of the trial.
    max_distance_mm : float, default 300.0
        Largest distance between a ghost and its anchor.
    diffusion_mm : float, default 80.0
        Random-walk spread: the displacement after 1 s has a standard
        deviation of ``diffusion_mm`` per axis.
    follow_body : bool, default True
        If True, the ghost moves with its anchor (like a reflection off
        the body or a prop; where the anchor is missing its last or next
        position is used); if False, the walk is around the anchor's
        position at the ghost's first frame.

    Returns
    -------
    Perturbed
        The input columns followed by ``n_ghosts`` ghost columns.
    """
    p = _as_perturbed(p)
    rng = _check_rng(rng)
    n_ghosts = _check_int("n_ghosts", n_ghosts)
    rate_hz = _check_float("rate_hz", rate_hz, low=0.0, low_open=True)
    min_duration_s = _check_float("min_duration_s", min_duration_s, low=0.0, low_open=True)
    max_duration_s = _check_float("max_duration_s", max_duration_s, low=0.0, low_open=True)
    if max_duration_s < min_duration_s:
        raise ValueError("max_duration_s must be >= min_duration_s, got "
                         f"{max_duration_s} < {min_duration_s}")
    max_distance_mm = _check_float("max_distance_mm", max_distance_mm, low=0.0, low_open=True)
    diffusion_mm = _check_float("diffusion_mm", diffusion_mm, low=0.0)
    if n_ghosts == 0:
        return Perturbed(points_mm=p.points_mm.copy(), truth=p.truth.copy())
    points = p.points_mm
    n_frames = points.shape[0]
    valid = _valid(points)
    visible_frames = np.flatnonzero(valid.any(axis=1))
    if visible_frames.size == 0:
        raise ValueError("add_ghosts needs at least one present sample to place "
                         "ghosts near, got only missing samples")
    lo = _frames(min_duration_s, rate_hz)
    hi = max(lo, int(round(max_duration_s * rate_hz)))
    step_sd = diffusion_mm / math.sqrt(rate_hz)
    ghosts = np.full((n_frames, n_ghosts, 3), np.nan)
    for g in range(n_ghosts):
        length = int(rng.integers(lo, hi + 1))
        start = int(rng.choice(visible_frames))
        stop = min(n_frames, start + length)
        anchor_col = int(rng.choice(np.flatnonzero(valid[start])))
        if follow_body:
            anchor = _fill_missing(points[start:stop, anchor_col])
        else:
            anchor = np.broadcast_to(points[start, anchor_col], (stop - start, 3))
        direction = rng.standard_normal(3)
        direction /= np.linalg.norm(direction)
        offset = direction * max_distance_mm * rng.uniform() ** (1.0 / 3.0)
        walk = np.cumsum(rng.normal(0.0, step_sd, (stop - start, 3)), axis=0)
        walk -= walk[0]
        rel = offset + walk
        dist = np.linalg.norm(rel, axis=1, keepdims=True)
        rel *= np.minimum(1.0, max_distance_mm / np.maximum(dist, 1e-12))
        ghosts[start:stop, g] = anchor + rel
    return Perturbed(points_mm=np.concatenate([points, ghosts], axis=1),
                     truth=np.concatenate([p.truth, np.full(n_ghosts, -1)]))


def _fill_missing(track):
    """Fill NaN rows (k, 3) with the previous present row, or the next one."""
    ok = ~np.isnan(track).any(axis=1)
    idx = np.where(ok, np.arange(len(track)), 0)
    np.maximum.accumulate(idx, out=idx)
    first = np.flatnonzero(ok)[0]
    idx[:first] = first
    return track[idx]


def zero_gaps(points) -> np.ndarray:
    """Replace missing samples by exact (0, 0, 0), as some C3D files do.

    Parameters
    ----------
    points : Perturbed or ndarray of shape (n_frames, n_columns, 3)
        NaN = missing (a sample with any NaN coordinate is missing).

    Returns
    -------
    ndarray of shape (n_frames, n_columns, 3)
        A copy with every missing sample set to (0, 0, 0).
    """
    if isinstance(points, Perturbed):
        points = points.points_mm
    points = np.asarray(points, dtype=float)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError("points must have shape (n_frames, n_columns, 3), "
                         f"got shape {points.shape}")
    out = points.copy()
    out[~_valid(points)] = 0.0
    return out


def drop_markers(p, *, indices) -> Perturbed:
    """Remove markers entirely (e.g. fell off, not placed).

    Parameters
    ----------
    p : Perturbed or ndarray of shape (n_frames, n_markers, 3)
    indices : sequence of int
        True marker indices (values of ``truth``) to remove; every column of
        these markers is dropped.

    Returns
    -------
    Perturbed
        The remaining columns, in their order.
    """
    p = _as_perturbed(p)
    indices = np.asarray(indices)
    if indices.ndim != 1 or (indices.size and not np.issubdtype(indices.dtype, np.integer)):
        raise ValueError(f"indices must be a 1-D sequence of integers, got {indices!r}")
    present = set(p.truth[p.truth >= 0].tolist())
    missing = sorted(set(indices.tolist()) - present)
    if missing:
        raise ValueError(f"indices must be markers present in truth, got {missing} "
                         f"(present: {sorted(present)})")
    keep = ~np.isin(p.truth, indices)
    return Perturbed(points_mm=p.points_mm[:, keep], truth=p.truth[keep])


def occlude(p, *, rng: np.random.Generator, rate_hz: float,
            episodes_per_s: float, max_episode_s: float,
            min_episode_s: float = 0.0) -> Perturbed:
    """Blank random occlusion episodes within the columns (no new column).

    For every column the number of episodes is Poisson with mean
    ``episodes_per_s * duration``; each starts at a uniformly random frame
    and lasts ``min_episode_s`` (at least 1 frame) to ``max_episode_s``.

    Parameters
    ----------
    p : Perturbed or ndarray of shape (n_frames, n_columns, 3)
    rng : numpy.random.Generator
    rate_hz : float
        Frame rate.
    episodes_per_s : float
        Mean number of episodes per second and column (>= 0).
    max_episode_s : float
        Longest episode (> 0).
    min_episode_s : float, default 0.0
        Shortest episode (the minimum is 1 frame).

    Returns
    -------
    Perturbed
        Same columns and truth, with NaN during the episodes.
    """
    p = _as_perturbed(p)
    rng = _check_rng(rng)
    rate_hz = _check_float("rate_hz", rate_hz, low=0.0, low_open=True)
    episodes_per_s = _check_float("episodes_per_s", episodes_per_s, low=0.0)
    max_episode_s = _check_float("max_episode_s", max_episode_s, low=0.0, low_open=True)
    min_episode_s = _check_float("min_episode_s", min_episode_s, low=0.0)
    if max_episode_s < min_episode_s:
        raise ValueError("max_episode_s must be >= min_episode_s, got "
                         f"{max_episode_s} < {min_episode_s}")
    n_frames, n_cols, _ = p.points_mm.shape
    lo = _frames(min_episode_s, rate_hz) if min_episode_s > 0 else 1
    hi = max(lo, int(round(max_episode_s * rate_hz)))
    counts = rng.poisson(episodes_per_s * n_frames / rate_hz, n_cols)
    total = int(counts.sum())
    cols = np.repeat(np.arange(n_cols), counts)
    starts = rng.integers(0, n_frames, total)
    stops = np.minimum(n_frames, starts + rng.integers(lo, hi + 1, total))
    # difference array: +1 at each start, -1 at each stop, per column
    delta = np.zeros((n_frames + 1, n_cols), dtype=np.int64)
    np.add.at(delta, (starts, cols), 1)
    np.add.at(delta, (stops, cols), -1)
    hidden = np.cumsum(delta[:-1], axis=0) > 0
    out = p.points_mm.copy()
    out[hidden] = np.nan
    return Perturbed(points_mm=out, truth=p.truth.copy())


def make_unlabeled(points_mm, *, rate_hz: float, seed, fragment: bool = True,
                   ghosts: int = 0, shuffle: bool = True,
                   drop: tuple[int, ...] = (),
                   occlusions_per_s: float = 0.0, max_occlusion_s: float = 0.3,
                   min_fragment_s: float = 0.5, max_fragment_s: float = 3.0,
                   max_gap_s: float = 0.2, ghost_max_duration_s: float = 1.0,
                   ghost_max_distance_mm: float = 300.0) -> Perturbed:
    """Make unlabelled capture-like data from clean labelled trajectories.

    Applies, in this order: `drop_markers` (``drop``), `occlude` (if
    ``occlusions_per_s > 0``), `fragment` (if ``fragment``), `add_ghosts`
    (``ghosts`` tracks) and `shuffle_columns` (if ``shuffle``).  Use
    `zero_gaps` on the result's ``points_mm`` to mimic files that store
    missing samples as zeros.

    Parameters
    ----------
    points_mm : ndarray of shape (n_frames, n_markers, 3) or Perturbed
        Clean trajectories in mm, NaN = missing.
    rate_hz : float
        Frame rate.
    seed : int or numpy.random.Generator
        Seed of all the randomness.
    fragment : bool, default True
        Cut trajectories into fragments in new columns.
    ghosts : int, default 0
        Number of ghost tracks.
    shuffle : bool, default True
        Randomly permute the output columns.
    drop : sequence of int, default ()
        Marker indices to remove entirely.
    occlusions_per_s : float, default 0.0
        Mean number of occlusion episodes per second and marker.
    max_occlusion_s : float, default 0.3
        Longest occlusion episode.
    min_fragment_s, max_fragment_s, max_gap_s : float
        See `fragment`.
    ghost_max_duration_s, ghost_max_distance_mm : float
        See `add_ghosts`.

    Returns
    -------
    Perturbed
    """
    if isinstance(seed, np.random.Generator):
        rng = seed
    elif isinstance(seed, numbers.Integral) and not isinstance(seed, bool) and seed >= 0:
        rng = np.random.default_rng(int(seed))
    else:
        raise ValueError("seed must be a non-negative integer or a "
                         f"numpy.random.Generator, got {seed!r}")
    p = _as_perturbed(points_mm, "points_mm")
    _check_float("rate_hz", rate_hz, low=0.0, low_open=True)
    if len(drop):
        p = drop_markers(p, indices=drop)
    if occlusions_per_s > 0:
        p = occlude(p, rng=rng, rate_hz=rate_hz, episodes_per_s=occlusions_per_s,
                    max_episode_s=max_occlusion_s)
    if fragment:
        p = _fragment(p, rate_hz=rate_hz, rng=rng, min_fragment_s=min_fragment_s,
                      max_fragment_s=max_fragment_s, max_gap_s=max_gap_s)
    if ghosts:
        p = add_ghosts(p, rng=rng, n_ghosts=ghosts, rate_hz=rate_hz,
                       max_duration_s=ghost_max_duration_s,
                       max_distance_mm=ghost_max_distance_mm)
    if shuffle:
        p = shuffle_columns(p, rng=rng)
    return p


_fragment = fragment   # `make_unlabeled` has a parameter of the same name
