"""Model-predictive control: a receding-horizon particle (MPPI) controller on the joint state.

cuRobo's reactive mode. Every control step, from the measured state (q, qd, qdd):
1. draw P acceleration sequences (H, dof) around the warm-started mean (`optim.particle`);
2. roll each out through a double integrator at `dt` and score it: goal attraction at every step
   with a heavier terminal step (pose, goal set or joint goal), world and self collision of the
   robot's spheres, position / velocity / jerk limits, the speed left at the horizon's end (every
   rollout must be able to stop inside the horizon) and a small acceleration penalty;
3. move the mean toward the exponentially weighted average of the rollouts (`iterations` times);
4. command the mean's first step, clipped so that the executed acceleration, velocity and jerk
   never exceed the robot's limits; shift the mean one step for the next call.

Costs are normalised by their spread over the particles before weighting, so `beta` is unit-free.
The world is an argument of every step: obstacles may move between calls without a recompile.
`mpc_rollout` runs the closed loop under perfect tracking in one `lax.scan` (simulation, tests,
benchmarks). Everything is a pure function of pytrees: jit, vmap (many robots / problems) and
shard as any other.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion import status as st
from jaxmotion._host import device_leaves
from jaxmotion._pytree import pytree_dataclass, static_field
from jaxmotion.costs.backend import check_impl, self_cost, self_distance, world_cost
from jaxmotion.costs.collision import sphere_world_distance
from jaxmotion.costs.pose import bound_cost, pose_cost_rt, pose_errors_rt
from jaxmotion.optim.particle import ParticleConfig, particle_init, particle_shift, particle_update
from jaxmotion.planning.ik import goal_frames, scaled_pose_error
from jaxmotion.planning.motion_gen import _as_batch_of_one, _split_goal
from jaxmotion.robot.kinematics import tool_frames_and_spheres
from jaxmotion.robot.model import Robot
from jaxmotion.world.world import World


@pytree_dataclass
class MPCConfig:
    """MPC settings: static sizes (changing them recompiles) and traced weights / tunables.

    Actions are joint accelerations in units of the robot's acceleration limits, so `init_std` and
    `min_std` are fractions of those limits.
    """

    horizon: int = static_field(default=30)  # H steps of dt (0.6 s at the default dt)
    num_particles: int = static_field(default=128)  # rollouts per iteration (the mean is one of them)
    # noise is drawn at this many knots over the horizon and interpolated linearly: smooth perturbations
    # explore coherently (independent per-step noise mostly adds jerk and averages out)
    noise_knots: int = static_field(default=4)
    iterations: int = static_field(default=2)  # particle iterations per control step
    collision_impl: str = static_field(default="reference")  # "reference" / "pallas" / "auto"
    dt: float = 0.02  # s, control period and rollout step
    beta: float = 0.1  # temperature on costs normalised to their spread over the particles
    k_mu: float = 0.9  # mean step toward the weighted average
    init_std: float = 0.3  # starting sampling std (fraction of the acceleration limit)
    k_sigma: float = 0.5  # std step toward the weighted spread of the rollouts (it shrinks near the goal)
    min_std: float = 0.01
    position_weight: float = 1000.0  # goal attraction at every rollout step (~10 per m, linear regime)
    rotation_weight: float = 30.0  # times 3 - trace(R_goal^T R) = 2 (1 - cos angle)
    position_scale: float = 100.0  # 1 / m: the pose cost is quadratic within ~1 cm, linear beyond
    joint_weight: float = 10.0  # joint goals: squared joint distance
    terminal_weight: float = 10.0  # multiplies the last step's goal cost
    world_collision_weight: float = 5000.0
    self_collision_weight: float = 5000.0
    activation_distance: float = 0.025  # m, collision cost starts this far from obstacles
    bound_weight: float = 100.0  # position limits (with position_margin), velocity and jerk limits
    position_margin: float = 0.01  # rad inside the position limits
    limit_scale: float = 0.95  # rollouts aim within this fraction of the velocity / jerk limits
    stop_weight: float = 1.0  # squared speed (rad/s) at the horizon's end
    acceleration_weight: float = 1e-3  # squared normalised accelerations
    position_tolerance: float = 0.005  # m, `reached` (pose goals)
    rotation_tolerance: float = 0.05  # rad
    joint_tolerance: float = 0.01  # rad, `reached` (joint goals)
    speed_tolerance: float = 0.05  # rad/s: `reached` also needs the arm (nearly) at rest

    def __post_init__(self):
        for name in ("horizon", "num_particles", "iterations", "noise_knots"):
            v = getattr(self, name)
            low = 4 if name == "num_particles" else 1  # the mean, coasting and braking ride along
            if not isinstance(v, int) or v < low:
                raise ValueError(f"MPCConfig.{name} must be an int >= {low}, got {v!r}")
        check_impl(self.collision_impl)
        if isinstance(self.dt, (int, float)) and not self.dt > 0:
            raise ValueError(f"MPCConfig.dt must be > 0, got {self.dt}")

    def particle_config(self) -> ParticleConfig:
        return ParticleConfig(num_particles=self.num_particles, iterations=self.iterations, include_mean=True,
                              beta=1.0, k_mu=self.k_mu, k_sigma=self.k_sigma, init_std=self.init_std,
                              min_std=self.min_std)


@pytree_dataclass
class MPCState:
    """The controller's memory between steps: the warm-start action mean and std, and the PRNG key."""

    mean: jax.Array  # (H, dof) accelerations / acceleration limit
    std: jax.Array  # (H, dof) sampling std, same units
    key: jax.Array
    steps: jax.Array  # () int32, control steps taken


