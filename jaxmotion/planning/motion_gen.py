"""Motion generation: validate start -> collision-free IK -> seeds -> trajopt (+ dt re-opt) ->
interpolate -> validate (spheres; and, given the robot's `CollisionMeshes`, the meshes on a 1 ms grid),
with attempts on fresh seeds. The whole pipeline, attempts included, is one
jittable function: `plan` works inside a user's `jax.jit` and under `jax.vmap`; `plan_batch` plans B
problems (different starts, goals and worlds of one capacity) in one call.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion import status as st
from jaxmotion._host import array_module, is_traced
from jaxmotion._pytree import pytree_dataclass
from jaxmotion.costs.backend import self_distance
from jaxmotion.costs.collision import sphere_world_distance
from jaxmotion.costs.mesh_collision import (DEFAULT_BLOCK, DEFAULT_CHUNK, DEFAULT_MARGIN, mesh_world_collision,
                                            trajectory_mesh_collision)
from jaxmotion.planning.graph import collision_free_fn, path_seeds
from jaxmotion.planning.graph_core import GraphPlannerConfig, plan_path_core
from jaxmotion.planning.ik import IKConfig, _solve_one
from jaxmotion.planning.trajopt import (TrajOptConfig, TrajOptResult, check_horizon, finish_stages,
                                       linear_seed, optimize_trajectory, prepare_seeds, trajopt_stage, via_seed)
from jaxmotion.robot.kinematics import check_config_layout, fk_layout_scope, layout_for_batch, sphere_positions
from jaxmotion.robot.meshes import CollisionMeshes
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


# MotionPlan.seed_source: which kind of seed the chosen trajectory was optimised from
SEED_LINE = 0  # straight joint-space line to an IK solution (or the joint goal)
SEED_VIA = 1  # piecewise line through the retract (or mid-range) configuration
SEED_GRAPH = 2  # path of the geometric planner, resampled to the horizon
SEED_SOURCES = ("line", "via", "graph")


@dataclasses.dataclass(frozen=True)
class PlanConfig:
    """Motion-generation settings (frozen, hashable: a jit static argument).

    Geometric-planner seeds: with `graph_seeds_after = k >= 0` every attempt has one more trajopt
    seed, the geometric planner's path (`planning.graph`, `graph` settings) from the start to the
    attempt's IK solutions (a goal set; or to the joint goal), used from attempt k on (k = 0: every
    attempt); before that, and when the planner finds no path, that slot holds a straight line to
    the best target. The planner runs inside the one jitted program. Its cost: a planner query per
    attempt, and because the attempt index is data (and a `cond` under `vmap`, as in `plan_batch`,
    computes both branches) attempts before k still run it with every goal masked out, which stops
    it after its start / goal checks. With k = -1 none of it is compiled.
    """

    # 128 LM seeds, the 32 nearest the goal on to the collision phase (IKConfig.lm_seeds): on 50
    # MotionBenchMaker goals with their worlds the collision-free seeds of 32 per goal rose from a
    # median of 11 to 32, the minimum from 1 to 4 (bench/results/ik_active_set_cpu.md): more distinct
    # trajopt targets per attempt. The IK collision phase runs on all 32 (collision_seeds=0, not
    # IKConfig's 4): on the 7 hard problems of bench/results/motion_gen_cpu_ikcs{0,8}.md (CPU) 8 needed
    # a second attempt on one of them and no less plan time (trajopt, not IK, is most of a plan)
    # The collision phase is skipped when 8 of the 32 seeds already succeed after the LM pose phase
    # (IKConfig.collision_skip_at; always run in retries that ask for clearance): that holds for 96% of
    # the first 10 MotionBenchMaker problems per scene (bench/results/ik_skip_rate_cpu.md), where the
    # phase's 50 L-BFGS iterations were 1551 of the 11.1k kernel launches of a plan on the H200
    # (motion_gen_latency_pose_head_launches_pose.md). Same successes and attempts on the 7 hard and the
    # first 4 problems per scene (CPU, bench/results/motion_gen_cpu_ikskip8.md); first on a GPU, with
    # other changes, in motion_gen_latency_pose_4a21.md (H200)
    ik: IKConfig = IKConfig(num_seeds=32, lm_seeds=128, collision_seeds=0, collision_skip_at=8)
    # the trajectory's collision cost starts no farther from obstacles than IK's (1 cm): with
    # TrajOptConfig's 2.5 cm the held terminal state was pushed off IK goals in tight spots (the
    # MotionBenchMaker bookshelf goal has 1.03 cm clearance: TRAJOPT_FAIL at 3.4 cm, now reached)
    # the re-optimisation stages (1 and 2) run 25 L-BFGS iterations, not stage 0's 40: on an H100,
    # 105 MotionBenchMaker pose goals one per call, 8 configs side by side, median 24.34 ms against
    # 26.68 / 27.73 ms for two runs of 40 (p98 38.66 against 47.66 / 50.61 ms), 104/104 valid solved
    # either way, motion time 1.684 against 1.659 s (bench/results/mg_s40_refine25.md, mg_s40_base_*.md)
    trajopt: TrajOptConfig = TrajOptConfig(activation_distance=0.01, refine_iterations=25)
    num_goal_seeds: int = 3  # IK solutions turned into straight-line trajopt seeds
    num_via_seeds: int = 1  # seeds through the retract configuration
    max_attempts: int = 3
    start_limit_tolerance: float = 1e-4  # rad a start may sit outside its limits (then clipped)
    # from this attempt on (0-based), one seed comes from the geometric planner (-1: never). From the
    # first attempt by default: straight and retract seeds that start through an obstacle (a goal
    # under a table, a reach into a shelf) stay stuck in it, while the planner's path goes around.
    # With the planner from the second attempt (1, the default until 2026-12-23), on 11
    # MotionBenchMaker problems that needed a retry the first attempt solved 1 and 8 with it from the
    # first (the 3 left: MESH_COLLISION); the 7 hard problems took 1.14 attempts in mean against
    # 1.57, all validated either way (CPU, bench/results/motion_gen_cpu_graph0.md). (With 1 the first
    # attempt's planner slot holds a straight line to the first IK target, a copy of the first seed.)
    graph_seeds_after: int = 0
    # the planner is the way out where trajopt from straight seeds is stuck (a reach through the
    # MotionBenchMaker cage's slots), so it gets six more rounds than plan_path's default, at the
    # 10th round's shapes: on 119 cage and table_under_pick joint goals (CPU) 116 solved against
    # 110, each query 41% slower in median (bench/results/graph_variants_cpu.md)
    graph: GraphPlannerConfig = GraphPlannerConfig(rounds=16, growth_rounds=10)
    # the mesh check (when `plan` is given the robot's CollisionMeshes): the output trajectory
    # re-interpolated every `mesh_fine_dt` s (the grid jaxmotion.validate checks), obstacles grown by
    # `mesh_margin` m; a plan whose meshes touch the world fails the attempt (MESH_COLLISION) and the
    # next attempt runs; IK solutions whose meshes touch the world are not aimed at (`_ik_targets`).
    # `mesh_chunk`: narrow-phase pairs per step, `mesh_block`: trajectory samples per FK + broad-phase
    # step (memory vs loop trips; each trip of those loops waits on the host on a GPU)
    mesh_fine_dt: float = 1e-3
    mesh_margin: float = DEFAULT_MARGIN
    mesh_chunk: int = DEFAULT_CHUNK
    mesh_block: int = DEFAULT_BLOCK
    # plan_batch of B >= retry_min_batch problems (outside jit): attempt 1 for all of them, then the
    # failed ones gathered into calls of ceil(B * retry_fraction) problems for the remaining attempts.
    # Under vmap a while loop runs every problem until the slowest is done, so a batch with a few hard
    # problems would pay max_attempts for all. 0: one vmapped loop (also what plan_batch does under
    # jit). Host-side only, so left out of the hash: changing them reuses the compiled programs
    retry_fraction: float = dataclasses.field(default=0.25, compare=False)
    retry_min_batch: int = dataclasses.field(default=32, compare=False)
    # the FK layout of every FK call in the program (`robot.kinematics`): "auto" is `layout_for_batch`'s
    # choice by backend and problems per call (the Pallas kernel for a few on a GPU); or one of LAYOUTS.
    # JAXMOTION_FK_LAYOUT overrides it
    fk_layout: str = "auto"
    # after an attempt whose meshes touched the world (the mesh check), the IK and trajectory
    # world-collision costs of the next attempts keep this much more clearance (m) for the spheres of
    # the links whose meshes touched (accumulated over attempts; the feasibility and mesh checks are
    # unchanged): where the spheres under-cover a mesh (panda_link5) the retry stays farther from the
    # obstacle with that link only (the links touching in rejected IK solutions count too). 0: off.
    # The earlier form, every sphere grown from the second attempt on, solved one of 4 MotionBenchMaker
    # mesh failures at 0.02 and lost a problem whose retry was not about meshes (bench/results/
    # motion_gen_cpu_retry_clear2.md); per link, with the mesh-checked IK targets, 0.02 solved that mesh
    # failure (693) and kept the other problem (320) (bench/results/motion_gen_cpu_meshik.md)
    retry_clearance: float = 0.02

    def __post_init__(self):
        check_config_layout(self.fk_layout, "PlanConfig")
        if not self.retry_clearance >= 0:
            raise ValueError(f"retry_clearance must be >= 0 (m), got {self.retry_clearance!r}")
        for name in ("mesh_chunk", "mesh_block"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"PlanConfig.{name} must be a positive int, got {v!r}")


@pytree_dataclass
class MotionPlan:
    """Result of `plan` (leading batch axes for `plan_batch`).

    success: bool; status: int32 (jaxmotion.status); q, qd, qdd, qddd: (max_output_steps, dof) at
    `dt` (output dt), holding the final state after `length` samples; coarse: (T, dof) optimised
    waypoints at `coarse_dt`; motion_time: s; position_error: m; rotation_error: rad;
    joint_error: rad (joint goals); goal_q: (dof,) the IK solution aimed at; attempts: int32;
    seed_source: int32, the kind of seed the chosen trajectory came from (SEED_LINE, SEED_VIA,
    SEED_GRAPH; names in SEED_SOURCES); graph_success: bool, the last attempt's geometric planner
    found a path (False when it did not run).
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
    seed_source: jax.Array
    graph_success: jax.Array

    def trajectory(self) -> dict:
        """Host-side dict of the valid part of the output trajectory (numpy)."""
        n = int(self.length)
        return {k: np.asarray(getattr(self, k))[:n] for k in ("q", "qd", "qdd", "qddd")} | {
            "dt": float(self.dt), "t": np.arange(n) * float(self.dt)}


