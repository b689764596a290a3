"""Motion generation on the CPU with small seed counts: feasibility of the output, failure statuses,
determinism, one compile per static shape, jit / vmap composition."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmotion as jm
from jaxmotion import status as st
from jaxmotion.planning.motion_gen import compile_count
from jaxmotion.world import read_scene

# small sizes for a CPU suite (the benchmarks use the defaults): a world capacity that fits the bundled
# scenes, fewer seeds and iterations
CAP = jm.WorldCapacity(cuboids=8, cylinders=4, capsules=2, spheres=2)
CFG = jm.PlanConfig(ik=jm.IKConfig(num_seeds=8, lbfgs=jm.LBFGSConfig(max_iterations=60, fixed_iterations=True,
                                                                    history=6, gradient_tol=1e-10, cost_delta_tol=0.0,
                                                                    step_clamp=0.3)),
                    trajopt=jm.TrajOptConfig(horizon=24, lbfgs=jm.LBFGSConfig(
                        max_iterations=40, fixed_iterations=True, history=6, gradient_tol=1e-9, cost_delta_tol=0.0,
                        line_search_scales=(0.01, 0.1, 0.3, 0.6, 1.0), step_clamp=0.2)),
                    max_attempts=2, num_goal_seeds=2)
IN_COLLISION = jax.jit(jm.in_collision)
_TOOLS = jax.jit(lambda r, q: jm.forward_kinematics(r, q).tool_poses)


@pytest.fixture(scope="module")
def franka():
    return jm.load_robot("franka_panda")


@pytest.fixture(scope="module")
def table():
    return read_scene("franka_table", capacity=CAP)


def _pose(p):
    gp = p["goal_pose"]
    return list(gp["position_xyz"]) + list(gp["quaternion_wxyz"])


@pytest.fixture(scope="module")
def pose_batch(franka, table):
    p0, p1 = table.problems[0], table.problems[1]
    starts = np.array([p0["start"], [0.0, 0.9, 0.0, -0.5, 0.0, 1.0, 0.0], p1["start"]])  # 1: into the table
    goals = np.array([_pose(p0), _pose(p1), [2.5, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0]])  # 2: unreachable
    res = jm.plan_batch(franka, table.world, jnp.asarray(starts), jnp.asarray(goals), CFG)
    return starts, goals, res


def _check_feasible(robot, world, res, i, start, goal_pose=None, goal_q=None):
    n = int(res.length[i])
    q, qd, qdd, qddd = (np.asarray(getattr(res, k)[i])[:n] for k in ("q", "qd", "qdd", "qddd"))
    lim = 1.0 + 1e-3
    assert np.all(np.abs(qd) <= np.asarray(robot.velocity_limit) * lim)
    assert np.all(np.abs(qdd) <= np.asarray(robot.acceleration_limit) * lim)
    assert np.all(np.abs(qddd) <= np.asarray(robot.jerk_limit) * lim)
    assert np.all(q >= np.asarray(robot.lower) - 1e-5) and np.all(q <= np.asarray(robot.upper) + 1e-5)
    np.testing.assert_allclose(q[0], start, atol=1e-5)
    for end in (0, -1):
        np.testing.assert_allclose(qd[end], 0.0, atol=1e-6)
        np.testing.assert_allclose(qdd[end], 0.0, atol=1e-6)
    assert not np.any(np.asarray(IN_COLLISION(robot, world, jnp.asarray(q)))), "output trajectory collides"
    if goal_pose is not None:
        tool = np.asarray(_TOOLS(robot, jnp.asarray(q[-1])))[0]
        assert np.linalg.norm(tool[:3] - goal_pose[:3]) <= 0.005
        assert 2 * np.arccos(min(1.0, abs(float(np.dot(tool[3:], goal_pose[3:]))))) <= 0.05
    if goal_q is not None:
        np.testing.assert_allclose(q[-1], goal_q, atol=1e-3)


def test_pose_goal_plan_is_feasible(franka, table, pose_batch):
    starts, goals, res = pose_batch
    assert bool(res.success[0]), st.name(res.status[0])
    assert int(res.status[0]) == st.SUCCESS
    _check_feasible(franka, table.world, res, 0, starts[0], goal_pose=goals[0])
    assert 0.0 < float(res.motion_time[0]) < 10.0


def test_invalid_start_and_unreachable_goal_statuses(pose_batch):
    _, _, res = pose_batch
    assert int(res.status[1]) == st.INVALID_START_COLLISION and not bool(res.success[1])
    assert int(res.attempts[1]) == 0, "a start in collision must not be planned"
    assert not bool(res.success[2]) and int(res.status[2]) in (st.IK_FAIL, st.TRAJOPT_FAIL)
    for k in ("q", "qd", "qdd", "qddd", "position_error", "motion_time"):
        assert np.all(np.isfinite(np.asarray(getattr(res, k)))), k


def test_deterministic_and_one_compile_per_shape(franka, pose_batch):
    starts, goals, res = pose_batch
    n0 = compile_count()
    again = jm.plan_batch(franka, read_scene("franka_table", capacity=CAP).world, jnp.asarray(starts), jnp.asarray(goals), CFG)
    np.testing.assert_array_equal(np.asarray(again.q), np.asarray(res.q))
    # a MotionBenchMaker scene (same capacity) and new starts / goals: new data, no new compile
    shelf = read_scene("mbm_bookshelf_small_0", capacity=CAP)
    p = shelf.problems[0]
    goal = np.asarray(_TOOLS(franka, jnp.asarray(p["goal"], jnp.float32)))[0]
    s = np.stack([p["start"]] * 3)
    g = np.stack([goal] * 3)
    res2 = jm.plan_batch(franka, shelf.world, jnp.asarray(s), jnp.asarray(g), CFG, key=jax.random.PRNGKey(5))
    assert compile_count() == n0, "new data of the same shapes recompiled"
    # with this CPU-sized config the shelf goal is not always solved (see the session note); whatever
    # the outcome, a success must be feasible and a failure must say why, with finite outputs
    for i in range(3):
        if bool(res2.success[i]):
            _check_feasible(franka, shelf.world, res2, i, s[0], goal_pose=g[0])
        else:
            assert int(res2.status[i]) in (st.IK_FAIL, st.TRAJOPT_FAIL)
    assert np.all(np.isfinite(np.asarray(res2.q)))


def test_joint_goal(franka, table):
    p = table.problems[1]
    res = jm.plan(franka, table.world, jnp.asarray(p["start"]), jm.JointGoal(jnp.asarray(p["goal"])), CFG)
    assert bool(res.success), st.name(res.status)
    _check_feasible(franka, table.world, jax.tree_util.tree_map(lambda a: a[None], res), 0, np.asarray(p["start"]),
                    goal_q=np.asarray(p["goal"]))


def test_plan_inside_user_jit(franka, table):
    p = table.problems[0]
    start = jnp.asarray(p["start"], jnp.float32)
    goal = jnp.asarray(_pose(p), jnp.float32)

    @jax.jit
    def user_fn(world, goal):
        r = jm.plan(franka, world, start, goal, CFG)
        return r.success, r.q[r.length - 1]

    ok, q_end = user_fn(table.world, goal)
    assert bool(ok)
    tool = np.asarray(_TOOLS(franka, q_end))[0]
    assert np.linalg.norm(tool[:3] - np.asarray(goal[:3])) <= 0.005


def test_bad_inputs_are_clear_errors(franka, table):
    with pytest.raises(ValueError, match="start"):
        jm.plan(franka, table.world, jnp.zeros(6), jnp.zeros(7), CFG)
    with pytest.raises(ValueError, match="JointGoal"):
        jm.plan(franka, table.world, franka.retract, jnp.zeros(5), CFG)