@pytree_dataclass
class MPCCommand:
    """One control step's output. `q`, `qd`, `qdd` are the state to reach after `dt` (command it to a
    position / velocity controller); never NaN: a bad input holds or brakes (see `status`)."""

    q: jax.Array  # (dof,)
    qd: jax.Array  # (dof,)
    qdd: jax.Array  # (dof,) the executed acceleration over the step
    status: jax.Array  # () int32: SUCCESS, IN_COLLISION (the next state collides), JOINT_LIMITS,
    #   INVALID_START (non-finite state), INVALID_GOAL (non-finite goal)
    reached: jax.Array  # () bool: the current state is within the goal tolerances and at rest
    position_error: jax.Array  # () m, current state (pose goals; 0 for joint goals)
    rotation_error: jax.Array  # () rad
    joint_error: jax.Array  # () rad, max |q - goal| (joint goals; 0 for pose goals)
    cost: jax.Array  # () the commanded mean rollout's cost
    world_distance: jax.Array  # () m, smallest sphere-obstacle distance along the commanded rollout


@pytree_dataclass
class MPCRollout:
    """`mpc_rollout`'s closed loop: states 0..steps (state 0 is the start), per-step commands' info."""

    q: jax.Array  # (steps + 1, dof)
    qd: jax.Array
    qdd: jax.Array
    status: jax.Array  # (steps,)
    reached: jax.Array  # (steps,) at the state each step started from
    position_error: jax.Array  # (steps,)
    rotation_error: jax.Array
    joint_error: jax.Array
    world_distance: jax.Array  # (steps,)
    state: MPCState  # the controller's memory after the last step


def mpc_init(robot: Robot, config: MPCConfig = MPCConfig(), key=None) -> MPCState:
    """A fresh controller: zero-acceleration mean."""
    key = jax.random.PRNGKey(0) if key is None else key
    shape = (config.horizon, robot.dof)
    return MPCState(mean=jnp.zeros(shape, jnp.float32), std=jnp.full(shape, config.init_std, jnp.float32), key=key,
                    steps=jnp.int32(0))


