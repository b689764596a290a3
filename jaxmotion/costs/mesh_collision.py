"""Exact, jittable collision of a robot's collision MESHES with a World (no sphere model).

The planner optimises against spheres, which never match the meshes exactly: a plan can be free under
its spheres and still touch an obstacle with a mesh (a "false success" for a mesh validator). This
module checks configurations, or a whole output trajectory at a fine time grid, with the meshes of
`jaxmotion.robot.meshes.CollisionMeshes`, inside jit / vmap, so `plan` can reject and retry such plans.

Obstacles: each is a box (+) disc (+) ball in its own frame: half extents h, a disc of radius r in the
local xy plane and the margin m as a ball. A cuboid is exact (r = 0); a cylinder is the box (0, 0, H/2)
(+) disc r, exact; a capsule is bounded by its enclosing cylinder (length L + 2r) and a sphere by the
cylinder of radius r, height 2r (conservative: they may report a collision the exact shape has not).

A part collides with an obstacle iff one of its triangles intersects the obstacle or the obstacle lies
inside it. Triangles: the separating-axis test with the obstacle's exact support function
(sum_i h_i |a_i| + r |a_xy| + m |a|) on candidate axes. For boxes the 13 axes (3 face normals, the
triangle normal, 9 edge cross products) make the test exact; for the round shapes the axes also cover
the 16 directions of a circumscribed 16-gon prism, and any axis that separates that prism separates the
shape, so the test never misses a collision and reports at most what the prism touches (2% of r more).
Containment (an obstacle inside a part's closed mesh, touching no triangle): the obstacle's centre
inside the part's convex hull.

Broad phase: a part's bounding ball against the obstacle's box grown by r; candidate pairs go to the
narrow phase in chunks of `chunk` pairs (a while loop: every candidate is checked, no capacity can
overflow; the trajectory check stops at its first hit). Self-collision of meshes is not checked here.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxmotion.geometry.rotation import quat_to_matrix
from jaxmotion.planning.trajectory import _quintic_coeffs, _quintic_eval
from jaxmotion.robot.kinematics import link_frames
from jaxmotion.robot.meshes import CollisionMeshes
from jaxmotion.robot.model import Robot
from jaxmotion.world.world import World

DEFAULT_MARGIN = 1e-4  # m the obstacles are grown by: float32 round-off, well below any clearance we keep
DEFAULT_CHUNK = 512  # candidate (configuration, part, obstacle) pairs per narrow-phase step
DEFAULT_BLOCK = 1024  # trajectory samples per FK + broad-phase step

# fixed axes in the obstacle frame: the box's face normals, then (round shapes) the 16-gon's other
# radial directions (its face normals and cap-edge directions, k pi / 8)
_BOX_DIRS = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
_ROUND_DIRS = _BOX_DIRS + tuple((math.cos(k * math.pi / 8), math.sin(k * math.pi / 8), 0.0) for k in (1, 2, 3, 5, 6, 7))


def obstacle_groups(world: World):
    """The world's obstacles as box (+) disc shapes, in two groups (boxes, round shapes).

    Returns ((R (M, 3, 3), t (M, 3), half (M, 3), disc radius (M,), mask (M,)), round: bool) pairs."""
    cub = (quat_to_matrix(world.cuboid_pose[:, 3:]), world.cuboid_pose[:, :3], 0.5 * world.cuboid_dims,
           jnp.zeros_like(world.cuboid_dims[:, 0]), world.cuboid_mask)
    zero = lambda x: jnp.zeros_like(x)  # noqa: E731
    cyl_half = jnp.stack([zero(world.cylinder_radius), zero(world.cylinder_radius), 0.5 * world.cylinder_height], -1)
    cap_half = jnp.stack([zero(world.capsule_radius), zero(world.capsule_radius),
                          0.5 * world.capsule_length + world.capsule_radius], -1)
    sph_half = jnp.stack([zero(world.sphere_radius), zero(world.sphere_radius), world.sphere_radius], -1)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=world.sphere_center.dtype), world.sphere_center.shape[:-1] + (3, 3))
    rnd = (jnp.concatenate([quat_to_matrix(world.cylinder_pose[:, 3:]), quat_to_matrix(world.capsule_pose[:, 3:]), eye]),
           jnp.concatenate([world.cylinder_pose[:, :3], world.capsule_pose[:, :3], world.sphere_center]),
           jnp.concatenate([cyl_half, cap_half, sph_half]),
           jnp.concatenate([world.cylinder_radius, world.capsule_radius, world.sphere_radius]),
           jnp.concatenate([world.cylinder_mask, world.capsule_mask, world.sphere_mask]))
    return ((cub, False), (rnd, True))


def _dot(a, x):
    """a . x for a 3-vector of python floats or arrays and x a list of 3 arrays (python zeros skipped)."""
    terms = [ai * xi for ai, xi in zip(a, x) if not (isinstance(ai, float) and ai == 0.0)]
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def _cross(u, w):
    return [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]]


def _separated(a, v, half, r, margin):
    """Axis a separates the triangle v (3 vertices x 3 coordinate arrays) from box(half) (+) disc(r in
    the xy plane) (+) ball(margin): the support of the shape is sum_i h_i |a_i| + r |a_xy| + m |a|."""
    p = [_dot(a, vj) for vj in v]
    sq = lambda x: x * x  # noqa: E731
    a_xy = sq(a[0]) + sq(a[1])
    s = _dot([jnp.abs(jnp.asarray(ai)) if not isinstance(ai, float) else abs(ai) for ai in a], half)
    s = s + r * jnp.sqrt(a_xy + 1e-30) + margin * jnp.sqrt(a_xy + sq(a[2]) + 1e-30)
    return (jnp.minimum(jnp.minimum(p[0], p[1]), p[2]) > s) | (jnp.maximum(jnp.maximum(p[0], p[1]), p[2]) < -s)


def triangle_vertices_overlap(v, half, r, margin, round_shape: bool):
    """Separating-axis test of triangles against obstacles: (...,) bool, True where a triangle touches
    the shape grown by `margin`. v[j][i]: coordinate i of vertex j in the obstacle's frame, half[i] and
    r (disc radius), all arrays broadcast against the triangles' batch. Written as elementwise
    arithmetic on coordinate arrays (no dots), so that XLA fuses the whole test, and the gathers and
    transforms feeding it, into one loop: no (..., axes, 3) intermediate in memory."""
    dirs = _ROUND_DIRS if round_shape else _BOX_DIRS
    e = [[v[(j + 1) % 3][i] - v[j][i] for i in range(3)] for j in range(3)]
    sep = _separated(_cross(e[0], e[1]), v, half, r, margin)
    for d in dirs:
        sep = sep | _separated(list(d), v, half, r, margin)
        for ej in e:
            sep = sep | _separated(_cross(ej, list(d)), v, half, r, margin)
    return ~sep


def _part_poses(robot: Robot, meshes: CollisionMeshes, q):
    R, t = link_frames(robot, q)
    idx = jnp.asarray(meshes.part_link.array)
    return R[..., idx, :, :], t[..., idx, :]  # (N, P, 3, 3), (N, P, 3)


def _candidates(meshes, Rp, tp, group, margin):
    """(N, P, M) pairs whose part ball reaches the obstacle's box grown by its disc radius."""
    Ro, to, half, r, mask = group
    cw = jnp.einsum("npij,pj->npi", Rp, meshes.center) + tp  # ball centres (N, P, 3)
    d = cw[:, :, None, :] - to  # (N, P, M, 3)
    # each coordinate in the obstacle's frame as a sum of broadcast products (one fused loop to the
    # (N, P, M) bools, no (N, P, M, 3) intermediate in memory)
    out = 0.0
    for i in range(3):
        ci = d[..., 0] * Ro[:, 0, i] + d[..., 1] * Ro[:, 1, i] + d[..., 2] * Ro[:, 2, i]
        out = out + jnp.maximum(jnp.abs(ci) - half[:, i], 0.0) ** 2
    return mask & (jnp.sqrt(out) - r <= meshes.radius[:, None] + margin)


