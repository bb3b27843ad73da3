"""Subject model: the labeled subject's own rigid geometry, learned from calibration.

After calibration the labeler knows the actual subject, so it stops relying
on the template (another person). For every marker it keeps a few
*partners* — the labeled markers whose distance to it varied least — and
the marker's position relative to them. A marker's position in any frame
can then be predicted from whichever partners are visible (a least-squares
rigid fit), which is how a reappearing fragment gets its label back and
how a wrong label is noticed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ._util import nanmedian, quiet_nan

from .rigid import apply_transform, fit_transform, procrustes_mean
from .stats import DistanceStats

__all__ = ["SubjectModel"]


def _prediction_error(k, sets, ev):
    """Median prediction error of marker k from each partner set (all the same size), on frames ev.

    Each set's reference is its first frame where marker and partners are all
    visible; the error is that of predicting k in every other frame from a
    rigid fit of the partners (all sets in one batched fit).
    """
    sets = np.asarray(sets, dtype=int)                    # (S, j)
    target = ev[:, k]                                      # (f, 3)
    ok = ~np.isnan(target[:, 0])
    if ok.sum() < 3:
        return np.full(len(sets), np.inf)
    x = np.moveaxis(ev[ok][:, sets], 0, 1)                 # (S, f, j, 3)
    target = target[ok]
    full = ~np.isnan(x[..., 0]).any(-1)                   # (S, f)
    has = full.any(1)
    first = np.argmax(full, axis=1)
    ref = x[np.arange(len(sets)), first]                   # (S, j, 3)
    ref_t = target[first]                                  # (S, 3)
    r, t, s, _ = fit_transform(ref[:, None], x)
    pred = s[..., None] * np.einsum("sfij,sj->sfi", r, ref_t) + t
    e = np.linalg.norm(pred - target[None], axis=-1)       # (S, f)
    cnt = np.isfinite(e).sum(1)
    with np.errstate(invalid="ignore"):
        med = nanmedian(np.where(np.isfinite(e), e, np.nan), axis=1) if e.size else np.full(len(sets), np.nan)
    return np.where(has & (cnt >= 3) & np.isfinite(med), med, np.inf)


def _select_partners(k, candidates, ev, n_partners):
    """Best-predicting triple among candidates, then greedy additions that lower the error."""
    cand = [int(c) for c in candidates if c != k]
    if len(cand) < 3:
        return None
    triples = list(itertools.combinations(cand[:6], 3))
    errs = _prediction_error(k, triples, ev)
    if not np.isfinite(errs).any():
        return None
    best = list(triples[int(np.argmin(errs))])
    best_err = float(np.min(errs))
    while len(best) < n_partners:
        rest = [c for c in cand if c not in best]
        if not rest:
            break
        e = _prediction_error(k, [best + [c] for c in rest], ev)
        a = int(np.argmin(e))
        if not e[a] < best_err * 0.95:
            break
        best.append(rest[a])
        best_err = float(e[a])
    return np.array(best, dtype=int)


@dataclass
class SubjectModel:
    """Per-marker rigid predictors.

    Attributes
    ----------
    n_markers : int
    partners : list of ndarray of int
        For marker k, the partner marker indices (up to ``n_partners``).
    local_mm : list of ndarray of shape (1 + n_k, 3)
        Row 0: marker k; rows 1..: its partners, in a common rigid frame.
    err_mm : ndarray of shape (n_markers,)
        Typical (median) prediction error on the data the model was fit on;
        NaN for markers the model cannot predict.
    """

    n_markers: int
    partners: list
    local_mm: list
    err_mm: np.ndarray

    @classmethod
    @quiet_nan
    def fit(cls, points_mm: np.ndarray, *, n_partners: int = 5, max_frames: int = 400, min_frames: int = 5,
            n_candidates: int = 8, fallback=None) -> "SubjectModel":
        """Fit predictors from labeled trajectories.

        Parameters
        ----------
        points_mm : ndarray of shape (n_frames, n_markers, 3)
            Labeled positions, NaN = missing.
        n_partners : int
        max_frames : int
            Frames used at most (evenly spaced over those with data).
        min_frames : int
            A marker (and a partner pair) needs this many co-visible frames.
        n_candidates : int
            Partners are chosen among this many markers of lowest distance
            std: the best-predicting triple first, then any candidate that
            lowers the prediction error further (a set of low pairwise
            distance std is not necessarily rigid, so the choice is made on
            actual prediction error).
        fallback : callable or None
            ``fallback(k, partner_candidates) -> (partners, local_mm)`` for
            markers with too little data of their own (e.g. from the
            template); None leaves them unpredictable.
        """
        p = np.asarray(points_mm, dtype=float)
        if p.ndim != 3 or p.shape[-1] != 3:
            raise ValueError(f"points_mm: expected shape (n_frames, n_markers, 3), got {p.shape}")
        n = p.shape[1]
        vis = ~np.isnan(p[..., 0])
        rows = np.flatnonzero(vis.sum(1) >= 3)
        if rows.size > max_frames:
            rows = rows[np.linspace(0, rows.size - 1, max_frames).round().astype(int)]
        q = p[rows]
        st = DistanceStats(n).update(q)
        sd = st.std(min_count=min_frames)
        sd = np.where(np.isnan(sd), np.inf, sd)
        np.fill_diagonal(sd, np.inf)
        partners, local = [], []
        seen = (~np.isnan(q[..., 0])).sum(0)
        ev = q[np.linspace(0, q.shape[0] - 1, min(q.shape[0], 40)).round().astype(int)] if q.shape[0] else q
        for k in range(n):
            order = np.argsort(sd[k])
            good = order[np.isfinite(sd[k, order])]
            chosen = _select_partners(k, good[:n_candidates], ev, n_partners) if seen[k] >= min_frames else None
            if chosen is None:
                if fallback is not None:
                    fb = fallback(k, good)
                    if fb is not None:
                        partners.append(np.asarray(fb[0], dtype=int))
                        local.append(np.asarray(fb[1], dtype=float))
                        continue
                partners.append(np.zeros(0, dtype=int))
                local.append(np.zeros((0, 3)))
                continue
            sub = q[:, np.concatenate([[k], chosen])]
            both = ~np.isnan(sub[:, 0, 0]) & ((~np.isnan(sub[:, 1:, 0])).sum(1) >= 3)
            shape = procrustes_mean(sub[both])
            keep = ~np.isnan(shape[:, 0])
            if not keep[0] or keep[1:].sum() < 3:
                partners.append(np.zeros(0, dtype=int))
                local.append(np.zeros((0, 3)))
                continue
            partners.append(chosen[keep[1:]])
            local.append(shape[keep])
        model = cls(n_markers=n, partners=partners, local_mm=local, err_mm=np.full(n, np.nan))
        pred = model.predict(q)
        err = np.linalg.norm(pred - q, axis=-1)
        with np.errstate(invalid="ignore"):
            model.err_mm = nanmedian(err, axis=0) if err.size else np.full(n, np.nan)
        return model

    def can_predict(self) -> np.ndarray:
        """(n_markers,) bool: markers with a predictor."""
        return np.array([len(pk) >= 3 for pk in self.partners])

    @quiet_nan
    def predict(self, points_mm: np.ndarray, *, markers=None) -> np.ndarray:
        """Predict every marker from its visible partners.

        Parameters
        ----------
        points_mm : ndarray of shape (n_frames, n_markers, 3) or (n_markers, 3)
            Labeled positions, NaN = missing. A marker's own position is not
            used for its prediction.
        markers : sequence of int, optional
            Only predict these (others NaN).

        Returns
        -------
        ndarray, same shape as *points_mm*
            NaN where fewer than three partners are visible.
        """
        p = np.asarray(points_mm, dtype=float)
        single = p.ndim == 2
        if single:
            p = p[None]
        out = np.full(p.shape, np.nan)
        ks = range(self.n_markers) if markers is None else markers
        # One batched fit per partner count (all markers with k partners at once).
        groups: dict[int, list[int]] = {}
        for k in ks:
            if len(self.partners[k]) >= 3:
                groups.setdefault(len(self.partners[k]), []).append(k)
        for n_p, members in groups.items():
            idx = np.array([self.partners[k] for k in members])              # (G, n_p)
            local = np.stack([self.local_mm[k] for k in members])             # (G, 1 + n_p, 3)
            x = p[:, idx]                                                      # (f, G, n_p, 3)
            r, t, s, _ = fit_transform(np.broadcast_to(local[:, 1:], x.shape), x)
            pred = np.einsum("fgij,gj->fgi", r, local[:, 0]) + t
            out[:, members] = pred
        return out[0] if single else out

    def to_dict(self) -> dict:
        return {"n_markers": self.n_markers,
                "partners": [pk.tolist() for pk in self.partners],
                "local_mm": [np.round(loc, 4).tolist() for loc in self.local_mm],
                "err_mm": [None if not np.isfinite(e) else float(e) for e in self.err_mm]}

    @classmethod
    def from_dict(cls, data: dict) -> "SubjectModel":
        n = int(data["n_markers"])
        partners = [np.asarray(pk, dtype=int) for pk in data["partners"]]
        local = [np.asarray(loc, dtype=float).reshape(-1, 3) for loc in data["local_mm"]]
        if len(partners) != n or len(local) != n:
            raise ValueError(f"subject model: expected {n} predictors, got {len(partners)}")
        for k, (pk, loc) in enumerate(zip(partners, local)):
            if len(pk) and (loc.shape[0] != len(pk) + 1 or pk.max() >= n or pk.min() < 0):
                raise ValueError(f"subject model: predictor of marker {k} is inconsistent")
        err = np.array([np.nan if e is None else e for e in data["err_mm"]], dtype=float)
        if err.shape != (n,):
            raise ValueError(f"subject model: expected {n} prediction errors, got {err.size}")
        return cls(n_markers=n, partners=partners, local_mm=local, err_mm=err)