def _knot_matrix(horizon: int, knots: int):
    """(H, K) linear interpolation from K knots spread over the horizon (static)."""
    k = min(max(knots, 1), horizon)
    if k == 1:
        return jnp.ones((horizon, 1), jnp.float32)
    pos = np.linspace(0.0, k - 1, horizon)
    M = np.maximum(0.0, 1.0 - np.abs(pos[:, None] - np.arange(k)[None]))
    return jnp.asarray(M, jnp.float32)


def _brake_actions(robot: Robot, qd, cfg: MPCConfig):
    """(H, dof) normalised accelerations that bring qd to rest over the first few steps."""
    steps = jnp.maximum(jnp.ceil(jnp.max(jnp.abs(qd) / (0.5 * robot.acceleration_limit)) / cfg.dt), 1.0)
    a = jnp.clip(-qd / (steps * cfg.dt) / robot.acceleration_limit, -1.0, 1.0)
    return jnp.where((jnp.arange(cfg.horizon) < steps)[:, None], a[None], 0.0)


def _integrate(q, qd, acc, dt):
    """Double integrator: accelerations (H, dof) from (q, qd) -> positions and velocities after each step."""
    def step(c, a):
        q, v = c
        nq, nv = q + v * dt + 0.5 * a * dt * dt, v + a * dt
        return (nq, nv), (nq, nv)

    _, (qs, vs) = jax.lax.scan(step, (q, qd), acc)
    return qs, vs


def _goal_cost(robot, qs, gR, gt, goal_q, cfg: MPCConfig, joint_goal: bool):
    """(H,) goal cost per rollout step, weighted, the goal set's best member; and (R, t, spheres)."""
    R, t, spheres = tool_frames_and_spheres(robot, qs)  # (H, n_tools, 3, 3), (H, n_tools, 3), (H, S, 4)
    H = qs.shape[0]
    w = jnp.where(jnp.arange(H) == H - 1, cfg.terminal_weight, 1.0)
    if joint_goal:
        return jnp.sum(w * jnp.sum((qs - goal_q) ** 2, -1)) * cfg.joint_weight, spheres
    c = pose_cost_rt(R[:, None], t[:, None], gR[None], gt[None], cfg.position_weight, cfg.rotation_weight,
                     cfg.position_scale).sum(-1)  # (H, G)
    return jnp.min(jnp.sum(w[:, None] * c, axis=0)), spheres


def rollout_cost(robot: Robot, world: Optional[World], q, qd, qdd, actions, gR, gt, goal_q, cfg: MPCConfig,
                 joint_goal: bool):
    """Cost of one action sequence (H, dof) (normalised accelerations) from the state (q, qd, qdd)."""
    amax, vmax, jmax = robot.acceleration_limit, robot.velocity_limit, robot.jerk_limit
    acc = actions * amax
    qs, vs = _integrate(q, qd, acc, cfg.dt)
    cost, spheres = _goal_cost(robot, qs, gR, gt, goal_q, cfg, joint_goal)
    jerk = jnp.diff(jnp.concatenate([qdd[None], acc]), axis=0) / cfg.dt
    s = cfg.limit_scale
    lim = (100.0 * bound_cost(qs, robot.lower + cfg.position_margin, robot.upper - cfg.position_margin)
           + bound_cost(vs / (vmax * s), -1.0, 1.0) + bound_cost(jerk / (jmax * s), -1.0, 1.0))
    cost += cfg.bound_weight * jnp.sum(lim)
    cost += cfg.stop_weight * jnp.sum(vs[-1] ** 2) + cfg.acceleration_weight * jnp.sum(actions ** 2)
    cost += cfg.self_collision_weight * jnp.sum(self_cost(spheres, robot.self_collision_pairs,
                                                          robot.self_collision_buffer, cfg.collision_impl))
    if world is not None:
        cost += cfg.world_collision_weight * jnp.sum(world_cost(world, spheres, cfg.activation_distance,
                                                                cfg.collision_impl))
    return cost