def _config_status(robot: Robot, world: Optional[World], q, limit_tolerance: float):
    """Status of a configuration as a start: finite, within limits (+ tolerance), collision-free."""
    finite = jnp.all(jnp.isfinite(q))
    in_limits = jnp.all((q >= robot.lower - limit_tolerance) & (q <= robot.upper + limit_tolerance))
    spheres = sphere_positions(robot, jnp.where(finite, q, robot.retract))
    free = self_distance(spheres, robot.self_collision_pairs, robot.self_collision_buffer) >= 0.0
    if world is not None:
        free &= jnp.all(sphere_world_distance(world, spheres) >= 0.0)
    code = jnp.where(~finite, st.INVALID_START, jnp.where(~in_limits, st.INVALID_START_LIMITS,
                                                          jnp.where(~free, st.INVALID_START_COLLISION, st.SUCCESS)))
    return code.astype(jnp.int32)


def _prepare(robot: Robot, world, start, goal_pose, goal_q, cfg: PlanConfig, joint_goal: bool, meshes=None):
    """Start validation and input sanitising: (start code, clipped start, goal ok, goal pose, goal q).
    With `meshes`, a start whose meshes touch the world is INVALID_START_COLLISION too (every
    trajectory from it would fail the mesh check)."""
    start_code = _config_status(robot, world, start, cfg.start_limit_tolerance)
    start_c = jnp.clip(jnp.where(jnp.isfinite(start), start, robot.retract), robot.lower, robot.upper)
    if meshes is not None and world is not None:
        hit = mesh_world_collision(meshes, robot, world, start_c[None], cfg.mesh_margin, cfg.mesh_chunk)[0]
        start_code = jnp.where((start_code == st.SUCCESS) & hit, st.INVALID_START_COLLISION, start_code)
    goal_ok = jnp.all(jnp.isfinite(goal_q)) if joint_goal else jnp.all(jnp.isfinite(goal_pose))
    goal_pose = jnp.where(jnp.isfinite(goal_pose), goal_pose, 0.0).at[..., 3].add(
        jnp.where(goal_ok, 0.0, 1.0))
    goal_q = jnp.where(jnp.isfinite(goal_q), goal_q, robot.retract)
    return start_code, start_c, goal_ok, goal_pose, goal_q


