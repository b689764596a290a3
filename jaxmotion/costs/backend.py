"""Which implementation the library's collision costs run: the Pallas kernels of
`jaxmotion_kernels` or the plain-jnp references of `jaxmotion.costs.collision`.

IK and trajectory optimisation call these with their config's `collision_impl` (static):
"reference" (jnp, everywhere), "kernel" (Pallas; interpret mode without a GPU) or "auto" (the
kernel on a GPU unless `JAXMOTION_KERNELS=0`, the reference elsewhere; see
`jaxmotion_kernels.config`). The kernels are imported lazily: `jaxmotion_kernels` builds on
`jaxmotion.costs`, so importing it here at module level would be circular.
"""

from __future__ import annotations

from jaxmotion.costs import collision as _ref

IMPLS = ("auto", "kernel", "reference")


def check_impl(impl: str) -> str:
    if impl not in IMPLS:
        raise ValueError(f"collision_impl must be one of {IMPLS}, got {impl!r}")
    return impl


def uses_kernel(impl: str) -> bool:
    """Whether `impl` resolves to the Pallas kernels here (see `jaxmotion_kernels.config`)."""
    if check_impl(impl) == "reference":
        return False
    from jaxmotion_kernels import config as kconfig

    return kconfig.resolve_impl(impl) == "kernel"


def world_table(world, impl: str = "reference"):
    """What a solver builds once outside its loop for `world_cost` / `swept_cost` / `world_distance`
    (their `table`): the kernels' obstacle table where `impl` resolves to the kernel
    (`prepare_table`), else None."""
    if world is None or not uses_kernel(impl):
        return None
    from jaxmotion_kernels.swept_collision import prepare_table

    return prepare_table(world)


def world_cost(world, spheres, activation_distance, impl: str = "reference", table=None):
    """Discrete world-collision cost (..., S) of spheres (..., S, 4); `table`: `world_table(world, impl)`."""
    if check_impl(impl) == "reference":
        return _ref.world_collision_cost(world, spheres, activation_distance)
    from jaxmotion_kernels.swept_collision import world_collision

    return world_collision(world, spheres, activation_distance, impl=impl, table=table)


def swept_cost(world, spheres_traj, dt, activation_distance, sweep_steps: int, speed_metric: bool = True,
               impl: str = "reference", table=None):
    """Swept world-collision cost (..., T, S) of sphere trajectories (..., T, S, 4); `table`: as in
    `world_cost`."""
    if check_impl(impl) == "reference":
        return _ref.swept_world_collision_cost(world, spheres_traj, dt, activation_distance,
                                               sweep_steps=sweep_steps, speed_metric=speed_metric)
    from jaxmotion_kernels.swept_collision import swept_world_collision

    return swept_world_collision(world, spheres_traj, dt, activation_distance, sweep_steps, speed_metric,
                                 impl=impl, table=table)


def uses_distance_kernel(impl: str) -> bool:
    """Whether `world_distance` runs its kernel for `impl` (`KernelConfig.world_distance`)."""
    from jaxmotion_kernels import config as kconfig

    return uses_kernel(impl) and kconfig.DEFAULT_CONFIG.world_distance


def world_distance(world, spheres, cap, impl: str = "auto", table=None):
    """min(cap, `sphere_world_distance`) (..., S) of spheres (..., S, 4): for validity checks, which ask
    only whether a distance is below a margin (`in_collision`: cap = margin). With "auto" / "kernel"
    the Pallas kernel runs where `jaxmotion_kernels.config.resolve_impl` says (on a GPU); `table`: as in
    `world_cost`."""
    from jaxmotion_kernels.world_distance import world_distance as kernel, world_distance_reference

    if not uses_distance_kernel(impl):
        return world_distance_reference(world, spheres, cap)
    return kernel(world, spheres, cap, impl=impl, table=table)


def self_cost(spheres, pairs, buffer, impl: str = "reference"):
    """Self-collision cost (...) of spheres (..., S, 4): the largest pair penetration."""
    if check_impl(impl) == "reference":
        return _ref.self_collision_cost(spheres, pairs, buffer)
    from jaxmotion_kernels.self_collision import self_collision

    return self_collision(spheres, pairs, buffer, impl=impl)


def self_distance(spheres, pairs, buffer, impl: str = "auto"):
    """Smallest signed self-collision distance (...) of spheres (..., S, 4) over the pairs, as
    `jaxmotion.costs.collision.self_collision_distance`: for validity checks (no gradient). With
    "auto" / "kernel" the gather kernel runs where `jaxmotion_kernels.self_collision_distance` says
    (on a GPU, batches up to `KernelConfig.self_gather_max_batch`, 16384 by default)."""
    if check_impl(impl) == "reference":
        return _ref.self_collision_distance(spheres, pairs, buffer)
    from jaxmotion_kernels.self_collision import self_collision_distance

    return self_collision_distance(spheres, pairs, buffer, impl=impl)
