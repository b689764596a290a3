"""Collision costs and queries over robot spheres: world (discrete and swept) and self collision.

Pure functions with leading batch axes `...` (seeds x timesteps x spheres). Spheres are
`(..., S, 4)` rows [x, y, z, r] in the robot base frame (= world frame); a sphere with r <= 0 is
disabled, as in cuRobo's kernels (`if (sphere_cache.w <= 0.0)` -> zero cost). These are the
plain-jnp references; the Pallas kernels in jaxmotion_kernels/ compute the same functions.

Obstacles are stacked along one axis of length N = sum of the capacities, in
`jaxmotion.world.OBSTACLE_TYPES` order (cuboids, cylinders, capsules, spheres, voxel grids); masked
slots read `FAR_DISTANCE`, so they never contribute.
"""

from __future__ import annotations

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from jaxmotion._pytree import StaticArray
from jaxmotion.geometry import sdf as _sdf
from jaxmotion.geometry import voxel as _voxel
from jaxmotion.world.world import FAR_DISTANCE, OBSTACLE_TYPES, World

DEFAULT_ACTIVATION_DISTANCE = 0.025  # cuRobo's gradient_trajopt.yml / particle configs: 2.5 cm
DEFAULT_SWEEP_STEPS = 4  # cuRobo's gradient_trajopt.yml `sweep_steps: 4`

_SDF = {
    "cuboid": (_sdf.box_sdf, _sdf.box_sdf_and_grad),
    "cylinder": (_sdf.cylinder_sdf, _sdf.cylinder_sdf_and_grad),
    "capsule": (_sdf.capsule_sdf, _sdf.capsule_sdf_and_grad),
    "sphere": (_sdf.sphere_sdf, _sdf.sphere_sdf_and_grad),
    "voxel": (_voxel.voxel_sdf, _voxel.voxel_sdf_and_grad),
}


def _size_partials(kind, gx, gy, gz):
    """d(distance)/d(size arguments) from the outward direction (growing a primitive brings its
    surface closer by the direction's component along that size)."""
    if kind == "cuboid":  # half extents
        return -jnp.abs(gx), -jnp.abs(gy), -jnp.abs(gz)
    if kind == "cylinder":  # radius, half height
        return -_sdf.safe_norm(jnp.stack([gx, gy], -1)), -jnp.abs(gz)
    if kind == "capsule":  # radius, half length
        return -jnp.ones_like(gx), -jnp.abs(gz)
    return (-jnp.ones_like(gx),)  # sphere radius


def _with_analytic_jvp(kind):
    """The component SDF of `kind` with its analytic derivative as a custom JVP.

    The value is the plain component function; the derivative w.r.t. the local point is the
    analytic direction (what the kernels use), and w.r.t. the sizes `_size_partials`. This keeps
    reference and kernel gradients identical and the backward pass small.
    """
    value_fn, grad_fn = _SDF[kind]

    @jax.custom_jvp
    def f(x, y, z, *params):
        return value_fn(x, y, z, *params)

    def f_jvp(primals, tangents):
        x, y, z, *params = primals
        tx, ty, tz, *tparams = tangents
        if kind == "voxel":  # symbolic zeros: the point tangents may be zero, the grid's usually are
            tx, ty, tz = _instantiate((tx, ty, tz), (x, y, z))
        d, gx, gy, gz = grad_fn(x, y, z, *params)
        dt = gx * tx + gy * ty + gz * tz
        if kind == "voxel":
            if not _is_zero(tparams):  # sizes and samples (rarely asked for): autodiff of the interpolant
                zero = jnp.zeros_like(x)
                dt = dt + jax.jvp(value_fn, (x, y, z, *params),
                                  (zero, zero, zero, *_instantiate(tuple(tparams), tuple(params))))[1]
            return d, dt
        for dp, tp in zip(_size_partials(kind, gx, gy, gz), tparams):
            dt = dt + dp * tp
        return d, dt

    # the voxel JVP skips the grid's tangent pass when nothing asks for it (it would trace a second
    # interpolation into every gradient); the closed-form size partials of the primitives are cheap
    f.defjvp(f_jvp, symbolic_zeros=kind == "voxel")
    return f


_SDF_AD = {kind: _with_analytic_jvp(kind) for kind in _SDF}


def sdf_params(world: World, kind: str) -> tuple[jax.Array, ...]:
    """The size arguments of the component SDF of `kind`, each (N_kind,): cuboid (hx, hy, hz) half
    extents; cylinder (radius, half height); capsule (radius, half length); sphere (radius,);
    voxel grid (hx, hy, hz) half extents of its box and its samples (N_kind, R, R, R)."""
    if kind == "cuboid":
        h = 0.5 * world.cuboid_dims
        return h[..., 0], h[..., 1], h[..., 2]
    if kind == "cylinder":
        return world.cylinder_radius, 0.5 * world.cylinder_height
    if kind == "capsule":
        return world.capsule_radius, 0.5 * world.capsule_length
    if kind == "sphere":
        return (world.sphere_radius,)
    if kind == "voxel":
        h = 0.5 * world.voxel_dims
        return h[..., 0], h[..., 1], h[..., 2], world.voxel_sdf
    raise KeyError(kind)


