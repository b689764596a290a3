"""The parallel geometric planner (the seed's "Parallel Geometric Planner"), generic over validity.

`plan_path_core(valid_fn, lower, upper, start, goal, retract, config, key)` plans one query in one
XLA program; `valid_fn(q: (M, dof)) -> (M,) bool` (True = collision-free) is the only coupling to
a robot, so the same code plans for a 2-D point or a Franka. Batching is `jax.vmap` (or the
work-queue scheduler in `graph_batch`).

Algorithm (every set is processed in parallel; no Python loop per node or edge):
1. Heuristics: steer start -> each goal and start -> retract -> each goal. The valid edges seed
   the graph; when one reaches a goal no sampling happens.
2. Rounds r = 0..R-1, a `lax.while_loop` that stops once a goal is reached:
   - add n_r collision-free samples from the informed ellipse around start and goal (transverse
     diameter c_max = (c_max0 + r c_max_growth) |goal - start|, a `uniform_fraction` uniform in
     the limits, a `local_fraction` Gaussian around random nodes of the start's and the goals'
     components, which grows the trees out of pockets such as shelves and cages; with
     `local_balance` the smaller component gets the larger share of them); they were
     drawn as `oversample x n_r` candidates and checked one step earlier;
   - connect each to its k_r nearest nodes by parallel steering: each neighbour is steered toward
     the new node (at most `steer_range`); all edges are discretised at `resolution` and checked
     in one packed call; a blocked edge keeps its valid prefix, whose end becomes a node (the
     graph grows toward the sample as an RRT extension would). With `connect_terminals` the
     nearest node of the start's component and of the goals' component are steered toward the
     sample too, so both trees grow every round (RRTConnect's idea, n samples at a time);
   - warm-started Bellman-Ford from the start and from the goals (one loop, two channels).
   Between rounds the sample count and k grow by `sample_growth` / `k_growth` (static schedule:
   one loop body at the largest round's shapes, masked) and c_max by `c_max_growth` (traced).
3. The graph's shortest path is shortcut (all-pairs vertex shortcut, then random partial
   shortcuts), re-validated at `resolution` and padded to `max_waypoints`.

Validity is evaluated at exactly two call sites, the main loop body (checking the current
round's steering edges together with the next round's candidates) and the post-processing loop
(one phase per shortcut pass), so a robot's collision model is compiled twice, not once per use.

Goal sets: `goal` (G, dof) with an optional mask. Samples are spread over the valid goals'
ellipses; success when any goal is reached; the goal with the shortest graph path is reported.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from jaxmotion import status as _status
from jaxmotion._pytree import pytree_dataclass, static_field
from jaxmotion.planning.graph_search import (bellman_ford, extract_path, path_edges, predecessors,
                                             random_apply, random_candidates, vertex_apply,
                                             vertex_edges)
from jaxmotion.planning.graph_steer import ValidFn, check_edges, pad_path, path_length, point_on_edge

# GraphResult.status codes: the shared ones of jaxmotion.status
SUCCESS = _status.SUCCESS
START_COLLISION = _status.INVALID_START_COLLISION  # start in collision
START_LIMITS = _status.INVALID_START_LIMITS  # start outside the joint limits
START_NONFINITE = _status.INVALID_START  # NaN / inf in the start
GOAL_INVALID = _status.INVALID_GOAL  # every goal in collision, outside the limits, masked or NaN
NO_PATH = _status.GRAPH_FAIL  # no goal reached within the rounds, or path over max_waypoints
PATH_INVALID = _status.IN_COLLISION  # the final path failed re-validation (or post_budget)


@pytree_dataclass
class GraphPlannerConfig:
    """Graph planner settings: static capacities / loop bounds, and traced tunables.

    Static fields fix array shapes and loop bounds (changing them recompiles); the float fields
    are pytree leaves, so tuning them does not recompile.

    Capacities follow from the round schedule: round r adds n_r samples and, per sample, k_r
    neighbour edges (+ 2 terminal-component edges), each of which may add one prefix node;
    n_r = round(samples (1 + sample_growth)^r), k_r = round(k (1 + k_growth)^r). Every round runs
    one loop body at the largest round's shapes, masked to (n_r, k_r); see `round_schedule`,
    `node_capacity`, `edge_capacity`. Checks are chunked (`check_chunk`), so the `*_budget` caps
    bound memory, not work.
    """

    # --- static: shapes and loop bounds
    rounds: int = static_field(default=10)  # sampling rounds after the heuristics
    samples: int = static_field(default=32)  # new nodes in round 0
    sample_growth: float = static_field(default=0.1)  # n_{r+1} = n_r (1 + growth)
    oversample: int = static_field(default=4)  # candidates per kept sample (rejection sampling)
    k: int = static_field(default=8)  # neighbours per new node in round 0
    k_growth: float = static_field(default=0.05)
    # rounds from this one on (0-based) keep the last grown round's sample count and k (None: all
    # rounds grow). Every round runs at the largest round's shapes, so rounds past the growth add
    # node / edge capacity (the neighbour search and Bellman-Ford run over all of it) but leave the
    # per-round samples, neighbours and edge checks as they are. Motion generation's planner runs
    # 16 rounds growing for 10 (`PlanConfig.graph`); bench/results/graph_variants_cpu.md
    growth_rounds: Optional[int] = static_field(default=None)
    max_waypoints: int = static_field(default=32)  # path capacity (graph path and output)
    steer_budget: int = static_field(default=48)  # cap: checked states per graph edge, on average
    heuristic_budget: int = static_field(default=256)  # cap: checked states per heuristic edge
    shortcut: bool = static_field(default=True)  # run the shortcut passes
    shortcut_iters: int = static_field(default=6)  # random partial-shortcut passes (sequential)
    shortcut_candidates: int = static_field(default=48)  # parallel candidates per pass
    post_budget: int = static_field(default=8192)  # cap: checked states per post-processing pass
    check_chunk: int = static_field(default=8192)  # states per validity call; a check loops over
    #   chunks only as far as its states go, so the caps above cost nothing when unused
    bf_max_iters: int = static_field(default=32)  # Bellman-Ford loop bound (trips of bf_unroll relaxations)
    # relaxations per Bellman-Ford loop trip: one convergence test (on a GPU a host sync, ~30 us) per
    # trip against a scatter-min over all edges (~22 us on an H200) per relaxation past convergence
    bf_unroll: int = static_field(default=8)
    # True: compute both sides of the step's heuristics / round switch and of the finish's
    # post-process / give-up switch, then select (what vmap does), instead of a lax.cond, whose
    # predicate a GPU reads on the host. Measured slower: 6.89 against 6.73 ms per query on an H200
    # (bench/results/graph_variants_s39.md), so off
    select_branches: bool = static_field(default=False)
    keep_prefix: bool = static_field(default=True)  # blocked edges' valid prefixes become nodes
    connect_terminals: bool = static_field(default=True)  # also steer from the start's and the
    #   goals' components (nearest member) toward every sample: bidirectional growth, as RRTConnect
    # --- traced tunables
    resolution: float = 0.05  # rad, max L2 distance between checked states of an edge
    steer_range: float = 2.0  # rad, longest graph edge; a farther sample is approached this far
    c_max: float = 1.25  # initial ellipse transverse diameter / |goal - start|
    c_max_growth: float = 0.25  # added to c_max after every failed round
    uniform_fraction: float = 0.1  # share of samples drawn uniformly in the joint limits
    # share drawn near the start's / goals' components (Gaussian), and how they split: 0 half per
    # component, 1 the smaller component gets the larger share (`sample_local`). A goal inside the
    # MotionBenchMaker cage grows a small tree that half the samples left stuck: 0.75 and 1 solve
    # 99 of its 100 joint goals against 89 at 0.25 and 0; 139 of 139 valid problems over all 7 scenes
    # (the first 20 each) against 135 (bench/results/graph_variants_cage_cpu.md, _balance_cpu.md)
    local_fraction: float = 0.75
    local_sigma: float = 0.5  # rad, std of those local samples around a random component node
    local_balance: float = 1.0
    min_prefix_length: float = 0.1  # rad, shorter valid prefixes add no node

    def __post_init__(self):
        for name in ("bf_max_iters", "bf_unroll"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"GraphPlannerConfig.{name} must be a positive int, got {v!r}")

    def round_schedule(self) -> tuple[tuple[int, int], ...]:
        """(n_r, k_r) for every round, static."""
        out = []
        for r in range(self.rounds):
            g = r if self.growth_rounds is None else min(r, max(self.growth_rounds - 1, 0))
            n = max(1, int(round(self.samples * (1.0 + self.sample_growth) ** g)))
            k = max(1, int(round(self.k * (1.0 + self.k_growth) ** g)))
            out.append((n, k))
        return tuple(out)

    def max_round(self) -> tuple[int, int]:
        """(n_max, k_max): the loop body's shapes."""
        sched = self.round_schedule()
        return (max(n for n, _ in sched), max(k for _, k in sched)) if sched else (0, 0)

    def edges_per_sample(self) -> int:
        """Edge slots per sample: k_max neighbours (+ 2 terminal-component connections)."""
        return self.max_round()[1] + (2 if self.connect_terminals else 0)

    def node_capacity(self, n_goals: int = 1) -> int:
        """Node slots: start, goals, retract, then per round n_max samples and one prefix node per
        edge slot."""
        n, _ = self.max_round()
        return 2 + n_goals + self.rounds * n * (1 + self.edges_per_sample())

    def edge_capacity(self, n_goals: int = 1) -> int:
        """Edge slots: 2 G + 1 heuristic edges, then n_max edges_per_sample per round."""
        n, _ = self.max_round()
        return 1 + 2 * n_goals + self.rounds * n * self.edges_per_sample()


