"""Trajectory stencils, held ends and quintic interpolation (pure functions, fast)."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion.planning.trajectory import HOLD, held, hold_ends, interpolate, interpolated_limit_ratio, \
    stencil_derivatives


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
