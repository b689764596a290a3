"""Inverse kinematics over many seeds, collision-free when a world is given.

Per problem: N quasi-random seeds within the joint limits and a pose phase: by default
`IKConfig.lm_iterations` Levenberg-Marquardt steps per seed on the pose residual
(`jaxmotion_kernels.pose_lm`, whose reference is `refine_pose`), else a particle (MPPI-style) warm
start and batched L-BFGS on the log-cosh pose cost + joint-limit cost (+ retract regularisation)
and an LM polish. Without a world that is the solve. With one, batched L-BFGS on the full cost
(+ self and world collision) follows (`IKConfig.pose_first_fraction` of the L-BFGS budget went to
the pose phase), then a few LM steps per seed (kept only where they do not cost a success): the
seeds reach the goal pose first, then get pushed clear.
The best seed is picked by the seed paper's rule, pose error then distance: among successful seeds
the one closest to the retract (or current) configuration, those within `precise_position` /
`precise_rotation` of the goal first; otherwise the smallest pose error.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion import status as st
from jaxmotion._host import is_traced
from jaxmotion._pytree import pytree_dataclass
from jaxmotion.costs.backend import check_impl, self_cost, self_distance, world_cost, world_table
from jaxmotion.costs.collision import grow_spheres, sphere_world_distance
from jaxmotion.costs.pose import bound_cost, cspace_distance, pose_cost_rt, pose_errors_rt, relative_rotation
from jaxmotion.geometry.rotation import quat_normalize, quat_to_matrix
from jaxmotion.optim import LBFGSConfig, ParticleConfig, lbfgs_minimize, particle_minimize
from jaxmotion.planning.sampling import sample_configurations
from jaxmotion.robot.kinematics import (check_config_layout, fk_layout, fk_layout_scope, frames_and_spheres_xla,
                                        layout_for_batch, tool_frames_and_spheres)
from jaxmotion.robot.model import Robot
from jaxmotion.world.world import World


@dataclasses.dataclass(frozen=True)
class IKConfig:
    """IK settings (frozen, hashable: a jit static argument).

    Tolerances follow cuRobo's defaults: 5 mm position, 0.05 rad rotation (geodesic angle).
    """

    num_seeds: int = 32
    position_tolerance: float = 0.005
    rotation_tolerance: float = 0.05
    position_weight: float = 1.0
    rotation_weight: float = 0.1
    position_scale: float = 30.0  # log-cosh of position error is quadratic within ~1 / scale m
    limit_weight: float = 100.0
    retract_weight: float = 0.0
    world_collision_weight: float = 50.0
    self_collision_weight: float = 50.0
    activation_distance: float = 0.01  # world collision cost starts this far from obstacles (m)
    collision_margin: float = 0.0  # a solution must clear obstacles by this much to succeed
    lbfgs: LBFGSConfig = LBFGSConfig(max_iterations=100, fixed_iterations=True, history=6, gradient_tol=1e-10,
                                     cost_delta_tol=0.0,
                                     line_search_scales=(0.01, 0.1, 0.3, 0.6, 1.0), step_clamp=0.3)
    particle: Optional[ParticleConfig] = ParticleConfig(num_particles=16, iterations=4, init_std=0.2,
                                                        beta=0.05)
    # Levenberg-Marquardt polish of every seed on the pose residual after L-BFGS (0: off): the
    # log-cosh cost's gradient vanishes with the error, so L-BFGS leaves ~1 mm on a few % of
    # problems; Gauss-Newton steps on the pose residual take those to float32 precision
    # 12, not 6: on 16 MotionBenchMaker goals that failed IK in 3 attempts on the H100 run (CPU, 3 keys)
    # 6 steps solved 8/7/8 of them, 12 steps 11/10/12 (20 and 40: no better). A variant whose residual
    # also held the spheres' penetration hinges solved fewer (9/9/12): closer to obstacles but short of the pose
    refine_iterations: int = 12
    refine_damping: float = 1.0  # LM damping: lambda = refine_damping x |residual|^2, added to J^T J
    # with a world: this fraction of the L-BFGS iterations (and the particle warm start) first runs on
    # the pose and limit costs only, then the seeds are polished (refine_iterations) and the rest of
    # the iterations run on the full cost. The collision cost's gradient (up to 50 per sphere) dwarfs
    # the log-cosh pose gradient (~|error|), so seeds started away from the goal stall at obstacles
    # mm to cm short of it; started at the goal pose they only need pushing clear of contact.
    # bench/results/ik_mbm_cpu.md (every 7th MotionBenchMaker goal): 100% against 97% with 0, in half
    # the time (phase 1 has no collision terms)
    pose_first_fraction: float = 0.5
    # among successful seeds, those this close to the goal (m, rad) are preferred (then by distance
    # to the retract configuration): the pose error comes first, a seed stuck at a joint limit 1 mm
    # off loses to one that converged
    precise_position: float = 1e-5
    precise_rotation: float = 1e-4
    return_seeds: bool = False
    # collision costs: "auto" (the Pallas kernels on a GPU where they measured faster: world and swept
    # terms, self-collision from 8192 configurations; the jnp reference elsewhere), "kernel" or
    # "reference"; see costs/backend.py and bench/results/collision.md
    collision_impl: str = "auto"
    # > 0: the pose phase is this many Levenberg-Marquardt steps from the raw seeds (each seed aimed
    # at goal i % G of a goal set), in place of the particle warm start and (with a world) the
    # pose-first L-BFGS iterations and their polish; without a world it is the whole solve. It runs
    # in one kernel launch on a GPU (`jaxmotion_kernels.pose_lm`), where the L-BFGS iterations are
    # dozens of small launches each. 0: the particle + L-BFGS pose phase. 60 by default: on the CPU
    # without a world batch 1 in 18.9 ms against 133.5 ms, batch 100 in 1.30 s against 6.19 s, 100%
    # either way (bench/results/ik_cpu_lm.md); 100 MotionBenchMaker goals with their worlds 100/100
    # either way (ik_mbm_cpu_lm.md). With 16 seeds it solved fewer of 1000 random poses (99.3%)
    lm_iterations: int = 60
    lm_step_clamp: float = 0.3  # rad (or m) per joint per LM step of the pose phase
    # > num_seeds: the LM pose phase runs this many seeds and the num_seeds nearest the goal go on
    # (to the collision phase, or as the solution). From uniform seeds about a third reach a Franka
    # pose (the rest end at joint-limit minima), so a goal whose few solutions touch the world gets
    # more candidates for the price of one wider LM launch (0: num_seeds)
    lm_seeds: int = 0
    # with a world, > 0: the collision phase (L-BFGS on the full cost, then the LM polish) runs on this
    # many of the num_seeds seeds per problem (at most num_seeds), those that failed the pose phase's
    # evaluation first (reached but colliding, then the nearest the goal); the rest keep their pose-phase
    # result. The phase is most of a collision-free solve's cost and scales with its seeds (0: all).
    # On 50 MotionBenchMaker goals with their worlds (CPU) 100% with 2, 4, 8 or all, the median
    # collision-free seeds of 32 per goal 10-10.5 against 11 (lm_seeds=128: 31.5-32, minimum 4), in 0.8 /
    # 1.2 / 2.0 s against 7.1 s (bench/results/ik_collision_seeds_cpu.md): most seeds the LM phase brings
    # to the pose are clear already or stay stuck. On the GPU at batch 1000 the phase is throughput-bound
    # (H100, bookshelf_small: 48 ms with 8, 175 ms with all 32; ik_h100_collision_seeds.md), so 4 (not 8):
    # 300 random collision-free bookshelf goals 100% with 2, 4 or 8 (ik_collision_seeds_bookshelf_cpu.md)
    collision_seeds: int = 4
    # with a world, > 0: when at least this many seeds already succeed (at the pose, within limits,
    # collision-free) after the pose phase, the collision phase (L-BFGS + polish) is skipped and the
    # seeds stay as the pose phase left them; never while motion generation's retries ask for extra
    # clearance. 0: never skipped. 4 = collision_seeds: the phase works on failed seeds only, so a
    # problem that skips keeps every seed that succeeds either way and loses only the failed seeds the
    # phase might have rescued. On 1000 random collision-free bookshelf_small goals (bench.ik's) 99.7%
    # of the problems have 4 such seeds after the LM pose phase (97.1% at 8; CPU,
    # bench/results/ik_skip_rate_bookshelf_cpu.md)
    collision_skip_at: int = 4
    # with collision_skip_at, a batch of B problems (solve_ik) runs the collision phase only for the
    # problems that need it, gathered into calls of ceil(B * fraction) problems (a while loop of
    # ceil(needing / that) trips) instead of one vmapped phase over all B, where every problem pays
    # the phase's L-BFGS iterations when any one needs it. 0, or >= 1: the vmapped phase
    collision_batch_fraction: float = 0.125
    # the LM steps (pose phase and polish): "auto" (the kernel on a GPU, the reference elsewhere),
    # "kernel" or "reference". On an H100 without a world, 60 steps: batch 1 in 6.0 ms against
    # 12.7 ms, batch 1000 in 6.1 ms against 31.3 ms, 100% either way (bench/results/ik_lm.md)
    lm_impl: str = "auto"
    # the FK layout of solve_ik's program ("auto": `kinematics.layout_for_batch` by backend and batch
    # size, the Pallas FK kernel for a few goals on a GPU; or one of LAYOUTS). Inside `plan` its
    # PlanConfig.fk_layout decides instead
    fk_layout: str = "auto"

    def __post_init__(self):
        check_config_layout(self.fk_layout, "IKConfig")
        check_impl(self.collision_impl)
        check_impl(self.lm_impl)
        if self.lm_seeds and (self.lm_seeds < self.num_seeds or not self.lm_iterations):
            raise ValueError(f"IKConfig: lm_seeds ({self.lm_seeds}) must be 0 or >= num_seeds ({self.num_seeds}), "
                             f"with lm_iterations > 0 ({self.lm_iterations})")
        if self.collision_skip_at < 0:
            raise ValueError(f"IKConfig: collision_skip_at must be >= 0 (0: never), got {self.collision_skip_at}")
        if not 0.0 <= self.collision_batch_fraction:
            raise ValueError(f"IKConfig: collision_batch_fraction must be >= 0, got {self.collision_batch_fraction}")
        if self.collision_seeds < 0:
            raise ValueError(f"IKConfig: collision_seeds must be >= 0 (0: all seeds), got {self.collision_seeds}")
        if self.lm_iterations < 0 or not self.lm_step_clamp > 0:
            raise ValueError(f"IKConfig: lm_iterations must be >= 0 and lm_step_clamp > 0, got "
                             f"{self.lm_iterations}, {self.lm_step_clamp}")
        if self.refine_iterations < 0 or not self.refine_damping > 0:
            raise ValueError(f"IKConfig: refine_iterations must be >= 0 and refine_damping > 0, got "
                             f"{self.refine_iterations}, {self.refine_damping}")
        if not 0.0 <= self.pose_first_fraction < 1.0:
            raise ValueError(f"IKConfig: pose_first_fraction must be in [0, 1), got {self.pose_first_fraction}")

    def pose_first_iterations(self) -> int:
        """L-BFGS iterations on the pose cost alone before the full cost (with a world)."""
        return min(int(round(self.pose_first_fraction * self.lbfgs.max_iterations)), self.lbfgs.max_iterations - 1)


@pytree_dataclass
class IKResult:
    """IK results; leading axes are the problems' batch shape.

    q: (..., dof) best solution; success: (...) bool; position_error: (...) m;
    rotation_error: (...) rad; status: (...) int32 (jaxmotion.status); goal_index: (...) index of
    the reached goal in a goal set (0 otherwise); seeds: (..., N, dof) every seed's solution and
    seed_success: (..., N) (only with `IKConfig.return_seeds`, else size-0 arrays).
    """

    q: jax.Array
    success: jax.Array
    position_error: jax.Array
    rotation_error: jax.Array
    status: jax.Array
    goal_index: jax.Array
    seeds: jax.Array
    seed_success: jax.Array


def goal_frames(goals):
    """Pose goals (..., 7) -> rotation matrices (..., 3, 3) and positions (..., 3)."""
    return quat_to_matrix(quat_normalize(goals[..., 3:7])), goals[..., :3]


def _goal_terms(robot: Robot, q, goals, cfg: IKConfig, frames=None):
    """q (dof,), goals (G, n_tools, 7) -> pose cost per goal (G,), pos/rot errors per goal (G,), spheres.
    `frames`: `goal_frames(goals)` where the caller has them (computed once outside a solver loop:
    XLA left their quaternion normalisation in the loop body, three launches per iteration on a GPU)."""
    R, t, spheres = tool_frames_and_spheres(robot, q)  # (n_tools, 3, 3), (n_tools, 3)
    gR, gt = goal_frames(goals) if frames is None else frames
    c = pose_cost_rt(R[None], t[None], gR, gt, cfg.position_weight, cfg.rotation_weight,
                     cfg.position_scale).sum(-1)
    pe, re = pose_errors_rt(R[None], t[None], gR, gt)
    return c, pe.max(-1), re.max(-1), spheres


def _ik_cost(q, robot: Robot, world: Optional[World], goals, retract, cfg: IKConfig, clearance=0.0, frames=None,
             table=None):
    """`clearance` (m; () or per sphere (S,), may be traced): spheres grown by it in the world term;
    `frames`: as in `_goal_terms`; `table`: `backend.world_table(world, cfg.collision_impl)`, built once
    outside the solver loop like `frames`."""
    c, _, _, spheres = _goal_terms(robot, q, goals, cfg, frames)
    cost = jnp.min(c)  # a goal set pulls each seed to its nearest goal
    cost = cost + cfg.limit_weight * bound_cost(q, robot.lower, robot.upper)
    if cfg.retract_weight:
        cost = cost + cfg.retract_weight * cspace_distance(q, retract)
    if world is not None:
        cost = cost + cfg.world_collision_weight * jnp.sum(
            world_cost(world, grow_spheres(spheres, clearance), cfg.activation_distance, cfg.collision_impl, table))
        cost = cost + cfg.self_collision_weight * self_cost(
            spheres, robot.self_collision_pairs, robot.self_collision_buffer, cfg.collision_impl)
    return cost


def scaled_pose_error(pe, re, cfg):
    """Pose error in units of cfg's tolerances (position + rotation; an IKConfig or TrajOptConfig):
    ranks seeds and goals."""
    return pe / cfg.position_tolerance + re / cfg.rotation_tolerance


def _evaluate(robot: Robot, world: Optional[World], q, goals, cfg: IKConfig):
    """Per seed: success flags, errors, goal index, status."""
    _, pe, re, spheres = _goal_terms(robot, q, goals, cfg)
    g = jnp.argmin(scaled_pose_error(pe, re, cfg))
    pe, re = pe[g], re[g]
    reached = (pe <= cfg.position_tolerance) & (re <= cfg.rotation_tolerance)
    in_limits = jnp.all((q >= robot.lower - 1e-6) & (q <= robot.upper + 1e-6))
    free = jnp.array(True)
    if world is not None:
        d_world = jnp.min(sphere_world_distance(world, spheres))
        d_self = self_distance(spheres, robot.self_collision_pairs, robot.self_collision_buffer, cfg.collision_impl)
        free = (d_world >= cfg.collision_margin) & (d_self >= 0.0)
    status = jnp.where(~reached, st.POSE_NOT_REACHED,
                       jnp.where(~in_limits, st.JOINT_LIMITS, jnp.where(~free, st.IN_COLLISION, st.SUCCESS)))
    return reached & in_limits & free, pe, re, g, status.astype(jnp.int32)


def _pose_residual(robot: Robot, q, goals, layout: Optional[str] = None):
    """q (dof,), goals (n_tools, 7) -> (12 n_tools,): per tool the position error (m) and the entries
    of goal_R^T R - I (whose squared norm, 4 (1 - cos angle), grows with the angle up to pi).
    `layout`: the FK layout (default `fk_layout()`)."""
    R, t, _ = frames_and_spheres_xla(robot, q, robot.tool_links, spheres=False, layout=layout)
    gR, gt = goal_frames(goals)
    Rr = relative_rotation(R, gR)
    dR = (Rr - jnp.eye(3, dtype=Rr.dtype)).reshape(Rr.shape[:-2] + (9,))
    return jnp.concatenate([t - gt, dR], -1).reshape(-1)


def refine_pose(robot: Robot, q, goals, iterations: int, damping: float = 1.0, step_clamp: float = 0.2,
                floor: float = 1e-6):
    """Levenberg-Marquardt on the pose residual of q (dof,) to goals (n_tools, 7): `iterations` damped
    Gauss-Newton steps dq = -(J^T J + damping |r|^2 I)^-1 J^T r (per joint at most `step_clamp` rad, the
    result kept within the joint limits; a joint at a limit that descent would push out of range
    is held there, its column out of J), returning the iterate with the smallest |r|. J comes from
    forward mode (dof JVPs), or reverse mode (12 n_tools VJPs) with the FK kernel's layout, whose
    custom VJP has no JVP."""
    res = lambda x: _pose_residual(robot, x, goals)  # noqa: E731
    m = 12 * robot.n_tools
    eye, eye_q = jnp.eye(m, dtype=q.dtype), jnp.eye(q.shape[-1], dtype=q.dtype)

    reverse = fk_layout() == "kernel"  # the FK kernel has a custom VJP only

    def body(_, c):
        x, best, best_e = c
        if reverse:
            r, vjp = jax.vjp(res, x)
            J = jax.vmap(lambda e: vjp(e)[0])(eye)  # (m, dof)
        else:  # forward mode: dof tangents, cheaper to trace and to run than m cotangents
            r = res(x)
            J = jax.vmap(lambda e: jax.jvp(res, (x,), (e,))[1], out_axes=1)(eye_q)  # (m, dof)
        e = jnp.sum(r * r)
        better = e < best_e
        best, best_e = jnp.where(better, x, best), jnp.where(better, e, best_e)
        # lambda = damping |r|^2 (Yamashita-Fukushima): steps stay tame far off and grow to full
        # Gauss-Newton as r -> 0, so convergence stays fast near singular configurations too
        Jtr = jnp.einsum("id,i->d", J, r, precision=jax.lax.Precision.HIGHEST)
        # active set: a joint at a limit whose descent direction (-J^T r) points out of its range
        # stays there and leaves the system, so the other joints take the Gauss-Newton step of the
        # reduced problem instead of one that assumed it moves (which the clip then breaks); seeds
        # stalled at a limit otherwise end short of the pose (bench/results/ik_active_set_cpu.md)
        free = ~(((x >= robot.upper - 1e-6) & (Jtr < 0)) | ((x <= robot.lower + 1e-6) & (Jtr > 0)))
        Jf = J * free
        A = jnp.einsum("id,ie->de", Jf, Jf, precision=jax.lax.Precision.HIGHEST) + (damping * e + floor) * eye_q
        dq = -jnp.linalg.solve(A, Jtr * free)
        dq = jnp.clip(jnp.where(jnp.isfinite(dq), dq, 0.0), -step_clamp, step_clamp)
        return jnp.clip(x + dq, robot.lower, robot.upper), best, best_e

    x, best, best_e = jax.lax.fori_loop(0, iterations, body, (q, q, jnp.asarray(jnp.inf, q.dtype)))
    r = res(x)
    return jnp.where(jnp.sum(r * r) < best_e, x, best)


class _Ops:
    """One problem's cost and solver steps (goals (G, n_tools, 7), retract (dof,)), shared by its phases."""

    def __init__(self, robot: Robot, world: Optional[World], goals, retract, cfg: IKConfig, clearance=0.0):
        from jaxmotion_kernels.lm_ik import pose_lm  # (jaxmotion_kernels imports jaxmotion)

        frames, table = goal_frames(goals), world_table(world, cfg.collision_impl)  # once, outside the solver loops
        self.fun = lambda q: _ik_cost(q, robot, world, goals, retract, cfg, clearance, frames, table)  # noqa: E731
        # phase 1 (with a world): pose and limits only, see IKConfig.pose_first_fraction
        self.fun1 = lambda q: _ik_cost(q, robot, None, goals, retract, cfg, frames=frames)  # noqa: E731
        self.lbfgs = lambda f, s, n: lbfgs_minimize(  # noqa: E731
            f, s, config=dataclasses.replace(cfg.lbfgs, max_iterations=n), lower=robot.lower, upper=robot.upper).x
        self.lm = lambda q, gi, n, clamp: pose_lm(robot, q, goals[gi], n, cfg.refine_damping, clamp,  # noqa: E731
                                                  impl=cfg.lm_impl)
        self.polish = lambda q, gi: self.lm(q, gi, cfg.refine_iterations, 0.2)  # noqa: E731
        self.evaluate = jax.vmap(lambda q: _evaluate(robot, world, q, goals, cfg))
        self.goal_terms = jax.vmap(lambda q: _goal_terms(robot, q, goals, cfg))