def _to_local(R, t, x, y, z):
    """Elementwise R @ [x, y, z] + t; R (n, 3, 3), t (n, 3), x/y/z broadcast against (n,)."""
    lx = R[:, 0, 0] * x + R[:, 0, 1] * y + R[:, 0, 2] * z + t[:, 0]
    ly = R[:, 1, 0] * x + R[:, 1, 1] * y + R[:, 1, 2] * z + t[:, 1]
    lz = R[:, 2, 0] * x + R[:, 2, 1] * y + R[:, 2, 2] * z + t[:, 2]
    return lx, ly, lz


def _per_type_points(world: World, points, paired: bool, frames=None):
    """Yield (kind, R, t, mask, x, y, z) with x/y/z broadcastable to (..., N_kind)."""
    frames = world.local_transforms() if frames is None else frames
    start = 0
    for kind in OBSTACLE_TYPES:
        R, t = frames[kind]
        n = R.shape[0]
        if paired:
            p = points[..., start:start + n, :]
        else:
            p = points[..., None, :]
        start += n
        if n == 0:  # no slots of this type: nothing to trace (zero-width columns add nothing)
            continue
        yield kind, R, t, world.mask(kind), p[..., 0], p[..., 1], p[..., 2]


def _check_points(world: World, points, paired: bool):
    points = jnp.asarray(points)
    if points.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {points.shape}")
    if paired:
        n = sum(world.capacity.of(k) for k in OBSTACLE_TYPES)
        if points.ndim < 2 or points.shape[-2] != n:
            raise ValueError(f"paired points must have shape (..., {n}, 3) for this world, got {points.shape}")
    return points


def obstacle_sdf(world: World, points, paired: bool = False, frames=None) -> jax.Array:
    """Signed distance from points to every obstacle slot.

    Args:
        world: an unbatched World (vmap for batches of worlds).
        points: (..., 3) world-frame points, or with `paired=True` (..., N, 3): one point per slot.
    Returns:
        (..., N) distances, negative inside; masked slots give FAR_DISTANCE.
    `frames` optionally passes `world.local_transforms()` computed once by the caller.
    """
    points = _check_points(world, points, paired)
    out = []
    for kind, R, t, mask, x, y, z in _per_type_points(world, points, paired, frames):
        d = _SDF_AD[kind](*_to_local(R, t, x, y, z), *sdf_params(world, kind))
        out.append(jnp.where(mask, d, FAR_DISTANCE))
    return jnp.concatenate(out, axis=-1) if out else jnp.zeros(_columns_shape(points, paired), points.dtype)


def _columns_shape(points, paired: bool) -> tuple:
    """Shape of a zero-slot world's (..., 0) distance columns."""
    return (points.shape[:-2] if paired else points.shape[:-1]) + (0,)


def obstacle_sdf_and_grad(world: World, points, paired: bool = False) -> tuple[jax.Array, jax.Array]:
    """`obstacle_sdf` plus each slot's outward unit direction in the world frame.

    Returns:
        distances (..., N) and directions (..., N, 3) (zero for masked slots).
    """
    points = _check_points(world, points, paired)
    ds, gs = [], []
    for kind, R, t, mask, x, y, z in _per_type_points(world, points, paired):
        d, gx, gy, gz = _SDF[kind][1](*_to_local(R, t, x, y, z), *sdf_params(world, kind))
        # local -> world direction: R^T g
        g = jnp.stack([R[:, 0, 0] * gx + R[:, 1, 0] * gy + R[:, 2, 0] * gz,
                       R[:, 0, 1] * gx + R[:, 1, 1] * gy + R[:, 2, 1] * gz,
                       R[:, 0, 2] * gx + R[:, 1, 2] * gy + R[:, 2, 2] * gz], axis=-1)
        ds.append(jnp.where(mask, d, FAR_DISTANCE))
        gs.append(jnp.where(mask[:, None], g, 0.0))
    if not ds:
        shape = _columns_shape(points, paired)
        return jnp.zeros(shape, points.dtype), jnp.zeros(shape + (3,), points.dtype)
    return jnp.concatenate(ds, axis=-1), jnp.concatenate(gs, axis=-2)


def point_world_distance(world: World, points, frames=None) -> jax.Array:
    """points (..., 3) -> (...) signed distance to the nearest valid obstacle (FAR_DISTANCE if none).
    `frames`: optionally `world.local_transforms()`, computed once by the caller."""
    return jnp.min(obstacle_sdf(world, points, frames=frames), axis=-1, initial=FAR_DISTANCE)


