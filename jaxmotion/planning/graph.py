"""Parallel geometric planner for a robot in a world: `plan_path`, `plan_path_batch`, seeds.

The planner itself (`graph_core`) is generic over a validity function; here that function is
jaxmotion's own collision check, `jaxmotion.costs.collision.in_collision` (robot spheres against
the World's obstacles, plus self-collision), so the graph planner, trajectory optimisation and
validation all agree on what "collision-free" means. Joint limits are the robot's `lower` /
`upper`, the via configuration of the heuristics is `robot.retract`.

Paths are geometric (c-space polylines, no timing). Motion generation turns them into
trajectory-optimisation seeds with `path_seeds` (arc-length resampling to the trajopt horizon).

Example:
    >>> robot = jaxmotion.load_robot("franka_panda")
    >>> world = World.from_obstacles(problem["obstacles"])
    >>> res = plan_path(robot, world, start, goal_q, GraphPlannerConfig(), jax.random.PRNGKey(0))
    >>> res.waypoints[: int(res.n_waypoints)]  # (n, 7) collision-free at config.resolution
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion._host import device_leaves
from jaxmotion.costs.backend import uses_distance_kernel, world_table
from jaxmotion.costs.collision import in_collision
from jaxmotion.planning.graph_batch import plan_batch_core
from jaxmotion.planning.graph_core import GraphPlannerConfig, GraphResult, plan_path_core
from jaxmotion.planning.graph_steer import resample_path


def collision_free_fn(robot, world, margin=0.0, self_collision: bool = True):
    """valid_fn(q (M, dof)) -> (M,) bool: no world or self collision with clearance `margin` (m).
    The obstacles' local frames (or the kernel's obstacle table) are computed here, once, not in every
    loop trip that checks."""
    table = world_table(world, "auto") if uses_distance_kernel("auto") else None
    frames = None if table is not None else world.local_transforms()

    def valid(q):
        return ~in_collision(robot, world, q, margin, self_collision, frames, table=table)
    return valid


@functools.partial(jax.jit, static_argnames=("self_collision",))
def _plan_path(robot, world, start, goal, config, key, goal_mask, margin, self_collision):
    return plan_path_core(collision_free_fn(robot, world, margin, self_collision), robot.lower,
                          robot.upper, start, goal, robot.retract, config, key, goal_mask)


@functools.partial(jax.jit, static_argnames=("self_collision", "lanes", "world_batched"))
def _plan_path_batch(robot, world, start, goal, config, key, goal_mask, margin, self_collision,
                     lanes, world_batched):
    keys = jax.random.split(key, start.shape[0])
    return plan_batch_core(lambda w, q: ~in_collision(robot, w, q, margin, self_collision), world,
                           world_batched, robot.lower, robot.upper, start, goal, robot.retract,
                           config, keys, goal_mask, lanes)


def _margin(margin):
    # a Python number: one cached float32 device scalar (no host-to-device copy per call), the
    # argument that jnp.float32(margin) gave; anything else (traced, an array) as before
    if isinstance(margin, (int, float)):
        m = device_leaves(float(margin), jnp.float32)  # the float itself under a caller's trace
        if isinstance(m, jax.Array):
            return m
    return jnp.float32(margin)


def _check_shapes(robot, start, goal, batched: bool):
    dof = robot.dof
    s, g = np.shape(start), np.shape(goal)
    lead = 1 if batched else 0
    if len(s) != lead + 1 or s[-1] != dof:
        want = "(B, dof)" if batched else "(dof,)"
        raise ValueError(f"start must have shape {want} with dof={dof}, got {s}")
    if len(g) not in (lead + 1, lead + 2) or g[-1] != dof or (batched and g[0] != s[0]):
        want = "(B, dof) or (B, G, dof)" if batched else "(dof,) or (G, dof)"
        raise ValueError(f"goal_q must have shape {want} with dof={dof}, got {g} (start {s})")


def plan_path(robot, world, start, goal_q, config: GraphPlannerConfig | None = None, key=None,
              goal_mask=None, margin: float = 0.0, self_collision: bool = True) -> GraphResult:
    """Plan a collision-free joint-space path for `robot` in `world` (one query, one XLA program).

    Args:
      robot: jaxmotion Robot.
      world: an unbatched World.
      start: (dof,) joint positions.
      goal_q: (dof,) goal joint positions, or a goal set (G, dof): success when any is reached,
        `GraphResult.goal_index` says which.
      config: GraphPlannerConfig (default settings when None).
      key: PRNG key (PRNGKey(0) when None).
      goal_mask: optional (G,) bool, goals of the set to use.
      margin: clearance (m) required from obstacles and between self-collision spheres.
      self_collision: check self-collision pairs too.

    Returns:
      GraphResult: success, status, waypoints (max_waypoints, dof) padded with the last one,
      n_waypoints, length (c-space), graph_length, goal_index, rounds, n_nodes.
    """
    _check_shapes(robot, start, goal_q, batched=False)
    config = GraphPlannerConfig() if config is None else config
    key = jax.random.PRNGKey(0) if key is None else key
    gm = None if goal_mask is None else jnp.asarray(goal_mask, bool)
    return _plan_path(robot, world, jnp.asarray(start, jnp.float32), jnp.asarray(goal_q, jnp.float32),
                      device_leaves(config), key, gm, _margin(margin), self_collision)


def plan_path_batch(robot, world, start, goal_q, config: GraphPlannerConfig | None = None,
                    key=None, goal_mask=None, margin: float = 0.0, self_collision: bool = True,
                    lanes: int | None = None) -> GraphResult:
    """Plan B queries in one call: start (B, dof) to goal_q (B, dof) or goal sets (B, G, dof).

    `world` is one World shared by all queries, or a batched World (leading axis B, e.g. from
    `jaxmotion.world.stack_worlds`) with one world per query. `lanes` (static) is how many
    unfinished queries advance per planning iteration (a work queue, see `graph_batch`); None
    advances all of them together (plain vmap).

    Returns:
      GraphResult with a leading axis B on every field.
    """
    _check_shapes(robot, start, goal_q, batched=True)
    config = GraphPlannerConfig() if config is None else config
    key = jax.random.PRNGKey(0) if key is None else key
    n = np.shape(start)[0]
    world_batched = np.ndim(world.cuboid_mask) == 2
    if world_batched and np.shape(world.cuboid_mask)[0] != n:
        raise ValueError(f"batched world has {np.shape(world.cuboid_mask)[0]} worlds for {n} queries")
    gm = None if goal_mask is None else jnp.asarray(goal_mask, bool)
    return _plan_path_batch(robot, world, jnp.asarray(start, jnp.float32),
                            jnp.asarray(goal_q, jnp.float32), device_leaves(config), key, gm,
                            _margin(margin), self_collision, lanes, world_batched)


def path_seeds(result: GraphResult, horizon: int) -> jax.Array:
    """Trajectory seeds from graph paths: (..., horizon, dof), evenly spaced in c-space arc length.

    Works on single or batched results; a failed query gives its straight start -> goal line.
    """
    wp, n = result.waypoints, result.n_waypoints
    lead = n.shape
    flat = jax.vmap(lambda w, k: resample_path(w, k, horizon))(
        wp.reshape((-1,) + wp.shape[-2:]), n.reshape(-1))
    return flat.reshape(lead + (horizon, wp.shape[-1]))


__all__ = ["plan_path", "plan_path_batch", "path_seeds", "collision_free_fn"]