def _pair_hits(meshes, Rp, tp, group, round_shape, margin, n, p, m):
    """Narrow phase of pairs (configuration n, part p, obstacle m), each (K,) int: (K,) bool."""
    Ro, to, half, r, _ = group
    Rpk, tpk, Rok, tok = Rp[n, p], tp[n, p], Ro[m], to[m]  # (K, 3, 3), (K, 3) ...
    A = jnp.einsum("kji,kjl->kil", Rok, Rpk)  # part -> obstacle rotation
    b = jnp.einsum("kji,kj->ki", Rok, tpk - tok)
    tri = meshes.triangles[p]  # (K, F, 3, 3), consumed elementwise (fused, never stored)
    v = [[sum(A[:, None, i, l] * tri[:, :, j, l] for l in range(3)) + b[:, None, i] for i in range(3)]
         for j in range(3)]
    hm, rm = half[m], r[m]
    hit = triangle_vertices_overlap(v, [hm[:, None, i] for i in range(3)], rm[:, None], margin, round_shape)
    hit = jnp.any(hit & meshes.triangle_mask[p], -1)
    c = jnp.einsum("kji,kj->ki", Rpk, tok - tpk)  # obstacle centre in the part's frame
    inside = jnp.all(jnp.einsum("khi,ki->kh", meshes.hull_normals[p], c) <= meshes.hull_offsets[p], -1)
    return hit | inside