def _first_iterations(cfg: IKConfig, world) -> int:
    """L-BFGS iterations of the pose phase (the rest go to the collision phase)."""
    if world is None:
        return cfg.lbfgs.max_iterations if cfg.lm_iterations else 0
    return cfg.pose_first_iterations()


def _collision_plan(cfg: IKConfig, world):
    """(L-BFGS iterations of the collision phase, its seeds n_col, collision_skip_at in effect,
    whether the pose phase's seeds are evaluated before it)."""
    n_rest = cfg.lbfgs.max_iterations - _first_iterations(cfg, world)
    n_col = min(cfg.collision_seeds, cfg.num_seeds) if world is not None and n_rest else 0
    skip_at = cfg.collision_skip_at if world is not None and n_rest else 0
    return n_rest, n_col, skip_at, bool(0 < n_col < cfg.num_seeds or skip_at)


def _pose_phase(robot: Robot, world: Optional[World], goals, key, seed_q, retract, cfg: IKConfig):
    """One problem's seeds and pose phase: goals (G, n_tools, 7), seed_q (n_given, dof) user seeds (may
    be empty) -> (seeds (num_seeds, dof), their evaluation (ok, pe, re, g, status) where the
    collision phase needs it, else None)."""
    ops = _Ops(robot, world, goals, retract, cfg)
    k_seed, k_particle = jax.random.split(key)
    n_lm = max(cfg.lm_seeds, cfg.num_seeds) if cfg.lm_iterations else cfg.num_seeds
    seeds = sample_configurations(k_seed, n_lm, robot.lower, robot.upper)
    if seed_q.shape[0]:
        n = min(seed_q.shape[0], cfg.num_seeds)
        seeds = seeds.at[:n].set(jnp.clip(seed_q[:n], robot.lower, robot.upper))
    n_first = _first_iterations(cfg, world)
    fun1 = ops.fun1 if world is not None and n_first else ops.fun
    if cfg.lm_iterations:
        # LM pose phase (IKConfig.lm_iterations); non-finite steps are dropped, so seeds stay finite
        seeds = ops.lm(seeds, jnp.arange(n_lm) % goals.shape[0], cfg.lm_iterations, cfg.lm_step_clamp)
        if n_lm > cfg.num_seeds:  # IKConfig.lm_seeds: the num_seeds nearest their goal go on
            _, pe1, re1, _ = ops.goal_terms(seeds)
            err = jnp.min(scaled_pose_error(pe1, re1, cfg), -1)
            seeds = seeds[jax.lax.top_k(-jnp.where(jnp.isfinite(err), err, jnp.inf), cfg.num_seeds)[1]]
    else:
        if cfg.particle is not None and cfg.particle.iterations > 0:
            keys = jax.random.split(k_particle, cfg.num_seeds)
            warm = jax.vmap(lambda s, k: particle_minimize(fun1, s, k, config=cfg.particle, lower=robot.lower,
                                                           upper=robot.upper))(seeds, keys)
            seeds = warm.x
        if n_first:
            first = jax.vmap(lambda s: ops.lbfgs(fun1, s, n_first))(seeds)
            seeds = jnp.where(jnp.isfinite(first), first, seeds)
            if cfg.refine_iterations:  # towards each seed's nearest goal (LM drops non-finite steps)
                _, pe1, re1, _ = ops.goal_terms(seeds)
                seeds = ops.polish(seeds, jnp.argmin(scaled_pose_error(pe1, re1, cfg), -1))
    evaluated = _collision_plan(cfg, world)[3]
    return seeds, (ops.evaluate(seeds) if evaluated else None)


