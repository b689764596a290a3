"""Trajectory optimisation (the seed's Sec. 2 / App. A) with dt re-optimisation.

Variables: T joint waypoints (T, dof) at a uniform dt; waypoints 0..HOLD are the start and the
last HOLD + 1 equal the final waypoint (for a joint goal, the goal), so the trajectory starts and
ends at rest in the stencils' terms, which is what the interpolation imposes (see
`trajectory.hold_ends`); seeds are resampled onto that layout, timed along their paths by a
rest-to-rest minimum-jerk profile. Costs: terminal pose (log-cosh) or terminal joint goal,
acceleration and jerk l2 on 5-point-stencil derivatives, position / velocity / acceleration / jerk
bound costs (on the stencils and, with interp_steps > 0, on the returned interpolant's samples),
self-collision, and world collision on the interpolated trajectory that is returned
(`interp_steps` samples per segment of its quintics, spheres inflated by the clearance the
between-sample check needs; position limits there too) or, with interp_steps = 0, swept world
collision on the waypoints with the speed metric. All seeds are optimised in parallel (optional
particle warm start + L-BFGS). Time discretisation: optimise at a large dt, retime to the limits
on the interpolant (times `finetune_dt_scale`), re-optimise at the new dt (`stages` - 1 times),
retime the last two stages' trajectories exactly on their interpolants, pick the best feasible one
(`finish_stages`), interpolate it to the output dt without the held ends' standstill.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion._pytree import pytree_dataclass
from jaxmotion.costs.backend import check_impl, self_cost, self_distance, swept_cost, world_cost, world_table
from jaxmotion.costs.collision import grow_spheres, sphere_world_distance
from jaxmotion.costs.pose import bound_cost, pose_cost_rt, pose_errors_rt
from jaxmotion.optim import LBFGSConfig, ParticleConfig, lbfgs_minimize, particle_minimize
from jaxmotion.planning.trajectory import (HOLD, SEED_TIMINGS, held, held_derivatives, hold_ends, interpolate,
                                          interpolated_limit_ratio, moving_duration, respace, sample_segments,
                                          stencil_derivatives)
from jaxmotion.planning.ik import goal_frames, scaled_pose_error
from jaxmotion.robot.kinematics import tool_frames_and_spheres
from jaxmotion.robot.model import Robot
from jaxmotion.world.world import World


@dataclasses.dataclass(frozen=True)
class TrajOptConfig:
    """Trajectory optimisation settings (frozen, hashable: a jit static argument)."""

    horizon: int = 32
    initial_dt: float = 0.15  # the large dt of the first optimisation (s)
    min_dt: float = 0.01
    max_dt: float = 1.0
    output_dt: float = 0.025
    max_output_steps: int = 400  # capacity of the interpolated trajectory (10 s at 0.025 s)
    terminal_position_weight: float = 1000.0
    terminal_rotation_weight: float = 500.0
    joint_goal_weight: float = 1000.0
    acceleration_weight: float = 1e-4
    jerk_weight: float = 1e-7
    bound_weight: float = 100.0
    bound_activation: float = 0.1  # velocity / acceleration / jerk costs start at (1 - a) * limit
    position_margin: float = 0.01  # rad kept from the position limits by the bound cost
    self_collision_weight: float = 500.0
    world_collision_weight: float = 500.0
    activation_distance: float = 0.025
    sweep_steps: int = 2  # swept samples per direction of the waypoint cost (used when interp_steps = 0)
    # > 0: world collision (and position limits) costed on the interpolated trajectory, this many
    # samples per waypoint segment (`interpolated_world_cost`); 0: swept cost on the waypoints
    interp_steps: int = 3
    # pose goals: each seed's final waypoint is held where its seed ends (an IK solution) while it
    # is optimised; False: free, pulled by the terminal pose cost
    hold_pose_goal_end: bool = True
    interp_margin: float = 0.6  # clearance kept, per unit of a sphere's travel in one output step
    # samples per waypoint segment of the final sphere-model check of the interpolant
    # (`interpolated_feasible`): its between-sample test (clearances at two consecutive samples adding
    # up to the distance travelled) is sound at any spacing but rejects fast motion past obstacles
    # when the samples are far apart. The output grid (output_dt, 400 samples for 10 s) spends most
    # of its samples on the standstill after a 2-4 s motion; 12 per segment (373 for the default
    # horizon) spaces them dt / 12 ~ 8 ms apart. On the 3 MotionBenchMaker problems the CPU still
    # failed in 3 attempts, the output-grid test alone rejected an otherwise feasible seed in 2; the
    # 24 the H100 had failed: 22 validated against 21 (bench/results/motion_gen_cpu_h100fails_finecheck.md)
    check_steps: int = 12
    position_tolerance: float = 0.005
    rotation_tolerance: float = 0.05
    joint_tolerance: float = 1e-3
    retime_margin: float = 1.02  # final dt = ratio * margin: limits are met with 2 % to spare
    # 40 L-BFGS iterations per stage (was 60): on an H100, 105 MotionBenchMaker pose goals one per
    # call, median plan 26.2 ms against 31.2 / 31.6 ms and 98th 48.8 against 58.8 / 61.3 ms, 105/105
    # validated either way, attempts 1.04 against 1.03, motion time 1.659 against 1.665 s
    # (bench/results/motion_gen_latency_s35_it40.md); 30 lost a problem (..._s35_it30.md). An older
    # CPU run (f091c20, motion_gen_cpu_trajopt40.md) matched 60 on the 7 hard problems but retried 4
    # of 27 easy ones against 1. The GPU plan is launch-bound: its time scales with iterations.
    # PlanConfig runs the later stages shorter (`refine_iterations` = 25)
    lbfgs: LBFGSConfig = LBFGSConfig(max_iterations=40, fixed_iterations=True, history=6,
                                     gradient_tol=1e-9, cost_delta_tol=0.0,
                                     line_search_scales=(0.01, 0.1, 0.3, 0.6, 1.0), step_clamp=0.2)
    stages: int = 3  # optimise at initial_dt, then re-optimise at the retimed dt (twice)
    # L-BFGS iterations of the re-optimisation stages (stage 1 on), which start from the previous
    # stage's optimised trajectory; None: lbfgs.max_iterations. Another count traces the stage body
    # twice (stage 0, then the rest), so the program takes longer to compile
    refine_iterations: Optional[int] = None
    # the retimed dt is scaled by this before the next stage (cuRobo's finetune_dt_scale): below 1 the
    # next stage starts past the limits and its bound costs reshape the trajectory into a faster one
    # (the final retime restores the limits exactly); 1: re-optimise at the limit-tight dt.
    # 3 stages at 0.8 (not 2 at 1.0): motion time -20% at the same success in two CPU runs of
    # bench/results/trajopt_timing_cpu_stages.md (joint and pose goals); 2 stages at 0.8 lost a problem
    # in the pose run, 0.7 lost two. The third stage costs half again the trajopt iterations of two.
    # 0.75 (not 0.8): motion time -2.8% to -6.1% and lower max jerk at the same success on 63 pose
    # goals one problem per call, one more retry in 63 (bench/results/motion_gen_cpu_finetune075.md)
    finetune_dt_scale: float = 0.75
    # how a seed's knots advance along its path (`trajectory.hold_ends`, `timing_profile`): "trapezoid"
    # (half-cosine speed ramps, 1.25x the mean speed at the peak), "minimum_jerk" (rest-to-rest quintic,
    # 1.875x) or "linear" (constant speed with a stop at each end)
    seed_timing: str = "trapezoid"
    # after every stage but the last, the optimised knots are re-spaced along their own path with this
    # timing (`trajectory.respace`; "none": off) before the retime: the next stage starts from a
    # trajectory whose speed follows the profile instead of one that crawls where the speed-scaled
    # collision margin made it slow, which then set the whole motion's dt.
    # bench/results/trajopt_timing_cpu.md has the CPU comparison behind both defaults
    respace_timing: str = "trapezoid"
    # the joint norm of `respace`'s arc length (2, or any p >= 1; inf: the largest joint step per
    # velocity limit, the time the step takes at the limits)
    respace_norm: float = 2.0
    # first stage whose cost bounds the interpolant's acceleration and jerk (`trajectory_cost`). In
    # stage 0, whose dt is far below the limits, they also reshape the path into a faster one: 14
    # MotionBenchMaker joint goals on the CPU config, motion time 5.69 -> 4.21 s at 11/14 either way
    interp_bounds_from_stage: int = 0
    particle: Optional[ParticleConfig] = None
    # collision costs: "auto" (the Pallas kernels on a GPU where they measured faster: world and swept
    # terms, self-collision from 8192 configurations; the jnp reference elsewhere), "kernel" or
    # "reference"; see costs/backend.py and bench/results/collision.md
    collision_impl: str = "auto"

    def __post_init__(self):
        check_impl(self.collision_impl)
        if self.seed_timing not in SEED_TIMINGS:
            raise ValueError(f"seed_timing must be one of {SEED_TIMINGS}, got {self.seed_timing!r}")
        if self.respace_timing not in SEED_TIMINGS + ("none",):
            raise ValueError(f"respace_timing must be 'none' or one of {SEED_TIMINGS}, got {self.respace_timing!r}")
        if not self.respace_norm >= 1.0:
            raise ValueError(f"respace_norm must be >= 1 (or inf), got {self.respace_norm!r}")
        if self.check_steps < 1:
            raise ValueError(f"check_steps must be >= 1, got {self.check_steps}")
        if self.refine_iterations is not None and (not isinstance(self.refine_iterations, int)
                                                   or self.refine_iterations < 0):
            raise ValueError(f"refine_iterations must be None or an int >= 0, got {self.refine_iterations!r}")

    def stage_groups(self) -> tuple:
        """((first stage, end stage, config of those stages), ...): runs of stages that share an
        L-BFGS iteration count, each one traced loop body."""
        n = self.refine_iterations
        if n is None or n == self.lbfgs.max_iterations or self.stages == 1:
            return ((0, self.stages, self),)
        refine = dataclasses.replace(self, lbfgs=dataclasses.replace(self.lbfgs, max_iterations=n))
        return ((0, 1, self), (1, self.stages, refine))

    def for_stage(self, s: int) -> "TrajOptConfig":
        """The config stage s (static) runs with."""
        return next(c for lo, hi, c in self.stage_groups() if lo <= s < hi)


@pytree_dataclass
class TrajOptResult:
    """Per problem (seeds reduced to the chosen one).

    success: () bool; q/qd/qdd/qddd: (max_output_steps, dof) interpolated at output_dt, holding the
    final state after `length` samples; length: () valid samples; dt: () coarse dt after retiming;
    coarse: (T, dof) optimised waypoints; motion_time: () s; position_error / rotation_error: ();
    collision_free, within_limits: () bool, at the coarse waypoints and along the interpolant
    (`interpolated_feasible`); seed_index: ().
    """

    success: jax.Array
    q: jax.Array
    qd: jax.Array
    qdd: jax.Array
    qddd: jax.Array
    length: jax.Array
    dt: jax.Array
    coarse: jax.Array
    motion_time: jax.Array
    position_error: jax.Array
    rotation_error: jax.Array
    joint_error: jax.Array
    collision_free: jax.Array
    within_limits: jax.Array
    seed_index: jax.Array

    @staticmethod
    def zeros(cfg: TrajOptConfig, dof: int, dtype) -> "TrajOptResult":
        """A failed, all-zero result of `optimize_trajectory`'s shapes (e.g. a loop's initial carry;
        built directly, as a `jax.eval_shape` would trace the whole optimisation once more)."""
        T, n = cfg.horizon, cfg.max_output_steps
        f = lambda *shape: jnp.zeros(shape, dtype)  # noqa: E731
        b, i = jnp.zeros((), bool), jnp.zeros((), jnp.int32)
        return TrajOptResult(success=b, q=f(n, dof), qd=f(n, dof), qdd=f(n, dof), qddd=f(n, dof), length=i,
                             dt=f(), coarse=f(T, dof), motion_time=f(), position_error=f(), rotation_error=f(),
                             joint_error=f(), collision_free=b, within_limits=b, seed_index=i)


def _assemble(x, start, goal_q, joint_goal: bool):
    return held(x, start, goal_q if joint_goal else x[-1])


def trajectory_cost(x, dt, robot: Robot, world: Optional[World], start, goal_pose, goal_q,
                    cfg: TrajOptConfig, joint_goal: bool, interp_bounds=1.0, end_jerk_bounds=1.0, clearance=0.0,
                    goal_frames_=None, table=None):
    """Cost of one seed x (T, dof) at timestep dt.

    `goal_frames_`, `table`: `goal_frames(goal_pose)` and `backend.world_table(world, impl)` where the
    caller has them, computed once outside the solver loop (XLA left both in the loop body: about
    five launches per iteration on a GPU).

    `clearance` (m, may be traced; () or per sphere (S,)): spheres grown by it in the world-collision
    term only (motion generation's retries after a mesh hit, `PlanConfig.retry_clearance`).

    With `cfg.interp_steps = m > 0` the world-collision and position-limit terms also see the
    interpolated trajectory that `finish_trajectories` returns (`sample_segments`: m samples per
    segment of the same quintics, differentiated through); the waypoints are every m-th sample, so
    one forward kinematics call serves both, and the world term is `interpolated_world_cost` in place
    of the swept cost. With m = 0 the world term is the swept cost on the waypoints."""
    traj = _assemble(x, start, goal_q, joint_goal)
    m = cfg.interp_steps
    # every derivative and interpolant sample the cost uses, as rows of one product (`held_derivatives`):
    # stencil velocity / acceleration / jerk, the interpolant's ((T-1) m + 1, dof) samples (the knots
    # with m = 0; qs[::m] == traj) with their accelerations and jerks, and the segments' end jerks
    y, rows = held_derivatives(traj, dt, m)
    qs = y[rows["positions"]]
    if m > 0 and world is not None:
        R, t, samples = tool_frames_and_spheres(robot, qs)
        R, t, spheres = R[::m], t[::m], samples[::m]
    else:
        R, t, spheres = tool_frames_and_spheres(robot, traj)  # (T, n_tools, 3, 3), (T, n_tools, 3), (T, S, 4)
    cost = 0.0
    if joint_goal:
        cost += cfg.joint_goal_weight * jnp.sum((traj[-1] - goal_q) ** 2)
    else:
        # goal_pose (G, n_tools, 7): a goal set pulls towards its nearest goal
        gR, gt = goal_frames(goal_pose) if goal_frames_ is None else goal_frames_
        cost += jnp.min(jnp.sum(pose_cost_rt(R[-1][None], t[-1][None], gR, gt, cfg.terminal_position_weight,
                                             cfg.terminal_rotation_weight), axis=-1))
    cost += _limit_and_smoothness_cost(y, rows, robot, cfg, interp_bounds, end_jerk_bounds)
    cost += cfg.self_collision_weight * jnp.sum(self_cost(spheres, robot.self_collision_pairs,
                                                         robot.self_collision_buffer, cfg.collision_impl))
    if world is not None:
        if m == 0:
            cost += cfg.world_collision_weight * jnp.sum(swept_cost(
                world, grow_spheres(spheres, clearance), dt, cfg.activation_distance, cfg.sweep_steps, True,
                cfg.collision_impl, table))
        else:
            cost += cfg.world_collision_weight * interpolated_world_cost(samples, dt, world, cfg, clearance, table)
    return cost


def _limit_and_smoothness_cost(y, rows, robot: Robot, cfg: TrajOptConfig, interp_bounds, end_jerk_bounds):
    """The acceleration and jerk l2 terms and every bound cost of `trajectory_cost`, on the rows y (R,
    dof) of `held_derivatives`, as one weighted sum over them: sum_r w_r bound_cost(y_r / d_r, lo_r,
    up_r) + l_r |y_r|^2. Rows and weights:
    - stencil velocity, acceleration, jerk: bound_weight on y / limit in [-1, 1], the limits (1 -
      bound_activation) x the robot's; acceleration_weight and jerk_weight l2 on the last two;
    - positions (the interpolant's samples, or the knots with interp_steps m = 0): the limits less
      position_margin, 100 bound_weight at the knots plus 100 bound_weight / m at every sample: the
      interpolant can pass a limit between knots that keep to it;
    - the samples' acceleration and jerk, interp_bounds x bound_weight / m: where a moving knot meets
      a held end (zero velocity there, not the stencil's) the last segment brakes hard; that spike set
      the final retime of MotionBenchMaker plans at 3x the stencil's acceleration. `interp_bounds`
      (trajopt_stage: 1 from stage `interp_bounds_from_stage` on, else 0);
    - the segments' end jerks (the left limits at the knots, which the samples, holding each segment's
      jerk from the right, miss), end_jerk_bounds x interp_bounds x bound_weight / m (trajopt_stage:
      from the second stage on, where dt is near the limits; in the first, at an arbitrary dt, the spike
      into the held end only says how long the motion must be, which the retime sets). Unseen, that
      braking set the final retime of 12 of 14 CPU-config MotionBenchMaker plans, at about twice the
      largest sampled jerk."""
    m = cfg.interp_steps
    a = 1.0 - cfg.bound_activation
    vm, am, jm = robot.velocity_limit * a, robot.acceleration_limit * a, robot.jerk_limit * a
    lo, up = robot.lower + cfg.position_margin, robot.upper - cfg.position_margin
    n = lambda name: rows[name].stop - rows[name].start  # noqa: E731
    bw = cfg.bound_weight
    knot = (np.arange(n("positions")) % max(m, 1)) == 0
    pos_w = bw * 100.0 * knot + (bw * 100.0 / m if m > 0 else 0.0)
    sample_w = interp_bounds * bw / max(m, 1)
    parts = [  # (block, weight: scalar or per row, divisor, lower, upper, l2 weight)
        ("velocity", bw, vm, -1.0, 1.0, 0.0),
        ("acceleration", bw, am, -1.0, 1.0, cfg.acceleration_weight),
        ("jerk", bw, jm, -1.0, 1.0, cfg.jerk_weight),
        ("positions", pos_w, 1.0, lo, up, 0.0),
        ("sample_accelerations", sample_w, am, -1.0, 1.0, 0.0),
        ("sample_jerks", sample_w, jm, -1.0, 1.0, 0.0),
        ("end_jerks", end_jerk_bounds * sample_w, jm, -1.0, 1.0, 0.0)]

    def stack(i, *shape):  # field i of every block, broadcast to (rows, *shape) and stacked: (R, *shape)
        return jnp.concatenate([jnp.broadcast_to(jnp.asarray(p[i], y.dtype), (n(p[0]),) + shape) for p in parts])
    dof = y.shape[-1]
    w, l2 = stack(1), stack(5)
    d, lower, upper = stack(2, dof), stack(3, dof), stack(4, dof)
    return jnp.sum(w * bound_cost(y / d, lower, upper) + l2 * jnp.sum(y * y, axis=-1))


def interpolated_world_cost(samples, dt, world: World, cfg: TrajOptConfig, clearance=0.0, table=None):
    """World-collision cost of sphere samples (n, S, 4) of the interpolated trajectory, taken
    `cfg.interp_steps` = m per segment at a waypoint spacing dt (`sample_segments` + kinematics).

    The discrete cost (activation distance `activation_distance`) of each sample's spheres, each
    inflated by `interp_margin` times the distance it travels in one output step (`output_dt`)
    there (estimated from its larger neighbouring sample step; not differentiated): that is the
    clearance a between-sample test on the output grid demands (clearances at both ends adding up
    to 1.05 x the travel), with some to spare for the final retime; `interpolated_feasible` samples
    finer (`check_steps`) and needs less. Summed and divided by m, so the term weighs like one
    discrete cost per waypoint. `clearance`: grown by that much more; `table`: as in `trajectory_cost`."""
    m = cfg.interp_steps
    c, r = samples[..., :3], samples[..., 3]
    step = jnp.sqrt(jnp.sum((c[1:] - c[:-1]) ** 2, axis=-1) + 1e-12)  # (n-1, S), per dt / m
    step = jnp.maximum(jnp.pad(step, ((1, 0), (0, 0))), jnp.pad(step, ((0, 1), (0, 0))))
    margin = jax.lax.stop_gradient(cfg.interp_margin * step * (cfg.output_dt * m / dt))
    inflated = grow_spheres(samples, margin + clearance)
    return jnp.sum(world_cost(world, inflated, cfg.activation_distance, cfg.collision_impl, table)) / m


def evaluate_trajectory(traj, dt, robot: Robot, world: Optional[World], goal_pose, goal_q,
                        cfg: TrajOptConfig, joint_goal: bool):
    """Feasibility of waypoints (T, dof): terminal errors, collision-free, within position limits."""
    R, t, spheres = tool_frames_and_spheres(robot, traj)
    gR, gt = goal_frames(goal_pose)
    pe, re = pose_errors_rt(R[-1][None], t[-1][None], gR, gt)  # (G, n_tools)
    pe, re = jnp.max(pe, -1), jnp.max(re, -1)
    g = jnp.argmin(scaled_pose_error(pe, re, cfg))
    pe, re = pe[g], re[g]
    je = jnp.max(jnp.abs(traj[-1] - goal_q))
    reached = (je <= cfg.joint_tolerance) if joint_goal else (
        (pe <= cfg.position_tolerance) & (re <= cfg.rotation_tolerance))
    free = jnp.all(self_distance(spheres, robot.self_collision_pairs, robot.self_collision_buffer,
                                 cfg.collision_impl) >= 0.0)
    if world is not None:
        free &= jnp.all(sphere_world_distance(world, spheres) >= 0.0)
    within = jnp.all((traj >= robot.lower - 1e-6) & (traj <= robot.upper + 1e-6))
    return reached, free, within, pe, re, je


def samples_feasible(q, robot: Robot, world: Optional[World]):
    """(collision-free, within position limits) of a sampled trajectory q (n, dof), e.g. the output of
    `interpolate`: checked at every sample and, for the world, between samples too: a sphere whose
    clearances d0, d1 at two consecutive samples add up to more than the distance it moves between
    them (d0 + d1 >= l) stays clear in between, because the distance is 1-Lipschitz in the centre
    (5 % is added to the chord for the arc)."""
    spheres = tool_frames_and_spheres(robot, q)[2]  # (n, S, 4)
    free = jnp.all(self_distance(spheres, robot.self_collision_pairs, robot.self_collision_buffer) >= 0.0)
    if world is not None:
        d = sphere_world_distance(world, spheres)  # (n, S)
        step = jnp.sqrt(jnp.sum((spheres[1:, :, :3] - spheres[:-1, :, :3]) ** 2, axis=-1))
        free &= jnp.all(d >= 0.0) & jnp.all(d[1:] + d[:-1] >= 1.05 * step)
    within = jnp.all((q >= robot.lower - 1e-6) & (q <= robot.upper + 1e-6))
    return free, within


def interpolated_feasible(traj, dt, robot: Robot, world: Optional[World], cfg: TrajOptConfig):
    """`samples_feasible` of the interpolant that `interpolate` samples for the waypoints traj (T, dof)
    at dt, not only of its waypoints (between them the quintic can cut through an obstacle the
    waypoints clear): at `cfg.check_steps` samples per segment (`sample_segments`), the between-sample
    test covering the rest, so the whole continuous trajectory is checked, output samples included."""
    return samples_feasible(sample_segments(traj, dt, cfg.check_steps), robot, world)


def _optimize_seeds(seeds, dts, robot, world, start, goal_pose, goal_q, cfg, joint_goal, lbfgs_cfg, key,
                    interp_bounds=1.0, end_jerk_bounds=1.0, clearance=0.0):
    # loop invariants, built once outside the solver loop
    # a pose goal with a held end is optimised as the joint goal of the seed's end: no pose term
    held_end = cfg.hold_pose_goal_end and not joint_goal
    frames = None if joint_goal or held_end else goal_frames(goal_pose)
    table = world_table(world, cfg.collision_impl)

    def one(x0, dt, k):
        gq, jg = goal_q, joint_goal
        if held_end:
            # pose goal: hold the seed's end (an IK solution, exact and collision-free) instead of
            # letting the collision term push it off a goal that sits within the activation distance
            gq, jg = x0[-1], True
        fun = lambda x: trajectory_cost(x, dt, robot, world, start, goal_pose, gq, cfg, jg, interp_bounds,  # noqa
                                        end_jerk_bounds, clearance, frames, table)
        if cfg.particle is not None and cfg.particle.iterations > 0:
            x0 = particle_minimize(fun, x0, k, config=cfg.particle, lower=robot.lower, upper=robot.upper).x
        res = lbfgs_minimize(fun, x0, config=lbfgs_cfg, lower=robot.lower, upper=robot.upper)
        x = jnp.where(jnp.all(jnp.isfinite(res.x)), res.x, x0)
        return _assemble(x, start, gq, jg)

    keys = jax.random.split(key, seeds.shape[0])
    return jax.vmap(one)(seeds, dts, keys)


def check_horizon(cfg: TrajOptConfig) -> None:
    if cfg.horizon < 2 * HOLD + 3:
        raise ValueError(f"TrajOptConfig.horizon must be >= {2 * HOLD + 3} (the ends hold {HOLD} extra "
                         f"waypoints each), got {cfg.horizon}")


def prepare_seeds(seeds, timing: str = "trapezoid"):
    """Seeds (N, T, dof) resampled onto the held layout (start / end repeated HOLD times), with the
    knots timed along each seed's path by `timing` (`trajectory.hold_ends`)."""
    return jax.vmap(lambda q: hold_ends(q, timing=timing))(seeds)


def trajopt_stage(robot: Robot, world: Optional[World], start, traj, dt, goal_pose, goal_q, key, i,
                  cfg: TrajOptConfig, joint_goal: bool, clearance=0.0):
    """Stage i: optimise all seeds (N, T, dof) at their dts (N,) (world term grown by `clearance`,
    `trajectory_cost`), then retime each to its limits on its interpolant, times
    `cfg.finetune_dt_scale`. Returns (the next stage's trajectories: the optimised ones, re-spaced
    before a next stage, new dts, the optimised trajectories as they are)."""
    vmax, amax, jmax = robot.velocity_limit, robot.acceleration_limit, robot.jerk_limit
    interp_bounds = jnp.where(i >= cfg.interp_bounds_from_stage, 1.0, 0.0)
    traj = optimised = _optimize_seeds(traj, dt, robot, world, start, goal_pose, goal_q, cfg, joint_goal, cfg.lbfgs,
                                       jax.random.fold_in(key, i), interp_bounds, jnp.where(i >= 1, 1.0, 0.0), clearance)
    if cfg.respace_timing != "none" and cfg.stages > 1:
        spaced = jax.vmap(lambda x: respace(x, 1.0 / vmax, timing=cfg.respace_timing, norm=cfg.respace_norm))(traj)
        traj = jnp.where(i < cfg.stages - 1, spaced, traj)
    # retimed on the interpolant (what finish_trajectories retimes too), not the waypoint stencils,
    # which miss its braking into a held end
    ratio = jax.vmap(lambda x, d: interpolated_limit_ratio(x, d, cfg.output_dt, cfg.max_output_steps, vmax, amax,
                                                           jmax))(traj, dt)
    return traj, jnp.clip(dt * ratio * cfg.finetune_dt_scale, cfg.min_dt, cfg.max_dt), optimised


def finish_stages(robot: Robot, world: Optional[World], last, last_dt, prev, prev_dt, goal_pose, goal_q,
                  cfg: TrajOptConfig, joint_goal: bool) -> TrajOptResult:
    """`finish_trajectories` over the last stage's optimised trajectories (N, T, dof) at the dts they
    were optimised at (N,) and the previous stage's (with one stage: the seeds). Re-optimised at a dt
    below its limits, a seed can end in collision where the slower trajectory it came from was free;
    the final choice takes the fastest feasible of both. seed_index is the seed's, in [0, N)."""
    res = finish_trajectories(robot, world, jnp.concatenate([last, prev]), jnp.concatenate([last_dt, prev_dt]),
                              goal_pose, goal_q, cfg, joint_goal)
    return res.replace(seed_index=res.seed_index % last.shape[0])


def final_checks(robot: Robot, world: Optional[World], traj2, dt1, goal_pose, goal_q, cfg: TrajOptConfig,
                 joint_goal: bool) -> dict:
    """Final retime of each optimised seed (N, T, dof) at its dt (N,) on its interpolated trajectory
    (exact up to the margin) and the checks at the new dt, each (N,): dt2, reached, free (waypoints),
    path_free (interpolant), within, path_within, motion_time (the held ends' standstill trimmed),
    fits (the output capacity), position_error, rotation_error, joint_error."""
    vmax, amax, jmax = robot.velocity_limit, robot.acceleration_limit, robot.jerk_limit
    n_out = cfg.max_output_steps
    ratio2 = jax.vmap(lambda x, dt: interpolated_limit_ratio(x, dt, cfg.output_dt, n_out, vmax, amax, jmax))(
        traj2, dt1)
    dt2 = jnp.maximum(dt1 * ratio2 * cfg.retime_margin, cfg.min_dt)
    reached, free, within, pe, re, je = jax.vmap(
        lambda x, dt: evaluate_trajectory(x, dt, robot, world, goal_pose, goal_q, cfg, joint_goal))(traj2, dt2)
    # every seed's interpolant is checked; only the chosen seed is interpolated to the output dt
    path_free, path_within = jax.vmap(lambda x, dt: interpolated_feasible(x, dt, robot, world, cfg))(traj2, dt2)
    motion_time = jax.vmap(moving_duration)(traj2, dt2)
    return dict(dt2=dt2, reached=reached, free=free, path_free=path_free, within=within, path_within=path_within,
                motion_time=motion_time, fits=motion_time <= (n_out - 1) * cfg.output_dt, position_error=pe,
                rotation_error=re, joint_error=je)


def finish_trajectories(robot: Robot, world: Optional[World], traj2, dt1, goal_pose, goal_q,
                        cfg: TrajOptConfig, joint_goal: bool) -> TrajOptResult:
    """Final retime of each optimised seed on its interpolated trajectory (exact up to the margin),
    feasibility, best-seed selection and interpolation to the output dt."""
    jmax, n_out = robot.jerk_limit, cfg.max_output_steps
    c = final_checks(robot, world, traj2, dt1, goal_pose, goal_q, cfg, joint_goal)
    dt2, reached, motion_time, fits = c["dt2"], c["reached"], c["motion_time"], c["fits"]
    pe, re, je = c["position_error"], c["rotation_error"], c["joint_error"]
    free, within = c["free"] & c["path_free"], c["within"] & c["path_within"]
    ok = reached & free & within & fits & jnp.isfinite(dt2)
    # the seed's blend of pose error, jerk and motion time, feasible seeds first
    jerk = jax.vmap(lambda x, dt: jnp.max(jnp.abs(stencil_derivatives(x, dt)[2]) / jmax))(traj2, dt2)
    err = (je / cfg.joint_tolerance) if joint_goal else scaled_pose_error(pe, re, cfg)
    score = motion_time + 0.1 * jerk + 0.1 * err
    score = jnp.where(ok, score, 1e6 + err + 1e3 * (~free))
    score = jnp.where(jnp.isfinite(score), score, jnp.inf)
    best = jnp.argmin(score)
    qb, qd, qdd, qddd, length = interpolate(traj2[best], dt2[best], cfg.output_dt, n_out, True)
    return TrajOptResult(success=ok[best], q=qb, qd=qd, qdd=qdd, qddd=qddd,
                         length=length, dt=dt2[best], coarse=traj2[best],
                         motion_time=motion_time[best], position_error=pe[best], rotation_error=re[best],
                         joint_error=je[best], collision_free=free[best], within_limits=within[best],
                         seed_index=best.astype(jnp.int32))


def optimize_trajectory(robot: Robot, world: Optional[World], start, seeds, goal_pose, goal_q, key,
                        cfg: TrajOptConfig, joint_goal: bool, clearance=0.0) -> TrajOptResult:
    """Optimise all seeds (N, T, dof) for one problem, with dt re-optimisation; pick the best.

    goal_pose: (G, n_tools, 7) goal set (G = 1 for one pose; ignored for a joint goal); goal_q: (dof,)
    (ignored for a pose goal).
    Seeds are resampled onto the held layout (`prepare_seeds`); their ends are replaced by the start
    and (joint goals) the goal. `clearance` (m): extra world clearance of the cost (`trajectory_cost`);
    the final feasibility check is the unchanged sphere model's.
    """
    check_horizon(cfg)
    N = seeds.shape[0]
    seeds = prepare_seeds(seeds, cfg.seed_timing)
    dt0 = jnp.full((N,), cfg.initial_dt, seeds.dtype)

    # stages of one iteration count share one traced body (`TrajOptConfig.stage_groups`; less to
    # compile): optimise at the large dt, retime each seed to its limits, then re-optimise at the new
    # dt (jerk is in the cost)
    def run(lo, hi, c, carry):
        def stage(i, carry):
            traj, dt, last, last_dt, _, _ = carry
            nxt, new_dt, optimised = trajopt_stage(robot, world, start, traj, dt, goal_pose, goal_q, key, i, c,
                                                   joint_goal, clearance)
            return nxt, new_dt, optimised, dt, last, last_dt

        return jax.lax.fori_loop(lo, hi, stage, carry)

    carry = (seeds, dt0) * 3
    for lo, hi, c in cfg.stage_groups():
        carry = run(lo, hi, c, carry)
    _, _, last, last_dt, prev, prev_dt = carry
    return finish_stages(robot, world, last, last_dt, prev, prev_dt, goal_pose, goal_q, cfg, joint_goal)


def linear_seed(start, goal, T: int):
    """Straight joint-space line (T, dof)."""
    s = jnp.linspace(0.0, 1.0, T, dtype=start.dtype)[:, None]
    return start + s * (goal - start)


def via_seed(start, via, goal, T: int):
    """Piecewise-linear start -> via -> goal (T, dof)."""
    h = T // 2
    return jnp.concatenate([linear_seed(start, via, h + 1)[:-1], linear_seed(via, goal, T - h)], axis=0)
