"""The segment search's enumeration order (kdlabel.engine.matching._Matcher._search).

Among many extra points (a trial with a second marker set on the same body)
the assignments that satisfy every pairwise distance constraint run into the
thousands; only a capped number is scored. Best placement first, the cap
keeps the most plausible ones; depth first, it keeps whatever the first
candidates of the first markers combine into.
"""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np

from kdlabel.engine.matching import MatchOptions, _Matcher


def _problem(seed=0, n_tracks=30, n_free=4, n_cand=12):
    rng = np.random.default_rng(seed)
    costs = rng.uniform(0.0, 10.0, size=(n_free, n_tracks))
    cands = {i: np.argsort(costs[i])[:n_cand] for i in range(n_free)}
    # Pairwise compatibility: random, symmetric, about 60 % of the pairs allowed.
    allowed = {}
    for i, i2 in itertools.permutations(range(n_free), 2):
        if (i2, i) in allowed:
            allowed[(i, i2)] = allowed[(i2, i)].T
        else:
            allowed[(i, i2)] = rng.random((n_tracks, n_tracks)) < 0.6
    return costs, cands, allowed, np.full(n_free, 6.0)


def _searcher():
    me = SimpleNamespace(o=MatchOptions())
    me._best_first = lambda *a: _Matcher._best_first(me, *a)
    return me


def _total(h, costs, miss):
    return sum(miss[i] if j < 0 else costs[i, j] for i, j in h.items())


def test_best_first_gives_the_cheapest_assignments_in_order():
    costs, cands, allowed, miss = _problem()
    order = list(range(costs.shape[0]))
    me = _searcher()
    full = _Matcher._search(me, order, cands, [], allowed, 1, None, limit=10 ** 6)      # depth first, all
    best = _Matcher._search(me, order, cands, [], allowed, 1, None, limit=50, costs=costs, miss_cost=miss)
    assert len(best) == 50 and len(full) > 1000
    got = [_total(h, costs, miss) for h in best]
    assert got == sorted(got)
    want = sorted(_total(h, costs, miss) for h in full)[:50]
    np.testing.assert_allclose(got, want)
    # every assignment is consistent: distinct tracks, allowed pairs, at most one missing
    for h in best:
        js = [j for j in h.values() if j >= 0]
        assert len(js) == len(set(js)) and len(js) >= len(order) - 1
        for (i, j), (i2, j2) in itertools.permutations(h.items(), 2):
            if j >= 0 and j2 >= 0:
                assert allowed[(i, i2)][j, j2]
    # depth first, the same cap keeps far worse ones
    dfs = _Matcher._search(me, order, cands, [], allowed, 1, None, limit=50)
    assert min(_total(h, costs, miss) for h in dfs) > got[0]


def test_best_first_keeps_anchors_and_missable_set():
    costs, cands, allowed, miss = _problem(seed=1, n_free=3)
    me = _searcher()
    # Marker 0 is an anchor (fixed track 5); only marker 2 may be left out.
    allowed_a = dict(allowed)
    order = [1, 2]
    out = _Matcher._search(me, order, cands, [(0, 5)], allowed_a, 1, {2}, limit=200, costs=costs, miss_cost=miss)
    assert out and all(h[0] == 5 for h in out)
    assert all(h[1] >= 0 for h in out)
    assert any(h[2] == -1 for h in out)
    for h in out:
        for i in (1, 2):
            if h[i] >= 0:
                assert h[i] != 5 and allowed_a[(i, 0)][h[i], 5]


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_trunk_segment_turned_round_on_its_context_pays():
    """_turn_costs: a thorax hypothesis facing backwards on its pelvis (the median over frames
    more than max_turn_deg from the template's relative orientation) pays turn_penalty; a twist
    of the trunk, or one frame turned round among many, does not."""
    o = MatchOptions()
    n_s = 9
    r_ctx = np.broadcast_to(_rot_z(30.0), (n_s, 3, 3))           # the pelvis, turned 30 degrees
    q_t = _rot_z(5.0)                                            # the template's thorax on its pelvis
    me = SimpleNamespace(o=o, _turn=(r_ctx, q_t))

    def hyp(rel_deg, n_odd=0, odd_deg=0.0):
        rel = [_rot_z(30.0) @ q_t @ _rot_z(rel_deg)] * (n_s - n_odd) + [_rot_z(30.0) @ q_t @ _rot_z(odd_deg)] * n_odd
        return np.array(rel)

    r_h = np.stack([hyp(0.0), hyp(40.0), hyp(-70.0), hyp(180.0), hyp(120.0), hyp(10.0, n_odd=3, odd_deg=180.0)])
    got = _Matcher._turn_costs(me, r_h)
    assert got.tolist() == [0.0, 0.0, 0.0, o.turn_penalty, o.turn_penalty, 0.0]