def _collision_phase(robot: Robot, world: Optional[World], goals, retract, seeds, first_eval, cfg: IKConfig,
                     clearance=0.0):
    """L-BFGS on the full cost (on n_col of the seeds, or all), then the LM polish -> (q_all, ok, pe,
    re, g, status); seeds (num_seeds, dof) and first_eval as `_pose_phase` returned them. `clearance`:
    of the world-collision cost (`_ik_cost`; motion generation's retries)."""
    ops = _Ops(robot, world, goals, retract, cfg, clearance)
    n_rest, n_col, _, _ = _collision_plan(cfg, world)
    lbfgs = lambda s: ops.lbfgs(ops.fun, s, n_rest)  # noqa: E731
    if 0 < n_col < cfg.num_seeds:  # IKConfig.collision_seeds: the failed seeds nearest success get the phase
        ok0, pe0, re0, _, st0 = first_eval
        err0 = scaled_pose_error(pe0, re0, cfg)
        rank = jnp.where(ok0, 2e6, jnp.where(st0 == st.IN_COLLISION, 0.0, 1e6) + jnp.where(
            jnp.isfinite(err0), jnp.minimum(err0, 1e5), 1e5))
        sel = jax.lax.top_k(-rank, n_col)[1]
        x = jax.vmap(lbfgs)(seeds[sel])
        x = seeds.at[sel].set(jnp.where(jnp.isfinite(x), x, seeds[sel]))
    else:
        x = jax.vmap(lbfgs)(seeds) if n_rest else seeds
    q_all = jnp.where(jnp.isfinite(x), x, seeds)
    ok, pe, re, g, status = ops.evaluate(q_all)
    if cfg.refine_iterations and n_rest:  # (an LM-only solve ends polished)
        # polish each seed towards the goal it is nearest; keep the polish unless it loses a
        # success (a step into collision) or, for a failed seed, raises the pose error
        q_ref = ops.polish(q_all, g)
        out = ops.evaluate(q_ref)
        keep = out[0] | (~ok & (scaled_pose_error(out[1], out[2], cfg) <= scaled_pose_error(pe, re, cfg)))
        q_all = jnp.where(keep[:, None], q_ref, q_all)
        ok, pe, re, g, status = (jnp.where(keep, a, b) for a, b in zip(out, (ok, pe, re, g, status)))
    return q_all, ok, pe, re, g, status


