"""Tests of the parallel geometric planner (jaxmotion.planning.graph*).

References: numpy brute-force edge discretisation, scipy.sparse.csgraph shortest paths, analytic
geometry of a point robot behind a wall (the path must cross the wall inside its gap; without a
gap no path exists), and jaxmotion's collision check re-evaluated independently on every returned
Franka edge in MotionBenchMaker scenes.

Compile time dominates: each planner variant is jitted once per module (fixtures) and reused;
point-robot queries with different walls share one compiled batch (the wall is per-query data).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.csgraph

import jax
import jax.numpy as jnp

from _loops import rolled_loops
from jaxmotion import status
from jaxmotion.planning.graph_batch import plan_batch_core
from jaxmotion.planning.graph_core import (GraphPlannerConfig, plan_path_core, sample_informed,
                                          sample_local)
from jaxmotion.planning.graph_search import (HOP_PENALTY, bellman_ford, extract_path, predecessors,
                                             random_apply, random_candidates, vertex_apply,
                                             vertex_edges)
from jaxmotion.planning.graph_steer import check_edges, path_length, resample_path

MBM = Path(__file__).resolve().parents[1] / "bench" / "data" / "mbm" / "panda_mbm.json"


# ----------------------------------------------------------------------------------------------
# numpy references

def np_edge_states(a, b, res, check_start=False):
    """States of edge a -> b at resolution res, as the planner defines them (j = 1..n or 0..n)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    n = max(int(np.ceil(np.linalg.norm(b - a) / res)), 1)
    j = np.arange(0 if check_start else 1, n + 1)
    return a + (j / n)[:, None] * (b - a), n


def discs_valid_np(q, centers, radius):
    d = np.linalg.norm(np.asarray(q)[:, None, :2] - centers[None], axis=-1)
    return np.all(d > radius, axis=1)


def wall_valid_np(q, gap):
    x, y = q[:, 0], q[:, 1]
    return ~((x > 0.45) & (x < 0.55) & ~((y > gap[0]) & (y < gap[1])))


def wall_valid(gap, q):
    """Point robot in [0,1]^2: a wall 0.45 < x < 0.55 with a gap gap[0] < y < gap[1]."""
    x, y = q[:, 0], q[:, 1]
    return ~((x > 0.45) & (x < 0.55) & ~((y > gap[0]) & (y < gap[1])))


# ----------------------------------------------------------------------------------------------
# steering

@pytest.mark.parametrize("budget,chunk", [(4000, None), (60, None), (4000, 64), (60, 16)])
def test_check_edges_matches_bruteforce(budget, chunk):
    rng = np.random.default_rng(0)
    E, res = 40, 0.03
    centers = rng.uniform(0, 1, (6, 2))
    radius = 0.08
    a = rng.uniform(0, 1, (E, 2)).astype(np.float32)
    b = rng.uniform(0, 1, (E, 2)).astype(np.float32)
    a[:5] = b[:5]  # zero-length edges check their end state
    active = rng.uniform(size=E) < 0.8
    valid_fn = lambda q: jnp.all(jnp.linalg.norm(q[:, None, :] - centers[None], axis=-1) > radius, axis=1)
    calls = []

    def counted(q):
        calls.append(q.shape[0])  # trace time: one call site, `chunk` states per call
        return valid_fn(q)

    out = jax.jit(lambda a, b, on: check_edges(counted, a, b, on, res, budget, short_first=True,
                                               chunk=chunk))(a, b, active)
    assert calls == [chunk or budget]
    # reference: pack active edges shortest first (stable), keep the prefix that fits
    counts = {}
    for e in range(E):
        _, n = np_edge_states(a[e], b[e], res)
        counts[e] = n
    order = sorted(range(E), key=lambda e: (counts[e] if active[e] else 10 ** 9, e))
    used, fits = 0, np.zeros(E, bool)
    for e in order:
        if not active[e]:
            continue
        used += counts[e]
        if used > budget:
            break
        fits[e] = True
    np.testing.assert_array_equal(np.asarray(out.checked), fits)
    np.testing.assert_array_equal(np.asarray(out.n_steps), [counts[e] for e in range(E)])
    for e in np.flatnonzero(fits):
        states, n = np_edge_states(a[e], b[e], res)
        ok = discs_valid_np(states, centers, radius)
        first = int(np.argmin(ok)) + 1 if not ok.all() else n + 1
        assert int(out.first_invalid[e]) == first, e
        assert bool(out.valid[e]) == ok.all()
    assert not np.any(np.asarray(out.valid)[~fits])
    if budget < 100:
        assert fits.sum() < active.sum()  # the small budget really overflows


