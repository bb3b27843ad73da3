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

from ._util import nanmean, nanmedian, nanquantile, quiet_nan

from .rigid import apply_transform, fit_transform
from .stats import DistanceStats

__all__ = ["SubjectModel"]


def _prediction_errors(ks, sets, ev):
    """High (90th percentile) prediction error of marker ks[i] from partner set sets[i],
    on frames ev.

    ks : (B,) int; sets : (B, j) int (all sets of one size); ev : (f, n, 3).
    Each set's reference is its first frame where the marker and its partners
    are all visible; the error is that of predicting the marker in every other
    frame where it is visible from a rigid fit of the partners (one batched
    fit for all rows).  inf where the marker is visible in fewer than 3
    frames or fewer than 3 predictions exist.

    Not the median: in a trial where the subject stands still most of the time,
    every marker predicts every other in most frames (vicon53_squat: the right
    hip from the left knee), and only the frames where the subject moves tell
    the partners of its own segment from the others.
    """
    ks = np.asarray(ks, dtype=int)
    sets = np.asarray(sets, dtype=int)                    # (B, j)
    b = ks.size
    if b == 0:
        return np.zeros(0)
    target = np.moveaxis(ev[:, ks], 0, 1)                  # (B, f, 3)
    x = np.moveaxis(ev[:, sets], 0, 1)                     # (B, f, j, 3)
    tv = ~np.isnan(target[..., 0])                         # (B, f)
    full = tv & ~np.isnan(x[..., 0]).any(-1)
    has = full.any(1)
    first = np.argmax(full, axis=1)
    rows = np.arange(b)
    ref = x[rows, first]                                   # (B, j, 3)
    ref_t = target[rows, first]                            # (B, 3)
    # Markers of one segment share candidate partners: a partner set with the same reference
    # frame is one fit, whichever marker it predicts (a third of the triples on a CMU trial).
    key = np.concatenate([np.sort(sets, axis=1), first[:, None]], axis=1)
    _, u, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    r, t, s, _ = fit_transform(ref[u][:, None], x[u], compute_rms=False)
    r, t, s = r[inv], t[inv], s[inv]
    pred = s[..., None] * np.einsum("bfij,bj->bfi", r, ref_t) + t
    e = np.linalg.norm(pred - target, axis=-1)             # (B, f); NaN where not visible
    e = np.where(tv & np.isfinite(e), e, np.nan)
    cnt = np.isfinite(e).sum(1)
    high = nanquantile(e, 0.9, axis=1) if e.shape[1] else np.full(b, np.nan)
    return np.where((tv.sum(1) >= 3) & has & (cnt >= 3) & np.isfinite(high), high, np.inf)


def _select_partners_all(cands, ev, n_partners):
    """Partners of every marker: the best-predicting triple among its first six candidates,
    then greedy additions (one candidate per round, while it lowers the error by 5 %).

    cands : dict marker -> candidate partner list (markers with too little data left out).
    Returns dict marker -> ndarray of partners, or None where no triple predicts it.
    All markers' hypotheses of one round are scored in one batched fit.
    """
    out = {}
    cand = {k: [int(c) for c in cs if c != k] for k, cs in cands.items()}
    rows_k, rows_set, spans = [], [], []
    for k, cs in cand.items():
        if len(cs) < 3:
            out[k] = None
            continue
        start = len(rows_set)
        for tri in itertools.combinations(cs[:6], 3):
            rows_k.append(k)
            rows_set.append(tri)
        spans.append((k, start, len(rows_set)))
    errs = _prediction_errors(rows_k, np.array(rows_set, dtype=int).reshape(-1, 3), ev)
    best, best_err = {}, {}
    for k, start, stop in spans:
        e = errs[start:stop]
        tris = rows_set[start:stop]
        if not np.isfinite(e).any():
            out[k] = None
            continue
        best[k] = list(tris[int(np.argmin(e))])
        best_err[k] = float(np.min(e))
    active = [k for k in best if len(best[k]) < n_partners]
    while active:
        rows_k, rows_set, spans = [], [], []
        for k in active:
            rest = [c for c in cand[k] if c not in best[k]]
            spans.append((k, len(rows_k), rest))
            for c in rest:
                rows_k.append(k)
                rows_set.append(best[k] + [c])
        if not rows_k:
            break
        errs = _prediction_errors(rows_k, np.array(rows_set, dtype=int), ev)
        nxt = []
        for k, at, rest in spans:
            if not rest:
                continue
            e = errs[at:at + len(rest)]
            a = int(np.argmin(e))
            if not e[a] < best_err[k] * 0.95:
                continue
            best[k].append(rest[a])
            best_err[k] = float(e[a])
            if len(best[k]) < n_partners:
                nxt.append(k)
        active = nxt
    for k in best:
        out[k] = np.array(best[k], dtype=int)
    return out