def _needs_collision_phase(first_eval, skip_at: int, clearance=0.0):
    """IKConfig.collision_skip_at: fewer than skip_at seeds succeed after the pose phase, or extra
    clearance is asked for."""
    return (jnp.sum(first_eval[0], -1) < skip_at) | jnp.any(jnp.asarray(clearance) != 0)


def _choose(q_all, ok, pe, re, status, retract, cfg: IKConfig):
    """The seed's selection: successful seeds, precise ones first, by distance to retract; else by
    pose error. -> index of the best seed."""
    dist = cspace_distance(q_all, retract)
    err = scaled_pose_error(pe, re, cfg)
    precise = (pe <= cfg.precise_position) & (re <= cfg.precise_rotation)
    score = jnp.where(ok, dist + 1e3 * ~precise, 1e6 + err + 1e3 * (status != st.POSE_NOT_REACHED))
    return jnp.argmin(score)


def _solve_one(robot: Robot, world: Optional[World], goals, key, seed_q, retract, cfg: IKConfig, clearance=0.0):
    """One problem: goals (G, n_tools, 7), seed_q (n_given, dof) user seeds (may be empty);
    `clearance`: of the world-collision cost (`_ik_cost`; motion generation's retries).
    -> (q_all, ok, pe, re, g, status, best)."""
    seeds, first_eval = _pose_phase(robot, world, goals, key, seed_q, retract, cfg)
    phase = lambda s: _collision_phase(robot, world, goals, retract, s, first_eval, cfg, clearance)  # noqa: E731
    skip_at = _collision_plan(cfg, world)[2]
    if skip_at:
        # IKConfig.collision_skip_at: enough seeds already succeed after the pose phase (and no extra
        # clearance is asked for) -> keep them as they are. A while loop of at most one trip, not a
        # cond: under vmap (plan's batch of one problem) a cond becomes a select that runs both
        # branches, while a loop's batched predicate still skips the trip when no problem needs it
        need = _needs_collision_phase(first_eval, skip_at, clearance)
        _, *outs = jax.lax.while_loop(lambda c: c[0], lambda c: (jnp.zeros((), bool), *phase(seeds)),
                                      (need, seeds, *first_eval))
        q_all, ok, pe, re, g, status = outs
    else:
        q_all, ok, pe, re, g, status = phase(seeds)
    return q_all, ok, pe, re, g, status, _choose(q_all, ok, pe, re, status, retract, cfg)