def _command(robot: Robot, q, qd, qdd, a, dt):
    """The executed acceleration: `a` within the jerk and acceleration limits, then the velocity limits."""
    amax, vmax, jmax = robot.acceleration_limit, robot.velocity_limit, robot.jerk_limit
    lo = jnp.maximum(qdd - jmax * dt, -amax)
    hi = jnp.minimum(qdd + jmax * dt, amax)
    a = jnp.clip(a, lo, hi)
    # velocity wins over jerk where both cannot hold (braking at the limit); the cost keeps the mean
    # inside limit_scale of both, so this rarely binds
    a = jnp.clip(a, (-vmax - qd) / dt, (vmax - qd) / dt)
    a = jnp.clip(a, -amax, amax)
    return q + qd * dt + 0.5 * a * dt * dt, qd + a * dt, a


def _current_errors(R, t, q, gR, gt, goal_q, cfg: MPCConfig, joint_goal: bool):
    """Errors of the measured state q (dof,), its tool frames R (n_tools, 3, 3), t (n_tools, 3)."""
    if joint_goal:
        z = jnp.zeros((), q.dtype)
        return z, z, jnp.max(jnp.abs(q - goal_q))
    pe, re = pose_errors_rt(R[None], t[None], gR, gt)  # (G, n_tools)
    best = jnp.argmin(scaled_pose_error(jnp.max(pe, -1), jnp.max(re, -1), cfg))
    return jnp.max(pe[best]), jnp.max(re[best]), jnp.zeros((), q.dtype)