def _narrow(meshes, Rp, tp, group, round_shape, cand, margin, chunk, stop_at_first, per_part=False):
    """Every candidate pair of `cand` (N, P, M) through the narrow phase: ((N,) bool hits per
    configuration, (P,) bool hits per part; (0,) unless `per_part`, static)."""
    N, P, M = cand.shape
    flat = cand.reshape(-1)
    rank = jnp.cumsum(flat) - 1
    total = rank[-1] + 1 if flat.shape[0] else jnp.zeros((), rank.dtype)
    K = min(chunk, max(flat.shape[0], 1))

    def body(c):
        i, hits, parts = c
        sel = flat & (rank >= i * K) & (rank < (i + 1) * K)
        (idx,) = jnp.nonzero(sel, size=K, fill_value=0)
        valid = jnp.arange(K) < jnp.minimum(total - i * K, K)
        n, rest = jnp.divmod(idx, P * M)
        p, m = jnp.divmod(rest, M)
        h = _pair_hits(meshes, Rp, tp, group, round_shape, margin, n, p, m) & valid
        # only hits update (the padding's n = 0 elsewhere: a GPU would serialise those atomics)
        return (i + 1, hits.at[jnp.where(h, n, N)].max(h, mode="drop"),
                parts.at[jnp.where(h, p, P)].max(h, mode="drop") if per_part else parts)

    def cond(c):
        i, hits, _ = c
        go = i * K < total
        return go & ~jnp.any(hits) if stop_at_first else go

    init = (jnp.zeros((), rank.dtype), jnp.zeros((N,), bool), jnp.zeros((P if per_part else 0,), bool))
    return jax.lax.while_loop(cond, body, init)[1:]


def _check_world(world: World):
    """The exact mesh check knows boxes and discs; a voxel grid (ESDF or mesh obstacle) has no such
    closed form, and skipping it would report a touching trajectory as clear."""
    if world.capacity.voxels > 0:
        raise ValueError(
            f"the robot-mesh collision check covers cuboids, cylinders, capsules and spheres; this world has "
            f"{world.capacity.voxels} voxel-grid slot(s) (voxel or mesh obstacles). Plan with meshes=None (the "
            f"sphere model sees voxel grids) and check the result exactly with jaxmotion.validate, which tests "
            f"mesh obstacles mesh-to-mesh")