def point_world_distance_and_direction(world: World, points) -> tuple[jax.Array, jax.Array]:
    """points (..., 3) -> distance (...) and outward unit direction (..., 3) of the nearest obstacle
    (zero direction when the world is empty)."""
    d, g = obstacle_sdf_and_grad(world, points)
    if d.shape[-1] == 0:
        return jnp.full(d.shape[:-1], FAR_DISTANCE, d.dtype), jnp.zeros(d.shape[:-1] + (3,), d.dtype)
    i = jnp.argmin(d, axis=-1)
    dmin = jnp.take_along_axis(d, i[..., None], axis=-1)[..., 0]
    gmin = jnp.take_along_axis(g, i[..., None, None], axis=-2)[..., 0, :]
    return dmin, gmin


def _check_spheres(spheres, name="spheres"):
    spheres = jnp.asarray(spheres)
    if spheres.ndim < 2 or spheres.shape[-1] != 4:
        raise ValueError(f"{name} must have shape (..., n_spheres, 4) [x, y, z, r], got {spheres.shape}")
    return spheres


def grow_spheres(spheres, clearance):
    """spheres (..., S, 4) with every real sphere (radius > 0; padding keeps its 0) grown by
    `clearance` (m; () or per sphere (S,), may be traced). A Python 0 returns them unchanged."""
    if isinstance(clearance, (int, float)) and clearance == 0:
        return spheres
    r = spheres[..., 3:]
    c = jnp.asarray(clearance, spheres.dtype)[..., None]  # against the radius column (..., S, 1)
    # a concatenation, not `.at[..., 3].set`: on a GPU the scatter became an in-place update of a
    # copy of the input (two launches per solver iteration), the concatenation one fused write
    return jnp.concatenate([spheres[..., :3], jnp.where(r > 0, r + c, r)], axis=-1)


def sphere_world_distance(world: World, spheres, frames=None) -> jax.Array:
    """spheres (..., S, 4) -> (..., S): signed distance of each sphere's surface to the nearest
    valid obstacle (centre distance minus radius; negative = penetration). Disabled spheres
    (r <= 0) and empty worlds give FAR_DISTANCE-sized values, never inf or NaN. `frames`: as in
    `point_world_distance`."""
    spheres = _check_spheres(spheres)
    r = spheres[..., 3]
    d = point_world_distance(world, spheres[..., :3], frames) - r
    return jnp.where(r > 0, d, FAR_DISTANCE)


def smooth_penetration(p, eta):
    """cuRobo's activation-distance penalty of a penetration p = eta - d (d = sphere-surface distance).

    0 for p <= 0; p^2 / (2 eta) for 0 < p <= eta; p - eta / 2 for p > eta: C1, gradient 0 -> 1.
    With eta = 0 it is max(p, 0). Source: NVlabs/curobo `sphere_obb_kernel.cu`, `scale_eta_metric`
    (`sph_dist > eta ? sph_dist - 0.5 * eta : (0.5 / eta) * sph_dist * sph_dist`, where sph_dist is
    the penetration of the sphere inflated by eta).
    """
    eta = jnp.asarray(eta, dtype=jnp.result_type(p))
    quad = 0.5 * p * p / jnp.where(eta > 0, eta, 1.0)
    return jnp.where(p <= 0, 0.0, jnp.where(p <= eta, quad, p - 0.5 * eta))


def world_collision_cost(world: World, spheres, activation_distance=DEFAULT_ACTIVATION_DISTANCE) -> jax.Array:
    """Discrete world-collision cost (for IK and graph planning), cuRobo's `sphere_obb_distance_fn`.

    Per sphere, the sum over valid obstacles of `smooth_penetration(eta - d_o, eta)`, d_o the
    signed distance of the sphere's surface to obstacle o (exact for every primitive type).

    Args:
        world: unbatched World.
        spheres: (..., S, 4) in the world frame.
        activation_distance: eta (m); the cost starts eta before contact.
    Returns:
        (..., S) cost, zero for disabled spheres.
    """
    spheres = _check_spheres(spheres)
    return _world_cost(world, spheres, jnp.asarray(activation_distance, spheres.dtype))


def _world_cost_autodiff(world: World, spheres, eta):
    r = spheres[..., 3]
    p = (r + eta)[..., None] - obstacle_sdf(world, spheres[..., :3])
    cost = jnp.sum(smooth_penetration(p, eta), axis=-1)
    return jnp.where(r > 0, cost, 0.0)


def _smooth_penetration_slope(p, eta):
    """d smooth_penetration / dp: 0 for p <= 0, p / eta up to eta, then 1."""
    return jnp.where(p <= 0, 0.0, jnp.where(p <= eta, p / jnp.where(eta > 0, eta, 1.0), 1.0))