def _ik_targets(robot, world, start, goal_pose, goal_q, k_ik, cfg: PlanConfig, joint_goal: bool, meshes=None,
               clearance=0.0):
    """IK stage: (targets (K, dof) best first, target_ok (K,), ik_ok (), mesh_blocked (), parts hit (P,)).

    With `meshes` (and a world), a solution whose meshes touch the world is not a success: every
    trajectory held at it fails the mesh check, so all attempts would end in MESH_COLLISION (3 of the
    4 MotionBenchMaker mesh failures on the H200 aimed at such IK solutions in every attempt, where
    the spheres under-cover panda_link5; on the CPU 2 of those 3 then succeeded). mesh_blocked: IK had
    sphere-model solutions, all touching; parts hit: the mesh parts that touched in the solutions
    rejected so (P = 0 without meshes). `clearance`: of IK's world cost (`_sphere_clearance`)."""
    no_block, parts = jnp.zeros((), bool), _no_parts(meshes, world)
    if joint_goal:
        ik_ok = _config_status(robot, world, goal_q, 1e-6) == st.SUCCESS
        return goal_q[None], ik_ok[None], ik_ok, no_block, parts
    q_all, ok, pe, re, g, status, best = _solve_one(robot, world, goal_pose, k_ik, jnp.zeros((0, robot.dof)),
                                                    start, cfg.ik, clearance)
    mesh_blocked = no_block
    if meshes is not None and world is not None:
        hit, parts = mesh_world_collision(meshes, robot, world, q_all, cfg.mesh_margin, cfg.mesh_chunk, valid=ok,
                                          per_part=True)
        mesh_blocked = jnp.any(ok) & ~jnp.any(ok & ~hit)
        ok = ok & ~hit
    # successful solutions closest to the start first
    dist = jnp.sum((q_all - start) ** 2, -1)
    order = jnp.argsort(jnp.where(ok, dist, 1e6 + pe))[:cfg.num_goal_seeds]
    return q_all[order], ok[order], jnp.any(ok), mesh_blocked, parts


def _valid_fn(robot: Robot, world: Optional[World]):
    if world is not None:
        return collision_free_fn(robot, world)

    def valid(q):  # no world: self-collision only
        spheres = sphere_positions(robot, q)
        return self_distance(spheres, robot.self_collision_pairs, robot.self_collision_buffer) >= 0.0
    return valid


def _seed_layout(cfg: PlanConfig):
    """Seed kinds in the order `_seeds` stacks them (static)."""
    src = [SEED_LINE] * cfg.num_goal_seeds + [SEED_VIA] * cfg.num_via_seeds
    return src + ([SEED_GRAPH] if cfg.graph_seeds_after >= 0 else [])