@quiet_nan
def _spare_positions(q, items, *, min_frames, max_spread_mm):
    """Spares' mean positions in the frames of partner shapes, and the spares kept.

    q : (f, n, 3); items : list of (partner_shape (n_p, 3) the partners' local
    positions, partners (n_p,) int, spares list of int).
    A spare is kept when seen in *min_frames* frames with three or more
    partners, spreading at most *max_spread_mm* (rms) about its mean.
    Returns, per item, (kept spares (s,) int, their local positions (s, 3)).
    All items with as many partners and spares are fitted in one batch.
    """
    out = [(np.zeros(0, dtype=int), np.zeros((0, 3)))] * len(items)
    groups: dict[tuple[int, int], list[int]] = {}
    for i, (_, pk, spares) in enumerate(items):
        if spares:
            groups.setdefault((len(pk), len(spares)), []).append(i)
    for members in groups.values():
        shapes = np.stack([items[i][0] for i in members])                     # (G, n_p, 3)
        pks = np.array([items[i][1] for i in members], dtype=int)             # (G, n_p)
        sps = np.array([items[i][2] for i in members], dtype=int)             # (G, n_s)
        x = q[:, pks]                                                          # (f, G, n_p, 3)
        r, t, _, _ = fit_transform(np.broadcast_to(shapes, x.shape), x, compute_rms=False)
        loc = np.einsum("fgji,fgkj->fgki", r, q[:, sps] - t[:, :, None, :])    # (f, G, n_s, 3)
        seen = ~np.isnan(loc[..., 0])
        mean = nanmean(loc, axis=0)                                         # (G, n_s, 3)
        spread = np.sqrt(nanmean(((loc - mean) ** 2).sum(-1), axis=0))     # (G, n_s)
        ok = (seen.sum(0) >= min_frames) & (spread <= max_spread_mm)
        for g, i in enumerate(members):
            out[i] = (sps[g][ok[g]], mean[g][ok[g]])
    return out


@quiet_nan
def _procrustes_means(q, sets, *, n_iter: int = 2):
    """``procrustes_mean`` of ``q[:, set]`` over the frames where the set's first point
    and at least three of the others are visible, for every set at once.

    q : (f, n, 3); sets : list of int arrays (first: the marker, then >= 3 partners).
    Returns a list of (len(set), 3) centred shapes (NaN rows: never seen); two
    iterations (a third moves them by at most 0.011 mm on CMU trials).  The sets
    are padded with missing points to one size and fitted in one batch per iteration
    (each frame's fit is independent, so this is the per-set computation).
    """
    if not sets:
        return []
    size = max(len(st) for st in sets)
    f = q.shape[0]
    pts = np.full((len(sets), f, size, 3), np.nan)
    for b, st in enumerate(sets):
        sub = q[:, st]
        both = ~np.isnan(sub[:, 0, 0]) & ((~np.isnan(sub[:, 1:, 0])).sum(1) >= 3)
        pts[b, both, :len(st)] = sub[both]
    nvis = (~np.isnan(pts[..., 0])).sum(-1)                          # (B, f)
    usable = nvis >= 3
    ref = pts[np.arange(len(sets)), np.argmax(nvis, axis=1)]        # (B, size, 3)
    for _ in range(n_iter):
        ref_c = ref - nanmean(ref, axis=1, keepdims=True)
        r, t, s, _ = fit_transform(pts, ref_c[:, None], min_points=3, compute_rms=False)
        good = ~np.isnan(s) & usable
        aligned = apply_transform(np.where(good[..., None, None], r, np.nan), t, 1.0, pts)
        new = nanmean(aligned, axis=1)
        ref = np.where(np.isnan(new), ref_c, new)
    ref = ref - nanmean(ref, axis=1, keepdims=True)
    return [ref[b, :len(st)] for b, st in enumerate(sets)]


def _fit_predict(local, w, x):
    """Markers predicted from their partners seen in x.

    local : (..., 1 + n_p, 3) each marker (row 0) and its partners in a common frame;
    w : (..., n_p) partner weights (1: partner proper; less: spare); x : (..., n_p, 3) the
    partners' positions, NaN = not seen (leading axes broadcast against local's and w's).
    Spares only stand in where fewer than three partners proper are seen.
    Returns (..., 3), NaN where fewer than three partners are seen.
    """
    if (w == 1.0).all():
        wf = None
    else:
        prim = w >= 1.0
        n_prim = (prim & ~np.isnan(x[..., 0])).sum(-1)
        wf = np.where(prim, 1.0, np.where(n_prim[..., None] >= 3, 0.0, w))
    r, t, _, _ = fit_transform(np.broadcast_to(local[..., 1:, :], x.shape), x, compute_rms=False, weights=wf)
    return np.einsum("...ij,...j->...i", r, local[..., 0, :]) + t


