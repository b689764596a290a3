"""MPC (jaxmotion.planning.mpc): closed-loop reaching, obstacle avoidance, limits, statuses, jit / vmap."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

import jaxmotion as jm
from jaxmotion import status as st

# small for the CPU suite (the benchmark uses the defaults)
CFG = jm.MPCConfig(horizon=16, num_particles=48, iterations=2)
CAP = jm.WorldCapacity(cuboids=1, cylinders=1, capsules=1, spheres=2)
STEPS = 120  # 2.4 s at dt 0.02
Q0 = np.array([-0.6, 0.5, 0.0, -1.6, 0.0, 2.1, 0.785], np.float32)  # hand ~0.69 m from the base axis
_TOOL = jax.jit(lambda r, q: jm.tool_poses(r, q))
_IN_COLLISION = jax.jit(jm.in_collision)
_DIST = jax.jit(lambda r, w, q: jm.sphere_world_distance(w, jm.forward_kinematics(r, q).spheres).min(-1))


@pytest.fixture(scope="module")
def franka():
    return jm.load_robot("franka_panda")


@pytest.fixture(scope="module")
def swing(franka):
    """Start Q0, goal: the hand pose after turning joint 0 by 1.2 rad; a ball of radius 6 cm on the
    hand's arc halfway (the straight swing passes through it)."""
    qg = Q0.copy()
    qg[0] += 1.2
    qm = Q0.copy()
    qm[0] += 0.6
    goal = np.asarray(_TOOL(franka, jnp.asarray(qg)))[0]
    mid = np.asarray(_TOOL(franka, jnp.asarray(qm)))[0][:3]
    world = jm.World.from_obstacles({"sphere": {"ball": {"position": mid.tolist(), "radius": 0.06}}}, CAP)
    # the swing without the ball passes through it: the obstacle matters
    assert np.any(np.asarray(_IN_COLLISION(franka, world, jnp.asarray(np.linspace(Q0, qg, 21)))))
    assert not np.any(np.asarray(_IN_COLLISION(franka, world, jnp.asarray(np.stack([Q0, qg])))))
    return qg, goal, world


@pytest.fixture(scope="module")
def rollouts(franka, swing):
    _, goal, world = swing
    free = world.set_enabled("ball", False)  # same capacity: the same compiled program
    return {name: jm.mpc_rollout(franka, w, jnp.asarray(Q0), jnp.asarray(goal), STEPS, CFG, key=jax.random.PRNGKey(1))
            for name, w in (("free", free), ("ball", world))}


def _check_limits(robot, r):
    q, qd, qdd = (np.asarray(x) for x in (r.q, r.qd, r.qdd))
    tol = 1 + 1e-5
    assert np.all(np.abs(qd) <= np.asarray(robot.velocity_limit) * tol)
    assert np.all(np.abs(qdd) <= np.asarray(robot.acceleration_limit) * tol)
    jerk = np.diff(qdd, axis=0) / float(CFG.dt)
    assert np.all(np.abs(jerk) <= np.asarray(robot.jerk_limit) * tol), np.abs(jerk).max(0)
    assert np.all(q >= np.asarray(robot.lower) - 1e-5) and np.all(q <= np.asarray(robot.upper) + 1e-5)
    # the commanded states are the double integrator of the commanded accelerations
    dt = float(CFG.dt)
    np.testing.assert_allclose(qd[1:], qd[:-1] + qdd[1:] * dt, atol=1e-4)
    np.testing.assert_allclose(q[1:], q[:-1] + qd[:-1] * dt + 0.5 * qdd[1:] * dt * dt, atol=1e-4)


def test_reaches_a_pose_goal_and_rests(franka, swing, rollouts):
    _, goal, _ = swing
    r = rollouts["free"]
    _check_limits(franka, r)
    tool = np.asarray(_TOOL(franka, r.q[-1]))[0]
    assert np.linalg.norm(tool[:3] - goal[:3]) <= 0.005
    assert 2 * np.arccos(min(1.0, abs(float(np.dot(tool[3:], goal[3:]))))) <= 0.05
    assert np.abs(np.asarray(r.qd[-1])).max() <= CFG.speed_tolerance
    reached = np.asarray(r.reached)
    assert reached[-1] and not reached[0]
    # the reported errors are those of the state each step started from
    assert np.asarray(r.position_error)[0] > 0.5 and np.asarray(r.position_error)[-1] <= 0.005
    assert np.all(np.asarray(r.status) == st.SUCCESS)


def test_goes_around_an_obstacle(franka, swing, rollouts):
    _, goal, world = swing
    r = rollouts["ball"]
    _check_limits(franka, r)
    assert not np.any(np.asarray(_IN_COLLISION(franka, world, r.q))), "an executed state collides"
    d = np.asarray(_DIST(franka, world, r.q))
    assert d.min() < 0.1, "never came near the ball: the test does not test avoidance"
    assert np.all(np.asarray(r.status) == st.SUCCESS)
    assert np.all(np.isfinite(np.asarray(r.world_distance)))  # the commanded rollouts' clearance
    tool = np.asarray(_TOOL(franka, r.q[-1]))[0]
    assert np.linalg.norm(tool[:3] - goal[:3]) <= 0.01