@pytree_dataclass
class GraphResult:
    """Result of one query (batched queries add a leading axis to every field).

    A failed query returns the straight line [start, goal] (n_waypoints 2), never NaN; check
    `success` / `status` before using the path.
    """

    success: jax.Array  # () bool
    status: jax.Array  # () int32, a jaxmotion.status code (SUCCESS, GRAPH_FAIL, ...)
    waypoints: jax.Array  # (max_waypoints, dof), padded by repeating the last waypoint
    n_waypoints: jax.Array  # () int32
    length: jax.Array  # () c-space (L2) length of the returned path
    graph_length: jax.Array  # () length of the graph path before shortcutting (inf if none)
    goal_index: jax.Array  # () int32, goal of the set that was reached (0 for one goal)
    rounds: jax.Array  # () int32, sampling rounds run (0: solved by the heuristics)
    n_nodes: jax.Array  # () int32, graph nodes in use at the end


@pytree_dataclass
class GraphState:
    """One query's planner state between loop iterations (fixed shapes, see GraphPlannerConfig)."""

    start: jax.Array  # (dof,)
    goals: jax.Array  # (G, dof)
    retract: jax.Array  # (dof,)
    lower: jax.Array  # (dof,)
    upper: jax.Array  # (dof,)
    goal_mask: jax.Array  # (G,) bool, caller's mask
    nodes: jax.Array  # (N, dof)
    node_on: jax.Array  # (N,) bool
    src: jax.Array  # (E,) int32
    dst: jax.Array  # (E,) int32
    weight: jax.Array  # (E,)
    edge_on: jax.Array  # (E,) bool
    dist: jax.Array  # (N,) shortest distance from the start
    dist_goal: jax.Array  # (N,) shortest distance from the nearest valid goal
    x_next: jax.Array  # (n_max, dof) checked samples for the coming round
    x_next_ok: jax.Array  # (n_max,) bool
    start_ok: jax.Array  # () bool
    goal_ok: jax.Array  # (G,) bool
    t: jax.Array  # () int32, loop iterations done (0: heuristics pending)
    done: jax.Array  # () bool
    key: jax.Array