def _seeds(robot, world, start, targets, target_ok, attempt, k_graph, cfg: PlanConfig):
    """Seeding stage: (seeds (N, T, dof), graph path found ())."""
    T = cfg.trajopt.horizon
    seeds = [jax.vmap(lambda q: linear_seed(start, q, T))(targets)]
    if cfg.num_via_seeds:
        vias = jnp.stack([robot.retract] + [0.5 * (robot.lower + robot.upper)] * (cfg.num_via_seeds - 1))
        seeds.append(jax.vmap(lambda v: via_seed(start, v, targets[0], T))(vias[:cfg.num_via_seeds]))
    graph_ok = jnp.asarray(False)
    if cfg.graph_seeds_after >= 0:
        active = attempt >= cfg.graph_seeds_after
        g = plan_path_core(_valid_fn(robot, world), robot.lower, robot.upper, start, targets, robot.retract,
                           cfg.graph, k_graph, target_ok & active)
        graph_ok = g.success & active
        seeds.append(jnp.where(graph_ok, path_seeds(g, T), linear_seed(start, targets[0], T))[None])
    return jnp.concatenate(seeds, axis=0), graph_ok


def _attempt_keys(key):
    k_ik, k_traj = jax.random.split(key)
    return k_ik, k_traj, jax.random.fold_in(k_traj, 7)


def _no_parts(meshes: Optional[CollisionMeshes], world) -> jax.Array:
    """No mesh part touched yet: (P,) False, P = 0 where there is no mesh check."""
    return jnp.zeros((meshes.n_parts if meshes is not None and world is not None else 0,), bool)


def _mesh_check(robot, world, meshes: Optional[CollisionMeshes], res: TrajOptResult, cfg: PlanConfig,
                ik_blocked=False):
    """(result with success cleared where the meshes touch the world, mesh hit (), parts hit (P,);
    P = 0 without meshes). Only a successful result is checked (for a failed one, `active=False`, the
    check's loop does not run). `ik_blocked` (`_ik_targets`' mesh_blocked): a failed result counts as a
    mesh hit too (the meshes blocked every IK solution)."""
    if meshes is None or world is None:
        return res, jnp.zeros((), bool), _no_parts(meshes, world)
    tc = cfg.trajopt
    parts = trajectory_mesh_collision(meshes, robot, world, res.q, res.qd, res.qdd, tc.output_dt, res.length,
                                      cfg.mesh_fine_dt, cfg.mesh_margin, cfg.mesh_chunk, active=res.success,
                                      block=cfg.mesh_block, per_part=True)
    res = res.replace(success=res.success & ~jnp.any(parts))
    return res, jnp.any(parts) | (ik_blocked & ~res.success), parts


def _sphere_clearance(robot: Robot, meshes: Optional[CollisionMeshes], parts_hit, cfg: PlanConfig):
    """Per-sphere extra clearance (S,) of an attempt's collision costs (`PlanConfig.retry_clearance`):
    the spheres of the links whose meshes touched the world in an earlier attempt (parts_hit (P,),
    accumulated), or 0.0 when off."""
    if not cfg.retry_clearance or meshes is None or parts_hit.shape[0] == 0:
        return 0.0
    link_hit = jnp.zeros((robot.n_links,), bool).at[jnp.asarray(meshes.part_link.array)].max(parts_hit)
    return jnp.where(link_hit[jnp.asarray(robot.sphere_link.array)], cfg.retry_clearance, 0.0)


def _attempt(robot, world, start, goal_pose, goal_q, key, attempt, cfg: PlanConfig, joint_goal: bool, meshes=None,
             clearance=0.0):
    """One attempt: IK (pose goals) -> seeds -> trajopt -> mesh check, the collision costs with
    `clearance` (`_sphere_clearance`). Returns ((TrajOptResult, ik_ok, aimed goal q, seed source,
    graph found, meshes hit), mesh parts that touched (P,): in rejected IK solutions or the trajectory)."""
    k_ik, k_traj, k_graph = _attempt_keys(key)
    targets, target_ok, ik_ok, blocked, ik_parts = _ik_targets(robot, world, start, goal_pose, goal_q, k_ik, cfg,
                                                               joint_goal, meshes, clearance)
    seeds, graph_ok = _seeds(robot, world, start, targets, target_ok, attempt, k_graph, cfg)
    res = optimize_trajectory(robot, world, start, seeds, goal_pose, targets[0], k_traj, cfg.trajopt, joint_goal,
                              clearance)
    res, mesh_hit, parts = _mesh_check(robot, world, meshes, res, cfg, blocked)
    source = jnp.asarray(_seed_layout(cfg), jnp.int32)[res.seed_index]
    return (res, ik_ok, targets[0], source, graph_ok, mesh_hit), parts | ik_parts


def _attempt_zeros(dof: int, cfg: PlanConfig, dtype):
    """Zeros shaped as `_attempt`'s output, the attempt loop's initial carry."""
    b = jnp.zeros((), bool)
    return TrajOptResult.zeros(cfg.trajopt, dof, dtype), b, jnp.zeros((dof,), dtype), jnp.zeros((), jnp.int32), b, b


def _make_plan(res, n, ik_ok, aimed, source, graph_ok, mesh_hit, start_code, start_c, goal_ok,
               cfg: PlanConfig) -> MotionPlan:
    status = jnp.where(~goal_ok, st.INVALID_GOAL,
                       jnp.where(start_code != st.SUCCESS, start_code,
                                 jnp.where(res.success, st.SUCCESS,
                                           jnp.where(mesh_hit, st.MESH_COLLISION,
                                                     jnp.where(~ik_ok, st.IK_FAIL,
                                                               st.TRAJOPT_FAIL))))).astype(jnp.int32)
    success = res.success & (status == st.SUCCESS)
    q = jnp.where(n > 0, res.q, start_c)
    return MotionPlan(success=success, status=status, q=q, qd=res.qd, qdd=res.qdd, qddd=res.qddd,
                      dt=jnp.asarray(cfg.trajopt.output_dt, start_c.dtype), length=jnp.maximum(res.length, 1),
                      coarse=res.coarse, coarse_dt=res.dt, motion_time=res.motion_time,
                      position_error=res.position_error, rotation_error=res.rotation_error,
                      joint_error=res.joint_error, goal_q=aimed, ik_success=ik_ok, attempts=jnp.asarray(n, jnp.int32),
                      seed_source=jnp.asarray(source, jnp.int32), graph_success=jnp.asarray(graph_ok, bool))