def _compact_capacity(cfg: IKConfig, world, batch: int) -> int:
    """Problems per collision-phase call of a compacted batch (IKConfig.collision_batch_fraction), 0
    where the batch runs the phase in one vmapped call."""
    skip_at = _collision_plan(cfg, world)[2]
    cap = int(np.ceil(batch * cfg.collision_batch_fraction))
    return cap if skip_at and 0 < cap < batch else 0


def _solve_compacted(robot, world, goals, keys, seed_q, retract, cfg: IKConfig, cap: int):
    """`_solve_one` over the batch with the collision phase only for the problems that need it
    (IKConfig.collision_skip_at), gathered into calls of `cap` problems: a `while_loop` of
    ceil(needing / cap) trips (none when no problem needs it)."""
    B = goals.shape[0]
    seeds, first = jax.vmap(lambda gl, k, s, r: _pose_phase(robot, world, gl, k, s, r, cfg))(
        goals, keys, seed_q, retract)
    todo = _needs_collision_phase(first, _collision_plan(cfg, world)[2])
    phase = jax.vmap(lambda gl, r, s, f: _collision_phase(robot, world, gl, r, s, f, cfg))

    def trip(c):
        todo, outs = c
        idx = jnp.nonzero(todo, size=cap, fill_value=B)[0]  # the next cap needing problems (B: padding)
        at = jnp.minimum(idx, B - 1)
        got = phase(goals[at], retract[at], seeds[at], jax.tree_util.tree_map(lambda a: a[at], first))
        outs = tuple(o.at[idx].set(n, mode="drop") for o, n in zip(outs, got))
        return todo.at[idx].set(False, mode="drop"), outs

    _, (q_all, ok, pe, re, g, status) = jax.lax.while_loop(lambda c: jnp.any(c[0]), trip, (todo, (seeds, *first)))
    best = jax.vmap(lambda *a: _choose(*a, cfg))(q_all, ok, pe, re, status, retract)
    return q_all, ok, pe, re, g, status, best