def _step(robot: Robot, world: Optional[World], state: MPCState, q, qd, qdd, goal_pose, goal_q,
          cfg: MPCConfig, joint_goal: bool):
    dof = robot.dof
    pcfg = cfg.particle_config()
    state_ok = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd)) & jnp.all(jnp.isfinite(qdd))
    goal_ok = jnp.all(jnp.isfinite(goal_q)) if joint_goal else jnp.all(jnp.isfinite(goal_pose))
    # sanitised inputs: the optimisation always runs on finite numbers, its result is discarded below
    q_s = jnp.where(state_ok, q, jnp.where(jnp.isfinite(q), q, jnp.clip(jnp.zeros_like(q), robot.lower, robot.upper)))
    qd_s, qdd_s = jnp.where(state_ok, qd, 0.0), jnp.where(state_ok, qdd, 0.0)
    gp = jnp.where(goal_ok, goal_pose, jnp.array([0, 0, 0, 1, 0, 0, 0], goal_pose.dtype))
    gq = jnp.where(goal_ok, goal_q, q_s)
    gR, gt = goal_frames(gp)  # (G, n_tools, 3, 3), (G, n_tools, 3)

    cost_fn = lambda a: rollout_cost(robot, world, q_s, qd_s, qdd_s, a, gR, gt, gq, cfg, joint_goal)  # noqa: E731
    lower, upper = -jnp.ones_like(state.mean), jnp.ones_like(state.mean)
    ps = particle_init(state.mean, state.key, config=pcfg, lower=lower, upper=upper, std0=state.std)

    M = _knot_matrix(cfg.horizon, cfg.noise_knots)
    brake = _brake_actions(robot, qd_s, cfg)

    def iteration(_, ps):
        key, sub = jax.random.split(ps.key)
        noise = jnp.einsum("hk,pkd->phd", M, jax.random.normal(sub, (cfg.num_particles, M.shape[1], dof)))
        samples = jnp.clip(ps.mean[None] + ps.std[None] * noise, lower, upper)
        # fixed candidates: the mean itself, coasting (zero acceleration) and braking to rest, so that
        # holding still near the goal is always on offer
        samples = samples.at[-1].set(ps.mean).at[-2].set(0.0).at[-3].set(brake)
        c = jax.vmap(cost_fn)(samples)
        finite = jnp.isfinite(c)
        c_min = jnp.min(jnp.where(finite, c, jnp.inf))
        spread = jnp.sum(jnp.where(finite, c - c_min, 0.0)) / jnp.maximum(jnp.sum(finite), 1)
        c_n = (c - c_min) / (cfg.beta * jnp.maximum(spread, 1e-12))
        ps = particle_update(ps.replace(key=key), samples, jnp.where(finite, c_n, jnp.inf), pcfg)
        return ps

    ps = jax.lax.fori_loop(0, cfg.iterations, iteration, ps)
    mean = ps.mean
    nq, nqd, na = _command(robot, q_s, qd_s, qdd_s, mean[0] * robot.acceleration_limit, cfg.dt)
    # report the commanded mean's rollout
    qs, _ = _integrate(q_s, qd_s, mean * robot.acceleration_limit, cfg.dt)
    # one FK for the measured state (its goal errors), the command and the commanded rollout
    R_all, t_all, spheres_all = tool_frames_and_spheres(robot, jnp.concatenate([q_s[None], nq[None], qs]))
    spheres = spheres_all[1:]
    if world is not None:
        dist = jnp.min(sphere_world_distance(world, spheres[1:]))
        hit = jnp.any(sphere_world_distance(world, spheres[0]) < 0.0)
    else:
        dist, hit = jnp.asarray(jnp.inf, jnp.float32), jnp.zeros((), bool)
    hit = hit | jnp.any(self_distance(spheres[0], robot.self_collision_pairs, robot.self_collision_buffer,
                                      cfg.collision_impl) < 0.0)
    out_of_limits = jnp.any(nq < robot.lower - 1e-6) | jnp.any(nq > robot.upper + 1e-6)
    pe, re, je = _current_errors(R_all[0], t_all[0], q_s, gR, gt, gq, cfg, joint_goal)
    at_rest = jnp.max(jnp.abs(qd_s)) <= cfg.speed_tolerance
    reached = at_rest & ((je <= cfg.joint_tolerance) if joint_goal
                         else (pe <= cfg.position_tolerance) & (re <= cfg.rotation_tolerance))
    status = jnp.where(~state_ok, st.INVALID_START,
                       jnp.where(~goal_ok, st.INVALID_GOAL,
                                 jnp.where(hit, st.IN_COLLISION,
                                           jnp.where(out_of_limits, st.JOINT_LIMITS, st.SUCCESS)))).astype(jnp.int32)
    # a bad goal brakes to rest within the limits; a bad state holds its finite joints (non-finite
    # ones at 0 clipped into the limits) at rest
    bq, bqd, ba = _command(robot, q_s, qd_s, qdd_s, -qd_s / cfg.dt, cfg.dt)
    nq, nqd, na = (jnp.where(goal_ok, x, b) for x, b in ((nq, bq), (nqd, bqd), (na, ba)))
    nq, nqd, na = jnp.where(state_ok, nq, q_s), jnp.where(state_ok, nqd, 0.0), jnp.where(state_ok, na, 0.0)
    good = state_ok & goal_ok
    # warm start: shift one step, the tail repeats the last action and restarts at init_std (a bad
    # input restarts the whole mean)
    shifted = particle_shift(ps, 1, config=pcfg)
    init = jnp.full_like(ps.std, cfg.init_std)
    new_state = MPCState(mean=jnp.where(good, shifted.mean, jnp.zeros_like(mean)),
                         std=jnp.where(good, shifted.std, init), key=ps.key, steps=state.steps + 1)
    cmd = MPCCommand(q=nq, qd=nqd, qdd=na, status=status, reached=reached & good, position_error=pe,
                     rotation_error=re, joint_error=je, cost=cost_fn(mean), world_distance=dist)
    return new_state, cmd


def _goal_arrays(robot: Robot, goal):
    """A single problem's goal -> (goal_pose (G, n_tools, 7), goal_q (dof,), joint_goal)."""
    gp, gq, joint_goal, _ = _split_goal(robot, _as_batch_of_one(goal))
    return gp[0], gq[0], joint_goal


