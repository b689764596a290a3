"""Trajectory stencils, held ends and quintic interpolation (pure functions, fast); feasibility and the
trajopt cost judged on the interpolated trajectory (a Franka check, a two-joint arm's trajopt)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _loops import rolled_loops

from jaxmotion.planning.trajectory import HOLD, TRAPEZOID_RAMP, held, hold_ends, interpolate, \
    interpolated_limit_ratio, respace, stencil_derivatives, timing_profile


def _smooth_path(T=16, dof=3, seed=0):
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, T)[:, None]
    return jnp.asarray(rng.normal(size=dof) + s * rng.normal(size=dof) + 0.3 * np.sin(3 * s) * rng.normal(size=dof),
                       jnp.float32)


def test_hold_ends_is_at_rest_in_stencil_terms():
    q = _smooth_path()
    h = hold_ends(q)
    assert h.shape == q.shape
    np.testing.assert_array_equal(np.asarray(h[:HOLD + 1]), np.repeat(np.asarray(q[:1]), HOLD + 1, 0))
    np.testing.assert_array_equal(np.asarray(h[-HOLD - 1:]), np.repeat(np.asarray(q[-1:]), HOLD + 1, 0))
    v, a, _ = stencil_derivatives(h, 0.1)
    for end in (0, -1):
        np.testing.assert_allclose(np.asarray(v[end]), 0.0, atol=1e-6)
        np.testing.assert_allclose(np.asarray(a[end]), 0.0, atol=1e-5)
    # without holding, the stencils see a moving first knot (what the interpolation used to zero out)
    v0, a0, _ = stencil_derivatives(q, 0.1)
    assert np.abs(np.asarray(v0[0])).max() > 1e-2 and np.abs(np.asarray(a0[0])).max() > 1e-1
    # held() overwrites the ends of any trajectory with the given start / end
    g = held(q, q[0] + 1.0, q[-1] - 1.0)
    np.testing.assert_allclose(np.asarray(g[:HOLD + 1]), np.asarray(q[0] + 1.0)[None].repeat(HOLD + 1, 0))
    np.testing.assert_allclose(np.asarray(g[HOLD + 1:-HOLD - 1]), np.asarray(q[HOLD + 1:-HOLD - 1]))


def test_interpolation_uses_the_stencil_at_every_moving_knot():
    dt, k = 0.1, 4
    h = hold_ends(_smooth_path())
    T = h.shape[0]
    q, qd, qdd, qddd, n = jax.jit(interpolate, static_argnums=(2, 3))(h, dt, dt / k, 200)
    assert int(n) == (T - 1) * k + 1
    v, a, _ = stencil_derivatives(h, dt)
    knots = np.arange(T - 1) * k  # the last knot's sample is the final (held, zeroed) state
    np.testing.assert_allclose(np.asarray(q)[knots], np.asarray(h)[:-1], atol=1e-5)
    moving = knots[HOLD + 1:T - 1 - HOLD]
    np.testing.assert_allclose(np.asarray(qd)[moving], np.asarray(v)[HOLD + 1:T - 1 - HOLD], atol=1e-3)
    np.testing.assert_allclose(np.asarray(qdd)[moving], np.asarray(a)[HOLD + 1:T - 1 - HOLD], atol=1e-2)
    # held knots rest: the output stands still until knot HOLD and from knot T-1-HOLD on
    np.testing.assert_allclose(np.asarray(q)[:HOLD * k + 1], np.asarray(h)[:1].repeat(HOLD * k + 1, 0), atol=1e-6)
    np.testing.assert_allclose(np.asarray(q)[(T - 1 - HOLD) * k:int(n)], np.asarray(h)[-1:].repeat(HOLD * k + 1, 0),
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(q)[int(n) - 1], np.asarray(h)[-1], atol=1e-5)
    # the interpolated jerk near the ends stays below the interior's (no spike from a forced rest) ...
    def end_and_interior(traj):
        jerk = np.asarray(interpolate(traj, dt, dt / k, 200)[3])[:int(n)]
        j = np.abs(jerk).max(1)
        return max(j[:k].max(), j[-k - 1:].max()), j[k:-k - 1].max()

    ends, interior = end_and_interior(h)
    assert ends <= interior, (ends, interior)
    # ... while the same path without held ends, forced to rest by the interpolation, spikes there
    ends, interior = end_and_interior(_smooth_path())
    assert ends > 3 * interior, (ends, interior)


def test_interpolation_never_passes_held_ends():
    """A goal (or start) on a joint limit: the output stays on its side of it (the stencil's backward
    velocity at the held knots used to carry it 2e-5..5e-3 rad past, on a smooth / a linear path)."""
    T, dt, k = 24, 0.1, 100
    s = np.linspace(0, 1, T - 2 * HOLD)
    for path in (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5, s, np.sin(np.pi * s / 2)):
        h = jnp.asarray(np.concatenate([np.zeros(HOLD), path, np.ones(HOLD)])[:, None], jnp.float32)
        q = np.asarray(interpolate(h, dt, dt / k, (T - 1) * k + 1)[0])
        assert q.min() >= 0.0 and q.max() <= 1.0, (q.min(), q.max() - 1.0)
    # the rule is per joint and needs exact equality: a trajectory without held ends keeps its
    # stencil derivatives at knots 1..HOLD
    q2 = _smooth_path()
    qd = np.asarray(interpolate(q2, dt, dt, T)[1])
    np.testing.assert_allclose(qd[1:HOLD + 1], np.asarray(stencil_derivatives(q2, dt)[0])[1:HOLD + 1], atol=1e-3)


def test_interpolated_retime_is_exact():
    h = hold_ends(_smooth_path())
    lim = (jnp.full(3, 2.0), jnp.full(3, 10.0), jnp.full(3, 100.0))
    f = jax.jit(lambda q, dt: interpolated_limit_ratio(q, dt, 0.005, 600, *lim))
    dt = 0.1
    r = float(f(h, dt))
    # after scaling dt by the ratio, the worst limit is met exactly (up to sampling)
    np.testing.assert_allclose(float(f(h, dt * r)), 1.0, atol=2e-2)


def test_feasibility_is_judged_on_the_interpolated_trajectory():
    """Waypoints that clear an obstacle while the interpolated motion between two of them passes
    through it: the waypoint check says free, `interpolated_feasible` does not; with the obstacle
    out of the way both say free. (The MotionBenchMaker CPU run had such plans reported as successes.)"""
    import jaxmotion as jm
    from jaxmotion.planning.trajopt import evaluate_trajectory, interpolated_feasible
    from jaxmotion.world import World, WorldCapacity

    robot = jm.load_robot("franka_panda")
    cfg = jm.TrajOptConfig(horizon=12)
    a = np.array([-1.2, 0.3, 0.0, -1.2, 0.0, 1.6, 0.8])  # arm reaching out, ~0.6 m
    b = a.copy()
    b[0] += 2.4  # swing the base joint: the hand moves ~0.2 m between consecutive moving knots
    traj = hold_ends(jnp.asarray(np.linspace(a, b, cfg.horizon), jnp.float32))
    dt = 0.25
    q, _, _, _, n = interpolate(traj, dt, cfg.output_dt, cfg.max_output_steps)
    spheres = lambda x: np.asarray(jm.forward_kinematics(robot, x).spheres)  # noqa: E731
    S_knots = spheres(traj)  # (T, S, 4)
    # the output sample midway between the two middle knots, and its sphere farthest from every
    # sphere at every knot: an obstacle there is touched only between knots
    k = cfg.horizon // 2 - 1
    mid = int(round((k + 0.5) * dt / cfg.output_dt))
    S_mid = spheres(q[mid])
    gap = np.linalg.norm(S_mid[:, None, None, :3] - S_knots[None, :, :, :3], axis=-1) - S_knots[None, :, :, 3]
    s = int(np.argmax(gap.min(axis=(1, 2))))
    obstacle_r = 0.005
    assert gap[s].min() > obstacle_r + 0.01, "set-up: the obstacle must clear every knot"
    cap = WorldCapacity(cuboids=1, cylinders=0, capsules=0, spheres=1)
    # jitted once for both worlds (same capacity): eager execution of these is slow on the CPU
    knots = jax.jit(lambda *a: evaluate_trajectory(*a, cfg, True))
    path = jax.jit(lambda *a: interpolated_feasible(*a, cfg))
    for where, hit in ((S_mid[s, :3], True), (np.array([3.0, 3.0, 3.0]), False)):
        world = World.from_obstacles({"sphere": [{"name": "ball", "radius": obstacle_r,
                                                  "position": [float(v) for v in where]}]}, cap)
        goal = jnp.zeros((1, 1, 7))
        _, free_knots, within_knots, *_ = knots(traj, dt, robot, world, goal, traj[-1])
        free_path, within_path = path(traj, dt, robot, world)
        assert bool(free_knots) and bool(within_knots) and bool(within_path)
        assert bool(free_path) == (not hit), where


def test_sample_segments_is_the_returned_interpolant():
    """trajopt's cost samples (`sample_segments`, m per segment) are output samples of `interpolate`
    when the output dt divides dt, and the waypoints are every m-th sample."""
    from jaxmotion.planning.trajectory import sample_segments

    h = hold_ends(_smooth_path())
    dt, m = 0.1, 5
    T = h.shape[0]
    qs = jax.jit(sample_segments, static_argnums=2)(h, dt, m)
    assert qs.shape == ((T - 1) * m + 1, h.shape[1])
    np.testing.assert_array_equal(np.asarray(qs[::m]), np.asarray(h))
    q = jax.jit(interpolate, static_argnums=(2, 3))(h, dt, dt / m, (T - 1) * m + 1)[0]
    np.testing.assert_allclose(np.asarray(qs), np.asarray(q), atol=1e-5)


def test_trimmed_interpolation_drops_the_held_standstill():
    """`interpolate(trim_rest=True)` (what trajopt returns): the same motion without the standstill on
    the held knots, starting at the start and ending at the end, at rest; `moving_duration` is its
    length. A trajectory without repeated ends is not trimmed."""
    from jaxmotion.planning.trajectory import moving_duration, rest_knots

    h = hold_ends(_smooth_path())
    T, dt, k = h.shape[0], 0.1, 4
    fn = jax.jit(interpolate, static_argnums=(2, 3, 4))
    full = fn(h, dt, dt / k, (T - 1) * k + 1, False)
    trim = fn(h, dt, dt / k, (T - 1) * k + 1, True)
    assert tuple(int(x) for x in rest_knots(h)) == (HOLD, HOLD)
    n = int(trim[4])
    assert n == (T - 1 - 2 * HOLD) * k + 1 and int(full[4]) == (T - 1) * k + 1
    np.testing.assert_allclose(float(moving_duration(h, dt)), (n - 1) * dt / k, rtol=1e-6)
    for a, b in zip(full[:4], trim[:4]):
        np.testing.assert_allclose(np.asarray(b)[:n], np.asarray(a)[HOLD * k:HOLD * k + n], atol=1e-4)
    np.testing.assert_allclose(np.asarray(trim[0])[[0, n - 1]], np.asarray(h)[[0, -1]], atol=1e-6)
    assert np.abs(np.asarray(trim[1])[[0, n - 1]]).max() < 1e-5
    p = _smooth_path()
    assert tuple(int(x) for x in rest_knots(p)) == (0, 0)
    np.testing.assert_allclose(np.asarray(fn(p, dt, dt / k, 80, True)[0]), np.asarray(fn(p, dt, dt / k, 80, False)[0]))


def test_segment_end_jerks_are_the_interpolants_left_limits():
    """`segment_end_jerks` (bounded by trajopt's cost): each segment's jerk as it reaches its end knot,
    the finite difference of the returned interpolant's acceleration just before every knot, where
    the samples of `sample_segments` (right limits) differ from it."""
    from jaxmotion.planning.trajectory import sample_segments, segment_end_jerks

    h = hold_ends(_smooth_path(T=12, seed=3))
    dt, k = 0.2, 400
    T = h.shape[0]
    ends = np.asarray(jax.jit(segment_end_jerks)(h, dt))
    assert ends.shape == (T - 1, h.shape[1])
    qdd = np.asarray(jax.jit(interpolate, static_argnums=(2, 3))(h, dt, dt / k, (T - 1) * k + 1)[2], np.float64)
    i = np.arange(1, T) * k  # sample index of knot j + 1; the two samples before it lie in segment j
    fd = (qdd[i - 1] - qdd[i - 2]) / (dt / k)  # at 1.5 / k of a segment before its end
    scale = np.abs(ends).max()
    np.testing.assert_allclose(fd, ends, atol=0.03 * scale)
    right = np.asarray(sample_segments(h, dt, 3, derivatives=True)[3])[3::3]  # jerk at knots 1.., from the right
    assert np.abs(right - ends).max() > 0.3 * scale  # the jump the samples miss


# A two-joint arm (turn about z, then reach along the arm) with one sphere at the tip, and a thin post
# on the tip's arc between two coarse waypoints: small enough to trace fast on a CPU.
SLIDER_URDF = """<?xml version="1.0"?>
<robot name="slider_arm">
  <link name="base"/><link name="arm"/><link name="tip"/>
  <joint name="turn" type="revolute"><parent link="base"/><child link="arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" velocity="2" effort="1"/></joint>
  <joint name="reach" type="prismatic"><parent link="arm"/><child link="tip"/>
    <origin xyz="0.5 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="0" upper="0.4" velocity="1" effort="1"/></joint>
</robot>
"""


@pytest.fixture(scope="module")
def post_problem(tmp_path_factory):
    """The slider arm swinging its tip (radius 0.7 m) from -1.2 to 1.2 rad past a 1 cm post just
    off the arc at angle 0, midway between two moving waypoints (0.17 m of arc from each): a
    jitted one-seed trajopt per cost config, sharing the robot, world and seed."""
    import jaxmotion as jm
    from jaxmotion.planning.trajopt import linear_seed, optimize_trajectory
    from jaxmotion.world import World, WorldCapacity

    path = tmp_path_factory.mktemp("urdf") / "slider.urdf"
    path.write_text(SLIDER_URDF)
    robot = jm.Robot.from_urdf(path, tool_frames=["tip"], spheres={"tip": [([0.0, 0.0, 0.0], 0.03)]})
    world = World.from_obstacles({"sphere": [{"name": "post", "radius": 0.01, "position": [0.705, 0.0, 0.0]}]},
                                 WorldCapacity(cuboids=1, cylinders=0, capsules=0, spheres=1))
    start, goal = jnp.array([-1.2, 0.2]), jnp.array([1.2, 0.2])
    lbfgs = jm.LBFGSConfig(max_iterations=30, fixed_iterations=True, history=6, gradient_tol=1e-9,
                           cost_delta_tol=0.0, line_search_scales=(0.01, 0.1, 0.3, 0.6, 1.0), step_clamp=0.2)

    def run(clearance=0.0, **kw):
        # 4 s of output: the swing takes 2.8-3.3 s (the interpolant's acceleration bound bends it)
        cfg = jm.TrajOptConfig(horizon=10, sweep_steps=1, lbfgs=lbfgs, stages=1, max_output_steps=160, **kw)
        fn = jax.jit(lambda w, s, g, c: optimize_trajectory(robot, w, s, linear_seed(s, g, cfg.horizon)[None],
                                                            jnp.zeros((1, 1, 7)), g, jax.random.PRNGKey(0), cfg, True,
                                                            c))
        return cfg, fn(world, start, goal, jnp.float32(clearance))

    return robot, world, run


def test_interpolant_check_is_sound_and_finer_than_the_output_grid():
    """`interpolated_feasible` checks the interpolant at `check_steps` samples per segment: a fast
    swing (the hand at ~2.8 m/s, 7 cm per 25 ms output step) past a ball it clears by ~1.5 cm is
    rejected by the between-sample test on the output grid but accepted here; wherever it accepts,
    the interpolant sampled every 0.2 ms keeps clear of the ball (no false free), and a ball the
    swing touches is rejected."""
    import jaxmotion as jm
    from jaxmotion.costs.collision import sphere_world_distance
    from jaxmotion.planning.trajectory import sample_segments
    from jaxmotion.planning.trajopt import interpolated_feasible, samples_feasible
    from jaxmotion.world import World, WorldCapacity

    robot = jm.load_robot("franka_panda")
    cfg = jm.TrajOptConfig(horizon=12)
    a = np.array([-1.2, 0.3, 0.0, -1.2, 0.0, 1.6, 0.8])
    b = a.copy()
    b[0] += 2.4
    traj = hold_ends(jnp.asarray(np.linspace(a, b, cfg.horizon), jnp.float32))
    dt = 0.08
    dense = sample_segments(traj, dt, 400)  # every 0.2 ms
    S = np.asarray(jm.forward_kinematics(robot, dense).spheres)
    cap = WorldCapacity(cuboids=1, cylinders=0, capsules=0, spheres=1)
    grid = jax.jit(lambda w: samples_feasible(interpolate(traj, dt, cfg.output_dt, cfg.max_output_steps, True)[0],
                                              robot, w)[0])
    fine = jax.jit(lambda w: interpolated_feasible(traj, dt, robot, w, cfg)[0])
    clearance = jax.jit(lambda w: jnp.min(sphere_world_distance(w, jm.forward_kinematics(robot, dense).spheres)))
    seen = set()
    for k in (len(S) // 3, len(S) // 2):
        s = int(np.argmax(np.linalg.norm(S[k + 1, :, :3] - S[k - 1, :, :3], axis=-1)))  # the fastest sphere
        out = np.array([S[k, s, 0], S[k, s, 1], 0.0])
        out /= np.linalg.norm(out)  # away from the base, across the swing
        for gap in (-0.004, 0.002, 0.02, 0.04):
            ball = S[k, s, :3] + out * (S[k, s, 3] + 0.01 + gap)
            world = World.from_obstacles({"sphere": [{"name": "ball", "radius": 0.01,
                                                      "position": [float(v) for v in ball]}]}, cap)
            d, g, f = float(clearance(world)), bool(grid(world)), bool(fine(world))
            assert not f or d >= 0.0, (k, gap, d)  # sound
            assert not g or f, (k, gap)  # at least as permissive as the output grid
            seen.add((d > 0.01, d < 0.0, g, f))
    assert (True, False, False, True) in seen  # clear by > 1 cm: only the output grid rejects it
    assert (False, True, False, False) in seen  # touched: both reject it
    with pytest.raises(ValueError, match="check_steps"):
        jm.TrajOptConfig(check_steps=0)


def test_trajopt_cost_sees_the_interpolated_trajectory(post_problem):
    """The waypoint (swept) cost misses a thin post between two waypoints: that trajopt keeps the
    straight swing, whose interpolated motion hits the post, so it fails on the returned trajectory.
    The cost on the interpolated samples (`interp_steps`, on by default) pulls the tip in around the
    post: success, collision-free between waypoints (with the speed-matched margin
    `interpolated_feasible` needs)."""
    from jaxmotion.planning.trajopt import interpolated_feasible

    robot, world, run = post_problem
    cfg, old = run(interp_steps=0)
    assert not bool(old.success) and not bool(old.collision_free)
    np.testing.assert_allclose(np.asarray(old.coarse)[:, 1], 0.2, atol=1e-3)  # the reach never moved
    cfg, new = run()  # the default interp_steps
    assert cfg.interp_steps > 0
    assert bool(new.success) and bool(new.collision_free) and bool(new.within_limits)
    assert float(np.asarray(new.coarse)[:, 1].min()) < 0.19  # drawn in past the post
    free, within = jax.jit(lambda x, dt, w: interpolated_feasible(x, dt, robot, w, cfg))(new.coarse, new.dt, world)
    assert bool(free) and bool(within)


def test_clearance_grows_the_spheres_of_the_world_term(post_problem):
    """`clearance` (motion generation's `retry_clearance`) is the world term of a robot whose spheres
    are that much larger, on the interpolated samples and on the swept waypoints alike, gradient
    included; near the post it raises the cost. (The slider arm has one sphere, no self-collision
    pairs, so the whole cost must agree.) The optimised swing stays feasible under the unchanged
    sphere model."""
    import jaxmotion as jm
    from jaxmotion.planning.trajopt import linear_seed, trajectory_cost

    robot, world, run = post_problem
    start, goal = jnp.array([-1.2, 0.2]), jnp.array([1.2, 0.2])
    c = 0.03
    grown = robot.replace(sphere_radii=robot.sphere_radii + c)
    x = hold_ends(linear_seed(start, goal, 10))
    for m in (0, 3):
        cfg = jm.TrajOptConfig(horizon=10, sweep_steps=1, interp_steps=m)
        f = jax.jit(jax.value_and_grad(lambda x, r, k: trajectory_cost(x, 0.3, r, world, start, jnp.zeros((1, 1, 7)),
                                                                       goal, cfg, True, clearance=k)))
        (v, g), (v_ref, g_ref), (v0, _) = f(x, robot, c), f(x, grown, 0.0), f(x, robot, 0.0)
        np.testing.assert_allclose(v, v_ref, rtol=1e-5)
        np.testing.assert_allclose(g, g_ref, rtol=1e-4, atol=1e-3)
        v_s, g_s = f(x, robot, jnp.full(robot.sphere_radii.shape, c))  # per sphere (S,), as plan passes it
        np.testing.assert_allclose(v_s, v_ref, rtol=1e-5)
        np.testing.assert_allclose(g_s, g_ref, rtol=1e-4, atol=1e-3)
        assert float(v) > float(v0)  # the straight swing passes the post within reach of the grown spheres
    _, far = run(clearance=c)
    assert bool(far.success) and bool(far.collision_free)


def test_final_choice_falls_back_to_the_previous_stage(post_problem):
    """`finish_stages`: where the last stage's trajectory collides (the straight swing through the post)
    and the previous stage's is free, the free one is returned, whichever of the two is listed first;
    seed_index stays a seed's."""
    from jaxmotion.planning.trajopt import finish_stages

    robot, world, run = post_problem
    cfg, free = run()
    _, hits = run(interp_steps=0)
    assert bool(free.success) and not bool(hits.collision_free)
    fn = jax.jit(lambda a, da, b, db: finish_stages(robot, world, a[None], da[None], b[None], db[None],
                                                    jnp.zeros((1, 1, 7)), jnp.array([1.2, 0.2]), cfg, True))
    for out in (fn(hits.coarse, hits.dt, free.coarse, free.dt), fn(free.coarse, free.dt, hits.coarse, hits.dt)):
        assert bool(out.success) and int(out.seed_index) == 0
        np.testing.assert_allclose(np.asarray(out.coarse), np.asarray(free.coarse), atol=1e-6)


def test_pose_goal_end_held_at_its_ik_solution(tmp_path):
    """A pose goal whose configuration sits 5 mm from an obstacle (inside the 2.5 cm activation
    distance): with the seed's end free, the collision term pushes the tip off the goal (the
    log-cosh terminal gradient is capped); held at the seed's end (an exact IK solution, the
    default), trajopt reaches the goal pose."""
    import jaxmotion as jm
    from jaxmotion.planning.trajopt import linear_seed, optimize_trajectory
    from jaxmotion.world import World, WorldCapacity

    path = tmp_path / "slider.urdf"
    path.write_text(SLIDER_URDF)
    robot = jm.Robot.from_urdf(path, tool_frames=["tip"], spheres={"tip": [([0.0, 0.0, 0.0], 0.03)]})
    start, goal = jnp.array([-1.0, 0.2]), jnp.array([0.5, 0.2])
    tip = jm.forward_kinematics(robot, goal).tool_poses  # (1, 7)
    # a 1 cm post 5 mm beyond the tip's sphere, radially outwards
    c = np.asarray(tip[0, :3]) * (1.0 + (0.03 + 0.005 + 0.01) / 0.7)
    world = World.from_obstacles({"sphere": [{"name": "post", "radius": 0.01, "position": c.tolist()}]},
                                 WorldCapacity(cuboids=1, cylinders=0, capsules=0, spheres=1))
    lbfgs = jm.LBFGSConfig(max_iterations=30, fixed_iterations=True, history=6, gradient_tol=1e-9,
                           cost_delta_tol=0.0, line_search_scales=(0.01, 0.1, 0.3, 0.6, 1.0), step_clamp=0.2)
    out = {}
    for hold in (False, True):
        # two stages: with one, the seed itself (which ends on the goal and here is free) is the fallback
        cfg = jm.TrajOptConfig(horizon=10, lbfgs=lbfgs, stages=2, max_output_steps=120, hold_pose_goal_end=hold)
        fn = jax.jit(lambda w: optimize_trajectory(robot, w, start, linear_seed(start, goal, cfg.horizon)[None],
                                                   tip[None], goal, jax.random.PRNGKey(0), cfg, False))
        out[hold] = fn(world)
    assert float(out[False].position_error) > cfg.position_tolerance and not bool(out[False].success)
    assert bool(out[True].success) and float(out[True].position_error) <= 1e-5
    np.testing.assert_allclose(np.asarray(out[True].coarse[-1]), np.asarray(goal), atol=1e-6)


def test_finetune_dt_scale_scales_the_next_stage_dt(post_problem):
    """`finetune_dt_scale` (cuRobo's finetune): the dt a stage hands to the next is its retimed dt times
    the scale (below 1: the next stage starts past the limits)."""
    import jaxmotion as jm
    from jaxmotion.planning.trajopt import linear_seed, prepare_seeds, trajopt_stage

    robot, _, _ = post_problem
    start, goal = jnp.array([-1.2, 0.2]), jnp.array([1.2, 0.2])
    lbfgs = jm.LBFGSConfig(max_iterations=2, fixed_iterations=True, history=2)
    traj = prepare_seeds(linear_seed(start, goal, 10)[None], "minimum_jerk")
    dts = {}
    for scale in (1.0, 0.5):
        cfg = jm.TrajOptConfig(horizon=10, lbfgs=lbfgs, finetune_dt_scale=scale)
        _, dt, _ = trajopt_stage(robot, None, start, traj, jnp.array([0.15]), jnp.zeros((1, 1, 7)), goal,
                              jax.random.PRNGKey(0), 0, cfg, True)
        dts[scale] = float(dt[0])
    assert dts[1.0] > 4 * 0.01  # well above min_dt: not clipped
    np.testing.assert_allclose(dts[0.5], 0.5 * dts[1.0], rtol=1e-6)
    with pytest.raises(ValueError, match="seed_timing"):
        jm.TrajOptConfig(seed_timing="cubic")


def test_minimum_jerk_timing_is_slow_at_the_ends_and_keeps_the_path():
    """hold_ends(timing="minimum_jerk") walks a straight path with the rest-to-rest quintic profile:
    same held ends, knots on the path in order, steps 1.875x the mean midway and small at the ends."""
    a, b = np.zeros(3), np.array([1.0, -2.0, 0.5])
    line = jnp.asarray(np.linspace(a, b, 32), jnp.float32)
    h = np.asarray(hold_ends(line, timing="minimum_jerk"))
    lin = np.asarray(hold_ends(line))
    np.testing.assert_array_equal(h[:HOLD + 1], lin[:HOLD + 1])
    np.testing.assert_array_equal(h[-HOLD - 1:], lin[-HOLD - 1:])
    s = (h - a) @ (b - a) / ((b - a) @ (b - a))  # position along the path, 0..1
    np.testing.assert_allclose(h, a + s[:, None] * (b - a), atol=1e-5)  # on the line
    steps = np.diff(s[HOLD:len(s) - HOLD])
    assert np.all(steps >= 0)
    mean = 1.0 / len(steps)
    assert steps.max() == pytest.approx(1.875 * mean, rel=0.05)
    assert steps[0] < 0.1 * mean and steps[-1] < 0.1 * mean
    with pytest.raises(ValueError, match="timing"):
        hold_ends(line, timing="cubic")


@pytest.mark.parametrize("timing", ["linear", "minimum_jerk", "trapezoid"])
def test_timing_profiles_run_rest_to_rest_at_their_peak_speed(timing):
    """timing_profile goes 0 -> 1 monotonically; its speed (finite differences) peaks at 1, 1.875 and
    1 / (1 - ramp) times the mean, and (but for linear) starts and ends at rest."""
    s = jnp.linspace(0.0, 1.0, 401)
    p = np.asarray(timing_profile(s, timing), np.float64)
    assert p[0] == pytest.approx(0.0, abs=1e-6) and p[-1] == pytest.approx(1.0, abs=1e-6)
    v = np.diff(p) / np.diff(np.asarray(s, np.float64))
    assert np.all(v >= -1e-3)
    peak = {"linear": 1.0, "minimum_jerk": 1.875, "trapezoid": 1.0 / (1.0 - TRAPEZOID_RAMP)}[timing]
    assert v.max() == pytest.approx(peak, rel=1e-2)
    if timing != "linear":
        assert v[0] < 0.02 * peak and v[-1] < 0.02 * peak


def test_respace_keeps_the_path_and_follows_the_timing():
    """A held trajectory that crawls along half its path and hurries through the rest, respaced: the
    held ends stay, every knot lies on the polyline through the original knots, in order, and the knot
    steps (arc length in time at the velocity limits) follow the trapezoid profile."""
    import jaxmotion as jm

    rng = np.random.default_rng(3)
    corners = rng.normal(size=(4, 3))
    u = np.linspace(0, 1, 28) ** 3 * 3  # uneven progress along a 3-segment polyline
    path = np.stack([np.interp(u, np.arange(4), corners[:, k]) for k in range(3)], axis=-1)
    q = np.concatenate([np.repeat(path[:1], HOLD, 0), path, np.repeat(path[-1:], HOLD, 0)]).astype(np.float32)
    vmax = np.array([2.0, 1.0, 3.0], np.float32)
    r = np.asarray(jax.jit(lambda x: respace(x, 1.0 / vmax))(jnp.asarray(q)))
    assert r.shape == q.shape
    # no loop: it would be one per trajopt stage on a GPU
    assert not rolled_loops(jax.make_jaxpr(lambda x: respace(x, 1.0 / vmax))(jnp.asarray(q)).jaxpr)
    np.testing.assert_array_equal(r[:HOLD + 1], q[:HOLD + 1])
    np.testing.assert_array_equal(r[-HOLD - 1:], q[-HOLD - 1:])

    def arc_position(x):  # (distance to the polyline, arc length along it at the nearest point)
        best, at, acc = np.inf, 0.0, 0.0
        for a, b in zip(path[:-1], path[1:]):
            d = (b - a) / vmax
            if not d @ d:
                continue
            t = np.clip((x - a) / vmax @ d / (d @ d), 0, 1)
            dist = np.linalg.norm(a + t * (b - a) - x)
            if dist < best:
                best, at = dist, acc + t * np.linalg.norm(d)
            acc += np.linalg.norm(d)
        return best, at, acc

    pos = np.array([arc_position(x) for x in r[HOLD:len(r) - HOLD]])
    assert pos[:, 0].max() < 1e-4  # on the path
    steps = np.diff(pos[:, 1])
    assert np.all(steps >= -1e-5)
    want = np.diff(np.asarray(timing_profile(jnp.linspace(0.0, 1.0, len(pos)), "trapezoid"))) * pos[0, 2]
    np.testing.assert_allclose(steps, want, atol=2e-4 * pos[0, 2])
    with pytest.raises(ValueError, match="respace_timing"):
        jm.TrajOptConfig(respace_timing="cubic")


@pytest.mark.parametrize("norm", [np.inf, 8.0])
def test_respace_norm_spaces_the_slowest_joints_time(norm):
    """With norm inf, respaced knot steps take the profile's share of the path's time at the velocity
    limits (each step's largest |dq_j| / vmax_j) on a path whose dominant joint changes: the speed
    relative to the limits follows the profile where the L2 arc would leave it uneven. A large finite
    p does not underflow on small steps."""
    import jaxmotion as jm
    from jaxmotion.planning.trajectory import _step_norm

    # joint 0 moves alone, then joints 1 and 2 together: L2 and max arcs differ by sqrt(2) there
    path = np.concatenate([np.stack([np.linspace(0, 1, 14), np.zeros(14), np.zeros(14)], -1),
                           np.stack([np.ones(14), np.linspace(0, 1, 15)[1:], np.linspace(0, 1, 15)[1:]], -1)])
    q = np.concatenate([np.repeat(path[:1], HOLD, 0), path, np.repeat(path[-1:], HOLD, 0)]).astype(np.float32)
    vmax = np.ones(3, np.float32)
    r = np.asarray(jax.jit(lambda x: respace(x, 1.0 / vmax, norm=norm))(jnp.asarray(q)))
    core = r[HOLD:len(r) - HOLD]
    steps = np.max(np.abs(np.diff(core, axis=0)) / vmax, -1)
    want = np.diff(np.asarray(timing_profile(jnp.linspace(0.0, 1.0, len(core)), "trapezoid"))) * 2.0
    tol = 1e-4 if norm == np.inf else 0.1  # p = 8: within 2^(1/8) of the max on the two-joint half
    # every step but the one across the corner (its chord is shorter than the arc) follows the profile
    off = np.abs(steps - want) > tol * want + 1e-4
    assert off.sum() <= 1 and np.all(steps <= want * (1 + tol) + 1e-4)
    l2 = np.asarray(respace(jnp.asarray(q), 1.0 / vmax))[HOLD:len(r) - HOLD]
    assert np.max(np.abs(np.max(np.abs(np.diff(l2, axis=0)), -1) - want)) > 0.01  # the L2 arc does differ
    x = jnp.asarray(np.full((5, 7), 1e-3, np.float32))
    np.testing.assert_allclose(np.asarray(_step_norm(x, 32.0)), 1e-3 * 7 ** (1 / 32), rtol=1e-5)
    with pytest.raises(ValueError, match="respace_norm"):
        jm.TrajOptConfig(respace_norm=0.5)


@pytest.mark.parametrize("steps,product", [(0, "auto"), (1, "auto"), (3, "dot"), (3, "reduce")])
def test_held_derivatives_match_the_stencils_and_the_interpolant(steps, product, monkeypatch):
    """`held_derivatives` (trajopt's one matrix product) gives, for held trajectories at several dt,
    the stencils' velocity / acceleration / jerk, `sample_segments`' positions, accelerations and
    jerks and `segment_end_jerks` as computed directly (with steps = 0: the knots, no samples), with
    either form of the product (`held_product`); a bad JAXMOTION_HELD_PRODUCT is an error."""
    from jaxmotion.planning.trajectory import (HELD_BLOCKS, held_derivatives, held_operator, sample_segments,
                                               segment_end_jerks)

    monkeypatch.setenv("JAXMOTION_HELD_PRODUCT", product)  # both products (auto: the dot on the CPU)
    T = 12
    f = jax.jit(lambda q, dt: held_derivatives(q, dt, steps)[0])
    rows = held_operator(T, steps)[2]
    for seed, dt in ((0, 0.2), (1, 0.05), (2, 0.011)):
        q = held(jnp.asarray(np.random.default_rng(seed).normal(size=(T, 4)), jnp.float32),
                 jnp.full(4, 0.3), jnp.full(4, -0.7))
        y = f(q, dt)
        assert tuple(rows) == HELD_BLOCKS and y.shape[0] == rows["end_jerks"].stop
        v, a, j = stencil_derivatives(q, dt)
        if steps:
            p, _, sa, sj = sample_segments(q, dt, steps, derivatives=True)
            ref = (v, a, j, p, sa, sj, segment_end_jerks(q, dt))
        else:
            ref = (v, a, j, q, q[:0], q[:0], q[:0])
        for name, r in zip(HELD_BLOCKS, ref):
            got = np.asarray(y[rows[name]])
            assert got.shape == r.shape, name
            scale = float(np.max(np.abs(np.asarray(r)), initial=1.0))
            np.testing.assert_allclose(got, np.asarray(r), rtol=0, atol=2e-5 * scale, err_msg=name)
        if steps:  # the knots are every steps-th sample, exactly
            np.testing.assert_array_equal(np.asarray(y[rows["positions"]][::steps]), np.asarray(q))
    monkeypatch.setenv("JAXMOTION_HELD_PRODUCT", "gemm")
    with pytest.raises(ValueError, match="JAXMOTION_HELD_PRODUCT"):
        held_derivatives(q, 0.1, steps)


def test_limit_and_smoothness_cost_is_the_sum_of_its_terms():
    """trajopt's fused bound + smoothness term (`_limit_and_smoothness_cost`, one weighted sum over the
    rows of `held_derivatives`) equals the terms written out one by one with `bound_cost` on the
    stencil derivatives, the interpolant's samples and the segments' end jerks, value and gradient."""
    import jaxmotion as jm
    from jaxmotion.costs.pose import bound_cost
    from jaxmotion.planning.trajectory import held_derivatives, sample_segments, segment_end_jerks
    from jaxmotion.planning.trajopt import _limit_and_smoothness_cost

    robot = jm.load_robot("franka_panda")
    T = 16
    rng = np.random.default_rng(3)
    for m in (0, 3):
        cfg = jm.TrajOptConfig(horizon=T, interp_steps=m)

        def direct(x, dt, ib, eb):
            vel, acc, jerk = stencil_derivatives(x, dt)
            a = 1.0 - cfg.bound_activation
            vm, am, jm_ = robot.velocity_limit * a, robot.acceleration_limit * a, robot.jerk_limit * a
            lo, up = robot.lower + cfg.position_margin, robot.upper - cfg.position_margin
            c = cfg.acceleration_weight * jnp.sum(acc * acc) + cfg.jerk_weight * jnp.sum(jerk * jerk)
            lim = bound_cost(vel / vm, -1.0, 1.0) + bound_cost(acc / am, -1.0, 1.0) + bound_cost(jerk / jm_, -1.0, 1.0)
            c += cfg.bound_weight * jnp.sum(lim + 100.0 * bound_cost(x, lo, up))
            if m:
                qs, _, sa, sj = sample_segments(x, dt, m, derivatives=True)
                c += cfg.bound_weight * 100.0 / m * jnp.sum(bound_cost(qs, lo, up))
                ls = jnp.sum(bound_cost(sa / am, -1.0, 1.0) + bound_cost(sj / jm_, -1.0, 1.0))
                ls += eb * jnp.sum(bound_cost(segment_end_jerks(x, dt) / jm_, -1.0, 1.0))
                c += ib * cfg.bound_weight / m * ls
            return c

        fused = lambda x, dt, ib, eb: _limit_and_smoothness_cost(*held_derivatives(x, dt, m), robot, cfg, ib, eb)  # noqa
        f, g = jax.jit(jax.value_and_grad(fused)), jax.jit(jax.value_and_grad(direct))
        for dt, ib, eb in ((0.15, 1.0, 0.0), (0.03, 1.0, 1.0), (0.05, 0.0, 1.0)):
            mid = robot.lower + (robot.upper - robot.lower) * jnp.asarray(rng.uniform(-0.1, 1.1, size=(T, 7)), jnp.float32)
            x = held(mid, mid[0], mid[-1])  # some knots past the limits, every bound term active
            (v1, g1), (v2, g2) = f(x, dt, ib, eb), g(x, dt, ib, eb)
            assert float(v2) > 0
            np.testing.assert_allclose(float(v1), float(v2), rtol=2e-5)
            np.testing.assert_allclose(np.asarray(g1), np.asarray(g2), rtol=2e-4, atol=2e-4 * float(jnp.max(jnp.abs(g2))))


def test_refine_iterations_run_the_later_stages_shorter(post_problem):
    """`TrajOptConfig.refine_iterations`: stage 0 runs lbfgs.max_iterations L-BFGS iterations, the
    later stages this many. `optimize_trajectory` (two traced stage loops) equals the stages run one
    by one with `for_stage`'s configs, and differs from the uniform count; bad values fail early."""
    import jaxmotion as jm
    from jaxmotion.planning.trajopt import finish_stages, linear_seed, optimize_trajectory, prepare_seeds, trajopt_stage

    robot, _, _ = post_problem  # no world: less to compile
    start, goal = jnp.array([-1.2, 0.2]), jnp.array([1.2, 0.2])
    lbfgs = jm.LBFGSConfig(max_iterations=4, fixed_iterations=True, history=2)
    cfg = jm.TrajOptConfig(horizon=10, lbfgs=lbfgs, stages=3, max_output_steps=160, refine_iterations=1)
    assert [(lo, hi, c.lbfgs.max_iterations) for lo, hi, c in cfg.stage_groups()] == [(0, 1, 4), (1, 3, 1)]
    assert cfg.for_stage(0) == cfg and cfg.for_stage(2).lbfgs.max_iterations == 1
    uniform = dataclasses.replace(cfg, refine_iterations=None)
    assert len(uniform.stage_groups()) == 1 and uniform.for_stage(2) == uniform
    seed, key, no_pose = linear_seed(start, goal, cfg.horizon)[None], jax.random.PRNGKey(0), jnp.zeros((1, 1, 7))
    run = jax.jit(lambda c: optimize_trajectory(robot, None, start, seed, no_pose, goal, key, c, True),
                  static_argnums=0)
    got, full = run(cfg), run(uniform)

    @jax.jit
    def stage_by_stage():
        traj = prepare_seeds(seed, cfg.seed_timing)
        dts = jnp.full((1,), cfg.initial_dt)
        last, last_dt = traj, dts
        for s in range(cfg.stages):
            prev, prev_dt, last_dt = last, last_dt, dts
            traj, dts, last = trajopt_stage(robot, None, start, traj, dts, no_pose, goal, key, jnp.int32(s),
                                            cfg.for_stage(s), True)
        return finish_stages(robot, None, last, last_dt, prev, prev_dt, no_pose, goal, cfg, True)

    want = stage_by_stage()
    np.testing.assert_allclose(np.asarray(got.coarse), np.asarray(want.coarse), atol=1e-5)
    np.testing.assert_allclose(float(got.dt), float(want.dt), rtol=1e-5)
    assert np.max(np.abs(np.asarray(got.coarse) - np.asarray(full.coarse))) > 1e-4
    for bad in (-1, 2.5):
        with pytest.raises(ValueError, match="refine_iterations"):
            jm.TrajOptConfig(refine_iterations=bad)