def _solve_batch(robot, world, goals, keys, seed_q, retract, valid_goal, cfg: IKConfig) -> IKResult:
    with fk_layout_scope(layout_for_batch(cfg.fk_layout, goals.shape[0])):  # B is static: part of the jit key
        cap = _compact_capacity(cfg, world, goals.shape[0])
        if cap:
            q_all, ok, pe, re, g, status, best = _solve_compacted(robot, world, goals, keys, seed_q, retract, cfg, cap)
        else:
            q_all, ok, pe, re, g, status, best = jax.vmap(
                lambda gl, k, s, r: _solve_one(robot, world, gl, k, s, r, cfg))(goals, keys, seed_q, retract)
    take = lambda a: jnp.take_along_axis(a, best[:, None], axis=1)[:, 0]  # noqa: E731
    q = jnp.take_along_axis(q_all, best[:, None, None], axis=1)[:, 0]
    success = take(ok) & valid_goal
    stat = jnp.where(valid_goal, take(status), st.INVALID_GOAL).astype(jnp.int32)
    pos_err = jnp.where(valid_goal, take(pe), jnp.inf)
    rot_err = jnp.where(valid_goal, take(re), jnp.inf)
    q = jnp.where(valid_goal[:, None], q, retract)
    if cfg.return_seeds:
        seeds, seed_ok = q_all, ok & valid_goal[:, None]
    else:
        seeds = jnp.zeros((q.shape[0], 0, q.shape[-1]), q.dtype)
        seed_ok = jnp.zeros((q.shape[0], 0), bool)
    return IKResult(q=q, success=success, position_error=pos_err, rotation_error=rot_err, status=stat,
                    goal_index=take(g).astype(jnp.int32), seeds=seeds, seed_success=seed_ok)