# The sphere gradient in closed form: d cost / d centre = -sum_o slope_o n_o (n_o the outward
# direction of obstacle o), d cost / d r = sum_o slope_o. Autodiff of the same function goes through
# the per-pair local transforms and costs ~8x the forward on the CPU; this costs one extra pass.
# World and eta tangents (rare) take the autodiff path. Values are the same function either way.
@jax.custom_jvp
def _world_cost(world: World, spheres, eta):
    return _world_cost_autodiff(world, spheres, eta)


def _is_zero(t) -> bool:
    return all(isinstance(leaf, SymbolicZero) for leaf in jax.tree_util.tree_leaves(
        t, is_leaf=lambda x: isinstance(x, SymbolicZero)))


def _instantiate(t, primal):
    def one(leaf, x):
        if not isinstance(leaf, SymbolicZero):
            return leaf
        x = jnp.asarray(x)
        return jnp.zeros_like(x) if jnp.issubdtype(x.dtype, jnp.inexact) else np.zeros(x.shape, jax.dtypes.float0)
    return jax.tree_util.tree_map(one, t, primal, is_leaf=lambda x: isinstance(x, SymbolicZero))


def _world_cost_jvp(primals, tangents):
    world, spheres, eta = primals
    t_world, t_spheres, t_eta = tangents
    r = spheres[..., 3]
    d, n = obstacle_sdf_and_grad(world, spheres[..., :3])
    p = (r + eta)[..., None] - d
    on = r > 0
    cost = jnp.where(on, jnp.sum(smooth_penetration(p, eta), axis=-1), 0.0)
    tangent = jnp.zeros_like(cost)
    if not _is_zero(t_spheres):
        slope = jnp.where(on[..., None], _smooth_penetration_slope(p, eta), 0.0)
        ts = _instantiate(t_spheres, spheres)
        along = ts[..., None, 0] * n[..., 0] + ts[..., None, 1] * n[..., 1] + ts[..., None, 2] * n[..., 2]
        tangent = tangent + jnp.sum(slope * (ts[..., None, 3] - along), axis=-1)
    if not (_is_zero(t_world) and _is_zero(t_eta)):
        tangent = tangent + jax.jvp(lambda w, e: _world_cost_autodiff(w, spheres, e), (world, eta),
                                    (_instantiate(t_world, world), _instantiate(t_eta, eta)))[1]
    return cost, tangent


_world_cost.defjvp(_world_cost_jvp, symbolic_zeros=True)