def test_resample_path():
    wp = jnp.asarray([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [1.0, 2.0]])
    resample = jax.jit(resample_path, static_argnums=2)
    out = np.asarray(resample(wp, jnp.int32(3), 7))
    np.testing.assert_allclose(out[0], [0, 0], atol=1e-6)
    np.testing.assert_allclose(out[-1], [1, 2], atol=1e-6)
    step = np.linalg.norm(np.diff(out, axis=0), axis=1)
    np.testing.assert_allclose(step, 0.5, atol=1e-5)  # total 3, 6 equal steps (no corner cut here)
    on_path = (np.isclose(out[:, 1], 0) & (out[:, 0] <= 1 + 1e-6)) | np.isclose(out[:, 0], 1)
    assert on_path.all()
    same = np.asarray(resample(wp[:1].repeat(4, 0), jnp.int32(1), 7))
    np.testing.assert_allclose(same, 0.0)


def test_sample_informed_inside_ellipse():
    rng = np.random.default_rng(1)
    for dof in (2, 7):
        lo, hi = -5 * np.ones(dof), 5 * np.ones(dof)
        start = rng.uniform(-1, 1, dof)
        goals = rng.uniform(-1, 1, (3, dof))
        order = jnp.asarray([2, 0, 1], jnp.int32)
        x = np.asarray(jax.jit(sample_informed, static_argnums=1)(
            jax.random.PRNGKey(dof), 3000, lo, hi, jnp.asarray(start), jnp.asarray(goals), order,
            jnp.int32(2), 1.5, 0.0))
        gi = np.asarray(order)[np.arange(3000) % 2]
        c_min = np.linalg.norm(goals[gi] - start, axis=1)
        focal = np.linalg.norm(x - start, axis=1) + np.linalg.norm(x - goals[gi], axis=1)
        assert np.all(focal <= 1.5 * c_min + 1e-4)  # inside the ellipse of the assigned goal
        # the samples fill the ellipse: some near its boundary, mean near the centre
        assert np.mean(focal > 1.4 * c_min) > 0.05
        centre = 0.5 * (start + goals[2])
        assert np.linalg.norm(x[gi == 2].mean(0) - centre) < 0.1 * c_min[gi == 2][0]
        assert set(np.unique(gi)) == {0, 2}  # only the first n_goals_valid of the order


def test_sample_local_shares_between_components():
    N, m = 400, 4000
    nodes = jnp.arange(N, dtype=jnp.float32)[:, None] * jnp.ones((1, 2))
    comp_s = jnp.arange(N) < 300  # a big start tree
    comp_g = (jnp.arange(N) >= 300) & (jnp.arange(N) < 325)  # a small goal tree (25 nodes)
    f = jax.jit(sample_local, static_argnums=1)
    for balance, want in ((0.0, 0.5), (1.0, 300 / 325), (0.5, 0.25 + 0.5 * 300 / 325)):
        c, has = f(jax.random.PRNGKey(3), m, nodes, comp_s, comp_g, balance)
        idx = np.asarray(c[:, 0]).astype(int)
        assert np.all(has) and np.all(comp_s[idx] | comp_g[idx])  # centres are component members
        share = np.mean(np.asarray(comp_g)[idx])
        assert abs(share - want) < 0.03, (balance, share, want)
        if balance == 0.0:  # the old rule exactly: odd i from the goals'
            np.testing.assert_array_equal(np.asarray(comp_g)[idx], np.arange(m) % 2 == 1)
    # an empty component falls back to the other, whatever the balance
    c, has = f(jax.random.PRNGKey(4), 64, nodes, comp_s, jnp.zeros(N, bool), 1.0)
    assert np.all(np.asarray(comp_s)[np.asarray(c[:, 0]).astype(int)]) and np.all(has)
    c, has = f(jax.random.PRNGKey(4), 64, nodes, jnp.zeros(N, bool), jnp.zeros(N, bool), 1.0)
    assert not np.any(has)
    # no loop in it: a while loop (searchsorted's default method) costs a GPU round ~300 launches
    jaxpr = jax.make_jaxpr(sample_local, static_argnums=1)(jax.random.PRNGKey(0), m, nodes, comp_s, comp_g, 1.0)
    assert not rolled_loops(jaxpr.jaxpr), "sample_local compiles to a loop"