@dataclass
class SubjectModel:
    """Per-marker rigid predictors.

    Attributes
    ----------
    n_markers : int
    partners : list of ndarray of int
        For marker k, the partner marker indices (up to ``n_partners``),
        then its spares.
    local_mm : list of ndarray of shape (1 + n_k, 3)
        Row 0: marker k; rows 1..: its partners, in a common rigid frame.
    err_mm : ndarray of shape (n_markers,)
        Typical (median) prediction error on the data the model was fit on;
        NaN for markers the model cannot predict.
    weights : list of ndarray of float
        Fit weight of each of marker k's partners: 1 for partners, less for
        spares, which only count where fewer than three partners proper
        are seen (see :meth:`fit`).
    """

    n_markers: int
    partners: list
    local_mm: list
    err_mm: np.ndarray
    weights: list = None

    def __post_init__(self):
        if self.weights is None:
            self.weights = [np.ones(len(pk)) for pk in self.partners]

    def primary_partners(self, k: int) -> np.ndarray:
        """Marker k's partners proper (its spares left out)."""
        return np.asarray(self.partners[k])[np.asarray(self.weights[k]) >= 1.0]

    @classmethod
    @quiet_nan
    def fit(cls, points_mm: np.ndarray, *, n_partners: int = 5, max_frames: int = 400, min_frames: int = 5,
            n_candidates: int = 8, fallback=None, n_spares: int = 3, spare_weight: float = 0.05,
            spare_spread_mm: float = 20.0, _predict_all: bool = False) -> "SubjectModel":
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
        n_spares, spare_weight, spare_spread_mm : int, float, float
            Up to *n_spares* further candidates (lowest distance std first)
            whose position in the partners' frame spreads at most
            *spare_spread_mm*: where fewer than three of the partners are
            seen, they stand in at weight *spare_weight* (two neighbours
            that are each other's partners, an ankle and a toe, can then be
            found while both are unlabeled); otherwise they take no part.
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
        goods = []
        for k in range(n):
            order = np.argsort(sd[k])
            goods.append(order[np.isfinite(sd[k, order])])
        picked = _select_partners_all({k: goods[k][:n_candidates] for k in range(n) if seen[k] >= min_frames},
                                      ev, n_partners)
        with_sets = [k for k in range(n) if picked.get(k) is not None]
        shapes = dict(zip(with_sets, _procrustes_means(q, [np.concatenate([[k], picked[k]]) for k in with_sets])))
        weights = []
        spare_items = {}
        for k in with_sets:
            shape = shapes[k]
            keep = ~np.isnan(shape[:, 0])
            if keep[0] and keep[1:].sum() >= 3:
                pk = picked[k][keep[1:]]
                spares = [int(j) for j in goods[k][:n_candidates] if j != k and j not in pk][:n_spares]
                spare_items[k] = (shape[keep][1:], pk, spares)
        spare_out = dict(zip(spare_items, _spare_positions(q, list(spare_items.values()), min_frames=min_frames,
                                                           max_spread_mm=spare_spread_mm)))
        for k in range(n):
            good = goods[k]
            chosen = picked.get(k)
            if chosen is None:
                if fallback is not None:
                    fb = fallback(k, good)
                    if fb is not None:
                        partners.append(np.asarray(fb[0], dtype=int))
                        local.append(np.asarray(fb[1], dtype=float))
                        weights.append(np.ones(len(fb[0])))
                        continue
                partners.append(np.zeros(0, dtype=int))
                local.append(np.zeros((0, 3)))
                weights.append(np.zeros(0))
                continue
            if k not in spare_items:
                partners.append(np.zeros(0, dtype=int))
                local.append(np.zeros((0, 3)))
                weights.append(np.zeros(0))
                continue
            shape = shapes[k]
            keep = ~np.isnan(shape[:, 0])
            pk = spare_items[k][1]
            sp, sp_local = spare_out[k]
            partners.append(np.concatenate([pk, sp]).astype(int))
            local.append(np.vstack([shape[keep], sp_local]))
            weights.append(np.concatenate([np.ones(len(pk)), np.full(len(sp), spare_weight)]))
        model = cls(n_markers=n, partners=partners, local_mm=local, err_mm=np.full(n, np.nan),
                    weights=weights)
        # A frame's prediction depends on that frame alone: the fit frames' are rows of all.
        pred_all = model.predict(p) if _predict_all else None
        pred = pred_all[rows] if _predict_all else model.predict(q)
        err = np.linalg.norm(pred - q, axis=-1)
        with np.errstate(invalid="ignore"):
            model.err_mm = nanmedian(err, axis=0) if err.size else np.full(n, np.nan)
        return (model, pred_all) if _predict_all else model

    @classmethod
    def fit_predict(cls, points_mm: np.ndarray, **kwargs) -> tuple["SubjectModel", np.ndarray]:
        """:meth:`fit`, and the fitted model's :meth:`predict` of *points_mm*.

        Cheaper than the two one after the other: the fit's own error estimate is
        taken from that prediction.

        Parameters
        ----------
        points_mm : ndarray of shape (n_frames, n_markers, 3)
            Labeled positions, NaN = missing.
        **kwargs
            As for :meth:`fit`.

        Returns
        -------
        model : SubjectModel
        prediction_mm : ndarray of shape (n_frames, n_markers, 3)
            ``model.predict(points_mm)``.
        """
        return cls.fit(points_mm, _predict_all=True, **kwargs)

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
        for members in self._groups(ks):
            idx = np.array([self.partners[k] for k in members])              # (G, n_p)
            local = np.stack([self.local_mm[k] for k in members])             # (G, 1 + n_p, 3)
            w = np.stack([self.weights[k] for k in members])                  # (G, n_p)
            out[:, members] = _fit_predict(local, w, p[:, idx])               # x (f, G, n_p, 3)
        return out[0] if single else out

    @quiet_nan
    def predict_update(self, points_mm: np.ndarray, before_mm: np.ndarray, pred_before: np.ndarray) -> np.ndarray:
        """:meth:`predict` of *points_mm*, given its prediction *pred_before* of *before_mm*.

        A marker's prediction in a frame depends only on its partners' positions
        in that frame: it is computed again only where one of them changed
        (a fragment labeled or unlabeled since), and copied elsewhere.

        Parameters
        ----------
        points_mm, before_mm, pred_before : ndarray of shape (n_frames, n_markers, 3)
            NaN = missing; *pred_before* is ``predict(before_mm)``.

        Returns
        -------
        ndarray of shape (n_frames, n_markers, 3)
        """
        p = np.asarray(points_mm, dtype=float)
        b = np.asarray(before_mm, dtype=float)
        if p.shape != b.shape or p.shape != np.shape(pred_before) or p.ndim != 3:
            raise ValueError(f"points_mm, before_mm, pred_before: expected one shape (n_frames, "
                             f"{self.n_markers}, 3), got {p.shape}, {b.shape}, {np.shape(pred_before)}")
        same = ((p == b) | (np.isnan(p) & np.isnan(b))).all(axis=-1)       # (f, n)
        out = np.array(pred_before, dtype=float, copy=True)
        if same.all():
            return out
        changed = ~same
        for members in self._groups(range(self.n_markers)):
            idx = np.array([self.partners[k] for k in members])              # (G, n_p)
            f, g = np.nonzero(changed[:, idx].any(axis=-1))                   # frames x members to redo
            if f.size == 0:
                continue
            local = np.stack([self.local_mm[k] for k in members])[g]          # (N, 1 + n_p, 3)
            w = np.stack([self.weights[k] for k in members])[g]               # (N, n_p)
            out[f, np.asarray(members)[g]] = _fit_predict(local, w, p[f[:, None], idx[g]])
        return out

    def _groups(self, ks) -> list:
        """The markers of ks that have a predictor, grouped by partner count (one batched fit
        per group)."""
        groups: dict[int, list[int]] = {}
        for k in ks:
            if len(self.partners[k]) >= 3:
                groups.setdefault(len(self.partners[k]), []).append(k)
        return list(groups.values())

    def to_dict(self) -> dict:
        return {"n_markers": self.n_markers,
                "partners": [pk.tolist() for pk in self.partners],
                "local_mm": [np.round(loc, 4).tolist() for loc in self.local_mm],
                "err_mm": [None if not np.isfinite(e) else float(e) for e in self.err_mm],
                "weights": [np.asarray(w, dtype=float).tolist() for w in self.weights]}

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
        weights = data.get("weights")
        if weights is None:
            weights = [np.ones(len(pk)) for pk in partners]
        else:
            weights = [np.asarray(w, dtype=float).reshape(-1) for w in weights]
            if len(weights) != n or any(w.shape != (len(pk),) or (w < 0).any() for w, pk in zip(weights, partners)):
                raise ValueError("subject model: 'weights' must give one non-negative weight per partner")
        return cls(n_markers=n, partners=partners, local_mm=local, err_mm=err, weights=weights)
