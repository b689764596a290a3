"""Parallel steering: check many straight c-space edges at a fixed resolution in one batched call.

An edge a -> b of length L is discretised into n = ceil(L / resolution) steps; the states
q_j = a + (j / n) (b - a), j = 1..n (j = 0 too with `check_start`), are checked, so consecutive
checked states are at most `resolution` apart (L2 norm in c-space, radians for revolute joints).

Edges have different lengths, so the states of all edges are packed into one flat buffer of a
static size (`budget`): edge e owns a contiguous run of n_e (+1) slots, and a flat slot finds its
edge from a running max over marks at the runs' first slots. One call site of the validity
function covers every edge, and the work is proportional to the total checked length instead of
`n_edges x longest edge`; with `chunk` the buffer is walked `chunk` states at a time and only as
far as it is filled. Edges that do not fit the budget are reported unchecked (callers treat them
as invalid); `short_first` packs short edges first so an overflow drops the long ones.

The first colliding index of every edge comes from a scatter-min over its states, which gives the
"valid prefix" the graph planner keeps when an edge is blocked.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

ValidFn = Callable[[jax.Array], jax.Array]  # (M, dof) -> (M,) bool, True = collision-free


class EdgeCheck(NamedTuple):
    """Result of `check_edges` for E edges.

    first_invalid: (E,) int32, smallest j whose state is invalid, `n_steps + 1` when none is.
    n_steps: (E,) int32, n = ceil(L / resolution) (>= 1), the edge's step count.
    checked: (E,) bool, the edge was active and fitted the budget.
    """

    first_invalid: jax.Array
    n_steps: jax.Array
    checked: jax.Array

    @property
    def valid(self) -> jax.Array:
        """(E,) bool: checked and every state collision-free."""
        return self.checked & (self.first_invalid > self.n_steps)


def edge_steps(a: jax.Array, b: jax.Array, resolution) -> jax.Array:
    """Number of steps n = max(ceil(|b - a| / resolution), 1) of edges a -> b, (..., dof) -> (...)."""
    length = jnp.sqrt(jnp.sum(jnp.square(b - a), axis=-1))
    return jnp.maximum(jnp.ceil(length / resolution), 1.0).astype(jnp.int32)


def check_edges(valid_fn: ValidFn, a: jax.Array, b: jax.Array, active: jax.Array, resolution,
                budget: int, check_start: bool = False, short_first: bool = False,
                chunk: int | None = None) -> EdgeCheck:
    """Check edges a[e] -> b[e] at `resolution`, all packed into one buffer of `budget` states.

    Args:
      valid_fn: (M, dof) -> (M,) bool, True where collision-free; pure and jittable.
      a, b: (E, dof) edge endpoints.
      active: (E,) bool, inactive edges use no budget and come back unchecked.
      resolution: max L2 distance between consecutive checked states.
      budget: static capacity in states (edges past it come back unchecked).
      check_start: also check the state at j = 0 (the start of each edge).
      short_first: pack edges by increasing step count, so an overflow drops the longest.
      chunk: None: one `valid_fn` call on all `budget` states. An int: a while-loop calls
        `valid_fn` on `chunk` states at a time and stops after the last used state, so the cost
        follows the states actually needed and `budget` can be a generous cap (still one call
        site for the compiler).

    Returns:
      EdgeCheck with per-edge first invalid index, step count and checked flag.
    """
    n_edges = a.shape[0]
    j0 = 0 if check_start else 1
    n = edge_steps(a, b, resolution)
    count = jnp.where(active, n + 1 - j0, 0)
    if short_first:
        order = jnp.argsort(jnp.where(active, n, jnp.iinfo(jnp.int32).max), stable=True)
    else:
        order = jnp.arange(n_edges)
    count_o = count[order]
    cum = jnp.cumsum(count_o)
    fits = cum <= budget  # a prefix in packing order, so dropping the rest keeps `cum` exact
    count_o = jnp.where(fits, count_o, 0)
    cum = jnp.cumsum(count_o)
    total = cum[-1] if n_edges else jnp.int32(0)

    chunk = budget if chunk is None or chunk >= budget else int(chunk)
    n_chunks = -(-budget // chunk)
    size = n_chunks * chunk
    # slot -> packed edge: mark each non-empty run's first slot with its index, a running max
    # fills the run (cheaper to compile and run than a searchsorted)
    offset = cum - count_o
    mark_at = jnp.where(count_o > 0, offset, size)
    marks = jnp.zeros((size,), jnp.int32).at[mark_at].max(
        jnp.arange(n_edges, dtype=jnp.int32), mode="drop")
    slot_edge_all = jax.lax.cummax(marks)
    big = jnp.iinfo(jnp.int32).max

    def run(c, first):
        t = c * chunk + jnp.arange(chunk, dtype=jnp.int32)
        slot_edge = jax.lax.dynamic_slice(slot_edge_all, (c * chunk,), (chunk,))
        edge = order[slot_edge]
        j = t - offset[slot_edge] + j0
        s = (j.astype(a.dtype) / n[edge].astype(a.dtype))[:, None]
        ok = valid_fn(a[edge] + s * (b[edge] - a[edge]))
        # slots past the packed states (and valid states) update nothing: an out-of-bounds index,
        # dropped, not a no-op `big` on the last edge, whose atomics a GPU would serialise
        hit = (t < total) & ~ok
        return first.at[jnp.where(hit, edge, n_edges)].min(j, mode="drop")

    first = jnp.full((n_edges,), big, jnp.int32)
    if n_chunks == 1:
        first = run(jnp.int32(0), first)
    else:
        used = (total + chunk - 1) // chunk
        _, first = jax.lax.while_loop(lambda c: c[0] < used, lambda c: (c[0] + 1, run(c[0], c[1])),
                                      (jnp.int32(0), first))
    first = jnp.minimum(first, n + 1)
    checked = jnp.zeros((n_edges,), bool).at[order].set(fits) & active
    return EdgeCheck(first_invalid=first, n_steps=n, checked=checked)


def point_on_edge(a: jax.Array, b: jax.Array, j: jax.Array, n: jax.Array) -> jax.Array:
    """The j-th of n steps on a -> b: a + (j / n)(b - a). a, b: (E, dof), j, n: (E,)."""
    s = (j.astype(a.dtype) / jnp.maximum(n, 1).astype(a.dtype))[:, None]
    return a + s * (b - a)


def path_valid(valid_fn: ValidFn, waypoints: jax.Array, n_waypoints: jax.Array, resolution,
               budget: int) -> jax.Array:
    """Whether every edge of a padded path (W, dof) with `n_waypoints` states is collision-free.

    Checks the first waypoint and every edge at `resolution`; a path too long for `budget`
    states is reported invalid. Returns a () bool.
    """
    w = waypoints.shape[0]
    a, b = waypoints[:-1], waypoints[1:]
    active = jnp.arange(w - 1) < n_waypoints - 1
    res = check_edges(valid_fn, a, b, active, resolution, budget)
    start_ok = valid_fn(waypoints[:1])[0]
    return start_ok & jnp.all(jnp.where(active, res.valid, True))


def path_length(waypoints: jax.Array, n_waypoints: jax.Array) -> jax.Array:
    """C-space (L2) length of the first `n_waypoints` states of a padded path (..., W, dof)."""
    seg = jnp.sqrt(jnp.sum(jnp.square(jnp.diff(waypoints, axis=-2)), axis=-1))
    idx = jnp.arange(waypoints.shape[-2] - 1)
    return jnp.sum(jnp.where(idx < jnp.expand_dims(n_waypoints, -1) - 1, seg, 0.0), axis=-1)


def pad_path(waypoints: jax.Array, n_waypoints: jax.Array) -> jax.Array:
    """Repeat the last valid waypoint over the padding of a (W, dof) path."""
    idx = jnp.minimum(jnp.arange(waypoints.shape[0]), jnp.maximum(n_waypoints, 1) - 1)
    return waypoints[idx]


def resample_path(waypoints: jax.Array, n_waypoints: jax.Array, horizon: int) -> jax.Array:
    """Resample a padded path (W, dof) to `horizon` states evenly spaced in c-space arc length.

    The first and last states are the path's endpoints; used to turn a geometric path into a
    trajectory-optimisation seed. A zero-length path gives `horizon` copies of its start.
    """
    w = waypoints.shape[0]
    seg = jnp.sqrt(jnp.sum(jnp.square(jnp.diff(waypoints, axis=0)), axis=-1))
    seg = jnp.where(jnp.arange(w - 1) < n_waypoints - 1, seg, 0.0)
    cum = jnp.concatenate([jnp.zeros((1,), seg.dtype), jnp.cumsum(seg)])
    total = cum[-1]
    s = jnp.linspace(0.0, 1.0, horizon, dtype=waypoints.dtype) * total
    i = jnp.clip(jnp.searchsorted(cum, s, side="right", method="compare_all") - 1, 0, jnp.maximum(n_waypoints - 2, 0))
    seg_i = seg[jnp.minimum(i, w - 2)] if w > 1 else jnp.zeros_like(s)
    frac = jnp.where(seg_i > 0, (s - cum[i]) / jnp.where(seg_i > 0, seg_i, 1.0), 0.0)
    frac = jnp.clip(frac, 0.0, 1.0)[:, None]
    nxt = jnp.minimum(i + 1, jnp.maximum(n_waypoints - 1, 0))
    return waypoints[i] + frac * (waypoints[nxt] - waypoints[i])