def swept_world_collision_cost(world: World, spheres_traj, dt, activation_distance=DEFAULT_ACTIVATION_DISTANCE,
                               sweep_steps: int = DEFAULT_SWEEP_STEPS, speed_metric: bool = True) -> jax.Array:
    """Swept (continuous) world-collision cost for trajectories, cuRobo's `swept_sphere_obb_distance_fn`.

    For each timestep t, sphere and obstacle: the smoothed penetration at t, plus samples on the
    straight segments towards the midpoints with t-1 and t+1 ("Continuous Collision Checking" of
    the seed). A segment is swept only where the sphere moves far enough that its eta-inflated
    copies at t and at the neighbour do not overlap. Samples advance by signed-distance jumps
    (sphere tracing): by the free distance to that obstacle, at least one inflated radius, so
    free space is skipped and at most `sweep_steps` samples are taken per direction.

    Speed metric (CHOMP, as in cuRobo's `scale_speed_metric`): where the sphere is swept both ways,
    the summed cost is multiplied by its speed ||c[t+1] - c[t-1]|| / (2 dt). Elsewhere (ends of
    the trajectory, slow spheres) it is not scaled, so a stopped sphere cannot hide its cost.

    Gradients: each sample moves rigidly with the sphere of its timestep (cuRobo writes the
    samples' gradients to that sphere: "loc_sphere_1 works better"); jump lengths are not
    differentiated; the speed factor is differentiated (its gradient gives CHOMP's curvature term).

    Args:
        world: unbatched World.
        spheres_traj: (..., T, S, 4) sphere trajectories in the world frame.
        dt: timestep (s), scalar or broadcastable to the batch shape `...`.
        activation_distance: eta (m).
        sweep_steps: samples per direction (static); 0 gives the discrete cost (times the speed).
        speed_metric: multiply by the sphere speed as above (static).
    Returns:
        (..., T, S) cost.
    """
    spheres_traj = _check_spheres(spheres_traj, "spheres_traj")
    if spheres_traj.ndim < 3:
        raise ValueError(f"spheres_traj must have shape (..., T, S, 4), got {spheres_traj.shape}")
    sweep_steps = int(sweep_steps)
    c = spheres_traj[..., :3]
    r = spheres_traj[..., 3]
    dtype = spheres_traj.dtype
    eta = jnp.asarray(activation_distance, dtype)
    active = r > 0
    r1 = r + eta  # inflated radius (..., T, S)
    T = c.shape[-3]
    frames = world.local_transforms()
    p_now = r1[..., None] - obstacle_sdf(world, c, frames=frames)  # (..., T, S, N)
    total = smooth_penetration(p_now, eta)

    # both sweep directions at once on a leading axis of 2: towards t-1 and towards t+1
    t_idx = np.arange(T)
    nbr_idx = np.stack([np.maximum(t_idx - 1, 0), np.minimum(t_idx + 1, T - 1)])  # (2, T) static
    has_nbr = np.stack([t_idx > 0, t_idx < T - 1]).reshape((2,) + (1,) * (c.ndim - 3) + (T, 1))
    nbr = jnp.stack([c[..., nbr_idx[0], :, :], c[..., nbr_idx[1], :, :]])
    seg = jax.lax.stop_gradient(nbr - c)  # (2, ..., T, S, 3)
    length = _sdf.safe_norm(seg)
    # swept only where the inflated spheres at t and at the neighbour do not overlap
    sweep = active & (length > 2.0 * r1) & has_nbr  # (2, ..., T, S)

    if sweep_steps > 0 and T > 1:
        inv_len = jnp.where(sweep, 1.0 / jnp.where(sweep, length, 1.0), 0.0)[..., None]
        half = 0.5 * length[..., None]
        # sphere tracing: start one jump from t (>= one inflated radius), step by the free distance
        jump0 = jax.lax.stop_gradient(jnp.broadcast_to(jnp.maximum(-p_now, r1[..., None]), (2,) + p_now.shape))

        def step(_, state):
            total, jump = state
            go = sweep[..., None] & (jump < half)  # (2, ..., T, S, N)
            frac = jax.lax.stop_gradient(jnp.where(go, jump * inv_len, 0.0))
            # one sample per obstacle, moving rigidly with the sphere at t
            x = c[..., None, :] + frac[..., None] * seg[..., None, :]  # (2, ..., T, S, N, 3)
            p = r1[..., None] - obstacle_sdf(world, x, paired=True, frames=frames)
            total = total + jnp.sum(jnp.where(go, smooth_penetration(p, eta), 0.0), axis=0)
            return total, jump + jax.lax.stop_gradient(jnp.maximum(-p, r1[..., None]))

        state = (total, jump0)
        for k in range(sweep_steps):  # unrolled: sweep_steps is small, and XLA fuses across steps
            state = step(k, state)
        total = state[0]

    cost = jnp.sum(total, axis=-1)  # (..., T, S)
    if speed_metric and T >= 3:
        dt = jnp.asarray(dt, dtype)
        vel = c[..., nbr_idx[1], :, :] - c[..., nbr_idx[0], :, :]
        speed = _sdf.safe_norm(vel) / (2.0 * dt[..., None, None])
        cost = jnp.where(sweep[0] & sweep[1], speed * cost, cost)
    return jnp.where(active, cost, 0.0)


# ---- self collision ----

def _pairs_array(pairs, n_spheres: int) -> np.ndarray:
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if p.size and (p.min() < 0 or p.max() >= n_spheres):
        raise ValueError(f"self-collision pairs index spheres outside [0, {n_spheres}): "
                         f"min {p.min()}, max {p.max()}")
    return p


SELF_COLLISION_LAYOUTS = ("pairs", "dense")


def self_collision_layout() -> str:
    """How the self-collision distance and cost are computed, read when a program is traced (set it
    before the first call): `JAXMOTION_SELF_COLLISION` = 'pairs' (default) or 'dense'.

    'pairs' gathers both spheres of every listed pair: (..., P) distances written out, then reduced.
    'dense' evaluates all S x S sphere combinations under the pair table's static mask inside one
    reduction (min, or the cost's argmax), written so that XLA can fuse the evaluation into it:
    ~S^2 / P times the arithmetic (5.4x for the Franka), no gathers, and (where XLA fuses, as it did
    for the cost on the CPU) nothing of size P or S^2 written. The same results up to float rounding
    (a row-major argmax picks the table's first maximising pair, so the table must be in row-major
    order without repeats; another table falls back to 'pairs'). On an H200 'dense' was slower:
    131 against 100 us for trajopt's value and gradient (bench/results/collision_dense_h200.md), and
    13.26 against 12.73 ms per planner query (graph_ab_8165.md), so 'pairs' is the default.
    """
    v = os.environ.get("JAXMOTION_SELF_COLLISION", "pairs")
    if v not in SELF_COLLISION_LAYOUTS:
        raise ValueError(f"JAXMOTION_SELF_COLLISION must be one of {SELF_COLLISION_LAYOUTS}, got {v!r}")
    return v