def _norm(x):
    return jnp.sqrt(jnp.sum(jnp.square(x), axis=-1))


def _householder_to(a: jax.Array) -> jax.Array:
    """Symmetric orthogonal H (dof, dof) with H e_1 = a for a unit vector a (I when a = e_1)."""
    dof = a.shape[-1]
    e1 = jnp.zeros((dof,), a.dtype).at[0].set(1.0)
    v = e1 - a
    vv = jnp.dot(v, v, precision=jax.lax.Precision.HIGHEST)
    safe = vv > 1e-12
    H = jnp.eye(dof, dtype=a.dtype) - 2.0 * jnp.outer(v, v) / jnp.where(safe, vv, 1.0)
    return jnp.where(safe, H, jnp.eye(dof, dtype=a.dtype))


def sample_local(key, m: int, nodes, comp_start, comp_goal, balance=0.0) -> tuple:
    """(m, dof) centres: random members of the start's component or the goals'.

    balance = 0: even i from the start's, odd i from the goals'. balance b in (0, 1]: i draws from
    the goals' component with probability (1 - b) / 2 + b n_start / (n_start + n_goal), so the
    smaller component (a goal deep in a cage) gets the larger share, as RRTConnect grows its
    smaller tree. A component with no member falls back to the other; with neither, centre 0
    (unused). Returns (centres, has_centre (m,)).
    """
    k_s, k_g, k_b = jax.random.split(key, 3)
    picks = []
    for k, comp in ((k_s, comp_start), (k_g, comp_goal)):
        cum = jnp.cumsum(comp.astype(jnp.int32))
        u = jax.random.uniform(k, (m,)) * cum[-1]
        # unrolled: the same binary search, but no loop (the default 'scan' is a 15-trip while loop
        # of 5 launches a trip on a GPU, two per call: 304 of the 457 launches of a planner round)
        i = jnp.searchsorted(cum, u, side="right", method="scan_unrolled")
        picks.append((jnp.minimum(i, nodes.shape[0] - 1), cum[-1]))
    (i_s, n_s), (i_g, n_g) = picks  # member index draws, component sizes
    has_s, has_g = n_s > 0, n_g > 0
    n_s, n_g = n_s.astype(nodes.dtype), n_g.astype(nodes.dtype)
    p_goal = 0.5 * (1.0 - balance) + balance * n_s / jnp.maximum(n_s + n_g, 1.0)
    drawn = jax.random.uniform(k_b, (m,), nodes.dtype) < p_goal
    pick_g = jnp.where(balance > 0, drawn, (jnp.arange(m) % 2) == 1)
    use_g = (pick_g & has_g) | ~has_s
    idx = jnp.where(use_g, i_g, i_s)
    return nodes[idx], jnp.broadcast_to(has_s | has_g, (m,))