def _plan_one(robot: Robot, world: Optional[World], start, goal_pose, goal_q, key, cfg: PlanConfig,
              joint_goal: bool, attempts=None, meshes=None) -> MotionPlan:
    """Attempts `attempts = (first, last)` (traced int32; default all of them) until one succeeds;
    attempt i draws its keys from fold_in(key, i), so a retry from attempt i on (`plan_batch`'s
    compacted retries) continues the same sequence."""
    start_code, start_c, goal_ok, goal_pose, goal_q = _prepare(robot, world, start, goal_pose, goal_q, cfg,
                                                               joint_goal, meshes)
    attempt = lambda i, parts: _attempt(robot, world, start_c, goal_pose, goal_q, jax.random.fold_in(key, i),  # noqa
                                        i, cfg, joint_goal, meshes, _sphere_clearance(robot, meshes, parts, cfg))
    init = _attempt_zeros(robot.dof, cfg, start_c.dtype)
    parts0 = _no_parts(meshes, world)
    runnable = (start_code == st.SUCCESS) & goal_ok
    first, last = (0, cfg.max_attempts) if attempts is None else attempts
    last = jnp.minimum(last, cfg.max_attempts)

    def cond(c):
        i, out, _ = c
        return runnable & (i < last) & ~out[0].success

    def body(c):
        i, _, parts = c
        out, hit = attempt(i, parts)
        return i + 1, out, parts | hit

    # (plan_batch's compacted retries start from attempt 1 without the parts of attempt 0: a retry
    # after a mesh hit there runs without the clearance until its own attempts hit)
    n, out, _ = jax.lax.while_loop(cond, body, (jnp.asarray(first, jnp.int32), init, parts0))
    return _make_plan(*out[:1], n, *out[1:], start_code, start_c, goal_ok, cfg)


def _plan_batch(robot, worlds, starts, goal_poses, goal_qs, keys, cfg: PlanConfig, joint_goal: bool,
                batched_world: bool, attempts=None, meshes=None):
    fn = lambda w, s, gp, gq, k: _plan_one(robot, w, s, gp, gq, k, cfg, joint_goal, attempts, meshes)  # noqa: E731
    with fk_layout_scope(layout_for_batch(cfg.fk_layout, starts.shape[0])):  # B is static: part of the jit key
        if starts.shape[0] == 1:
            # one problem (`plan`): no vmap. Under vmap, a while loop whose predicate depends on the
            # problem selects every carried buffer after each trip, and a cond on the problem's data
            # runs both branches (the planner's heuristic and sampling rounds, its shortcut and
            # give-up paths); unbatched, only the branch taken runs
            w = jax.tree_util.tree_map(lambda a: a[0], worlds) if batched_world else worlds
            out = fn(w, starts[0], goal_poses[0], goal_qs[0], keys[0])
            return jax.tree_util.tree_map(lambda a: a[None], out)
        return jax.vmap(fn, in_axes=(0 if batched_world else None, 0, 0, 0, 0))(worlds, starts, goal_poses, goal_qs,
                                                                                keys)


_PLAN_BATCH_STATIC = ("cfg", "joint_goal", "batched_world")  # also the tests' re-jits of _plan_batch
_plan_batch_jit = jax.jit(_plan_batch, static_argnames=_PLAN_BATCH_STATIC)


def _plan_single(robot, world, start, goal, key, cfg: PlanConfig, meshes=None) -> MotionPlan:
    """`plan`'s program: the problem as `plan_batch`'s batch of one (key fold_in(key, 0)), its result
    unbatched. The goal's reshapes, the key's fold and the result's slices are inside the program, so a
    single query costs the host one dispatch where `plan_batch` and its slices cost three and eager ops."""
    gp, gq, joint_goal, _ = _split_goal(robot, _as_batch_of_one(goal))
    keys = jax.random.fold_in(key, 0)[None]
    out = _plan_batch(robot, world, jnp.asarray(start, jnp.float32)[None], gp, gq, keys, cfg, joint_goal, False,
                      meshes=meshes)
    return jax.tree_util.tree_map(lambda a: a[0], out)


_plan_single_jit = jax.jit(_plan_single, static_argnames=("cfg",))


def compile_count() -> int:
    """Compiled variants of the planning programs so far (a jit cache-miss counter): `plan_batch`'s
    and `plan`'s."""
    return _plan_batch_jit._cache_size() + _plan_single_jit._cache_size()