def _dense_mask(p: np.ndarray, n_spheres: int, layout: str | None = None):
    """(S, S) bool mask of the pair table for the 'dense' layout, or None: the 'pairs' layout, or a
    table not in row-major order without repeats (where the dense argmax could pick another pair)."""
    if (layout or self_collision_layout()) != "dense" or p.shape[0] == 0:
        return None
    key = p[:, 0] * n_spheres + p[:, 1]
    if np.any(np.diff(key) <= 0):
        return None
    m = np.zeros((n_spheres, n_spheres), bool)
    m[p[:, 0], p[:, 1]] = True
    return m


def _dense_pairwise(spheres, rb, mask: np.ndarray, penetration: bool = False):
    """spheres (..., S, 4), rb (..., S) radii + buffer -> (..., S, S) signed distances of the masked
    pairs, FAR_DISTANCE elsewhere and for disabled spheres (penetration: their negatives, -FAR_DISTANCE
    elsewhere), in the pair layout's operation order (the same values up to float rounding: XLA may
    contract the written-out squared distance into FMAs, where the pair layout's is a reduction)."""
    r = spheres[..., 3]
    # the squared norm written out, not as a sum over xyz: a reduction there would be written out as
    # (..., S, S) before the min / argmax over pairs (XLA does not fuse a reduce into a reduce)
    dx, dy, dz = (spheres[..., :, None, k] - spheres[..., None, :, k] for k in range(3))
    dist = _sdf._safe_sqrt(dx * dx + dy * dy + dz * dz)
    ri, rj = rb[..., :, None], rb[..., None, :]
    on = jnp.asarray(mask) & (r[..., :, None] > 0) & (r[..., None, :] > 0)
    if penetration:
        return jnp.where(on, ri + rj - dist, -FAR_DISTANCE)
    return jnp.where(on, dist - ri - rj, FAR_DISTANCE)


def self_collision_distance(spheres, pairs, buffer=None, layout: str | None = None) -> jax.Array:
    """Smallest signed surface distance over the sphere pairs (negative = deepest penetration).

    Args:
        spheres: (..., S, 4) in the base frame.
        pairs: (P, 2) int sphere index pairs (static: numpy, list or StaticArray).
        buffer: (S,) per-sphere inflation added to the radii (the robot's per-link buffers).
        layout: 'pairs' or 'dense' (None: `self_collision_layout()`).
    Returns:
        (...) min over pairs of |c_i - c_j| - (r_i + b_i) - (r_j + b_j); FAR_DISTANCE with no
        (enabled) pairs.
    """
    spheres = _check_spheres(spheres)
    S = spheres.shape[-2]
    p = _pairs_array(pairs, S)
    batch = spheres.shape[:-2]
    if p.shape[0] == 0:
        return jnp.full(batch, FAR_DISTANCE, spheres.dtype)
    r = spheres[..., 3]
    rb = r if buffer is None else r + jnp.asarray(buffer, spheres.dtype)
    mask = _dense_mask(p, S, layout)
    if mask is not None:
        d = _dense_pairwise(spheres, rb, mask)
        return jnp.min(d.reshape(d.shape[:-2] + (S * S,)), axis=-1)  # over one flattened axis, as the cost
    i, j = p[:, 0], p[:, 1]
    dist = _sdf.safe_norm(spheres[..., i, :3] - spheres[..., j, :3])
    d = dist - rb[..., i] - rb[..., j]
    d = jnp.where((r[..., i] > 0) & (r[..., j] > 0), d, FAR_DISTANCE)
    return jnp.min(d, axis=-1)


@dataclasses.dataclass(frozen=True)
class PairTable:
    """A static (P, 2) int32 sphere-pair table and the sphere count, hashable: the non-differentiable
    argument of the custom derivatives here and in the self-collision kernel."""

    pairs: StaticArray
    n_spheres: int

    @property
    def array(self) -> np.ndarray:
        return self.pairs.array


def pair_gradient(pair, u, g, n_spheres: int):
    """The self-collision cost's VJP from its factored Jacobian (with g = 1: the Jacobian): pair (2, B) int (the maximising
    pair (i, j), -1 where the cost is 0), u (B, 3) unit vector from c_j to c_i, g (B,) cotangent
    -> (d spheres (B, S, 4), d buffer (S,)). d cost / d c_i = -u, d c_j = +u, d r_i = d r_j = 1:
    one-hot rows instead of the scatter-add that autodiff of the gathered pairs makes."""
    s = jnp.arange(n_spheres, dtype=jnp.int32)
    oi = (s[None, :] == pair[0][:, None]).astype(g.dtype)  # (B, S); all-zero rows when inactive
    oj = (s[None, :] == pair[1][:, None]).astype(g.dtype)
    gc = (g[:, None, None] * (oj - oi)[:, :, None]) * u[:, None, :]
    gr = g[:, None] * (oi + oj)
    return jnp.concatenate([gc, gr[..., None]], axis=-1), jnp.sum(gr, axis=0)