_solve_batch_jit = jax.jit(_solve_batch, static_argnames=("cfg",))


def _ik_inputs(robot: Robot, goal, seed_config, retract_config, goal_set: bool):
    """solve_ik's argument checks and shapes -> goals (B, G, n_tools, 7), seeds (B, n, dof),
    retract (B, dof), valid (B,), batch shape. Shared with `jaxmotion.parallel.solve_ik_sharded`.
    Concrete arguments are shaped in numpy on the host: a single query would otherwise pay a
    dispatch per reshape and mask (about 2 ms on the CPU, before the solve's one launch); under a
    user's jit the same steps are traced."""
    traced = is_traced(goal, seed_config, retract_config)
    xp = jnp if traced else np
    goal = xp.asarray(goal)
    nt = robot.n_tools
    tool_shape = (7,) if nt == 1 else (nt, 7)
    core = len(tool_shape) + int(goal_set)
    if goal.ndim < core or goal.shape[goal.ndim - len(tool_shape):] != tool_shape:
        raise ValueError(f"goal must have shape (..., {'G, ' if goal_set else ''}"
                         f"{'' if nt == 1 else f'{nt}, '}7) for {robot.name!r} ({nt} tool frame(s)), "
                         f"got {goal.shape}")
    batch = goal.shape[:goal.ndim - core]
    B = int(np.prod(batch)) if batch else 1
    G = goal.shape[len(batch)] if goal_set else 1
    goals = goal.reshape(B, G, nt, 7).astype(np.float32)
    valid = xp.all(xp.isfinite(goals), axis=(1, 2, 3)) & xp.all(
        xp.sum(goals[..., 3:] ** 2, -1) > 1e-12, axis=(1, 2))
    if not traced and not valid.all():
        bad = np.flatnonzero(~valid)
        raise ValueError(f"goal contains NaN/inf or a zero quaternion at batch index(es) {bad[:10].tolist()}")
    if traced:
        goals = jnp.where(valid[:, None, None, None], goals, jnp.array([0, 0, 0, 1, 0, 0, 0], jnp.float32))
    retract = xp.asarray(robot.retract if retract_config is None else retract_config, np.float32)
    retract = xp.broadcast_to(retract.reshape((-1, robot.dof))[0] if retract.ndim == 1 else
                              retract.reshape(B, robot.dof), (B, robot.dof))
    if seed_config is None:
        seeds = xp.zeros((B, 0, robot.dof), np.float32)
    else:
        s = xp.asarray(seed_config, np.float32)
        seeds = xp.broadcast_to(s, (B,) + s.shape[-2:]) if s.ndim == 2 else s.reshape(B, -1, robot.dof)
    return goals, seeds, retract, valid, batch