def sample_informed(key, m: int, lower, upper, start, goals, goal_order, n_goals_valid, c_factor,
                    uniform_fraction) -> jax.Array:
    """(m, dof) samples, uniform in the informed ellipses of the goals (some uniform in limits).

    Candidate i uses goal goal_order[i mod n_goals_valid]; its ellipse has foci start and goal,
    transverse diameter c_factor * |goal - start| and conjugate diameters
    sqrt(c_max^2 - c_min^2). Samples are clipped to the joint limits (as in the seed).
    """
    dof = start.shape[-1]
    k_ball, k_rad, k_uni, k_mix = jax.random.split(key, 4)
    gi = goal_order[jnp.arange(m) % jnp.maximum(n_goals_valid, 1)]
    goal = goals[gi]
    diff = goal - start
    c_min = _norm(diff)
    unit = diff / jnp.where(c_min > 1e-9, c_min, 1.0)[:, None]
    H = jax.vmap(_householder_to)(unit)
    c_max = c_factor * c_min
    r1 = 0.5 * c_max
    r2 = 0.5 * jnp.sqrt(jnp.maximum(c_max * c_max - c_min * c_min, 0.0))
    g = jax.random.normal(k_ball, (m, dof), start.dtype)
    g = g / jnp.maximum(_norm(g)[:, None], 1e-12)
    ball = g * jax.random.uniform(k_rad, (m, 1), start.dtype) ** (1.0 / dof)
    radii = jnp.concatenate([r1[:, None], jnp.broadcast_to(r2[:, None], (m, dof - 1))], axis=-1)
    ell = 0.5 * (start + goal) + jnp.einsum("mij,mj->mi", H, ball * radii, precision=jax.lax.Precision.HIGHEST)
    uni = lower + jax.random.uniform(k_uni, (m, dof), start.dtype) * (upper - lower)
    use_uni = (jax.random.uniform(k_mix, (m,)) < uniform_fraction) | (c_min < 1e-6)
    return jnp.clip(jnp.where(use_uni[:, None], uni, ell), lower, upper)


class _Layout:
    """Static sizes and offsets for G goals under a config."""

    def __init__(self, cfg: GraphPlannerConfig, n_goals: int):
        self.G = n_goals
        self.schedule = cfg.round_schedule()
        self.n_max, self.k_max = cfg.max_round()
        self.k_tot = cfg.edges_per_sample() if cfg.rounds else 0  # edges per sample
        self.m = self.n_max * cfg.oversample  # candidates per round
        self.n_fixed = n_goals + 2  # start, goals, retract
        self.n_heur = 2 * n_goals + 1
        self.edge_stride = self.n_max * self.k_tot  # edge slots per round
        self.n_steer = max(self.edge_stride, self.n_heur)  # steering slots per check
        self.n_points = self.n_fixed + self.m  # point slots per check
        self.budget = self.n_points + max(self.edge_stride * cfg.steer_budget,
                                          self.n_heur * cfg.heuristic_budget)
        self.node_stride = self.n_max + self.edge_stride
        self.n_cap = cfg.node_capacity(n_goals)
        self.e_cap = cfg.edge_capacity(n_goals)


def _valid_in_limits(valid_fn, lower, upper):
    def valid(q):
        inside = jnp.all((q >= lower - 1e-6) & (q <= upper + 1e-6), axis=-1)
        return valid_fn(q) & inside
    return valid


def init_state(lower, upper, start, goal, retract, config: GraphPlannerConfig, key,
               goal_mask=None) -> GraphState:
    """The state before the heuristics step (no validity calls). Shapes as in plan_path_core."""
    start = jnp.asarray(start)
    dtype = start.dtype if jnp.issubdtype(start.dtype, jnp.floating) else jnp.float32
    start = start.astype(dtype)
    goals = jnp.asarray(goal, dtype)
    goals = goals[None] if goals.ndim == 1 else goals
    n_goals, dof = goals.shape
    L = _Layout(config, n_goals)
    gmask = jnp.ones((n_goals,), bool) if goal_mask is None else jnp.asarray(goal_mask, bool)
    retract = jnp.asarray(retract, dtype)
    nodes = jnp.zeros((L.n_cap, dof), dtype).at[:L.n_fixed].set(
        jnp.concatenate([start[None], goals, retract[None]]))
    return GraphState(
        start=start, goals=goals, retract=retract, lower=jnp.asarray(lower, dtype),
        upper=jnp.asarray(upper, dtype), goal_mask=gmask, nodes=nodes,
        node_on=jnp.zeros((L.n_cap,), bool), src=jnp.zeros((L.e_cap,), jnp.int32),
        dst=jnp.zeros((L.e_cap,), jnp.int32), weight=jnp.zeros((L.e_cap,), dtype),
        edge_on=jnp.zeros((L.e_cap,), bool),
        dist=jnp.full((L.n_cap,), jnp.inf, dtype).at[0].set(0.0),
        dist_goal=jnp.full((L.n_cap,), jnp.inf, dtype),
        x_next=jnp.zeros((L.n_max, dof), dtype), x_next_ok=jnp.zeros((L.n_max,), bool),
        start_ok=jnp.asarray(False), goal_ok=jnp.zeros((n_goals,), bool), t=jnp.int32(0),
        done=jnp.asarray(False), key=key)