def _self_penetrations(spheres, rb, table: PairTable):
    """spheres (B, S, 4), rb (B, S) radii + buffer -> per pair penetration (B, P), centre
    differences c_i - c_j (B, P, 3) and distances (B, P); disabled pairs at -FAR_DISTANCE."""
    i, j = table.array[:, 0], table.array[:, 1]
    diff = spheres[:, i, :3] - spheres[:, j, :3]
    dist = _sdf.safe_norm(diff)
    pen = rb[:, i] + rb[:, j] - dist
    enabled = (spheres[:, i, 3] > 0) & (spheres[:, j, 3] > 0)
    return jnp.where(enabled, pen, -FAR_DISTANCE), diff, dist


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _self_cost_flat(spheres, buffer, table: PairTable):
    """spheres (B, S, 4), buffer (S,) -> (B,) cost."""
    rb = spheres[..., 3] + buffer
    return jnp.maximum(jnp.max(_self_penetrations(spheres, rb, table)[0], axis=-1), 0.0)


@_self_cost_flat.defjvp
def _self_cost_jvp(table, primals, tangents):
    # the derivative is nonzero on the maximising pair's two spheres only; as one-hot weights the
    # tangent map is elementwise, so its transpose (reverse mode) is too
    spheres, buffer = primals
    t_spheres, t_buffer = tangents
    pen, diff, dist = _self_penetrations(spheres, spheres[..., 3] + buffer, table)
    k = jnp.argmax(pen, axis=-1)  # the first maximising pair, as the kernel's strict comparison
    best = jnp.take_along_axis(pen, k[:, None], axis=-1)[:, 0]
    idx = jnp.asarray(table.array, jnp.int32)[k]  # (B, 2)
    d = jnp.take_along_axis(diff, k[:, None, None], axis=1)[:, 0]
    return _max_pair_jvp(idx.T, best, d, jnp.take_along_axis(dist, k[:, None], axis=-1)[:, 0], t_spheres, t_buffer,
                         table.n_spheres)


def _max_pair_jvp(idx, best, d, dist, t_spheres, t_buffer, n_spheres: int):
    """Both layouts' cost JVP from the maximising pair: idx (2, B) its spheres, best (B,) its
    penetration, d (B, 3) c_i - c_j, dist (B,) |d|; tangents of spheres (B, S, 4) and buffer (S,)
    -> (cost (B,), its tangent (B,))."""
    pair = jnp.where((best > 0)[None, :], idx, -1)
    u = d / jnp.maximum(dist, 1e-12)[:, None]  # coincident: u = 0
    w, _ = pair_gradient(pair, jax.lax.stop_gradient(u), jnp.ones_like(best), n_spheres)  # (B, S, 4)
    w = jax.lax.stop_gradient(w)
    return jnp.maximum(best, 0.0), jnp.sum(w * t_spheres, axis=(-2, -1)) + jnp.sum(w[..., 3] * t_buffer, axis=-1)


@dataclasses.dataclass(frozen=True)
class PairMask:
    """The 'dense' layout's static (S, S) bool pair mask, hashable (a custom derivative's
    non-differentiable argument)."""

    mask: StaticArray

    @property
    def array(self) -> np.ndarray:
        return self.mask.array


def _dense_penetrations(spheres, rb, mask: PairMask):
    """spheres (B, S, 4), rb (B, S) -> (B, S * S) masked penetrations, row-major over (i, j)."""
    B, S = spheres.shape[0], spheres.shape[1]
    return _dense_pairwise(spheres, rb, mask.array, penetration=True).reshape(B, S * S)


def _dense_best(spheres, rb, mask: PairMask):
    """spheres (B, S, 4), rb (B, S) -> the first maximising masked pair (2, B) int32, its
    penetration (B,) (-FAR_DISTANCE with no enabled pair), c_i - c_j (B, 3) and |c_i - c_j| (B,),
    recomputed from the pair's two spheres so that only the argmax reduction reads all S x S
    combinations."""
    S = spheres.shape[1]
    k = jnp.argmax(_dense_penetrations(spheres, rb, mask), axis=-1).astype(jnp.int32)
    i, j = k // S, k % S
    si = jnp.take_along_axis(spheres, i[:, None, None], axis=1)[:, 0]
    sj = jnp.take_along_axis(spheres, j[:, None, None], axis=1)[:, 0]
    rbi = jnp.take_along_axis(rb, i[:, None], axis=1)[:, 0]
    rbj = jnp.take_along_axis(rb, j[:, None], axis=1)[:, 0]
    diff = si[:, :3] - sj[:, :3]
    dist = _sdf.safe_norm(diff)
    on = jnp.asarray(mask.array)[i, j] & (si[:, 3] > 0) & (sj[:, 3] > 0)
    best = jnp.where(on, rbi + rbj - dist, -FAR_DISTANCE)
    return jnp.stack([i, j]), best, diff, dist


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _self_cost_dense(spheres, buffer, mask: PairMask):
    """spheres (B, S, 4), buffer (S,) -> (B,) cost, the 'dense' layout of `_self_cost_flat`."""
    return jnp.maximum(jnp.max(_dense_penetrations(spheres, spheres[..., 3] + buffer, mask), axis=-1), 0.0)


