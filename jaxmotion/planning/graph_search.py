"""Shortest paths, path extraction and path shortcutting on device, for fixed-capacity graphs.

Shortest path: Bellman-Ford over an undirected edge list (src, dst, weight, active); one
relaxation is one gather plus one scatter-min over all 2E directed edges. Why not Dijkstra: it is
a sequential priority-queue loop that settles one node per iteration (hundreds of dependent steps
per query), while Bellman-Ford needs only as many relaxations as the shortest path has edges (a
few to a few dozen on a roadmap) and each is fully parallel. A dense min-plus product would cost
N^2 per relaxation (N = node capacity, thousands) against 2E for the edge list. Distances of the
previous round are a valid warm start because adding edges only shortens paths, so each planning
round only propagates what its new edges changed.

Edge weights get a tiny per-hop penalty so every weight is strictly positive: the predecessor of a
node then has a strictly smaller distance and the predecessor map is a tree (no cycles, even with
coincident nodes). Paths are read out of a predecessor map by pointer doubling (log2(W) gathers
for a W-node path) instead of a W-step sequential walk.

Shortcutting (both never lengthen a path), written as builder / applier pairs so that the caller
checks every phase's edges with one validity call site (`graph_core` runs them in one scan):
- vertex shortcut (the seed's): all pairs (i, j) of path nodes are steered in one batch; the
  shortest chain of mutually visible nodes is a DAG shortest path, solved by min-plus squaring.
- random partial shortcuts: R pairs of points anywhere on the path, joined by straight edges and
  checked in parallel; the valid one that removes the most length is applied. This is the
  randomised shortcutting of OMPL's path simplifier, made parallel.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxmotion.planning.graph_steer import pad_path

HOP_PENALTY = 1e-4  # rad added to every edge weight in searches (not to reported lengths)


def _norm(x):
    return jnp.sqrt(jnp.sum(jnp.square(x), axis=-1))


def _dropped_unless(keep: jax.Array, index: jax.Array, n: int) -> jax.Array:
    """`index` where `keep`, else n (out of bounds: a scatter with mode="drop" skips it). Masked
    entries must not land on a real index: the thousands of unused edge slots all point at node 0,
    and a GPU scatter serialises their atomic updates of that one address."""
    return jnp.where(keep, index, n).astype(index.dtype)


def bellman_ford(dist: jax.Array, src: jax.Array, dst: jax.Array, weight: jax.Array,
                 active: jax.Array, max_iters: int, unroll: int = 8) -> jax.Array:
    """Single-source shortest distances on an undirected graph, warm-started from `dist`.

    Args:
      dist: (N,) upper bounds on the distances (inf where unknown, 0 at the source), or (N, C)
        for C sources (or source sets) at once.
      src, dst: (E,) int32 edge endpoints; weight: (E,) >= 0; active: (E,) bool.
      max_iters: while-loop bound; each iteration does `unroll` relaxations.

    Returns:
      distances like `dist` (with HOP_PENALTY per edge) after convergence or max_iters iterations.
    """
    u = jnp.concatenate([src, dst])
    v = _dropped_unless(jnp.concatenate([active, active]), jnp.concatenate([dst, src]), dist.shape[0])
    w = jnp.concatenate([weight, weight]) + HOP_PENALTY
    if dist.ndim == 2:  # several sources relaxed together
        w = w[:, None]

    def body(carry):
        d, _, it = carry
        prev = d
        for _ in range(unroll):  # amortise the loop's per-iteration cost
            prev, d = d, d.at[v].min(d[u] + w, mode="drop")
        # converged iff the trip's last relaxation changed nothing (testing the whole trip instead
        # would always cost one more trip, a host round trip and `unroll` relaxations on a GPU)
        return d, jnp.any(d < prev), it + 1

    d, _, _ = jax.lax.while_loop(lambda c: c[1] & (c[2] < max_iters), body,
                                 (dist, jnp.asarray(True), jnp.int32(0)))
    return d


def predecessors(dist: jax.Array, src: jax.Array, dst: jax.Array, weight: jax.Array,
                 active: jax.Array, source) -> jax.Array:
    """(N,) int32 predecessor of every node on a shortest path; -1 for the source / unreachable.

    `dist` must be converged Bellman-Ford distances of the same edges: the predecessor is the
    source of a tight edge (dist[u] + w == dist[v]).
    """
    u = jnp.concatenate([src, dst])
    v = jnp.concatenate([dst, src])
    w = jnp.concatenate([weight, weight]) + HOP_PENALTY
    act = jnp.concatenate([active, active])
    cand = dist[u] + w
    tight = act & jnp.isfinite(cand) & (cand <= dist[v]) & (v != source)
    eid = jnp.arange(u.shape[0], dtype=jnp.int32)
    best = jnp.full(dist.shape, -1, jnp.int32).at[_dropped_unless(tight, v, dist.shape[0])].max(eid, mode="drop")
    return jnp.where(best >= 0, u[jnp.maximum(best, 0)], -1)


def extract_path(pred: jax.Array, source, target, max_len: int):
    """Nodes source -> target along `pred` (N,), by pointer doubling.

    Returns (nodes (max_len,) int32 padded with target, length () int32, complete () bool);
    `complete` is False when target is more than max_len - 1 hops from source (or unreachable).
    """
    source = jnp.asarray(source, jnp.int32)
    p = jnp.where(pred < 0, source, pred).astype(jnp.int32).at[source].set(source)
    n_bits = max(1, math.ceil(math.log2(max_len)))
    tables = [p]
    for _ in range(n_bits - 1):
        tables.append(tables[-1][tables[-1]])  # 2^k-th ancestor
    m = jnp.arange(max_len, dtype=jnp.int32)
    node = jnp.full((max_len,), target, jnp.int32)  # node[m] = pred^m(target)
    for k in range(n_bits):
        node = jnp.where(((m >> k) & 1) == 1, tables[k][node], node)
    at_source = node == source
    complete = jnp.any(at_source)
    length = jnp.where(complete, jnp.argmax(at_source) + 1, max_len).astype(jnp.int32)
    idx = jnp.clip(length - 1 - m, 0, max_len - 1)
    nodes = jnp.where(m < length, node[idx], jnp.asarray(target, jnp.int32))
    return nodes, length, complete


# ---- vertex shortcut (all pairs of path nodes) ----

def vertex_pairs(waypoints: jax.Array):
    """Static pair indices (ii, jj), jj >= ii + 2, of a (W, dof) path; P = (W-1)(W-2)/2 pairs."""
    return jnp.triu_indices(waypoints.shape[0], k=2)


def vertex_edges(waypoints: jax.Array, n_waypoints: jax.Array):
    """Edges (a, b (P, dof), active (P,)) to steer for the vertex shortcut."""
    ii, jj = vertex_pairs(waypoints)
    return waypoints[ii], waypoints[jj], jj < n_waypoints


def vertex_apply(waypoints: jax.Array, n_waypoints: jax.Array, pair_valid: jax.Array):
    """Shortest chain of visible path nodes given the pairs' validity (P,) from `vertex_edges`.

    Returns (waypoints (W, dof), n_waypoints ()): a subsequence of the input nodes with the same
    endpoints and a length that is never larger.
    """
    w = waypoints.shape[0]
    ii, jj = vertex_pairs(waypoints)
    k = jnp.arange(w - 1)
    visible = jnp.zeros((w, w), bool).at[ii, jj].set(pair_valid).at[k, k + 1].set(True)
    dist = _norm(waypoints[:, None] - waypoints[None]) + HOP_PENALTY
    inf = jnp.asarray(jnp.inf, waypoints.dtype)
    A = jnp.where(visible, dist, inf)
    A = jnp.where(jnp.eye(w, dtype=bool), 0.0, A)
    for _ in range(max(1, math.ceil(math.log2(w)))):  # min-plus closure by squaring
        A = jnp.minimum(A, jnp.min(A[:, :, None] + A[None, :, :], axis=1))
    d0 = A[0]
    cost = jnp.where(visible, d0[:, None] + dist, inf)  # (i, j): reach j via i
    parent = jnp.argmin(cost, axis=0).astype(jnp.int32)  # visible i < j only, so acyclic
    target = jnp.maximum(n_waypoints - 1, 0)
    nodes, length, _ = extract_path(parent, 0, target, w)
    return pad_path(waypoints[nodes], length), length


# ---- random partial shortcuts ----

def random_candidates(waypoints: jax.Array, n_waypoints: jax.Array, key: jax.Array, count: int):
    """`count` random shortcut candidates and their 3 * count edges to check.

    Candidate c joins the points p1, p2 at arc lengths s1 < s2 (on segments i1 <= i2); the edges
    are (w[i1] -> p1), (p1 -> p2), (p2 -> w[i2 + 1]) for every candidate, stacked by kind.
    Returns (cand dict, a (3 count, dof), b, active (3 count,)).
    """
    w = waypoints.shape[0]
    slots = jnp.arange(w)
    n = n_waypoints
    seg = _norm(jnp.diff(waypoints, axis=0))
    seg = jnp.where(slots[:-1] < n - 1, seg, 0.0)
    cum = jnp.concatenate([jnp.zeros((1,), seg.dtype), jnp.cumsum(seg)])
    total = cum[-1]
    s = jnp.sort(jax.random.uniform(key, (count, 2), waypoints.dtype), axis=-1) * total

    def locate(si):
        i = jnp.searchsorted(cum, si, side="right", method="compare_all") - 1
        i = jnp.clip(i, 0, jnp.maximum(n - 2, 0))
        li = seg[i]
        f = jnp.where(li > 0, (si - cum[i]) / jnp.where(li > 0, li, 1.0), 0.0)
        nxt = jnp.minimum(i + 1, w - 1)
        return i, waypoints[i] + jnp.clip(f, 0.0, 1.0)[:, None] * (waypoints[nxt] - waypoints[i])

    i1, p1 = locate(s[:, 0])
    i2, p2 = locate(s[:, 1])
    gain = (s[:, 1] - s[:, 0]) - _norm(p2 - p1)
    new_n = n + 2 - (i2 - i1)
    ok = (i2 > i1) & (new_n <= w) & (gain > 1e-6 * jnp.maximum(total, 1.0)) & (n > 2)
    a = jnp.concatenate([waypoints[i1], p1, p2])
    b = jnp.concatenate([p1, p2, waypoints[jnp.minimum(i2 + 1, w - 1)]])
    cand = dict(i1=i1, i2=i2, p1=p1, p2=p2, gain=gain, new_n=new_n, ok=ok)
    return cand, a, b, jnp.tile(ok, 3)


def random_apply(waypoints: jax.Array, n_waypoints: jax.Array, cand: dict, edge_valid: jax.Array):
    """Apply the valid candidate (all 3 edges valid) that removes the most length, if any."""
    w = waypoints.shape[0]
    count = cand["ok"].shape[0]
    good = cand["ok"] & jnp.all(edge_valid.reshape(3, count), axis=0)
    c = jnp.argmax(jnp.where(good, cand["gain"], -jnp.inf))
    i1, i2, nn = cand["i1"][c], cand["i2"][c], cand["new_n"][c]
    slots = jnp.arange(w)
    new = waypoints[jnp.clip(jnp.where(slots <= i1, slots, slots + i2 - i1 - 2), 0, w - 1)]
    new = jnp.where((slots == i1 + 1)[:, None], cand["p1"][c], new)
    new = jnp.where((slots == i1 + 2)[:, None], cand["p2"][c], new)
    new = pad_path(new, nn)
    apply = good[c]
    return jnp.where(apply, new, waypoints), jnp.where(apply, nn, n_waypoints)


def path_edges(waypoints: jax.Array, n_waypoints: jax.Array):
    """Edges to re-validate a path: the start as a zero-length edge, then every segment (W,)."""
    w = waypoints.shape[0]
    a = jnp.concatenate([waypoints[:1], waypoints[:-1]])
    b = jnp.concatenate([waypoints[:1], waypoints[1:]])
    active = jnp.concatenate([jnp.ones((1,), bool), jnp.arange(w - 1) < n_waypoints - 1])
    return a, b, active


__all__ = ["bellman_ford", "predecessors", "extract_path", "vertex_edges", "vertex_apply",
           "random_candidates", "random_apply", "path_edges", "HOP_PENALTY"]