def _switch(cfg: GraphPlannerConfig, pred, true_fn, false_fn):
    """lax.cond(pred, true_fn, false_fn, None), or both sides and a select (cfg.select_branches)."""
    if not cfg.select_branches:
        return jax.lax.cond(pred, true_fn, false_fn, None)
    return jax.tree_util.tree_map(lambda x, y: jnp.where(pred, x, y), true_fn(None), false_fn(None))


def _pad_rows(x, n, value=0):
    pad = n - x.shape[0]
    if pad == 0:
        return x
    return jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], value, x.dtype)])


def step_state(valid_fn: ValidFn, state: GraphState, config: GraphPlannerConfig) -> GraphState:
    """One loop iteration: the heuristics (t = 0) or sampling round t - 1, then Bellman-Ford.

    Exactly one call site of `valid_fn` (chunks of `check_chunk` states, up to `_Layout.budget`).
    """
    cfg, st = config, state
    G, dof = st.goals.shape
    L = _Layout(cfg, G)
    valid = _valid_in_limits(valid_fn, st.lower, st.upper)
    goal_nodes = jnp.arange(1, 1 + G, dtype=jnp.int32)
    r_node = G + 1
    k_round, _ = jax.random.split(st.key)
    n_tab = jnp.asarray([n for n, _ in L.schedule] + [0], jnp.int32)
    k_tab = jnp.asarray([k for _, k in L.schedule] + [0], jnp.int32)
    upd = jax.lax.dynamic_update_slice
    h_src = jnp.concatenate([jnp.zeros((G + 1,), jnp.int32), jnp.full((G,), r_node, jnp.int32)])
    h_dst = jnp.concatenate([goal_nodes, jnp.full((1,), r_node, jnp.int32), goal_nodes])

    def candidates(r, goal_order, n_goals_valid, nodes, comp_start, comp_goal):
        """Candidates of round r: informed ellipse / uniform, a local_fraction near components."""
        k_e, k_l, k_n, k_m = jax.random.split(jax.random.fold_in(k_round, r), 4)
        c_factor = cfg.c_max + r.astype(st.start.dtype) * cfg.c_max_growth
        x = sample_informed(k_e, L.m, st.lower, st.upper, st.start, st.goals, goal_order,
                            n_goals_valid, c_factor, cfg.uniform_fraction)
        centre, has = sample_local(k_l, L.m, nodes, comp_start, comp_goal, cfg.local_balance)
        local = centre + cfg.local_sigma * jax.random.normal(k_n, centre.shape, centre.dtype)
        use = has & (jax.random.uniform(k_m, (L.m,)) < cfg.local_fraction)
        return jnp.where(use[:, None], jnp.clip(local, st.lower, st.upper), x)

    def goal_order_of(ok):
        return jnp.argsort(~ok, stable=True).astype(jnp.int32), jnp.sum(ok).astype(jnp.int32)

    # ---- builders: (nodes, node_on, a, b, active, aux) with identical shapes
    def build_heuristics(_):
        order, n_ok = goal_order_of(st.goal_mask)
        is_start = jnp.arange(L.n_cap) == 0
        is_goal = (jnp.arange(L.n_cap) >= 1) & (jnp.arange(L.n_cap) <= G)
        is_goal = is_goal & jnp.concatenate([jnp.zeros((1,), bool), st.goal_mask,
                                             jnp.zeros((L.n_cap - 1 - G,), bool)])
        cand = candidates(jnp.int32(0), order, n_ok, st.nodes, is_start, is_goal)
        fixed = st.nodes[:L.n_fixed]
        pts = jnp.concatenate([fixed, cand])
        a_s = _pad_rows(st.nodes[h_src], L.n_steer)
        b_s = _pad_rows(st.nodes[h_dst], L.n_steer)
        on_s = _pad_rows(jnp.concatenate([st.goal_mask, jnp.ones((1,), bool), st.goal_mask]),
                         L.n_steer, False)
        aux = dict(nbr=_pad_rows(h_src, L.n_steer), x_idx=_pad_rows(h_dst, L.n_steer),
                   capped=jnp.zeros((L.n_steer,), bool))
        return (st.nodes, st.node_on, jnp.concatenate([pts, a_s]), jnp.concatenate([pts, b_s]),
                jnp.concatenate([jnp.ones((L.n_points,), bool), on_s]), aux)

    def build_round(_):
        r = st.t - 1
        s_base = L.n_fixed + r * L.node_stride
        nodes = upd(st.nodes, st.x_next, (s_base, 0))
        node_on = upd(st.node_on, st.x_next_ok, (s_base,))
        # k nearest active nodes of every new sample (itself excluded)
        d2 = jnp.sum(jnp.square(st.x_next[:, None, :] - nodes[None, :, :]), axis=-1)
        own = jnp.arange(L.n_cap)[None, :] == (s_base + jnp.arange(L.n_max))[:, None]
        d2 = jnp.where(node_on[None, :] & ~own, d2, jnp.inf)
        neg, nbr = jax.lax.top_k(-d2, L.k_max)
        on = jnp.isfinite(neg) & (jnp.arange(L.k_max) < k_tab[r])[None]
        if cfg.connect_terminals:  # nearest node of the start's and of the goals' component
            extra, extra_on = [], []
            for comp in (jnp.isfinite(st.dist), jnp.isfinite(st.dist_goal)):
                dc = jnp.where(comp[None, :] & node_on[None, :], d2, jnp.inf)
                j = jnp.argmin(dc, axis=1).astype(jnp.int32)
                dup = jnp.any((nbr == j[:, None]) & on, axis=1)
                extra.append(j)
                extra_on.append(jnp.isfinite(jnp.min(dc, axis=1)) & ~dup)
            nbr = jnp.concatenate([nbr, jnp.stack(extra, 1)], axis=1)
            on = jnp.concatenate([on, jnp.stack(extra_on, 1)], axis=1)
        on = on & st.x_next_ok[:, None]
        nbr = nbr.reshape(-1).astype(jnp.int32)
        # steer every neighbour toward its sample, at most steer_range far
        a = nodes[nbr]
        b = jnp.repeat(st.x_next, L.k_tot, axis=0)
        length = _norm(b - a)
        capped = length > cfg.steer_range
        scale = jnp.where(capped, cfg.steer_range / jnp.where(capped, length, 1.0), 1.0)
        b = a + scale[:, None] * (b - a)
        order, n_ok = goal_order_of(st.goal_ok)
        cand = candidates(r + 1, order, n_ok, nodes, jnp.isfinite(st.dist) & node_on,
                          jnp.isfinite(st.dist_goal) & node_on)
        pts = jnp.concatenate([st.nodes[:L.n_fixed], cand])
        pts_on = jnp.arange(L.n_points) >= L.n_fixed
        x_idx = jnp.repeat(s_base + jnp.arange(L.n_max, dtype=jnp.int32), L.k_tot)
        aux = dict(nbr=_pad_rows(nbr, L.n_steer), x_idx=_pad_rows(x_idx, L.n_steer),
                   capped=_pad_rows(capped, L.n_steer, False))
        return (nodes, node_on, jnp.concatenate([pts, _pad_rows(a, L.n_steer)]),
                jnp.concatenate([pts, _pad_rows(b, L.n_steer)]),
                jnp.concatenate([pts_on, _pad_rows(on.reshape(-1), L.n_steer, False)]), aux)

    setup = st.t == 0
    if cfg.rounds > 0:
        nodes, node_on, a, b, active, aux = _switch(cfg, setup, build_heuristics, build_round)
    else:
        nodes, node_on, a, b, active, aux = build_heuristics(None)

    res = check_edges(valid, a, b, active, cfg.resolution, L.budget, short_first=True,
                      chunk=cfg.check_chunk)
    ok_all = res.valid
    pt_ok = ok_all[:L.n_points]
    s_res = jax.tree_util.tree_map(lambda x: x[L.n_points:], res)

    def pick_samples(cand_ok, r):
        """First n_r valid candidates (already checked) for round r."""
        cand = a[L.n_fixed:L.n_points]
        pick = jnp.argsort(~cand_ok, stable=True)[:L.n_max]
        return cand[pick], cand_ok[pick] & (jnp.arange(L.n_max) < n_tab[jnp.minimum(r, cfg.rounds)])

    # ---- consumers: new state fields from the check
    def use_heuristics(_):
        fixed_ok = pt_ok[:L.n_fixed]
        goal_ok = fixed_ok[1:1 + G] & st.goal_mask
        fixed_ok = fixed_ok.at[1:1 + G].set(goal_ok)
        h_ok = s_res.valid[:L.n_heur] & fixed_ok[h_src] & fixed_ok[h_dst]
        sl = (0,)
        x, x_ok = pick_samples(pt_ok[L.n_fixed:], jnp.int32(0))
        return dict(nodes=nodes, node_on=node_on.at[:L.n_fixed].set(fixed_ok),
                    src=upd(st.src, h_src, sl), dst=upd(st.dst, h_dst, sl),
                    weight=upd(st.weight, _norm(a[L.n_points:L.n_points + L.n_heur]
                                                - b[L.n_points:L.n_points + L.n_heur]), sl),
                    edge_on=upd(st.edge_on, h_ok, sl), x_next=x, x_next_ok=x_ok,
                    start_ok=fixed_ok[0], goal_ok=goal_ok)

    def use_round(_):
        r = st.t - 1
        E = L.edge_stride
        p_base = L.n_fixed + r * L.node_stride + L.n_max
        e_base = L.n_heur + r * L.edge_stride
        sa, sb = a[L.n_points:L.n_points + E], b[L.n_points:L.n_points + E]
        full = s_res.valid[:E]
        checked = s_res.checked[:E]
        capped = aux["capped"][:E]
        prefix_end = point_on_edge(sa, sb, s_res.first_invalid[:E] - 1, s_res.n_steps[:E])
        prefix = checked & ~full & (_norm(prefix_end - sa) >= cfg.min_prefix_length)
        prefix = prefix & cfg.keep_prefix
        end = jnp.where(full[:, None], sb, prefix_end)
        p_idx = p_base + jnp.arange(E, dtype=jnp.int32)
        e_dst = jnp.where(full & ~capped, aux["x_idx"][:E], p_idx)
        x, x_ok = pick_samples(pt_ok[L.n_fixed:], r + 1)
        return dict(nodes=upd(nodes, end, (p_base, 0)),
                    node_on=upd(node_on, (full & capped) | prefix, (p_base,)),
                    src=upd(st.src, aux["nbr"][:E], (e_base,)), dst=upd(st.dst, e_dst, (e_base,)),
                    weight=upd(st.weight, _norm(end - sa), (e_base,)),
                    edge_on=upd(st.edge_on, full | prefix, (e_base,)), x_next=x, x_next_ok=x_ok,
                    start_ok=st.start_ok, goal_ok=st.goal_ok)

    if cfg.rounds > 0:
        new = _switch(cfg, setup, use_heuristics, use_round)
    else:
        new = use_heuristics(None)
    goal_src = jnp.full((L.n_cap,), jnp.inf, st.dist.dtype).at[goal_nodes].set(
        jnp.where(new["goal_ok"], 0.0, jnp.inf))
    d2 = jnp.stack([st.dist, jnp.minimum(st.dist_goal, goal_src)], axis=1)
    d2 = bellman_ford(d2, new["src"], new["dst"], new["weight"], new["edge_on"], cfg.bf_max_iters, cfg.bf_unroll)
    dist, dist_goal = d2[:, 0], d2[:, 1]
    reached = jnp.any(new["goal_ok"] & jnp.isfinite(dist[goal_nodes]))
    t = st.t + 1
    done = reached | ~new["start_ok"] | ~jnp.any(new["goal_ok"]) | (t > cfg.rounds)
    return st.replace(dist=dist, dist_goal=dist_goal, t=t, done=done, **new)


