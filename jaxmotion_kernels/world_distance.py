"""Sphere-vs-world signed distance, clipped at a cap: the validity checks' hot loop (Pallas, Triton
backend), with a plain-jnp reference and a `custom_vjp`.

The function is `min(cap, jaxmotion.costs.collision.sphere_world_distance(world, spheres))` per sphere:
the distance of the sphere's surface to the nearest valid obstacle, negative inside, but never above
`cap`. `in_collision` asks only whether some distance is below its margin, so with cap = margin the
clipped distance answers exactly that, and obstacles that cannot bring a sphere below the cap need no
exact SDF: the planner's edge checks (thousands of configurations x 61 spheres per call) spent 63-129 us
per call in XLA's fusion of the reference on an H200 (`bench/results/kernel_profile_graph_s38.md`).

Kernel structure: the obstacle table and lane layout of `swept_collision` (one lane per sphere, `block`
lanes per program, a `fori_loop` per primitive type reading each table row as scalars). An obstacle
inside its bounding ball (centre c, radius b) is at least |x - c| - b - r from a sphere (x, r), so the
exact SDF runs only where that bound is below the lane's running minimum (which starts at the cap);
when no lane of the block passes, a uniform branch skips the obstacle. The skip is exact.

Gradient: the distance is piecewise smooth; the VJP is the reference's (autodiff through
`sphere_world_distance`), evaluated at the primal inputs.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from jaxmotion.costs import collision as _costs
from jaxmotion.geometry import sdf as _sdf
from jaxmotion.world.world import PRIMITIVE_TYPES, World
from jaxmotion_kernels import config as _config
from jaxmotion_kernels.swept_collision import (_SKIP_SLACK, _check_world, _row_local, _when_any, obstacle_table,
                                               table_layout)

_SDF = {"cuboid": _sdf.box_sdf, "cylinder": _sdf.cylinder_sdf, "capsule": _sdf.capsule_sdf, "sphere": _sdf.sphere_sdf}


def world_distance_reference(world: World, spheres: jax.Array, cap) -> jax.Array:
    """min(cap, signed distance of each sphere's surface to the nearest valid obstacle): (..., S)."""
    d = _costs.sphere_world_distance(world, spheres)
    return jnp.minimum(d, jnp.asarray(cap, d.dtype))


def _distance_kernel(sph_ref, tab_ref, cap_ref, out_ref, *, n_total: int, layout, block: int, skip_far: bool):
    """One program: `block` spheres against every obstacle of the table."""
    dtype = sph_ref.dtype
    n = pl.program_id(0) * block + jnp.arange(block)
    in_range = n < n_total
    n_safe = jnp.minimum(n, n_total - 1)
    x, y, z, r = (pltriton.load(sph_ref.at[n_safe, jnp.int32(c)], mask=in_range, other=0.0) for c in range(4))
    cap = cap_ref[0]
    active = in_range & (r > 0)

    def obstacle(kind, row, dmin):
        cx, cy, cz, bound = (tab_ref[row, k] for k in range(4))
        ex, ey, ez = x - cx, y - cy, z - cz
        # the obstacle can lower the minimum only within bound + r + dmin of its centre (none when
        # that is negative: it is never deeper than -bound inside)
        lim = (bound + r + dmin) * (1.0 + _SKIP_SLACK) + _SKIP_SLACK * 1e-2
        near = active & (bound >= 0.0) & (lim > 0.0) & (ex * ex + ey * ey + ez * ez <= lim * lim)

        def hit(dmin):
            _, params, local = _row_local(tab_ref, row, kind, x, y, z)
            return jnp.where(near, jnp.minimum(dmin, _SDF[kind](*local, *params) - r), dmin)

        return _when_any(near, hit, dmin, skip_far)

    dmin = jnp.full((block,), cap, dtype)
    for kind, start, count in layout:
        dmin = lax.fori_loop(0, count, functools.partial(
            lambda k, a, kind, start: obstacle(kind, start + k, a), kind=kind, start=start), dmin)
    # disabled spheres: the reference's FAR_DISTANCE, clipped
    out = jnp.where(r > 0, dmin, jnp.minimum(jnp.asarray(_costs.FAR_DISTANCE, dtype), cap))
    pltriton.store(out_ref.at[pl.ds(pl.program_id(0) * block, block)], out.astype(dtype), mask=in_range)


def _launch(spheres, table, cap, *, layout, cfg: _config.KernelConfig, interpret: bool):
    """spheres (N, 4) -> clipped distances (N,)."""
    N = spheres.shape[0]
    block = cfg.world_block_for(N)
    kernel = functools.partial(_distance_kernel, n_total=N, layout=layout, block=block, skip_far=cfg.world_skip_far)
    return pl.pallas_call(
        kernel, out_shape=jax.ShapeDtypeStruct((N,), spheres.dtype), grid=(pl.cdiv(N, block),), interpret=interpret,
        compiler_params=_config.compiler_params(num_warps=min(cfg.world_num_warps, max(1, block // 32))),
        name="jaxmotion_world_distance",
    )(spheres, table, jnp.reshape(cap, (1,)).astype(spheres.dtype))


@functools.lru_cache(maxsize=None)
def _make_kernel_fn(cfg: _config.KernelConfig, interpret: bool):
    """custom_vjp function (world, spheres (N, 4), cap (), table or None) -> (N,)."""

    def run(world, spheres, cap, table):
        if table is None:
            table, layout = obstacle_table(world, spheres.dtype)
        else:
            table, layout = table.astype(spheres.dtype), table_layout(world)
        return _launch(spheres, table, cap, layout=layout, cfg=cfg, interpret=interpret)

    @jax.custom_vjp
    def fn(world, spheres, cap, table):
        return run(world, spheres, cap, table)

    def fwd(world, spheres, cap, table):
        return run(world, spheres, cap, table), (world, spheres, cap)

    def bwd(res, g):
        world, spheres, cap = res
        _, vjp = jax.vjp(world_distance_reference, world, spheres.reshape(-1, 1, 4), cap)
        d_world, d_spheres, d_cap = vjp(g.reshape(-1, 1))
        return d_world, d_spheres.reshape(spheres.shape), d_cap, None

    fn.defvjp(fwd, bwd)
    return fn


def world_distance(world: World, spheres: jax.Array, cap, *, impl: str = "auto", interpret: bool | None = None,
                   config: _config.KernelConfig | None = None, table=None) -> jax.Array:
    """Per sphere, min(cap, signed distance of its surface to the nearest valid obstacle).

    Args:
        world: unbatched World (vmap over stacked worlds).
        spheres: (..., S, 4) sphere centres xyz and radii, world frame; disabled spheres (r <= 0) get
            min(cap, FAR_DISTANCE), as in `sphere_world_distance`.
        cap: () the largest distance reported (m); obstacles that cannot bring a sphere below it are
            skipped exactly.
        impl: "auto" | "kernel" | "reference" (see `jaxmotion_kernels.config`).
        interpret: Pallas interpret mode; None = only when not on a GPU.
        config: block sizes (`KernelConfig`).
        table: optional `swept_collision.prepare_table(world)`, built once outside a loop.

    Returns:
        (..., S) distances; differentiable (the reference's gradient).
    """
    _check_world(world)
    spheres = jnp.asarray(spheres)
    if spheres.ndim < 2 or spheres.shape[-1] != 4:
        raise ValueError(f"spheres must have shape (..., S, 4), got {spheres.shape}")
    if _config.resolve_impl(impl) == "reference":
        return world_distance_reference(world, spheres, cap)
    dtype = spheres.dtype if jnp.issubdtype(spheres.dtype, jnp.floating) else jnp.float32
    spheres = spheres.astype(dtype)
    cap = jnp.asarray(cap, dtype)
    prims = world.only(PRIMITIVE_TYPES)
    n = int(np.prod(spheres.shape[:-1]))
    if n == 0 or not table_layout(prims):  # nothing to launch: no spheres, or no primitive slots
        return world_distance_reference(world, spheres, cap)
    fn = _make_kernel_fn(config or _config.DEFAULT_CONFIG, _config.resolve_interpret(interpret))
    d = fn(prims, spheres.reshape(n, 4), cap, table).reshape(spheres.shape[:-1])
    if world.capacity.voxels:  # grids are not in the kernel: the reference's share, clipped alike
        d = jnp.minimum(d, world_distance_reference(world.only(("voxel",)), spheres, cap))
    return d