def _check_state(robot: Robot, q, qd, qdd):
    q = jnp.asarray(q, jnp.float32)
    if q.shape != (robot.dof,):
        raise ValueError(f"q must have shape ({robot.dof},) for {robot.name!r}, got {q.shape}")
    qd = jnp.zeros_like(q) if qd is None else jnp.asarray(qd, jnp.float32)
    qdd = jnp.zeros_like(q) if qdd is None else jnp.asarray(qdd, jnp.float32)
    for name, x in (("qd", qd), ("qdd", qdd)):
        if x.shape != q.shape:
            raise ValueError(f"{name} must have shape ({robot.dof},), got {x.shape}")
    return q, qd, qdd


def _check_world(world):
    if world is not None and not isinstance(world, World):
        raise TypeError(f"world must be a World or None, got {type(world).__name__}")
    if world is not None and world.cuboid_pose.ndim == 3:
        raise ValueError("mpc_step takes one (unbatched) World; vmap mpc_step for a batch of worlds")


_step_jit = jax.jit(_step, static_argnames=("joint_goal",))


def mpc_step(robot: Robot, world: Optional[World], state: MPCState, q, goal, qd=None, qdd=None,
             config: MPCConfig = MPCConfig()) -> tuple[MPCState, MPCCommand]:
    """One control step from the measured state (q, qd, qdd) (dof,) each (qd, qdd default 0).

    `goal`: a pose (7,) / (n_tools, 7) [x, y, z, qw, qx, qy, qz], a `GoalSet`, or a `JointGoal`.
    Returns the controller's next state and the command (the state to reach after `config.dt`).
    Jitted (one compile per robot, world capacity, goal kind and config shape); composes with a
    caller's `jit` / `vmap`.
    """
    q, qd, qdd = _check_state(robot, q, qd, qdd)
    _check_world(world)
    if state.mean.shape != (config.horizon, robot.dof):
        raise ValueError(f"MPCState is for horizon x dof {tuple(state.mean.shape)}, config wants "
                         f"{(config.horizon, robot.dof)}: make it with mpc_init(robot, config)")
    gp, gq, joint_goal = _goal_arrays(robot, goal)
    # the config's float leaves as cached device scalars: 23 host-to-device copies a step otherwise
    return _step_jit(robot, world, state, q, qd, qdd, gp, gq, device_leaves(config), joint_goal)


def _rollout(robot, world, q0, gp, gq, key, steps: int, cfg: MPCConfig, joint_goal: bool):
    state = mpc_init(robot, cfg, key)
    z = jnp.zeros_like(q0)

    def body(c, _):
        state, q, qd, qdd = c
        state, cmd = _step(robot, world, state, q, qd, qdd, gp, gq, cfg, joint_goal)
        info = (cmd.q, cmd.qd, cmd.qdd, cmd.status, cmd.reached, cmd.position_error, cmd.rotation_error,
                cmd.joint_error, cmd.world_distance)
        return (state, cmd.q, cmd.qd, cmd.qdd), info

    (state, _, _, _), (q, qd, qdd, status, reached, pe, re, je, wd) = jax.lax.scan(body, (state, q0, z, z), None,
                                                                                   length=steps)
    cat = lambda a, x: jnp.concatenate([a[None], x])  # noqa: E731
    return MPCRollout(q=cat(q0, q), qd=cat(z, qd), qdd=cat(z, qdd), status=status, reached=reached,
                      position_error=pe, rotation_error=re, joint_error=je, world_distance=wd, state=state)


_rollout_jit = jax.jit(_rollout, static_argnames=("steps", "joint_goal"))


def mpc_rollout(robot: Robot, world: Optional[World], q0, goal, steps: int, config: MPCConfig = MPCConfig(),
                key=None) -> MPCRollout:
    """Closed-loop simulation: `steps` control steps from rest at q0, each step's command taken as the
    next measured state (perfect tracking), in one jitted `lax.scan`."""
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    q0, _, _ = _check_state(robot, q0, None, None)
    _check_world(world)
    gp, gq, joint_goal = _goal_arrays(robot, goal)
    key = jax.random.PRNGKey(0) if key is None else key
    return _rollout_jit(robot, world, q0, gp, gq, key, steps, device_leaves(config), joint_goal)