def test_step_loop_matches_the_rollout_and_is_deterministic(franka, swing, rollouts):
    _, goal, world = swing
    state = jm.mpc_init(franka, CFG, key=jax.random.PRNGKey(1))
    q, qd, qdd = jnp.asarray(Q0), jnp.zeros(7), jnp.zeros(7)
    for k in range(5):
        state, cmd = jm.mpc_step(franka, world, state, q, jnp.asarray(goal), qd, qdd, CFG)
        q, qd, qdd = cmd.q, cmd.qd, cmd.qdd
        np.testing.assert_allclose(np.asarray(q), np.asarray(rollouts["ball"].q[k + 1]), atol=1e-5)
    assert int(state.steps) == 5
    # a moved obstacle is new data, not a new program: the world may change every control step
    from jaxmotion.planning.mpc import _step_jit

    n0 = _step_jit._cache_size()
    moved = world.set_pose("ball", [0.3, 0.3, 0.9, 1.0, 0.0, 0.0, 0.0])
    _, cmd = jm.mpc_step(franka, moved, state, q, jnp.asarray(goal), qd, qdd, CFG)
    assert _step_jit._cache_size() == n0 and int(cmd.status) == st.SUCCESS


def test_bad_input_statuses_and_errors(franka, swing):
    _, goal, world = swing
    state = jm.mpc_init(franka, CFG)
    qd = jnp.full((7,), 0.5)
    # a NaN goal brakes (never a NaN command); a NaN state holds its finite part
    s2, cmd = jm.mpc_step(franka, world, state, jnp.asarray(Q0), jnp.full((7,), jnp.nan), qd, None, CFG)
    assert int(cmd.status) == st.INVALID_GOAL and not bool(cmd.reached)
    assert np.all(np.abs(np.asarray(cmd.qd)) < 0.5) and np.all(np.isfinite(np.asarray(cmd.q)))
    assert np.all(np.asarray(s2.mean) == 0.0)
    bad = jnp.asarray(Q0).at[2].set(jnp.nan)
    _, cmd = jm.mpc_step(franka, world, state, bad, jnp.asarray(goal), None, None, CFG)
    assert int(cmd.status) == st.INVALID_START
    np.testing.assert_array_equal(np.asarray(cmd.q)[[0, 1, 3]], Q0[[0, 1, 3]])  # finite joints held
    assert np.all(np.asarray(cmd.qd) == 0.0)
    for k in ("q", "qd", "qdd", "cost", "position_error"):
        assert np.all(np.isfinite(np.asarray(getattr(cmd, k)))), k
    # a start in collision: the next state is reported as colliding
    inside = jm.World.from_obstacles({"sphere": {"ball": {"position": np.asarray(_TOOL(franka, jnp.asarray(Q0)))[0][:3].tolist(),
                                                          "radius": 0.05}}}, CAP)
    _, cmd = jm.mpc_step(franka, inside, state, jnp.asarray(Q0), jnp.asarray(goal), None, None, CFG)
    assert int(cmd.status) == st.IN_COLLISION
    with pytest.raises(ValueError, match="shape"):
        jm.mpc_step(franka, world, state, jnp.zeros(6), jnp.asarray(goal), config=CFG)
    with pytest.raises(ValueError, match="horizon"):
        jm.mpc_step(franka, world, jm.mpc_init(franka), jnp.asarray(Q0), jnp.asarray(goal), config=CFG)
    with pytest.raises(ValueError, match="num_particles"):
        jm.MPCConfig(num_particles=2)
    with pytest.raises(ValueError, match="steps"):
        jm.mpc_rollout(franka, world, jnp.asarray(Q0), jnp.asarray(goal), 0, CFG)


def test_joint_goals_under_user_jit_and_vmap(franka):
    """Two robots' controllers stepped together in a user's jit(vmap(mpc_step)), joint goals, no world."""
    starts = jnp.asarray(np.stack([Q0, np.asarray(franka.retract)]))
    goals = jnp.asarray(np.stack([np.asarray(franka.retract), Q0]))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    states = jax.vmap(lambda k: jm.mpc_init(franka, CFG, k))(keys)

    @jax.jit
    def step(states, q, qd, qdd):
        return jax.vmap(lambda s, q, qd, qdd, g: jm.mpc_step(franka, None, s, q, jm.JointGoal(g), qd, qdd, CFG))(
            states, q, qd, qdd, goals)

    q, qd, qdd = starts, jnp.zeros_like(starts), jnp.zeros_like(starts)
    for _ in range(STEPS):
        states, cmd = step(states, q, qd, qdd)
        q, qd, qdd = cmd.q, cmd.qd, cmd.qdd
    np.testing.assert_allclose(np.asarray(q), np.asarray(goals), atol=0.02)
    assert np.all(np.asarray(cmd.status) == st.SUCCESS)
    assert np.all(np.asarray(cmd.joint_error) <= 0.02)