def _solve_shaped(robot, world, goals, key, seeds, retract, valid, cfg: IKConfig, batch: tuple) -> IKResult:
    """`_solve_batch` with the keys drawn (key None: key 0) and the result in the batch shape, all in
    the one program."""
    key = jax.random.PRNGKey(0) if key is None else key
    res = _solve_batch(robot, world, goals, jax.random.split(key, goals.shape[0]), seeds, retract, valid, cfg)
    return jax.tree_util.tree_map(lambda a: a.reshape(batch + a.shape[1:]), res)


_SOLVE_SHAPED_STATIC = ("cfg", "batch")  # also the tests' re-jit of _solve_shaped
_solve_shaped_jit = jax.jit(_solve_shaped, static_argnames=_SOLVE_SHAPED_STATIC)


def solve_ik(robot: Robot, goal, world: Optional[World] = None, config: IKConfig = IKConfig(), key=None,
             seed_config=None, retract_config=None, goal_set: bool = False) -> IKResult:
    """Solve IK for a batch of pose goals.

    Args:
        robot: the Robot.
        goal: poses [x, y, z, qw, qx, qy, qz]: (..., 7) for a single-tool robot, (..., n_tools, 7)
            for one pose per tool frame; with `goal_set=True` an extra goal axis G before those
            ((..., G, 7) or (..., G, n_tools, 7)): reaching any one goal succeeds.
        world: optional World; then solutions are self- and world-collision-free.
        config: IKConfig (static: one compile per config, batch size and world capacity).
        key: PRNG key (default key 0): seeds are deterministic for a key.
        seed_config: optional (..., n, dof) or (n, dof) seeds tried first.
        retract_config: optional (..., dof) or (dof,) configuration preferred among solutions.
    Returns:
        IKResult with the problems' batch shape.
    """
    goals, seeds, retract, valid, batch = _ik_inputs(robot, goal, seed_config, retract_config, goal_set)
    return _solve_shaped_jit(robot, world, goals, key, seeds, retract, valid, config, batch)