def _goal_shape(robot: Robot, goal):
    """-> (batch shape, G, joint_goal) of a goal (pose, GoalSet or JointGoal), read from its shapes alone
    (no data is copied); a malformed goal raises here, at call time."""
    if isinstance(goal, JointGoal):
        shape = np.shape(goal.q)
        if shape[-1:] != (robot.dof,):
            raise ValueError(f"JointGoal.q must have shape (..., {robot.dof}), got {shape}")
        return shape[:-1], 1, True
    nt = robot.n_tools
    is_set = isinstance(goal, GoalSet)
    shape = np.shape(goal.poses if is_set else goal)
    tool = (7,) if nt == 1 else (nt, 7)
    core = len(tool) + int(is_set)
    if len(shape) < core or shape[len(shape) - len(tool):] != tool:
        raise ValueError(f"pose goal must have shape (..., {'G, ' if is_set else ''}{'' if nt == 1 else f'{nt}, '}7) "
                         f"for {robot.name!r}, got {shape}; use JointGoal(q) for a joint-space goal")
    batch = shape[:len(shape) - core]
    return batch, (shape[len(batch)] if is_set else 1), False


def _split_goal(robot: Robot, goal):
    """-> (goal_pose (B, G, n_tools, 7), goal_q (B, dof), joint_goal, batch shape). Concrete goals are
    shaped in numpy (no dispatch per reshape for a single query), traced ones in jnp."""
    batch, G, joint_goal = _goal_shape(robot, goal)
    B = int(np.prod(batch)) if batch else 1
    xp = array_module(goal)
    if joint_goal:
        gp = np.broadcast_to(np.array([0, 0, 0, 1, 0, 0, 0], np.float32), (B, 1, robot.n_tools, 7))
        return gp, xp.asarray(goal.q, np.float32).reshape(B, robot.dof), True, batch
    g = xp.asarray(goal.poses if isinstance(goal, GoalSet) else goal, np.float32)
    return g.reshape(B, G, robot.n_tools, 7), np.zeros((B, robot.dof), np.float32), False, batch


# one dispatch each, where eager jnp paid one per op: a single query's host time
_problem_keys = jax.jit(lambda key, n: jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n)),
                        static_argnums=1)
_first_of_batch = jax.jit(lambda tree: jax.tree_util.tree_map(lambda a: a[0], tree))


def plan_batch(robot: Robot, world, start, goal, config: PlanConfig = PlanConfig(), key=None,
               meshes: Optional[CollisionMeshes] = None) -> MotionPlan:
    """Plan B problems in one call.

    Args:
        robot: Robot.
        world: one World shared by all problems, a batched World (leading axis B, e.g. from
            `stack_worlds`), a list of Worlds of one capacity, or None.
        start: (B, dof) start configurations.
        goal: poses (B, 7) / (B, n_tools, 7), a `GoalSet` (B, G, ...), or a `JointGoal` (B, dof).
        config: PlanConfig (static).
        key: PRNG key; problem b uses fold_in(key, b).
        meshes: the robot's `CollisionMeshes` (`load_collision_meshes(robot)`): each attempt's
            trajectory is then also checked with the meshes against the world on a 1 ms grid
            (`PlanConfig.mesh_fine_dt`), and one that touches it fails with MESH_COLLISION (the next
            attempt runs). None: the sphere model only.
    Returns:
        MotionPlan with leading axis B.
    Outside jit, a batch of at least `config.retry_min_batch` problems runs its first attempt for all
    and its further attempts only for those that failed (`PlanConfig.retry_fraction`): the same plans
    as one vmapped loop, up to floating-point differences between programs of other batch sizes.
    """
    start, gp, gq, joint_goal, world, batched_world, key = _batch_inputs(robot, world, start, goal, key, meshes)
    B = start.shape[0]
    keys = _problem_keys(key, B)
    run = lambda w, s, p, q, k, a: _plan_batch_jit(robot, w, s, p, q, k, config, joint_goal, batched_world,  # noqa
                                                   np.asarray(a, np.int32), meshes)
    m = math.ceil(B * config.retry_fraction)
    if (config.max_attempts < 2 or config.retry_fraction <= 0 or B < max(config.retry_min_batch, 2) or m >= B
            or is_traced(start, gp, gq, world, key)):
        return run(world, start, gp, gq, keys, (0, config.max_attempts))
    res = run(world, start, gp, gq, keys, (0, 1))
    retry = np.flatnonzero(np.isin(np.asarray(res.status), (st.IK_FAIL, st.TRAJOPT_FAIL, st.MESH_COLLISION)))
    for c in range(0, len(retry), m):
        idx = retry[c:c + m]
        pad = np.concatenate([idx, np.full(m - len(idx), idx[-1])])  # one shape: one compile
        take = lambda a: a[pad]  # noqa: E731
        w = jax.tree_util.tree_map(take, world) if batched_world else world
        sub = run(w, start[pad], gp[pad], gq[pad], keys[pad], (1, config.max_attempts))
        res = jax.tree_util.tree_map(lambda a, b: a.at[idx].set(b[:len(idx)]), res, sub)
    return res


def _batch_inputs(robot: Robot, world, start, goal, key, meshes=None):
    """Checked `plan_batch` inputs (shared with `plan_batch_sharded`): start (B, dof), goal poses and
    joints, whether the goal is a JointGoal, the world (a list stacked), whether it is batched, key."""
    _check_meshes(robot, meshes)
    start = array_module(start).asarray(start, np.float32)
    robot.check_q(start)
    gp, gq, joint_goal, _ = _split_goal(robot, goal)
    B = start.reshape(-1, robot.dof).shape[0]
    if gp.shape[0] != B:
        raise ValueError(f"start has {B} problems but goal has {gp.shape[0]}")
    if isinstance(world, (list, tuple)):
        world = stack_worlds(world)
    batched_world = world is not None and world.cuboid_pose.ndim == 3
    if batched_world and world.cuboid_pose.shape[0] != B:
        raise ValueError(f"start has {B} problems but the batched world has {world.cuboid_pose.shape[0]}")
    key = _default_key() if key is None else key
    return start.reshape(B, robot.dof), gp, gq, joint_goal, world, batched_world, key