def finish_state(valid_fn: ValidFn, state: GraphState, config: GraphPlannerConfig) -> GraphResult:
    """Graph path of the best reached goal, shortcut passes, re-validation, padded result.

    Exactly one call site of `valid_fn` (inside the post-processing scan).
    """
    cfg, st = config, state
    G, dof = st.goals.shape
    W = cfg.max_waypoints
    valid = _valid_in_limits(valid_fn, st.lower, st.upper)
    goal_nodes = jnp.arange(1, 1 + G, dtype=jnp.int32)
    gdist = jnp.where(st.goal_ok, st.dist[goal_nodes], jnp.inf)
    g_best = jnp.argmin(gdist).astype(jnp.int32)
    found = jnp.isfinite(gdist[g_best]) & st.start_ok
    n_valid_goals = jnp.sum(st.goal_ok)

    pred = predecessors(st.dist, st.src, st.dst, st.weight, st.edge_on, 0)
    idx, h0, complete = extract_path(pred, 0, goal_nodes[g_best], W)
    wp0 = pad_path(st.nodes[idx], h0)
    graph_len = jnp.where(found & complete, path_length(wp0, h0), jnp.inf)

    # post-processing passes: 0 vertex shortcut, 1 random partial shortcut, 2 validation
    kinds = ([0] + [1] * cfg.shortcut_iters if cfg.shortcut else []) + [2]
    n_pairs = (W - 1) * (W - 2) // 2
    n_edges = max(n_pairs, 3 * cfg.shortcut_candidates, W)
    _, k_post = jax.random.split(st.key)

    def post(carry, xs):
        wp, h, ok = carry
        kind, key = xs
        va, vb, von = vertex_edges(wp, h)
        cand, ra, rb, ron = random_candidates(wp, h, key, cfg.shortcut_candidates)
        pa, pb, pon = path_edges(wp, h)

        def pick(v, r, p):
            v, r, p = (_pad_rows(x, n_edges, False if x.dtype == bool else 0) for x in (v, r, p))
            return jnp.where(kind == 0, v, jnp.where(kind == 1, r, p))

        e = check_edges(valid, pick(va, ra, pa), pick(vb, rb, pb), pick(von, ron, pon),
                        cfg.resolution, cfg.post_budget, short_first=True, chunk=cfg.check_chunk)
        vw, vh = vertex_apply(wp, h, e.valid[:n_pairs])
        rw, rh = random_apply(wp, h, cand, e.valid[:3 * cfg.shortcut_candidates])
        path_ok = jnp.all(jnp.where(pon, e.valid[:W], True))
        wp = jnp.where(kind == 0, vw, jnp.where(kind == 1, rw, wp))
        h = jnp.where(kind == 0, vh, jnp.where(kind == 1, rh, h))
        return (wp, h, jnp.where(kind == 2, path_ok, ok)), None

    def run_post(_):
        xs = (jnp.asarray(kinds, jnp.int32), jax.random.split(k_post, len(kinds)))
        (wp, h, ok), _ = jax.lax.scan(post, (wp0, h0, jnp.asarray(False)), xs)
        status = jnp.where(~complete, NO_PATH, jnp.where(ok, SUCCESS, PATH_INVALID))
        return wp, h, status.astype(jnp.int32)

    def give_up(_):
        g = jnp.where(n_valid_goals > 0, g_best, 0)
        wp = jnp.concatenate([st.start[None], jnp.broadcast_to(st.goals[g], (W - 1, dof))])
        finite = jnp.all(jnp.isfinite(st.start))
        inside = jnp.all((st.start >= st.lower - 1e-6) & (st.start <= st.upper + 1e-6))
        start_code = jnp.where(~finite, START_NONFINITE,
                               jnp.where(~inside, START_LIMITS, START_COLLISION))
        status = jnp.where(~st.start_ok, start_code,
                           jnp.where(n_valid_goals == 0, GOAL_INVALID, NO_PATH))
        return wp, jnp.int32(2), status.astype(jnp.int32)

    wp, h, status = _switch(cfg, found & complete, run_post, give_up)
    status = jnp.where(found & ~complete, NO_PATH, status).astype(jnp.int32)
    return GraphResult(success=status == SUCCESS, status=status, waypoints=wp, n_waypoints=h,
                       length=path_length(wp, h), graph_length=graph_len,
                       goal_index=jnp.where(found, g_best, 0).astype(jnp.int32),
                       rounds=jnp.maximum(st.t - 1, 0).astype(jnp.int32),
                       n_nodes=jnp.sum(st.node_on).astype(jnp.int32))


