"""Frame-to-frame tracking of unordered point clouds, without labels.

A capture system delivers every frame as an unordered set of points.
:class:`PointTracker` links the points of consecutive frames into
trajectories and gives every continuous trajectory a stable integer id:

- each live track predicts its next position at constant velocity (the
  displacement over its last two samples);
- points are associated with predictions by minimum total distance (an
  optimal assignment, :func:`scipy.optimize.linear_sum_assignment`), within
  a gate; the common case (every point's nearest prediction is mutual, well
  inside the gate and clearly closer than any other) is settled without the
  assignment solver, which then only sees the few contested points;
- a point that matches no track starts a new one (a new id); a track not
  matched for more than ``max_missing_frames`` frames ends, so a marker that
  comes back after a longer gap gets a new id;
- a match is *ambiguous* when a second point (or a second track) lies
  within ``ambiguity_mm`` of the best one's distance: then the track ends
  and the point gets a new id, rather than risking an id swap.

Two markers that cross within a few millimetres of each other therefore get
new ids at the crossing (the tracker never knows which is which there); when
they pass closer to each other than the prediction error, without the
distances ever being within ``ambiguity_mm`` of each other, the optimal
assignment may swap their ids.  Downstream code (the live labeler) re-checks
labels against the subject's geometry and repairs such swaps.

This module is pure computation (numpy/scipy).
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

__all__ = ["PointTracker", "DEFAULT_RATE_HZ"]

logger = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 120.0
"""Frame rate assumed while none is known."""

_GATE_AT_120_HZ_MM = 40.0


def _positive(name: str, value, *, allow_none: bool = False) -> float | None:
    if value is None and allow_none:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a positive number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: expected a positive finite number, got {value!r}")
    return v


class PointTracker:
    """Stable ids for the points of a stream of unordered frames.

    Parameters
    ----------
    rate_hz : float or None, default=None
        Frame rate; it only scales the default gate (slower cameras move the
        points farther between frames).  None assumes 120 Hz.
    gate_mm : float or None, default=None
        Largest distance, in mm, between a track's constant-velocity
        prediction and the point that continues it.  None: 40 mm at 120 Hz
        and above, proportionally more at lower rates.  Tracks with a single
        sample (no velocity yet) and tracks bridging a gap use twice the gate.
    max_missing_frames : int, default=2
        A track not matched for more frames than this ends; its point gets a
        new id when it comes back.  0 ends every track at its first gap.
    ambiguity_mm : float, default=4.0
        A match is ambiguous (the track ends, the point gets a new id) when
        another point or another track is within this many mm of the best
        match's distance.

    Attributes
    ----------
    gate_mm_ : float
        Gate in effect.
    n_tracks_ : int
        Tracks alive after the last update (seen, or missing for at most
        ``max_missing_frames`` frames).
    next_id_ : int
        Id the next new track will get (ids start at 0 and only grow).
    n_frames_ : int
        Frames processed since construction or :meth:`reset`.

    Examples
    --------
    >>> tracker = PointTracker(rate_hz=120.0)
    >>> ids = tracker.update(np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]))
    >>> tracker.update(np.array([[101.0, 0.0, 0.0], [1.0, 0.0, 0.0]])).tolist() == ids[::-1].tolist()
    True
    """

    def __init__(
        self,
        *,
        rate_hz: float | None = None,
        gate_mm: float | None = None,
        max_missing_frames: int = 2,
        ambiguity_mm: float = 4.0,
    ) -> None:
        self.rate_hz = _positive("rate_hz", rate_hz, allow_none=True)
        self.gate_mm = _positive("gate_mm", gate_mm, allow_none=True)
        if isinstance(max_missing_frames, bool) or not isinstance(max_missing_frames, (int, np.integer)):
            raise ValueError(f"max_missing_frames: expected an integer >= 0, got {max_missing_frames!r}")
        if max_missing_frames < 0:
            raise ValueError(f"max_missing_frames: expected an integer >= 0, got {max_missing_frames}")
        self.max_missing_frames = int(max_missing_frames)
        try:
            amb = float(ambiguity_mm)
        except (TypeError, ValueError):
            raise ValueError(f"ambiguity_mm: expected a number >= 0, got {ambiguity_mm!r}") from None
        if not np.isfinite(amb) or amb < 0:
            raise ValueError(f"ambiguity_mm: expected a finite number >= 0, got {ambiguity_mm!r}")
        self.ambiguity_mm = amb
        self.next_id_ = 0
        self.reset()

    # ------------------------------------------------------------------ state

    @property
    def gate_mm_(self) -> float:
        if self.gate_mm is not None:
            return self.gate_mm
        rate = self.rate_hz or DEFAULT_RATE_HZ
        return _GATE_AT_120_HZ_MM * max(1.0, DEFAULT_RATE_HZ / rate)

    @property
    def n_tracks_(self) -> int:
        return int(self._ids.size)

    def reset(self) -> None:
        """End every track (ids keep growing: no id is ever reused)."""
        self._ids = np.zeros(0, dtype=np.int64)
        self._pos = np.zeros((0, 3))
        self._vel = np.zeros((0, 3))
        self._missing = np.zeros(0, dtype=np.int64)   # frames since last seen (0: seen in the last frame)
        self._has_vel = np.zeros(0, dtype=bool)
        self._steady = False          # all tracks seen in the last frame, all with a velocity
        self.n_frames_ = 0

    def positions(self) -> tuple[np.ndarray, np.ndarray]:
        """Live tracks and their last positions.

        Returns
        -------
        ids : ndarray of shape (n_tracks,) int64
        positions_mm : ndarray of shape (n_tracks, 3)
            Last observed position of each track.
        """
        return self._ids.copy(), self._pos.copy()

    # ----------------------------------------------------------------- update

    def update(self, points_mm: np.ndarray) -> np.ndarray:
        """Track one frame.

        Parameters
        ----------
        points_mm : array-like of shape (n_points, 3)
            The frame's points in mm, any order; rows with a NaN (or inf)
            coordinate are missing.

        Returns
        -------
        ids : ndarray of shape (n_points,) int64
            Track id of every row, -1 for missing rows.  A row continues the
            track of a point of an earlier frame when it was associated with
            that track's prediction, else it has a new id.

        Raises
        ------
        ValueError
            If ``points_mm`` is not of shape (n_points, 3).
        """
        p = np.asarray(points_mm, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points_mm: expected shape (n_points, 3), got {np.shape(points_mm)}")
        self.n_frames_ += 1
        n = p.shape[0]
        if np.isfinite(p.sum()):
            rows = None                      # every row valid (the common case)
            x = p
        else:
            rows = np.flatnonzero(np.isfinite(p).all(axis=1))
            x = p[rows]
        nv = x.shape[0]
        nt = self._ids.size
        if nt and nv:
            point_track, clear = self._associate(x)
            if clear and nt == nv and self._steady:
                # Every steady track continues with one point: update in place.
                self._vel[point_track] = x - self._pos[point_track]
                self._pos[point_track] = x
                ids_rows = self._ids[point_track]
                if rows is None:
                    return ids_rows
                out = np.full(n, -1, dtype=np.int64)
                out[rows] = ids_rows
                return out
        else:
            point_track = np.full(nv, -1, dtype=np.int64)
        matched = point_track >= 0
        tr = point_track[matched]
        n_new = nv - tr.size
        if n_new == 0 and tr.size == nt:
            # Every track continues and nothing new: update in place.
            steps = (self._missing[tr] + 1)[:, None]
            self._vel[tr] = (x - self._pos[tr]) / steps
            self._pos[tr] = x
            if not self._steady:
                self._missing[:] = 0
                self._has_vel[:] = True
                self._steady = True
            ids_rows = self._ids[point_track]
        else:
            steps = (self._missing[tr] + 1)[:, None]
            new_vel = (x[matched] - self._pos[tr]) / steps
            seen = np.zeros(nt, dtype=bool)
            seen[tr] = True
            keep = ~seen & (self._missing < self.max_missing_frames)  # unmatched tracks that survive
            new_ids = np.arange(self.next_id_, self.next_id_ + n_new, dtype=np.int64)
            self.next_id_ += n_new
            ids_rows = np.empty(nv, dtype=np.int64)
            ids_rows[matched] = self._ids[tr]
            ids_rows[~matched] = new_ids
            self._ids = np.concatenate([self._ids[tr], self._ids[keep], new_ids])
            self._pos = np.concatenate([x[matched], self._pos[keep], x[~matched]])
            self._vel = np.concatenate([new_vel, self._vel[keep], self._borrowed_velocity(
                x[~matched], x[matched], new_vel, self._has_vel[tr] & (self._missing[tr] == 0))])
            self._missing = np.concatenate([np.zeros(tr.size, dtype=np.int64), self._missing[keep] + 1,
                                            np.zeros(n_new, dtype=np.int64)])
            self._has_vel = np.concatenate([np.ones(tr.size, dtype=bool), self._has_vel[keep],
                                            np.zeros(n_new, dtype=bool)])
            self._steady = False
        if rows is None:
            return ids_rows
        out = np.full(n, -1, dtype=np.int64)
        out[rows] = ids_rows
        return out

    def _borrowed_velocity(self, new_pos: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                           has_vel: np.ndarray) -> np.ndarray:
        """Initial velocity of new tracks: that of the nearest continuing track with a
        velocity, when one is within the gate (markers on one body part move alike), else 0.

        A new track near a fast-moving neighbour would otherwise be predicted where it
        was, a step behind, and be about as close to the neighbour's point as to its own:
        ambiguous, a new id again, every frame.
        """
        out = np.zeros((new_pos.shape[0], 3))
        src = np.flatnonzero(has_vel)
        if new_pos.shape[0] == 0 or src.size == 0:
            return out
        d = cdist(new_pos, pos[src])
        j = d.argmin(axis=1)
        near = d[np.arange(new_pos.shape[0]), j] <= self.gate_mm_
        out[near] = vel[src[j[near]]]
        return out

    def _associate(self, x: np.ndarray) -> tuple[np.ndarray, bool]:
        """Track index (into the state arrays) for every point of x, -1 for none, and
        whether every point clearly continued a track (no assignment was needed)."""
        nt, nv = self._ids.size, x.shape[0]
        steady = self._steady
        if steady:
            # Every track was seen in the last frame and has a velocity (the common case).
            pred = self._pos + self._vel
            d = cdist(pred, x)                               # (nt, nv)
            gate = None
        else:
            pred = self._pos + self._vel * (self._missing + 1)[:, None]
            d = cdist(pred, x)
            gate = np.where(self._has_vel & (self._missing == 0), self.gate_mm_, 2.0 * self.gate_mm_)
        amb = self.ambiguity_mm
        cols = np.arange(nv)
        best_t = d.argmin(axis=0)                            # nearest track of every point
        c = d[best_t, cols]
        best_p = d.argmin(axis=1)                            # nearest point of every track
        lim = c + amb
        # Clear: mutual nearest neighbours, inside the gate, and no other track (point) within
        # ambiguity_mm of the distance, for the point (for the track).
        clear = ((best_p[best_t] == cols) & (c <= (self.gate_mm_ if steady else gate[best_t]))
                 & ((d <= lim).sum(axis=0) == 1)
                 & ((d[best_t] <= lim[:, None]).sum(axis=1) == 1))
        if clear.all():
            return best_t, True
        if gate is None:
            gate = np.full(nt, self.gate_mm_)
        result = np.where(clear, best_t, -1)
        # Whatever is left (contested or unmatched) goes to the assignment solver.
        open_p = np.flatnonzero(~clear)
        taken = np.zeros(nt, dtype=bool)
        taken[best_t[clear]] = True
        open_t = np.flatnonzero(~taken)
        if open_t.size == 0:
            return result, False
        sub = d[np.ix_(open_t, open_p)]
        within = sub <= gate[open_t][:, None]
        if not within.any():
            return result, False
        ti, pi = linear_sum_assignment(np.where(within, sub, 1e9))
        ok = within[ti, pi]
        ti, pi = open_t[ti[ok]], open_p[pi[ok]]
        lim = d[ti, pi] + amb
        # Ambiguous: another track about as close to the point, or another point about as
        # close to the track (over everything, not only the open set).
        good = ((d[:, pi] <= lim[None, :]).sum(axis=0) == 1) & ((d[ti] <= lim[:, None]).sum(axis=1) == 1)
        result[pi[good]] = ti[good]
        if not good.all():
            # The tracks of ambiguous matches end now, so that the wrong point cannot
            # continue them later.
            self._missing[ti[~good]] = self.max_missing_frames
            self._steady = False
            logger.debug("tracker: %d ambiguous matches got new ids", int((~good).sum()))
        return result, False