def _check_meshes(robot: Robot, meshes) -> None:
    if meshes is not None:
        if not isinstance(meshes, CollisionMeshes):
            raise TypeError(f"meshes must be CollisionMeshes (load_collision_meshes(robot)), got {type(meshes).__name__}")
        links = [robot.link_names[i] if 0 <= i < robot.n_links else None for i in meshes.part_link.array.tolist()]
        if links != list(meshes.part_names):
            raise ValueError(f"meshes are for links {list(meshes.part_names)}, not {robot.name!r}'s: "
                             "load them with load_collision_meshes(robot) for this robot")


@functools.lru_cache(maxsize=None)
def _default_key():
    return jax.random.PRNGKey(0)


def _as_batch_of_one(goal):
    """A single problem's goal (pose, GoalSet or JointGoal) with a leading batch axis of 1."""
    xp = array_module(goal)
    if isinstance(goal, JointGoal):
        return JointGoal(xp.asarray(goal.q)[None])
    if isinstance(goal, GoalSet):
        return GoalSet(xp.asarray(goal.poses)[None])
    return xp.asarray(goal)[None]


def plan(robot: Robot, world: Optional[World], start, goal, config: PlanConfig = PlanConfig(),
         key=None, meshes: Optional[CollisionMeshes] = None) -> MotionPlan:
    """Plan one collision-free, minimum-jerk motion from `start` (dof,) to `goal`.

    `goal` is a pose (7,) / (n_tools, 7) [x, y, z, qw, qx, qy, qz] for the tool frame(s), a
    `GoalSet` (G, ...), or a `JointGoal` (dof,). Works inside `jax.jit` and under `jax.vmap`.
    `meshes` (`load_collision_meshes(robot)`) adds the mesh check of `plan_batch`.

    >>> import jaxmotion as jm
    >>> robot = jm.load_robot("franka_panda")
    >>> world = jm.load_scene("franka_table")
    >>> result = jm.plan(robot, world, robot.retract, jnp.array([0.45, 0.2, 0.4, 0, 1, 0, 0]))  # doctest: +SKIP
    """
    if np.shape(start) != (robot.dof,):
        raise ValueError(f"start must have shape ({robot.dof},), got {np.shape(start)}; use plan_batch for batches")
    if world is None or (isinstance(world, World) and world.cuboid_pose.ndim == 2):
        _check_meshes(robot, meshes)
        batch = _goal_shape(robot, goal)[0]
        if batch != ():
            raise ValueError(f"plan takes one goal; got a batch of shape {batch}: use plan_batch for batches")
        key = _default_key() if key is None else key
        return _plan_single_jit(robot, world, start, goal, key, config, meshes)
    # a list of one World, or a batched World of one: plan_batch stacks and checks it
    res = plan_batch(robot, world, array_module(start).asarray(start, np.float32)[None], _as_batch_of_one(goal),
                     config, key, meshes)
    return _first_of_batch(res)


# ---- host-side per-stage profiling ---------------------------------------------------------------
# `plan` is one XLA program, so it cannot time its stages on the device. `plan_timed` runs the same
# stage functions as separately jitted programs, blocking after each, with the same keys.

def _scoped(fn):
    """`fn` traced under the FK layout of a static `layout` argument, as plan's program is."""
    def run(*args, layout, **kwargs):
        with fk_layout_scope(layout):
            return fn(*args, **kwargs)
    return run


_t_prepare = jax.jit(_scoped(_prepare), static_argnames=("cfg", "joint_goal", "layout"))
_t_ik = jax.jit(_scoped(_ik_targets), static_argnames=("cfg", "joint_goal", "layout"))


def _prepared_seeds(robot, world, start, targets, target_ok, attempt, k_graph, cfg: PlanConfig):
    """The seeding stage for `trajopt_stage`: (seeds on the held layout (N, T, dof), graph path found
    ()), in one program, so the geometric planner (when configured) compiles and runs once."""
    seeds, graph_ok = _seeds(robot, world, start, targets, target_ok, attempt, k_graph, cfg)
    return prepare_seeds(seeds, cfg.trajopt.seed_timing), graph_ok


_t_seeds = jax.jit(_scoped(_prepared_seeds), static_argnames=("cfg", "layout"))
_t_stage = jax.jit(_scoped(trajopt_stage), static_argnames=("cfg", "joint_goal", "layout"))
_t_finish = jax.jit(_scoped(finish_stages), static_argnames=("cfg", "joint_goal", "layout"))
_t_mesh = jax.jit(_scoped(_mesh_check), static_argnames=("cfg", "layout"))
_t_make = jax.jit(_make_plan, static_argnames=("cfg",))
_t_keys = jax.jit(lambda k, i: _attempt_keys(jax.random.fold_in(k, i)))


def _timed(fn, *args, **kwargs):
    import time

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, time.perf_counter() - t0


