"""Many graph-planning queries in one call: a work queue over a fixed number of lanes.

`jax.vmap` of the single-query planner runs every query for as many rounds as the hardest one
needs (a batched while-loop runs until all lanes are done and a vmapped `cond` computes both
branches), so one hard query makes the whole batch pay for its rounds. Here the per-query states
live in one batched pytree and every iteration advances only `lanes` of them: the queries that
are not done yet, fewest iterations first, are gathered, stepped by the vmapped
`graph_core.step_state`, and scattered back. Queries solved by the heuristics leave the queue
after one step, so the work is proportional to the rounds actually needed. Post-processing
(shortcuts, validation) is vmapped over all queries at the end.

Every query carries a context pytree (e.g. its World) that the validity function reads:
`valid_fn(ctx, q: (M, dof)) -> (M,) bool`.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp

from jaxmotion.planning.graph_core import (GraphPlannerConfig, GraphResult, finish_state,
                                           init_state, step_state)

CtxValidFn = Callable[[Any, jax.Array], jax.Array]


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda x: x[idx], tree)


def plan_batch_core(valid_fn: CtxValidFn, ctx, ctx_batched: bool, lower, upper, start, goal,
                    retract, config: GraphPlannerConfig, keys, goal_mask=None,
                    lanes: int | None = None) -> GraphResult:
    """Plan B queries; see `graph_core.plan_path_core` for one.

    Args:
      valid_fn: (ctx, (M, dof)) -> (M,) bool, True where collision-free.
      ctx: context pytree passed to valid_fn; leading axis B when `ctx_batched`.
      lower, upper, retract: (dof,) shared.
      start: (B, dof); goal: (B, dof) or (B, G, dof); keys: (B, 2) PRNG keys.
      goal_mask: optional (B, G) bool.
      lanes: queries stepped per iteration (static); None or >= B steps all of them (plain
        vmap of the single-query loop).

    Returns:
      GraphResult with a leading axis B.
    """
    n = start.shape[0]
    goal = goal[:, None] if goal.ndim == 2 else goal
    gm = jnp.ones(goal.shape[:2], bool) if goal_mask is None else jnp.asarray(goal_mask, bool)
    states = jax.vmap(lambda s, g, k, m: init_state(lower, upper, s, g, retract, config, k, m))(
        start, goal, keys, gm)
    c_axis = 0 if ctx_batched else None

    def step_one(c, s):
        return step_state(lambda q: valid_fn(c, q), s, config)

    if lanes is None or lanes >= n:
        def single_loop(c, s):
            return jax.lax.while_loop(lambda x: ~x.done, lambda x: step_one(c, x), s)
        states = jax.vmap(single_loop, in_axes=(c_axis, 0))(ctx, states)
    else:
        max_iters = math.ceil(n * (config.rounds + 1) / lanes) + config.rounds + 1

        def body(carry):
            sts, it = carry
            prio = jnp.where(sts.done, jnp.iinfo(jnp.int32).max, sts.t)
            idx = jnp.argsort(prio, stable=True)[:lanes]
            sub = _take(sts, idx)
            sub_ctx = _take(ctx, idx) if ctx_batched else ctx
            stepped = jax.vmap(step_one, in_axes=(c_axis, 0))(sub_ctx, sub)
            keep = sub.done
            merged = jax.tree_util.tree_map(
                lambda old, new: jnp.where(keep.reshape(keep.shape + (1,) * (old.ndim - 1)),
                                           old, new), sub, stepped)
            sts = jax.tree_util.tree_map(lambda a, b: a.at[idx].set(b), sts, merged)
            return sts, it + 1

        states, _ = jax.lax.while_loop(lambda c: jnp.any(~c[0].done) & (c[1] < max_iters), body,
                                       (states, jnp.int32(0)))

    def finish_one(c, s):
        return finish_state(lambda q: valid_fn(c, q), s, config)

    return jax.vmap(finish_one, in_axes=(c_axis, 0))(ctx, states)


__all__ = ["plan_batch_core"]