@_self_cost_dense.defjvp
def _self_cost_dense_jvp(mask, primals, tangents):
    spheres, buffer = primals
    t_spheres, t_buffer = tangents
    idx, best, d, dist = _dense_best(spheres, spheres[..., 3] + buffer, mask)
    return _max_pair_jvp(idx, best, d, dist, t_spheres, t_buffer, spheres.shape[1])


def self_collision_cost(spheres, pairs, buffer=None, layout: str | None = None) -> jax.Array:
    """cuRobo's self-collision cost: the largest penetration over the sphere pairs, >= 0.

    `max(0, max_{(i,j)} (r_i + b_i + r_j + b_j - |c_i - c_j|))` (NVlabs/curobo
    `self_collision_kernel.cu`, `self_collision_distance_kernel`); the gradient flows to the two
    spheres of the maximising pair, along the line between their centres (a custom JVP with that
    factored Jacobian: autodiff's scatter-add over all P gathered pairs made value+grad ~10x the
    value on a GPU, bench/results/collision.md). Ties pick the first maximising pair. Shapes and
    `layout` as in `self_collision_distance`; returns (...).
    """
    spheres = _check_spheres(spheres)
    S = spheres.shape[-2]
    p = _pairs_array(pairs, S)
    batch = spheres.shape[:-2]
    if p.shape[0] == 0:
        return jnp.zeros(batch, spheres.dtype)
    buf = jnp.zeros((S,), spheres.dtype) if buffer is None else jnp.asarray(buffer, spheres.dtype)
    flat = spheres.reshape((-1, S, 4))
    mask = _dense_mask(p, S, layout)
    if mask is not None:
        return _self_cost_dense(flat, buf, PairMask(StaticArray(mask))).reshape(batch)
    return _self_cost_flat(flat, buf, PairTable(StaticArray(p.astype(np.int32)), S)).reshape(batch)


def self_collision_cost_autodiff(spheres, pairs, buffer=None) -> jax.Array:
    """`self_collision_cost` differentiated by autodiff through `self_collision_distance` (the
    plain formula; tests check the custom JVP against it)."""
    return jnp.maximum(-self_collision_distance(spheres, pairs, buffer), 0.0)


# ---- boolean queries ----

def in_collision(robot, world: World, q, margin: float = 0.0, self_collision: bool = True,
                 frames=None, impl: str = "auto", table=None) -> jax.Array:
    """Whether configurations collide, for validation and planning.

    Collision with the world: some sphere's surface is closer than `margin` to an obstacle.
    Self collision (optional): some checked sphere pair, radii inflated by the robot's
    self-collision buffers, is closer than `margin`. Touching exactly at distance `margin` is not
    a collision.

    Args:
        robot: `jaxmotion.robot.Robot`.
        world: unbatched World.
        q: (..., dof) joint positions.
        margin: clearance required (m).
        self_collision: also check the robot's self-collision pairs.
        frames: optionally `world.local_transforms()`, computed once by a caller that checks in a
            loop (XLA leaves the obstacles' quaternion -> matrix in a while loop's body).
        impl: the implementation of the world and self distances (`jaxmotion.costs.backend`'s
            `world_distance` and `self_distance`): "auto" runs the Pallas kernels on a GPU, the
            references elsewhere; "reference" for a function jitted on the CPU of a GPU machine.
        table: with the kernel, optionally `backend.world_table(world, impl)` built once by such a
            caller (as `frames` for the reference).
    Returns:
        (...) bool.
    """
    from jaxmotion.costs import backend  # (backend imports this module)
    from jaxmotion.robot.kinematics import sphere_positions

    spheres = sphere_positions(robot, q)  # (the kernel layout then writes no link frames)
    if backend.uses_distance_kernel(impl):  # distances clipped at the margin: only "below it" matters
        d_world = backend.world_distance(world, spheres, margin, impl, table)
    else:
        d_world = sphere_world_distance(world, spheres, frames)
    hit = jnp.any(d_world < margin, axis=-1)
    if self_collision:
        d_self = backend.self_distance(spheres, robot.self_collision_pairs, robot.self_collision_buffer, impl)
        hit = hit | (d_self < margin)
    return hit


# references for the kernel-backed versions (same signatures)
world_collision_cost_reference = world_collision_cost
swept_world_collision_cost_reference = swept_world_collision_cost
self_collision_cost_reference = self_collision_cost