def _staged_attempt(robot, world, start_c, goal_pose, goal_q, key, i: int, parts, cfg: PlanConfig, joint_goal: bool,
                    meshes, lay, add):
    """Attempt i of `plan` as the separately jitted stage programs (blocking after each, wall times
    summed into `add(name, s)`): -> (attempt output as `_attempt`'s, mesh parts hit so far, (the last
    stage's and the one before's trajectories and dts: last, last_dt, prev, prev_dt; target_ok))."""
    tc = cfg.trajopt
    k_ik, k_traj, k_graph = _t_keys(key, jnp.int32(i))
    clearance = _sphere_clearance(robot, meshes, parts, cfg)
    (targets, target_ok, ik_ok, blocked, ik_parts), dt = _timed(
        _t_ik, robot, world, start_c, goal_pose, goal_q, k_ik, cfg=cfg, joint_goal=joint_goal, meshes=meshes,
        clearance=clearance, layout=lay)
    parts = parts | ik_parts
    add("ik", dt)
    attempt = jnp.int32(i)
    (traj, graph_ok), dt = _timed(_t_seeds, robot, world, start_c, targets, target_ok, attempt, k_graph, cfg=cfg,
                                  layout=lay)
    add("seeding", dt)
    dts = jnp.full((traj.shape[0],), tc.initial_dt, traj.dtype)
    last, last_dt = traj, dts
    for s in range(tc.stages):
        prev, prev_dt, last_dt = last, last_dt, dts
        (traj, dts, last), dt = _timed(_t_stage, robot, world, start_c, traj, dts, goal_pose, targets[0], k_traj,
                                       jnp.int32(s), clearance=clearance, cfg=tc.for_stage(s), joint_goal=joint_goal,
                                       layout=lay)
        add(f"trajopt_stage{s + 1}", dt)
    res, dt = _timed(_t_finish, robot, world, last, last_dt, prev, prev_dt, goal_pose, targets[0], cfg=tc,
                     joint_goal=joint_goal, layout=lay)
    add("finish", dt)
    mesh_hit = jnp.zeros((), bool)
    if meshes is not None and world is not None:
        (res, mesh_hit, hit_parts), dt = _timed(_t_mesh, robot, world, meshes, res, cfg=cfg, ik_blocked=blocked,
                                                layout=lay)
        parts = parts | hit_parts
        add("mesh_check", dt)
    source = jnp.asarray(_seed_layout(cfg), jnp.int32)[res.seed_index]
    return (res, ik_ok, targets[0], source, graph_ok, mesh_hit), parts, (last, last_dt, prev, prev_dt, target_ok)


def _plan_staged(robot, world, start, goal_pose, goal_q, key, cfg: PlanConfig, joint_goal: bool, meshes=None):
    import time

    t_all = time.perf_counter()
    times: dict = {}

    def add(name, dt):
        times[name] = times.get(name, 0.0) + dt

    lay = layout_for_batch(cfg.fk_layout, 1)
    (start_code, start_c, goal_ok, goal_pose, goal_q), dt = _timed(
        _t_prepare, robot, world, start, goal_pose, goal_q, cfg=cfg, joint_goal=joint_goal, meshes=meshes, layout=lay)
    add("start_validation", dt)
    check_horizon(cfg.trajopt)
    out, n = None, 0
    parts = _no_parts(meshes, world)
    if bool(start_code == st.SUCCESS) and bool(goal_ok):
        for i in range(cfg.max_attempts):
            out, parts, _ = _staged_attempt(robot, world, start_c, goal_pose, goal_q, key, i, parts, cfg, joint_goal,
                                            meshes, lay, add)
            n = i + 1
            if bool(out[0].success):
                break
    if out is None:
        out = _attempt_zeros(robot.dof, cfg, start_c.dtype)
    result = jax.block_until_ready(_t_make(out[0], jnp.int32(n), *out[1:], start_code, start_c, goal_ok, cfg=cfg))
    times["total"] = time.perf_counter() - t_all
    times["attempts"] = n
    return result, times


def plan_timed(robot: Robot, world: Optional[World], start, goal, config: PlanConfig = PlanConfig(), key=None,
               warmup: bool = True, meshes: Optional[CollisionMeshes] = None):
    """Profile `plan`'s stages on the host: -> (MotionPlan, timings).

    Runs the pipeline of `plan` (start validation, IK, seeding, trajopt stage 1, retime + stage 2,
    final retime / selection / interpolation) as separately jitted programs with the same keys,
    blocking after each, so it returns what `plan(robot, world, start, goal, config, key)` returns
    (up to floating-point differences between the programs) and wall times in seconds:
    {"start_validation", "ik", "seeding", "trajopt_stage1", "trajopt_stage2", "finish", "total"}
    (and "mesh_check" with `meshes`; summed over attempts) and "attempts". With `warmup` a first, untimed run compiles every stage
    ("compile_and_first_run" holds its wall time), so the times are warm. Not jittable (host loop);
    for throughput use `plan` / `plan_batch`, which fuse everything into one program.
    """
    import time

    start = jnp.asarray(start, jnp.float32)
    if start.shape != (robot.dof,):
        raise ValueError(f"start must have shape ({robot.dof},), got {start.shape}")
    goal = _as_batch_of_one(goal)
    gp, gq, joint_goal, _ = _split_goal(robot, goal)
    key = jax.random.PRNGKey(0) if key is None else key
    key = jax.random.fold_in(key, 0)  # as plan_batch's problem 0
    first = None
    if warmup:
        t0 = time.perf_counter()
        _plan_staged(robot, world, start, gp[0], gq[0], key, config, joint_goal, meshes)
        first = time.perf_counter() - t0
    result, times = _plan_staged(robot, world, start, gp[0], gq[0], key, config, joint_goal, meshes)
    if first is not None:
        times["compile_and_first_run"] = first
    return result, times