def plan_path_core(valid_fn: ValidFn, lower: jax.Array, upper: jax.Array, start: jax.Array,
                   goal: jax.Array, retract: jax.Array, config: GraphPlannerConfig, key: jax.Array,
                   goal_mask: jax.Array | None = None) -> GraphResult:
    """Plan a collision-free c-space path start -> goal (or -> any goal of a set).

    Args:
      valid_fn: (M, dof) -> (M,) bool, True where collision-free; pure and jittable. Joint
        limits are checked here, `valid_fn` need not.
      lower, upper: (dof,) joint limits.
      start: (dof,); goal: (dof,) or a goal set (G, dof); retract: (dof,) the via configuration.
      config: GraphPlannerConfig.
      key: PRNG key.
      goal_mask: optional (G,) bool, goals to consider (padded goal sets).

    Returns:
      GraphResult. Jittable and vmappable (vmap over start / goal / key / the world in valid_fn).
    """
    state = init_state(lower, upper, start, goal, retract, config, key, goal_mask)
    state = jax.lax.while_loop(lambda s: ~s.done, lambda s: step_state(valid_fn, s, config), state)
    return finish_state(valid_fn, state, config)


def status_name(code) -> str:
    """Readable name of a GraphResult.status code."""
    return _status.name(code)


__all__ = ["GraphPlannerConfig", "GraphResult", "GraphState", "plan_path_core", "init_state",
           "step_state", "finish_state", "sample_informed", "sample_local", "status_name", "SUCCESS",
           "START_COLLISION", "START_LIMITS", "START_NONFINITE", "GOAL_INVALID", "NO_PATH",
           "PATH_INVALID"]
