"""Sphere-vs-world collision, discrete and swept: value and gradient in one pass (Pallas, Triton
backend), with plain-jnp references and a `custom_vjp`.

The functions are exactly `jaxmotion.costs.collision.world_collision_cost` (discrete, (..., S)) and
`swept_world_collision_cost` (trajectories, (..., T, S); sphere-traced sweep samples towards the
midpoints with the neighbouring timesteps, CHOMP speed metric) -- see their docstrings; the
`*_reference` functions here are those functions. The kernel evaluates, per sphere and obstacle,
the same component SDFs (`jaxmotion.geometry.sdf.*_sdf_and_grad`) and the same smoothing
(`jaxmotion.costs.collision.smooth_penetration`) on `(BLOCK,)` vectors.

Kernel structure. One program takes `BLOCK` consecutive sphere-timesteps of the natural
`(B, T, S, 4)` layout (lane n = (b T + t) S + s, so the same sphere at t -+ 1 sits at n -+ S and
is a contiguous load too); no transpose in the wrapper. Obstacles are packed once per call into
a `(N_obstacles, 19)` table [world centre (3), bounding radius (-1: masked slot), world->local
R (9) and t (3), size parameters (3)] and walked with a `fori_loop` per primitive type, reading
the row as scalars. Before the transform and the exact SDF, each obstacle's bounding sphere is
tested in the world frame (centre distance vs bounding radius + inflated sphere radius + half
the sweep, ~8 flops per lane): when no lane of the block is near, a uniform branch skips it.
The skip is exact: a convex obstacle inside its bounding ball is farther than the inflated radius
from every sample, so its cost and gradient are zero there.

Gradients. Per lane the kernel also writes d cost / d (centre, radius, eta) and, for the speed
metric, the vector w = S(t) u(t) / (2 dt) (u: unit sphere velocity) that couples timestep t to
t -+ 1, plus d cost / d dt; the VJP combines them with the cotangent in one fused elementwise
pass. This is the autodiff gradient of the reference (sample positions move rigidly with their
sphere; jump lengths are not differentiated), not cuRobo's projected CHOMP gradient.
Gradients with respect to the World's leaves are not computed by the kernel: when they are
requested (they rarely are), the VJP falls back to the reference for them, so they are correct.

Voxel grids (ESDFs, meshes) are not in the kernel: the cost is a sum over obstacles, so on the
kernel path the kernel takes the analytic primitives and the reference adds the grids' share.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.custom_derivatives import SymbolicZero, custom_vjp_primal_tree_values
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from jaxmotion.costs import collision as _costs
from jaxmotion.geometry import sdf as _sdf
from jaxmotion.world.world import PRIMITIVE_TYPES, World
from jaxmotion_kernels import config as _config

DEFAULT_ACTIVATION_DISTANCE = _costs.DEFAULT_ACTIVATION_DISTANCE
DEFAULT_SWEEP_STEPS = _costs.DEFAULT_SWEEP_STEPS

_SDF_AND_GRAD = {
    "cuboid": _sdf.box_sdf_and_grad,
    "cylinder": _sdf.cylinder_sdf_and_grad,
    "capsule": _sdf.capsule_sdf_and_grad,
    "sphere": _sdf.sphere_sdf_and_grad,
}
_TABLE_COLS = 19  # centre (3) | bounding radius (< 0: masked) | R (9) | t (3) | size parameters (3)
_SKIP_SLACK = 1e-4  # relative slack on the bounding-sphere test, far above float32 rounding


# ----------------------------------------------------------------------------------- references


def world_collision_reference(world: World, spheres: jax.Array,
                              activation_distance=DEFAULT_ACTIVATION_DISTANCE) -> jax.Array:
    """Discrete world-collision cost, (..., S): `jaxmotion.costs.collision.world_collision_cost`."""
    return _costs.world_collision_cost(world, spheres, activation_distance)


def swept_world_collision_reference(world: World, spheres_traj: jax.Array, dt,
                                    activation_distance=DEFAULT_ACTIVATION_DISTANCE,
                                    sweep_steps: int = DEFAULT_SWEEP_STEPS,
                                    speed_metric: bool = True) -> jax.Array:
    """Swept world-collision cost, (..., T, S): `jaxmotion.costs.collision.swept_world_collision_cost`."""
    return _costs.swept_world_collision_cost(world, spheres_traj, dt, activation_distance,
                                             sweep_steps=sweep_steps, speed_metric=speed_metric)


# ------------------------------------------------------------------------------ obstacle table


def obstacle_table(world: World, dtype) -> tuple[jax.Array, tuple[tuple[str, int, int], ...]]:
    """Pack a World into the kernel's (N, 19) obstacle table and its static (kind, start, count)
    layout (types with no slots are left out).

    Columns: world-frame centre (3), bounding radius (1; -1 for masked slots), world->local R (9,
    row-major) and t (3), SDF size parameters (3, zero padded)."""
    frames = world.local_transforms()
    rows = []
    for kind, _, n in table_layout(world):
        R, t = frames[kind]
        R, t = R.astype(dtype), t.astype(dtype)
        params = [jnp.asarray(p, dtype) for p in _costs.sdf_params(world, kind)]
        if kind == "cuboid":
            bound = jnp.sqrt(params[0] ** 2 + params[1] ** 2 + params[2] ** 2)
        elif kind == "cylinder":
            bound = jnp.sqrt(params[0] ** 2 + params[1] ** 2)
        elif kind == "capsule":
            bound = params[0] + params[1]
        else:
            bound = params[0]
        bound = jnp.where(world.mask(kind), bound, -1.0).astype(dtype)
        centre = -jnp.einsum("nji,nj->ni", R, t, precision=jax.lax.Precision.HIGHEST)  # local origin in the world: -R^T t
        params = params + [jnp.zeros((n,), dtype)] * (3 - len(params))
        rows.append(jnp.concatenate([centre, bound[:, None], R.reshape(n, 9), t,
                                     jnp.stack(params, axis=-1)], axis=-1))
    if not rows:
        return jnp.zeros((0, _TABLE_COLS), dtype), ()
    return jnp.concatenate(rows, axis=0), table_layout(world)


def table_layout(world: World) -> tuple[tuple[str, int, int], ...]:
    """`obstacle_table`'s static (kind, start, count) layout, from the world's shapes alone."""
    layout, start = [], 0
    for kind in PRIMITIVE_TYPES:
        n = int(world.mask(kind).shape[-1])
        if n:
            layout.append((kind, start, n))
            start += n
    return tuple(layout)


def prepare_table(world: World, dtype=jnp.float32) -> jax.Array:
    """The (N, 19) obstacle table of the world's primitives (`obstacle_table`), for the `table`
    argument of `world_collision` / `swept_world_collision`: a solver computes it once outside its
    loop, where XLA had left the table's build (quaternions to matrices, packing) in every iteration's
    body: about five of a trajopt iteration's 52 launches in the H100's compiled plan."""
    _check_world(world)
    return obstacle_table(world.only(PRIMITIVE_TYPES), dtype)[0]


# -------------------------------------------------------------------------------------- kernel


def _smooth_and_derivs(p, eta):
    """smooth_penetration(p, eta) and its partial derivatives in p and in eta (one definition:
    forward-mode AD of the reference function, traced into the kernel as elementwise ops)."""
    one = jnp.ones_like(p)
    zero = jnp.zeros_like(p)
    etav = jnp.broadcast_to(eta, p.shape)
    val, d_p = jax.jvp(_costs.smooth_penetration, (p, etav), (one, zero))
    _, d_eta = jax.jvp(_costs.smooth_penetration, (p, etav), (zero, one))
    return val, d_p, d_eta


@functools.lru_cache(maxsize=None)  # identical lambdas would defeat the jit cache otherwise
def _identity():
    return lambda acc: acc


_N_PARAMS = {"cuboid": 3, "cylinder": 2, "capsule": 2, "sphere": 1}


def _row_local(tab_ref, row, kind: str, x, y, z):
    """Obstacle `row` of the table read as scalars: (world->local R (9, row-major), its SDF size
    parameters, the points (x, y, z) in its local frame)."""
    Rm = [tab_ref[row, 4 + k] for k in range(9)]
    tv = [tab_ref[row, 13 + k] for k in range(3)]
    params = [tab_ref[row, 16 + k] for k in range(_N_PARAMS[kind])]
    local = tuple(Rm[3 * i] * x + Rm[3 * i + 1] * y + Rm[3 * i + 2] * z + tv[i] for i in range(3))
    return Rm, params, local


def _when_any(near, fn, acc, skip_far: bool):
    """fn(acc) where some lane of the block is `near`, else acc: a uniform branch (`skip_far`)."""
    if not skip_far:
        return fn(acc)
    any_near = jnp.max(jnp.where(near, 1, 0).astype(jnp.int32)) > 0
    return lax.cond(any_near, fn, _identity(), acc)


def _world_kernel(sph_ref, tab_ref, eta_ref, dt_ref, cost_ref, *grad_refs, n_total: int, T: int,
                  S: int, layout, block: int, sweep_steps: int, speed_metric: bool,
                  skip_far: bool):
    """One program: `block` lanes (sphere-timesteps) against every obstacle of the table."""
    with_grad = bool(grad_refs)
    dtype = sph_ref.dtype
    n = pl.program_id(0) * block + jnp.arange(block)
    in_range = n < n_total
    n_safe = jnp.minimum(n, n_total - 1)
    t_idx = lax.rem(lax.div(n_safe, S), T)
    swept_kernel = T >= 2

    def load(idx, c):
        return pltriton.load(sph_ref.at[idx, jnp.int32(c)], mask=in_range, other=0.0)

    x, y, z, r = (load(n_safe, c) for c in range(4))
    eta = eta_ref[0]
    r1 = r + eta
    active = in_range & (r > 0)
    zeros = jnp.zeros((block,), dtype)

    # Sweep segments towards t -+ 1 (static structure of the reference: swept only where the
    # inflated spheres at t and at the neighbour do not overlap).
    dirs = []
    if swept_kernel:
        for offset in (-1, 1):
            has = (t_idx + offset >= 0) & (t_idx + offset <= T - 1)
            idx = jnp.where(has, n_safe + offset * S, n_safe)
            sx, sy, sz = load(idx, 0) - x, load(idx, 1) - y, load(idx, 2) - z
            length = _sdf._safe_sqrt(sx * sx + sy * sy + sz * sz)
            sweep = active & has & (length > 2.0 * r1)
            inv_len = jnp.where(sweep, 1.0 / jnp.where(sweep, length, 1.0), 0.0)
            dirs.append((sweep, sx, sy, sz, inv_len, 0.5 * length))
    do_sweep = swept_kernel and sweep_steps > 0
    if do_sweep:
        reach = jnp.maximum(jnp.where(dirs[0][0], dirs[0][5], 0.0),
                            jnp.where(dirs[1][0], dirs[1][5], 0.0))
    else:
        reach = zeros

    def obstacle(kind, row, acc):
        # Cheap world-frame bounding-sphere test first; the transform only where it passes.
        cx, cy, cz, bound = (tab_ref[row, k] for k in range(4))
        ex, ey, ez = x - cx, y - cy, z - cz
        lim = (bound + r1 + reach) * (1.0 + _SKIP_SLACK) + _SKIP_SLACK * 1e-2
        near = active & (bound >= 0.0) & (ex * ex + ey * ey + ez * ez <= lim * lim)
        sdfg = _SDF_AND_GRAD[kind]

        def sample(px, py, pz, on, params):
            d, gx, gy, gz = sdfg(px, py, pz, *params)
            p = r1 - d
            val, d_p, d_eta = _smooth_and_derivs(p, eta)
            val = jnp.where(on, val, 0.0)
            d_p = jnp.where(on, d_p, 0.0)
            # d cost / d centre = d_p * d p / d centre = -d_p * grad sdf; d p / d eta = 1
            return p, val, (-d_p * gx, -d_p * gy, -d_p * gz, d_p, jnp.where(on, d_p + d_eta, 0.0))

        def hit(acc):
            Rm, params, (lx, ly, lz) = _row_local(tab_ref, row, kind, x, y, z)
            p0, total, g = sample(lx, ly, lz, near, params)
            glx, gly, glz, gr, ge = g
            if do_sweep:
                first_jump = jnp.maximum(-p0, r1)
                for sweep, sx, sy, sz, inv_len, half in dirs:
                    # segment in the local frame: samples are lx + frac * R seg
                    qx = Rm[0] * sx + Rm[1] * sy + Rm[2] * sz
                    qy = Rm[3] * sx + Rm[4] * sy + Rm[5] * sz
                    qz = Rm[6] * sx + Rm[7] * sy + Rm[8] * sz
                    jump = first_jump
                    for _ in range(sweep_steps):
                        go = near & sweep & (jump < half)
                        frac = jnp.where(go, jump * inv_len, 0.0)
                        p, val, g = sample(lx + frac * qx, ly + frac * qy, lz + frac * qz, go,
                                           params)
                        total = total + val
                        glx, gly, glz = glx + g[0], gly + g[1], glz + g[2]
                        gr, ge = gr + g[3], ge + g[4]
                        jump = jump + jnp.maximum(-p, r1)
            out = [acc[0] + total]
            if with_grad:
                # local -> world: R^T g
                out += [acc[1] + Rm[0] * glx + Rm[3] * gly + Rm[6] * glz,
                        acc[2] + Rm[1] * glx + Rm[4] * gly + Rm[7] * glz,
                        acc[3] + Rm[2] * glx + Rm[5] * gly + Rm[8] * glz,
                        acc[4] + gr, acc[5] + ge]
            return tuple(out)

        return _when_any(near, hit, acc, skip_far)

    acc = tuple(zeros for _ in range(6 if with_grad else 1))
    for kind, start, count in layout:
        acc = lax.fori_loop(0, count, functools.partial(
            lambda k, a, kind, start: obstacle(kind, start + k, a), kind=kind, start=start), acc)

    cost = acc[0]
    grads = list(acc[1:])
    if speed_metric and T >= 3:
        (sw0, ax, ay, az, _, _), (sw1, bx, by, bz, _, _) = dirs
        both = sw0 & sw1
        b_idx = lax.div(n_safe, T * S)
        dt = pltriton.load(dt_ref.at[b_idx], mask=in_range, other=1.0)
        # c[t+1] - c[t-1] = (c[t+1] - c[t]) - (c[t-1] - c[t]); only used where both neighbours exist
        vx, vy, vz = bx - ax, by - ay, bz - az
        vn = _sdf._safe_sqrt(vx * vx + vy * vy + vz * vz)
        speed = vn / (2.0 * dt)
        scale = jnp.where(both, speed, 1.0)
        if with_grad:
            wcoef = jnp.where(both, cost * _sdf._safe_inv(vn) / (2.0 * dt), 0.0)
            grads = [g * scale for g in grads] + [wcoef * vx, wcoef * vy, wcoef * vz,
                                                  jnp.where(both, -speed * cost / dt, 0.0)]
        cost = cost * scale
    blk = pl.ds(pl.program_id(0) * block, block)
    pltriton.store(cost_ref.at[blk], jnp.where(active, cost, 0.0).astype(dtype), mask=in_range)
    if with_grad:
        (g_ref,) = grad_refs
        for k, g in enumerate(grads):
            pltriton.store(g_ref.at[jnp.int32(k), blk], jnp.where(active, g, 0.0).astype(dtype),
                           mask=in_range)


def _launch(spheres, table, eta, dt_b, *, layout, T: int, sweep_steps: int, speed_metric: bool,
            with_grad: bool, cfg: _config.KernelConfig, interpret: bool):
    """spheres (N, 4) flat (lane n = (b T + t) S + s) -> cost (N,) [, grads (K, N)]."""
    N = spheres.shape[0]
    S = N // (dt_b.shape[0] * T)
    dtype = spheres.dtype
    block = cfg.world_block_for(N)
    speed = speed_metric and T >= 3
    n_grad = (9 if speed else 5) if with_grad else 0
    out_shape = [jax.ShapeDtypeStruct((N,), dtype)]
    if with_grad:
        out_shape.append(jax.ShapeDtypeStruct((n_grad, N), dtype))
    kernel = functools.partial(_world_kernel, n_total=N, T=T, S=S, layout=layout, block=block,
                               sweep_steps=sweep_steps, speed_metric=speed,
                               skip_far=cfg.world_skip_far)
    outs = pl.pallas_call(
        kernel, out_shape=out_shape, grid=(pl.cdiv(N, block),), interpret=interpret,
        compiler_params=_config.compiler_params(
            num_warps=min(cfg.world_num_warps, max(1, block // 32))),
        name="jaxmotion_swept_world_collision" if T >= 2 else "jaxmotion_world_collision",
    )(spheres, table, jnp.reshape(eta, (1,)).astype(dtype), dt_b.astype(dtype))
    return outs if with_grad else outs[0]


# ------------------------------------------------------------------------------- custom VJP


def _unwrap(x):
    return x.value if hasattr(x, "perturbed") else x


def _make_kernel_fn(T: int, S: int, sweep_steps: int, speed_metric: bool,
                    cfg: _config.KernelConfig, interpret: bool, reference):
    """custom_vjp function (world, spheres (N, 4), eta (), dt_b (B,), table) -> cost (N,); table: the
    world's `prepare_table`, or None to build it here. A given table is the world's, so its cotangent
    is zero (None): gradients w.r.t. the obstacles reach the world leaves (from the reference's VJP)."""
    static = dict(T=T, sweep_steps=sweep_steps, speed_metric=speed_metric, cfg=cfg,
                  interpret=interpret)

    def _table(world, table, dtype):
        if table is None:
            return obstacle_table(world, dtype)
        return table.astype(dtype), table_layout(world)

    @jax.custom_vjp
    def fn(world, spheres, eta, dt_b, table):
        table, layout = _table(world, table, spheres.dtype)
        return _launch(spheres, table, eta, dt_b, layout=layout, with_grad=False, **static)

    def fwd(world, spheres, eta, dt_b, table):
        world_perturbed = any(getattr(leaf, "perturbed", False) for leaf in jax.tree_util.tree_leaves(
            world, is_leaf=lambda v: hasattr(v, "perturbed")))
        world = custom_vjp_primal_tree_values(world)
        spheres, eta, dt_b = _unwrap(spheres), _unwrap(eta), _unwrap(dt_b)
        table = custom_vjp_primal_tree_values(table)
        table, layout = _table(world, table, spheres.dtype)
        cost, grads = _launch(spheres, table, eta, dt_b, layout=layout, with_grad=True, **static)
        world_vjp = None
        if world_perturbed:  # rare: gradients w.r.t. obstacles come from the reference
            _, world_vjp = jax.vjp(lambda w: reference(w, spheres, eta, dt_b), world)
        return cost, (grads, dt_b, world_vjp)

    def bwd(res, g):
        grads, dt_b, world_vjp = res
        if isinstance(g, SymbolicZero):
            g = jnp.zeros(grads.shape[1:], grads.dtype)
        gg = g[None] * grads  # (K, N)
        d_c = gg[0:3]
        if grads.shape[0] == 9:  # speed metric: t couples to t -+ 1 through w = gg[5:8]
            B = dt_b.shape[0]
            w = gg[5:8].reshape(3, B, T, S)
            zero = jnp.zeros_like(w[:, :, :1])
            from_prev = jnp.concatenate([zero, w[:, :, :-1]], axis=2)  # w of t-1 lands on t
            from_next = jnp.concatenate([w[:, :, 1:], zero], axis=2)  # w of t+1 lands on t
            d_c = d_c + (from_prev - from_next).reshape(3, -1)
            d_dt = jnp.sum(gg[8].reshape(B, T * S), axis=1)
        else:
            d_dt = jnp.zeros_like(dt_b)
        d_spheres = jnp.concatenate([d_c, gg[3:4]], axis=0).T
        d_eta = jnp.sum(gg[4]).astype(grads.dtype)
        d_world = world_vjp(g)[0] if world_vjp is not None else None
        # None: a symbolic zero for the table (a dense zero would meet the infinite derivative of the
        # bounding radius' sqrt at an empty slot in the table's own VJP: 0 * inf = NaN)
        return d_world, d_spheres, d_eta, d_dt, None

    fn.defvjp(fwd, bwd, symbolic_zeros=True)
    return fn


# ----------------------------------------------------------------------------------- public API


def _check_world(world):
    if not isinstance(world, World):
        raise TypeError(f"world must be a jaxmotion World, got {type(world).__name__}")
    if world.cuboid_mask.ndim != 1:
        raise ValueError("world must be unbatched (vmap over stacked worlds instead)")


def swept_world_collision(world: World, spheres_traj: jax.Array, dt,
                          activation_distance=DEFAULT_ACTIVATION_DISTANCE,
                          sweep_steps: int = DEFAULT_SWEEP_STEPS, speed_metric: bool = True, *,
                          impl: str = "auto", interpret: bool | None = None,
                          config: _config.KernelConfig | None = None, table=None) -> jax.Array:
    """Swept sphere-vs-world collision cost of sphere trajectories.

    The function of `jaxmotion.costs.collision.swept_world_collision_cost` (same arguments),
    computed by a Pallas kernel on the kernel path.

    Args:
        world: unbatched World.
        spheres_traj: (..., T, S, 4) sphere centres xyz and radii over time, world frame.
        dt: timestep (s), scalar or broadcastable to the batch shape `...`.
        activation_distance: eta (m), the cost starts eta before contact.
        sweep_steps: sphere-traced samples per direction (static); 0 = no sweep.
        speed_metric: scale by the sphere speed where swept both ways (static).
        impl: "auto" | "kernel" | "reference" (see `jaxmotion_kernels.config`).
        interpret: Pallas interpret mode; None = only when not on a GPU.
        config: block sizes (`KernelConfig`).
        table: optional `prepare_table(world)`, built once outside a solver loop (kernel path only).

    Returns:
        (..., T, S) cost; differentiable in every input (on the kernel path a custom VJP).
    """
    _check_world(world)
    spheres_traj = jnp.asarray(spheres_traj)
    if spheres_traj.ndim < 3 or spheres_traj.shape[-1] != 4:
        raise ValueError(f"spheres_traj must have shape (..., T, S, 4), got {spheres_traj.shape}")
    if _config.resolve_impl(impl) == "reference":
        return swept_world_collision_reference(world, spheres_traj, dt, activation_distance,
                                               sweep_steps, speed_metric)
    *batch, T, S, _ = spheres_traj.shape
    dtype = spheres_traj.dtype if jnp.issubdtype(spheres_traj.dtype, jnp.floating) else jnp.float32
    cost = _kernel_path(world.only(PRIMITIVE_TYPES), spheres_traj.astype(dtype), tuple(batch), T, S, dt,
                        activation_distance, int(sweep_steps), bool(speed_metric), interpret,
                        config, table)
    if world.capacity.voxels:
        cost = cost + swept_world_collision_reference(world.only(("voxel",)), spheres_traj.astype(dtype), dt,
                                                      activation_distance, sweep_steps, speed_metric)
    return cost


def world_collision(world: World, spheres: jax.Array,
                    activation_distance=DEFAULT_ACTIVATION_DISTANCE, *, impl: str = "auto",
                    interpret: bool | None = None,
                    config: _config.KernelConfig | None = None, table=None) -> jax.Array:
    """Discrete sphere-vs-world collision cost per sphere.

    The function of `jaxmotion.costs.collision.world_collision_cost`: per sphere, the sum over
    valid obstacles of `smooth_penetration(r + eta - sdf, eta)`; zero for disabled spheres (r <= 0).
    The kernel is the swept kernel with one timestep.

    Args:
        world: unbatched World.
        spheres: (..., S, 4) sphere centres xyz and radii, world frame.
        activation_distance: eta (m).
        impl, interpret, config, table: as in `swept_world_collision`.

    Returns:
        (..., S) cost; differentiable in every input.
    """
    _check_world(world)
    spheres = jnp.asarray(spheres)
    if spheres.ndim < 2 or spheres.shape[-1] != 4:
        raise ValueError(f"spheres must have shape (..., S, 4), got {spheres.shape}")
    if _config.resolve_impl(impl) == "reference":
        return world_collision_reference(world, spheres, activation_distance)
    *batch, S, _ = spheres.shape
    dtype = spheres.dtype if jnp.issubdtype(spheres.dtype, jnp.floating) else jnp.float32
    cost = _kernel_path(world.only(PRIMITIVE_TYPES), spheres.astype(dtype)[..., None, :, :], tuple(batch), 1, S,
                        1.0, activation_distance, 0, False, interpret, config, table)[..., 0, :]
    if world.capacity.voxels:
        cost = cost + world_collision_reference(world.only(("voxel",)), spheres.astype(dtype), activation_distance)
    return cost


def _kernel_path(world, spheres_traj, batch, T, S, dt, activation_distance, sweep_steps,
                 speed_metric, interpret, config, table=None):
    dtype = spheres_traj.dtype
    B = int(np.prod(batch)) if batch else 1
    if B * T * S == 0:
        return jnp.zeros(spheres_traj.shape[:-1], dtype)
    cfg = config or _config.DEFAULT_CONFIG
    interp = _config.resolve_interpret(interpret)

    def reference(w, sph_flat, eta, dt_b):
        traj = sph_flat.reshape(batch + (T, S, 4))
        if T == 1 and sweep_steps == 0 and not speed_metric:
            return world_collision_reference(w, traj[..., 0, :, :], eta).reshape(-1)
        return swept_world_collision_reference(w, traj, dt_b.reshape(batch), eta, sweep_steps,
                                               speed_metric).reshape(-1)

    fn = _make_kernel_fn(T, S, sweep_steps, speed_metric, cfg, interp, reference)
    dt_b = jnp.broadcast_to(jnp.asarray(dt, dtype), batch).reshape(B)
    eta = jnp.asarray(activation_distance, dtype)
    cost = fn(world, spheres_traj.reshape(B * T * S, 4), eta, dt_b, table)
    return cost.reshape(batch + (T, S))
