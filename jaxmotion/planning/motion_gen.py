"""Motion generation: validate start -> collision-free IK -> seeds -> trajopt (+ dt re-opt) ->
interpolate -> validate, with attempts on fresh seeds. The whole pipeline, attempts included, is one
jittable function: `plan` works inside a user's `jax.jit` and under `jax.vmap`; `plan_batch` plans B
problems (different starts, goals and worlds of one capacity) in one call.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion import status as st
from jaxmotion._pytree import pytree_dataclass
from jaxmotion.costs.collision import self_collision_distance, sphere_world_distance
from jaxmotion.planning.ik import IKConfig, _solve_one
from jaxmotion.planning.trajopt import TrajOptConfig, linear_seed, optimize_trajectory, via_seed
from jaxmotion.robot.kinematics import forward_kinematics
from jaxmotion.robot.model import Robot
from jaxmotion.world.world import World, stack_worlds


@pytree_dataclass
class JointGoal:
    """A joint-space goal (..., dof)."""

    q: jax.Array


@pytree_dataclass
class GoalSet:
    """Several pose goals (..., G, 7) or (..., G, n_tools, 7): reaching any one succeeds."""

    poses: jax.Array


@dataclasses.dataclass(frozen=True)
class PlanConfig:
    """Motion-generation settings (frozen, hashable: a jit static argument)."""

    ik: IKConfig = IKConfig(num_seeds=32)
    trajopt: TrajOptConfig = TrajOptConfig()
    num_goal_seeds: int = 3  # IK solutions turned into straight-line trajopt seeds
    num_via_seeds: int = 1  # seeds through the retract configuration
    max_attempts: int = 3
    start_limit_tolerance: float = 1e-4  # rad a start may sit outside its limits (then clipped)
    # after this many failed attempts, seeds come from the geometric planner (-1: never)
    graph_seeds_after: int = -1


@pytree_dataclass
class MotionPlan:
    """Result of `plan` (leading batch axes for `plan_batch`).

    success: bool; status: int32 (jaxmotion.status); q, qd, qdd, qddd: (max_output_steps, dof) at
    `dt` (output dt), holding the final state after `length` samples; coarse: (T, dof) optimised
    waypoints at `coarse_dt`; motion_time: s; position_error: m; rotation_error: rad;
    joint_error: rad (joint goals); goal_q: (dof,) the IK solution aimed at; attempts: int32.
    """

    success: jax.Array
    status: jax.Array
    q: jax.Array
    qd: jax.Array
    qdd: jax.Array
    qddd: jax.Array
    dt: jax.Array
    length: jax.Array
    coarse: jax.Array
    coarse_dt: jax.Array
    motion_time: jax.Array
    position_error: jax.Array
    rotation_error: jax.Array
    joint_error: jax.Array
    goal_q: jax.Array
    ik_success: jax.Array
    attempts: jax.Array

    def trajectory(self) -> dict:
        """Host-side dict of the valid part of the output trajectory (numpy)."""
        n = int(self.length)
        return {k: np.asarray(getattr(self, k))[:n] for k in ("q", "qd", "qdd", "qddd")} | {
            "dt": float(self.dt), "t": np.arange(n) * float(self.dt)}


def _config_status(robot: Robot, world: Optional[World], q, limit_tolerance: float):
    """Status of a configuration as a start: finite, within limits (+ tolerance), collision-free."""
    finite = jnp.all(jnp.isfinite(q))
    in_limits = jnp.all((q >= robot.lower - limit_tolerance) & (q <= robot.upper + limit_tolerance))
    spheres = forward_kinematics(robot, jnp.where(finite, q, robot.retract)).spheres
    free = self_collision_distance(spheres, robot.self_collision_pairs, robot.self_collision_buffer) >= 0.0
    if world is not None:
        free &= jnp.all(sphere_world_distance(world, spheres) >= 0.0)
    code = jnp.where(~finite, st.INVALID_START, jnp.where(~in_limits, st.INVALID_START_LIMITS,
                                                          jnp.where(~free, st.INVALID_START_COLLISION, st.SUCCESS)))
    return code.astype(jnp.int32)


def _attempt(robot, world, start, goal_pose, goal_q, key, cfg: PlanConfig, joint_goal: bool):
    """One attempt: IK (pose goals) -> seeds -> trajopt. Returns (TrajOptResult, ik_ok, aimed goal q)."""
    k_ik, k_traj = jax.random.split(key)
    T = cfg.trajopt.horizon
    if joint_goal:
        ik_ok = _config_status(robot, world, goal_q, 1e-6) == st.SUCCESS
        targets = goal_q[None]
    else:
        q_all, ok, pe, re, g, status, best = _solve_one(robot, world, goal_pose, k_ik, jnp.zeros((0, robot.dof)),
                                                        start, cfg.ik)
        ik_ok = jnp.any(ok)
        # successful solutions closest to the start first
        dist = jnp.sum((q_all - start) ** 2, -1)
        order = jnp.argsort(jnp.where(ok, dist, 1e6 + pe))
        targets = q_all[order[:cfg.num_goal_seeds]]
    seeds = [jax.vmap(lambda q: linear_seed(start, q, T))(targets)]
    if cfg.num_via_seeds:
        vias = jnp.stack([robot.retract] + [0.5 * (robot.lower + robot.upper)] * (cfg.num_via_seeds - 1))
        seeds.append(jax.vmap(lambda v: via_seed(start, v, targets[0], T))(vias[:cfg.num_via_seeds]))
    seeds = jnp.concatenate(seeds, axis=0)
    res = optimize_trajectory(robot, world, start, seeds, goal_pose, targets[0], k_traj, cfg.trajopt, joint_goal)
    return res, ik_ok, targets[0]


def _plan_one(robot: Robot, world: Optional[World], start, goal_pose, goal_q, key, cfg: PlanConfig,
              joint_goal: bool) -> MotionPlan:
    start_code = _config_status(robot, world, start, cfg.start_limit_tolerance)
    start_c = jnp.clip(jnp.where(jnp.isfinite(start), start, robot.retract), robot.lower, robot.upper)
    goal_ok = jnp.all(jnp.isfinite(goal_q)) if joint_goal else jnp.all(jnp.isfinite(goal_pose))
    goal_pose = jnp.where(jnp.isfinite(goal_pose), goal_pose, 0.0).at[..., 3].add(
        jnp.where(goal_ok, 0.0, 1.0))
    goal_q = jnp.where(jnp.isfinite(goal_q), goal_q, robot.retract)

    attempt = lambda k: _attempt(robot, world, start_c, goal_pose, goal_q, k, cfg, joint_goal)  # noqa: E731
    shapes = jax.eval_shape(attempt, key)
    init = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    runnable = (start_code == st.SUCCESS) & goal_ok

    def cond(c):
        i, (res, _, _), _ = c
        return runnable & (i < cfg.max_attempts) & ~res.success

    def body(c):
        i, _, k = c
        k, sub = jax.random.split(k)
        return i + 1, attempt(sub), k

    n, (res, ik_ok, aimed), _ = jax.lax.while_loop(cond, body, (jnp.int32(0), init, key))
    status = jnp.where(~goal_ok, st.INVALID_GOAL,
                       jnp.where(start_code != st.SUCCESS, start_code,
                                 jnp.where(res.success, st.SUCCESS,
                                           jnp.where(~ik_ok, st.IK_FAIL, st.TRAJOPT_FAIL)))).astype(jnp.int32)
    success = res.success & (status == st.SUCCESS)
    q = jnp.where(n > 0, res.q, start_c)
    return MotionPlan(success=success, status=status, q=q, qd=res.qd, qdd=res.qdd, qddd=res.qddd,
                      dt=jnp.asarray(cfg.trajopt.output_dt, start.dtype), length=jnp.maximum(res.length, 1),
                      coarse=res.coarse, coarse_dt=res.dt, motion_time=res.motion_time,
                      position_error=res.position_error, rotation_error=res.rotation_error,
                      joint_error=res.joint_error, goal_q=aimed, ik_success=ik_ok, attempts=n)


def _plan_batch(robot, worlds, starts, goal_poses, goal_qs, keys, cfg: PlanConfig, joint_goal: bool,
                batched_world: bool):
    fn = lambda w, s, gp, gq, k: _plan_one(robot, w, s, gp, gq, k, cfg, joint_goal)  # noqa: E731
    return jax.vmap(fn, in_axes=(0 if batched_world else None, 0, 0, 0, 0))(worlds, starts, goal_poses, goal_qs, keys)


_plan_batch_jit = jax.jit(_plan_batch, static_argnames=("cfg", "joint_goal", "batched_world"))


def compile_count() -> int:
    """Compiled variants of the planning program so far (a jit cache-miss counter)."""
    return _plan_batch_jit._cache_size()


def _split_goal(robot: Robot, goal, batch_ndim_hint=None):
    """-> (goal_pose (B, G, n_tools, 7), goal_q (B, dof), joint_goal, batch shape)."""
    nt = robot.n_tools
    if isinstance(goal, JointGoal):
        gq = jnp.asarray(goal.q, jnp.float32)
        if gq.shape[-1:] != (robot.dof,):
            raise ValueError(f"JointGoal.q must have shape (..., {robot.dof}), got {gq.shape}")
        batch = gq.shape[:-1]
        B = int(np.prod(batch)) if batch else 1
        gp = jnp.broadcast_to(jnp.array([0, 0, 0, 1, 0, 0, 0], jnp.float32), (B, 1, nt, 7))
        return gp, gq.reshape(B, robot.dof), True, batch
    is_set = isinstance(goal, GoalSet)
    g = jnp.asarray(goal.poses if is_set else goal, jnp.float32)
    tool = (7,) if nt == 1 else (nt, 7)
    core = len(tool) + int(is_set)
    if g.ndim < core or g.shape[g.ndim - len(tool):] != tool:
        raise ValueError(f"pose goal must have shape (..., {'G, ' if is_set else ''}{'' if nt == 1 else f'{nt}, '}7) "
                         f"for {robot.name!r}, got {g.shape}; use JointGoal(q) for a joint-space goal")
    batch = g.shape[:g.ndim - core]
    B = int(np.prod(batch)) if batch else 1
    G = g.shape[len(batch)] if is_set else 1
    return g.reshape(B, G, nt, 7), jnp.broadcast_to(jnp.zeros(robot.dof, jnp.float32), (B, robot.dof)), False, batch


def plan_batch(robot: Robot, world, start, goal, config: PlanConfig = PlanConfig(), key=None) -> MotionPlan:
    """Plan B problems in one call.

    Args:
        robot: Robot.
        world: one World shared by all problems, a batched World (leading axis B, e.g. from
            `stack_worlds`), a list of Worlds of one capacity, or None.
        start: (B, dof) start configurations.
        goal: poses (B, 7) / (B, n_tools, 7), a `GoalSet` (B, G, ...), or a `JointGoal` (B, dof).
        config: PlanConfig (static).
        key: PRNG key; problem b uses fold_in(key, b).
    Returns:
        MotionPlan with leading axis B.
    """
    start = jnp.asarray(start, jnp.float32)
    robot.check_q(start)
    gp, gq, joint_goal, batch = _split_goal(robot, goal)
    B = start.reshape(-1, robot.dof).shape[0]
    if gp.shape[0] != B:
        raise ValueError(f"start has {B} problems but goal has {gp.shape[0]}")
    if isinstance(world, (list, tuple)):
        world = stack_worlds(world)
    batched_world = world is not None and world.cuboid_pose.ndim == 3
    key = jax.random.PRNGKey(0) if key is None else key
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(B))
    return _plan_batch_jit(robot, world, start.reshape(B, robot.dof), gp, gq, keys, config, joint_goal,
                           batched_world)


def plan(robot: Robot, world: Optional[World], start, goal, config: PlanConfig = PlanConfig(),
         key=None) -> MotionPlan:
    """Plan one collision-free, minimum-jerk motion from `start` (dof,) to `goal`.

    `goal` is a pose (7,) / (n_tools, 7) [x, y, z, qw, qx, qy, qz] for the tool frame(s), a
    `GoalSet` (G, ...), or a `JointGoal` (dof,). Works inside `jax.jit` and under `jax.vmap`.

    >>> import jaxmotion as jm
    >>> robot = jm.load_robot("franka_panda")
    >>> world = jm.load_scene("franka_table")
    >>> result = jm.plan(robot, world, robot.retract, jnp.array([0.45, 0.2, 0.4, 0, 1, 0, 0]))  # doctest: +SKIP
    """
    start = jnp.asarray(start, jnp.float32)
    if start.shape != (robot.dof,):
        raise ValueError(f"start must have shape ({robot.dof},), got {start.shape}; use plan_batch for batches")
    if isinstance(goal, JointGoal):
        goal = JointGoal(jnp.asarray(goal.q)[None])
    elif isinstance(goal, GoalSet):
        goal = GoalSet(jnp.asarray(goal.poses)[None])
    else:
        goal = jnp.asarray(goal)[None]
    res = plan_batch(robot, world, start[None], goal, config, key)
    return jax.tree_util.tree_map(lambda a: a[0], res)