def mesh_world_collision(meshes: CollisionMeshes, robot: Robot, world: World, q, margin: float = DEFAULT_MARGIN,
                         chunk: int = DEFAULT_CHUNK, stop_at_first: bool = False, valid=None, per_part: bool = False,
                         groups=None):
    """Whether the robot's collision meshes touch the world at configurations q (N, dof): (N,) bool.

    `valid` (N,) bool: configurations to check (others report False). With `stop_at_first` the narrow
    phase may stop once some configuration hits (the others then may report False): for `any`.
    `per_part` (static): also return (P,) bool, the parts (`meshes.part_names`) found touching.
    `groups`: optionally `obstacle_groups(world)`, computed once by a caller that checks in a loop.
    Analytic obstacles only: a world with voxel-grid slots raises (see `_check_world`)."""
    _check_world(world)
    q = jnp.asarray(q)
    Rp, tp = _part_poses(robot, meshes, q)
    hits, parts = jnp.zeros(q.shape[:1], bool), jnp.zeros((meshes.n_parts if per_part else 0,), bool)
    for group, round_shape in (obstacle_groups(world) if groups is None else groups):
        if group[4].shape[0] == 0:
            continue
        cand = _candidates(meshes, Rp, tp, group, margin)
        if valid is not None:
            cand = cand & valid[:, None, None]
        h, ph = _narrow(meshes, Rp, tp, group, round_shape, cand, margin, chunk, stop_at_first, per_part)
        hits, parts = hits | h, parts | ph
    return (hits, parts) if per_part else hits


def fine_samples(q, qd, qdd, dt: float, length, fine_dt: float = 1e-3):
    """The quintic Hermite through samples (q, qd, qdd) (n, dof) at `dt` (static), at `fine_dt` steps:
    ((n - 1) S + 1, dof) positions and a (.,) mask of those within the first `length` samples, where
    S = ceil(dt / fine_dt) (the grid `jaxmotion.validate` re-interpolates on)."""
    n, dof = q.shape
    S = max(int(math.ceil(dt / fine_dt - 1e-9)), 1)
    tau = (jnp.arange(S, dtype=q.dtype) * (dt / S))[:, None, None]
    c = _quintic_coeffs(q[:-1], qd[:-1], qdd[:-1], q[1:], qd[1:], qdd[1:], dt)
    x = _quintic_eval(c, tau)[0]  # (S, n - 1, dof)
    x = jnp.concatenate([jnp.swapaxes(x, 0, 1).reshape(-1, dof), q[-1:]], 0)
    return x, jnp.arange(x.shape[0]) <= (jnp.clip(length, 1, n) - 1) * S


def trajectory_mesh_collision(meshes: CollisionMeshes, robot: Robot, world: World, q, qd, qdd, dt: float, length,
                              fine_dt: float = 1e-3, margin: float = DEFAULT_MARGIN, chunk: int = DEFAULT_CHUNK,
                              active=True, block: int = DEFAULT_BLOCK, per_part: bool = False):
    """Whether an output trajectory (q, qd, qdd (n, dof) at `dt`, first `length` samples) touches the
    world with its meshes, at every output sample and on the `fine_dt` re-interpolation: () bool.
    `active` () bool: False checks nothing and reports False (a traced switch, for vmap). The grid is
    checked `block` samples at a time (bounded memory: FK and broad phase of one block), stopping at
    the first hit or past the last valid sample. `per_part` (static): instead (P,) bool, the parts
    found touching in the block of the first hit (any of them: the trajectory touches)."""
    x, valid = fine_samples(q, qd, qdd, dt, length, fine_dt)
    valid = valid & active
    M = x.shape[0]
    block = max(1, min(block, M))
    nb = -(-M // block)
    pad = nb * block - M
    x = jnp.concatenate([x, jnp.broadcast_to(x[-1:], (pad, x.shape[1]))], 0)
    valid = jnp.concatenate([valid, jnp.zeros((pad,), bool)])
    n_valid = jnp.sum(valid)  # valid samples are a prefix
    groups = obstacle_groups(world)  # once: XLA left the quaternion -> matrix in the loop body

    def body(c):
        b, _ = c
        xb = jax.lax.dynamic_slice_in_dim(x, b * block, block)
        vb = jax.lax.dynamic_slice_in_dim(valid, b * block, block)
        out = mesh_world_collision(meshes, robot, world, xb, margin, chunk, True, vb, per_part=per_part, groups=groups)
        return b + 1, out[1] if per_part else jnp.any(out)

    def cond(c):
        b, hit = c
        return ~jnp.any(hit) & (b * block < n_valid)

    init = jnp.zeros((meshes.n_parts,) if per_part else (), bool)
    return jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), init))[1]