# ----------------------------------------------------------------------------------------------
# shortest paths

_bf = jax.jit(lambda d, s, t, w, on: bellman_ford(d, s, t, w, on, max_iters=100))
_pred = jax.jit(lambda d, s, t, w, on: predecessors(d, s, t, w, on, 0))
_extract = jax.jit(lambda p, target, n: extract_path(p, 0, target, n), static_argnums=2)


def test_bellman_ford_and_paths_match_scipy():
    rng = np.random.default_rng(2)
    for trial in range(5):
        N, E = 60, 150
        src = rng.integers(0, N, E).astype(np.int32)
        dst = rng.integers(0, N, E).astype(np.int32)
        w = rng.uniform(0.1, 1.0, E).astype(np.float32)
        on = (rng.uniform(size=E) < 0.85) & (src != dst)
        d0 = jnp.full((N,), jnp.inf).at[0].set(0.0)
        d = np.asarray(_bf(d0, src, dst, w, on))
        # reference: scipy on the same undirected graph with the per-hop penalty (min over duplicates)
        mat = np.full((N, N), np.inf)
        for s, t, ww, o in zip(src, dst, w + HOP_PENALTY, on):
            if o:
                mat[s, t] = mat[t, s] = min(mat[s, t], ww)
        ref = scipy.sparse.csgraph.dijkstra(np.where(np.isinf(mat), 0, mat), indices=0)
        np.testing.assert_allclose(d, ref, rtol=1e-5)
        if trial == 0:  # relaxations per loop trip (GraphPlannerConfig.bf_unroll): the same fixed point
            for unroll in (1, 3):
                du = jax.jit(lambda d, s, t, w, on: bellman_ford(d, s, t, w, on, 800 // unroll, unroll))(
                    d0, src, dst, w, on)
                np.testing.assert_array_equal(np.asarray(du), d)
        pred = _pred(jnp.asarray(d), src, dst, w, on)
        reach = np.flatnonzero(np.isfinite(ref))
        for target in reach[:10]:
            nodes, length, complete = _extract(pred, int(target), 64)
            nodes = np.asarray(nodes)[: int(length)]
            assert bool(complete) and nodes[0] == 0 and nodes[-1] == target
            hops = [mat[u, v] for u, v in zip(nodes[:-1], nodes[1:])]
            assert np.all(np.isfinite(hops))  # consecutive nodes are joined by active edges
            np.testing.assert_allclose(np.sum(hops), ref[target], rtol=1e-5)
        # a capacity shorter than the path is reported, not silently truncated
        hops = scipy.sparse.csgraph.dijkstra(np.where(np.isinf(mat), 0, mat), indices=0, unweighted=True)
        deep = int(reach[np.argmax(hops[reach])])
        if hops[deep] >= 2:
            _, _, complete = _extract(pred, deep, int(hops[deep]))  # needs hops + 1 slots
            assert not bool(complete)
            _, length, complete = _extract(pred, deep, int(hops[deep]) + 8)
            assert bool(complete) and int(length) >= hops[deep] + 1


_length = jax.jit(path_length)


def _random_polyline(rng, n, w):
    pts = np.cumsum(rng.uniform(-0.15, 0.25, (n, 2)), axis=0) + np.array([0.05, 0.5])
    wp = np.concatenate([pts, np.repeat(pts[-1:], w - n, axis=0)]).astype(np.float32)
    return wp


def test_shortcuts_never_lengthen_and_match_reference():
    rng = np.random.default_rng(3)
    W, res = 12, 0.01
    centers = np.array([[0.5, 0.55], [1.0, 0.4]])
    radius = 0.07
    valid_fn = lambda q: jnp.all(jnp.linalg.norm(q[:, None, :] - centers[None], axis=-1) > radius, axis=1)

    @jax.jit
    def vertex(wp, n):
        a, b, on = vertex_edges(wp, n)
        v = check_edges(valid_fn, a, b, on, res, 50000).valid
        return vertex_apply(wp, n, v)

    @jax.jit
    def random_pass(wp, n, key):
        cand, a, b, on = random_candidates(wp, n, key, 16)
        v = check_edges(valid_fn, a, b, on, res, 20000, short_first=True).valid
        return random_apply(wp, n, cand, v)

    tested = 0
    while tested < 6:
        n = int(rng.integers(4, W + 1))
        wp = _random_polyline(rng, n, W)
        segs_ok = all(discs_valid_np(np_edge_states(wp[i], wp[i + 1], res, True)[0], centers, radius).all()
                      for i in range(n - 1))
        if not segs_ok:
            continue
        tested += 1
        L0 = float(_length(jnp.asarray(wp), n))
        vw, vn = vertex(wp, n)
        vw, vn = np.asarray(vw), int(vn)
        # reference: scipy shortest path over the visibility DAG of the path nodes
        dag = np.zeros((n, n))
        for i in range(n):
            for j in range(i + 1, n):
                vis = j == i + 1 or discs_valid_np(np_edge_states(wp[i], wp[j], res)[0], centers, radius).all()
                if vis:
                    dag[i, j] = np.linalg.norm(wp[j] - wp[i]) + HOP_PENALTY
        ref = scipy.sparse.csgraph.dijkstra(dag, directed=True, indices=0)[n - 1]
        Lv = float(_length(jnp.asarray(vw), vn))
        np.testing.assert_allclose(Lv + HOP_PENALTY * (vn - 1), ref, rtol=1e-5)
        assert Lv <= L0 + 1e-5
        np.testing.assert_allclose(vw[0], wp[0])
        np.testing.assert_allclose(vw[vn - 1], wp[n - 1])
        # random partial shortcuts on the result: never longer, still valid, same endpoints
        rw, rn = jnp.asarray(vw), jnp.int32(vn)
        for k in range(4):
            prev = float(_length(rw, rn))
            rw, rn = random_pass(rw, rn, jax.random.PRNGKey(k))
            assert float(_length(rw, rn)) <= prev + 1e-6
        rw, rn = np.asarray(rw), int(rn)
        np.testing.assert_allclose(rw[0], wp[0], atol=1e-6)
        np.testing.assert_allclose(rw[rn - 1], wp[n - 1], atol=1e-6)
        for i in range(rn - 1):
            assert discs_valid_np(np_edge_states(rw[i], rw[i + 1], res)[0], centers, radius).all()
        assert np.allclose(rw[rn:], rw[rn - 1])  # padded by repeating the last waypoint


# ----------------------------------------------------------------------------------------------
# point robot behind a wall

POINT_CFG = GraphPlannerConfig(rounds=6, samples=48, k=8, max_waypoints=16, shortcut_iters=4,
                               shortcut_candidates=16, post_budget=1024, resolution=0.01,
                               steer_range=0.5, min_prefix_length=0.02, uniform_fraction=0.2)
LO, HI = np.zeros(2, np.float32), np.ones(2, np.float32)
RETRACT = np.array([0.5, 0.6], np.float32)


@pytest.fixture(scope="module")
def point_planner():
    @jax.jit
    def plan(gaps, starts, goals, gmask, keys):
        return plan_batch_core(wall_valid, gaps, True, LO, HI, starts, goals, RETRACT, POINT_CFG,
                               keys, gmask, lanes=None)

    @jax.jit
    def plan_lanes(gaps, starts, goals, gmask, keys):
        return plan_batch_core(wall_valid, gaps, True, LO, HI, starts, goals, RETRACT, POINT_CFG,
                               keys, gmask, lanes=5)

    return plan, plan_lanes


def _queries():
    """(name, gap, start, goals (3, 2), goal mask) for one shared batch; goal sets padded to 3."""
    gap = (0.5, 0.7)
    q = []
    for i in range(12):  # through the gap, from / to random places on both sides
        s = np.array([0.05 + 0.3 * ((i * 7) % 10) / 10, 0.05 + 0.9 * (i % 4) / 4])
        g = np.array([0.95 - 0.3 * ((i * 3) % 10) / 10, 0.95 - 0.9 * ((i + 1) % 4) / 4])
        q.append(("passage", gap, s, [g, g, g], [True, False, False]))
    for i in range(4):  # no gap: provably no path
        s, g = np.array([0.1, 0.1 + 0.25 * i]), np.array([0.9, 0.9 - 0.2 * i])
        q.append(("closed", (2.0, 2.0), s, [g, g, g], [True, False, False]))
    q.append(("direct", gap, np.array([0.1, 0.1]), [[0.3, 0.9]] * 3, [True, False, False]))
    q.append(("retract", gap, np.array([0.1, 0.2]), [[0.9, 0.2]] * 3, [True, False, False]))
    q.append(("start_in_wall", gap, np.array([0.5, 0.2]), [[0.9, 0.2]] * 3, [True, False, False]))
    q.append(("start_outside", gap, np.array([1.2, 0.2]), [[0.9, 0.2]] * 3, [True, False, False]))
    q.append(("goal_in_wall", gap, np.array([0.1, 0.2]), [[0.5, 0.3]] * 3, [True, False, False]))
    # goal set: an invalid goal, a far valid one and a near valid one -> the near one (index 2)
    q.append(("goal_set", gap, np.array([0.1, 0.6]),
              [[0.5, 0.2], [0.95, 0.05], [0.8, 0.6]], [True, True, True]))
    q.append(("goal_set_masked", gap, np.array([0.1, 0.6]),
              [[0.5, 0.2], [0.95, 0.05], [0.8, 0.6]], [True, True, False]))
    return q


@pytest.fixture(scope="module")
def point_results(point_planner):
    plan, _ = point_planner
    q = _queries()
    args = (jnp.asarray([x[1] for x in q], jnp.float32), jnp.asarray([x[2] for x in q], jnp.float32),
            jnp.asarray([x[3] for x in q], jnp.float32), jnp.asarray([x[4] for x in q]),
            jax.random.split(jax.random.PRNGKey(0), len(q)))
    res = jax.tree_util.tree_map(np.asarray, plan(*args))
    return q, args, res


def test_rounds_past_the_growth_keep_shapes_and_solved_queries(point_results):
    """`growth_rounds`: later rounds reuse the last grown round's (n, k), so the loop body's shapes
    stay; only the node / edge capacity grows. A query solved before the extra rounds returns the
    same path; extra rounds only run for queries still unsolved."""
    import dataclasses

    full = GraphPlannerConfig(rounds=10, growth_rounds=None)
    longer = GraphPlannerConfig(rounds=16, growth_rounds=10)
    assert longer.round_schedule()[:10] == full.round_schedule()
    assert set(longer.round_schedule()[10:]) == {full.round_schedule()[-1]}
    assert longer.max_round() == full.max_round() and longer.edges_per_sample() == full.edges_per_sample()
    assert longer.node_capacity(3) > full.node_capacity(3) and longer.edge_capacity(3) > full.edge_capacity(3)
    assert GraphPlannerConfig(rounds=6).round_schedule() == dataclasses.replace(
        GraphPlannerConfig(rounds=6), growth_rounds=None).round_schedule()  # growth_rounds >= rounds: all grow
    for bad in (dict(bf_unroll=0), dict(bf_max_iters=-1), dict(bf_unroll=2.0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            GraphPlannerConfig(**bad)

    q, args, res = point_results  # POINT_CFG: 6 rounds, all growing
    more = dataclasses.replace(POINT_CFG, rounds=9, growth_rounds=6)
    out = jax.tree_util.tree_map(np.asarray, jax.jit(lambda gaps, s, g, m, k: plan_batch_core(
        wall_valid, gaps, True, LO, HI, s, g, RETRACT, more, k, m, lanes=None))(*args))
    solved = res.success
    assert solved.sum() >= 12
    np.testing.assert_array_equal(out.success[solved], True)
    np.testing.assert_array_equal(out.rounds[solved], res.rounds[solved])
    np.testing.assert_allclose(out.waypoints[solved], res.waypoints[solved], atol=1e-6)
    closed = np.array([x[0] == "closed" for x in q])
    assert not out.success[closed].any() and (out.rounds[closed] == more.rounds).all()


def _crossing_ok(wp, gap, tol):
    """Analytic: every segment crossing the wall's faces or mid-plane (x = 0.45, 0.5, 0.55) does so
    inside the gap, up to `tol`: a segment may clip a wall corner by less than the resolution
    between its checked states, never more."""
    for a, b in zip(wp[:-1], wp[1:]):
        for x0 in (0.45, 0.5, 0.55):
            if (a[0] - x0) * (b[0] - x0) < 0:
                y = a[1] + (x0 - a[0]) / (b[0] - a[0]) * (b[1] - a[1])
                if not (gap[0] - tol <= y <= gap[1] + tol):
                    return False
    return True


def test_point_passage_paths(point_results):
    q, _, res = point_results
    idx = [i for i, x in enumerate(q) if x[0] == "passage"]
    succ = res.success[idx]
    assert succ.sum() >= len(idx) - 1, res.status[idx]
    for i in np.array(idx)[succ]:
        _, gap, s, goals, _ = q[i]
        n = int(res.n_waypoints[i])
        wp = res.waypoints[i][:n]
        np.testing.assert_allclose(wp[0], s, atol=1e-6)
        np.testing.assert_allclose(wp[-1], goals[0], atol=1e-6)
        assert np.allclose(res.waypoints[i][n:], wp[-1])
        for a, b in zip(wp[:-1], wp[1:]):  # collision-free at the steering resolution
            assert wall_valid_np(np_edge_states(a, b, POINT_CFG.resolution, True)[0], gap).all()
        assert _crossing_ok(wp, gap, POINT_CFG.resolution)
        # length: at least the shortest route through the gap, at most the graph path
        tol = POINT_CFG.resolution
        ys = np.linspace(gap[0] - tol, gap[1] + tol, 401)
        lower = np.min([np.hypot(0.5 - s[0], y - s[1]) + np.hypot(goals[0][0] - 0.5, goals[0][1] - y)
                        for y in ys])
        assert res.length[i] >= lower - 2e-3
        assert res.length[i] <= res.graph_length[i] + 1e-5
        np.testing.assert_allclose(res.length[i], np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1)),
                                   rtol=1e-5)


def test_point_no_passage(point_results):
    q, _, res = point_results
    idx = [i for i, x in enumerate(q) if x[0] == "closed"]
    assert not res.success[idx].any()
    assert (res.status[idx] == status.GRAPH_FAIL).all()
    assert (res.rounds[idx] == POINT_CFG.rounds).all()
    assert (res.n_waypoints[idx] == 2).all() and np.isfinite(res.waypoints[idx]).all()


def test_point_heuristics_and_statuses(point_results):
    q, _, res = point_results
    name = {x[0]: i for i, x in enumerate(q)}
    d = name["direct"]
    assert res.success[d] and res.rounds[d] == 0 and res.n_waypoints[d] == 2
    r = name["retract"]
    assert res.success[r] and res.rounds[r] == 0
    assert _crossing_ok(res.waypoints[r][: res.n_waypoints[r]], q[r][1], POINT_CFG.resolution)
    assert res.status[name["start_in_wall"]] == status.INVALID_START_COLLISION
    assert res.status[name["start_outside"]] == status.INVALID_START_LIMITS
    assert res.status[name["goal_in_wall"]] == status.INVALID_GOAL
    for k in ("start_in_wall", "start_outside", "goal_in_wall"):
        assert not res.success[name[k]]
    g = name["goal_set"]
    assert res.success[g] and res.goal_index[g] == 2
    np.testing.assert_allclose(res.waypoints[g][res.n_waypoints[g] - 1], [0.8, 0.6], atol=1e-6)
    m = name["goal_set_masked"]
    assert res.success[m] and res.goal_index[m] == 1


def test_point_work_queue_matches_vmap(point_planner, point_results):
    _, plan_lanes = point_planner
    _, args, res = point_results
    lanes = jax.tree_util.tree_map(np.asarray, plan_lanes(*args))
    np.testing.assert_array_equal(lanes.status, res.status)
    np.testing.assert_array_equal(lanes.rounds, res.rounds)
    np.testing.assert_array_equal(lanes.n_waypoints, res.n_waypoints)
    np.testing.assert_allclose(lanes.waypoints, res.waypoints, atol=1e-5)


def test_single_query_switches_select_or_branch_alike(point_results):
    """One query at a time (lax.map: real lax.conds, not vmap's selects): computing both sides of
    the step's and the finish's switches and selecting (`select_branches`) gives the lax.cond
    results (the default), and both give the vmapped batch's."""
    _, args, res = point_results
    out = {}
    for sel in (True, False):
        cfg = POINT_CFG.replace(select_branches=sel)

        @jax.jit
        def one_by_one(gaps, starts, goals, gmask, keys, cfg=cfg):
            return jax.lax.map(lambda a: plan_path_core(lambda q: wall_valid(a[0], q), LO, HI, a[1], a[2],
                                                        RETRACT, cfg, a[4], a[3]), (gaps, starts, goals, gmask, keys))
        out[sel] = jax.tree_util.tree_map(np.asarray, one_by_one(*args))
        n_case = one_by_one.lower(*args).as_text().count("stablehlo.case")  # lax.cond's lowering
        assert (n_case == 0) if sel else (n_case >= 3)
    for r in out.values():
        np.testing.assert_array_equal(r.status, res.status)
        np.testing.assert_array_equal(r.rounds, res.rounds)
        np.testing.assert_array_equal(r.n_waypoints, res.n_waypoints)
        np.testing.assert_allclose(r.waypoints, res.waypoints, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# Franka Panda in MotionBenchMaker scenes

FRANKA_CFG = GraphPlannerConfig(rounds=6, samples=32, k=8, max_waypoints=24, shortcut_iters=2,
                                shortcut_candidates=8, post_budget=4096, check_chunk=2048)


def test_config_floats_go_to_the_device_once():
    """plan_path(_batch) pass the config's float leaves as cached device scalars (`device_leaves`):
    a Python float leaf is a host-to-device copy on every call. Equal configs share one entry; a
    call inside a caller's trace gets the config back as it was (no tracer is cached)."""
    from jaxmotion._host import device_leaves

    cfg = GraphPlannerConfig(c_max=1.3)
    dev = device_leaves(cfg)
    assert dev is device_leaves(GraphPlannerConfig(c_max=1.3)) and dev is not device_leaves(GraphPlannerConfig())
    leaves = jax.tree_util.tree_leaves(dev)
    assert all(isinstance(x, jax.Array) and x.dtype == jnp.float32 and x.weak_type for x in leaves)
    np.testing.assert_allclose([float(x) for x in leaves], jax.tree_util.tree_leaves(cfg), rtol=1e-7)
    seen = []
    jax.jit(lambda x: seen.append(device_leaves(cfg) is cfg) or x)(1.0)
    assert seen == [True]
    assert device_leaves((1, 2.0)) == (1, 2.0)  # a non-float leaf: unchanged
    m = device_leaves(0.01, jnp.float32)
    assert m is device_leaves(0.01, jnp.float32) and m.dtype == jnp.float32 and not m.weak_type


@pytest.fixture(scope="module")
def franka_case():
    from jaxmotion.costs.collision import in_collision
    from jaxmotion.planning.graph import plan_path_batch
    from jaxmotion.robot import load_robot
    from jaxmotion.world import World, WorldCapacity, stack_worlds

    robot = load_robot("franka_panda")
    data = json.loads(MBM.read_text())["problems"]
    picks = [("box_panda", 0), ("table_pick_panda", 3), ("bookshelf_small_panda", 1),
             ("bookshelf_tall_panda", 2), ("table_under_pick_panda", 5), ("box_panda", 7)]
    probs = [dict(data[s][i]) for s, i in picks]
    cap = WorldCapacity(cuboids=12, cylinders=10, capsules=0, spheres=0)
    worlds = [World.from_obstacles(p["obstacles"], cap) for p in probs]
    starts = [p["start"] for p in probs]
    goals = [p["goal"] for p in probs]
    # infeasible on purpose: a box around the base (start in collision) and a box around the
    # hand at one problem's goal (goal in collision)
    from jaxmotion.robot import forward_kinematics

    def with_box(obstacles, centre, size):
        obs = dict(obstacles)
        obs["cuboid"] = list(obs["cuboid"]) + [{"name": "block", "dims": [size] * 3,
                                                "pose": list(map(float, centre)) + [1, 0, 0, 0]}]
        return World.from_obstacles(obs, cap)

    worlds.append(with_box(probs[0]["obstacles"], [0.0, 0.0, 0.3], 0.3))
    starts.append(probs[0]["start"])
    goals.append(probs[0]["goal"])
    hand = np.asarray(forward_kinematics(robot, jnp.asarray(probs[1]["goal"])).tool_poses[0, :3])
    worlds.append(with_box(probs[1]["obstacles"], hand, 0.25))
    starts.append(probs[1]["start"])
    goals.append(probs[1]["goal"])
    world = stack_worlds(worlds)
    starts = jnp.asarray(starts, jnp.float32)
    goals = jnp.asarray(goals, jnp.float32)
    res = plan_path_batch(robot, world, starts, goals, FRANKA_CFG, jax.random.PRNGKey(0), lanes=4)
    res = jax.tree_util.tree_map(np.asarray, res)
    collide = jax.jit(lambda w, q: in_collision(robot, w, q))
    return robot, worlds, np.asarray(starts), np.asarray(goals), res, collide


def test_warm_batch_call_copies_nothing_to_the_device(franka_case):
    """A warm plan_path_batch call with device arrays in makes no host-to-device transfer: the
    config's floats and the margin are cached device scalars (`device_leaves`), not a copy each
    per call (jax's transfer guard raises on any)."""
    from jaxmotion.planning.graph import plan_path_batch
    from jaxmotion.world import stack_worlds

    robot, worlds, starts, goals, res, _ = franka_case
    world, s, g = stack_worlds(worlds), jnp.asarray(starts), jnp.asarray(goals)
    key = jax.random.PRNGKey(0)
    with jax.transfer_guard_host_to_device("disallow"):
        again = plan_path_batch(robot, world, s, g, FRANKA_CFG, key, lanes=4)
    np.testing.assert_array_equal(np.asarray(again.status), res.status)


def test_franka_statuses_match_independent_checks(franka_case):
    robot, worlds, starts, goals, res, collide = franka_case
    for i, w in enumerate(worlds):
        hit = np.asarray(collide(w, jnp.asarray(np.stack([starts[i], goals[i]]))))
        if hit[0]:
            assert res.status[i] == status.INVALID_START_COLLISION, i
        elif hit[1]:
            assert res.status[i] == status.INVALID_GOAL, i
        else:
            assert res.status[i] in (status.SUCCESS, status.GRAPH_FAIL), i
    assert res.status[-2] == status.INVALID_START_COLLISION  # the block swallows the base
    assert res.status[-1] == status.INVALID_GOAL  # the block swallows the hand at the goal
    assert res.success[:-2].sum() >= 3, res.status


def test_franka_paths_collision_free_at_resolution(franka_case):
    robot, worlds, starts, goals, res, collide = franka_case
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    for i in np.flatnonzero(res.success):
        n = int(res.n_waypoints[i])
        wp = res.waypoints[i][:n].astype(np.float64)
        np.testing.assert_allclose(wp[0], starts[i], atol=1e-5)
        np.testing.assert_allclose(wp[-1], goals[i], atol=1e-5)
        states = np.concatenate([np_edge_states(a, b, FRANKA_CFG.resolution, True)[0]
                                 for a, b in zip(wp[:-1], wp[1:])])
        assert np.all(states >= lo - 1e-5) and np.all(states <= hi + 1e-5)
        pad = -len(states) % 256  # fixed bucket sizes keep the checker's compiles few
        states = np.concatenate([states, np.repeat(states[-1:], pad, 0)]).astype(np.float32)
        hit = np.concatenate([np.asarray(collide(worlds[i], jnp.asarray(c)))
                              for c in np.split(states, len(states) // 256)])
        assert not hit.any(), (i, np.flatnonzero(hit))
        # shortcutting never lengthens the graph path
        assert res.length[i] <= res.graph_length[i] + 1e-4
        np.testing.assert_allclose(res.length[i], np.sum(np.linalg.norm(np.diff(wp, axis=0), axis=1)),
                                   rtol=1e-4)
