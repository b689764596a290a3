"""Motion generation on the CPU with small seed counts: feasibility of the output (limits incl. jerk,
at rest at both ends), failure statuses, determinism, one compile per static shape, jit / vmap
composition, geometric-planner seeds with a goal set, per-stage timings.

Planning programs take minutes to compile on a CPU, so the tests share a few calls: one 4-problem
batch (table scene x3, empty world) whose compiled program is reused for the MotionBenchMaker
scenes, two joint-goal plans under a user's jit + vmap, and one plan with graph seeds to a goal set
that `plan_timed` reproduces stage by stage."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmotion as jm
from jaxmotion import status as st
from jaxmotion.planning.graph_core import GraphPlannerConfig
from jaxmotion.planning.motion_gen import SEED_GRAPH, SEED_LINE, compile_count
from jaxmotion.planning.trajectory import HOLD, interpolated_limit_ratio
from jaxmotion.world import read_scene

# small sizes for a CPU suite (the benchmarks use the defaults): a world capacity that fits the bundled
# scenes, fewer seeds and iterations, one swept sample per direction (the swept cost's gradient is most of
# a CPU trajopt iteration)
CAP = jm.WorldCapacity(cuboids=8, cylinders=4, capsules=2, spheres=2)
CFG = jm.PlanConfig(ik=jm.IKConfig(num_seeds=8, lbfgs=jm.LBFGSConfig(max_iterations=60, fixed_iterations=True,
                                                                    history=6, gradient_tol=1e-10, cost_delta_tol=0.0,
                                                                    step_clamp=0.3)),
                    trajopt=jm.TrajOptConfig(horizon=24, sweep_steps=1, lbfgs=jm.LBFGSConfig(
                        max_iterations=30, fixed_iterations=True, history=6, gradient_tol=1e-9, cost_delta_tol=0.0,
                        line_search_scales=(0.01, 0.1, 0.3, 0.6, 1.0), step_clamp=0.2),
                        # two dt stages at finetune 1.0, not the default three at 0.8: the third stage took
                        # the 2-core suite from 14.4 to 19.2 min; the stage loop is the same code either way
                        stages=2, finetune_dt_scale=1.0),
                    max_attempts=2, num_goal_seeds=2, graph_seeds_after=-1)
# geometric-planner seeds from the first attempt on, a small planner (as tests/test_graph.py's Franka case)
GRAPH_CFG = jm.PlanConfig(ik=CFG.ik, trajopt=CFG.trajopt, max_attempts=1, num_goal_seeds=1, num_via_seeds=0,
                          graph_seeds_after=0,
                          graph=GraphPlannerConfig(rounds=6, samples=32, k=8, max_waypoints=24, shortcut_iters=2,
                                                   shortcut_candidates=8, post_budget=4096, check_chunk=2048))
IN_COLLISION = jax.jit(jm.in_collision)
_RATIO = jax.jit(interpolated_limit_ratio, static_argnums=(3,))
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
def empty():
    return jm.World.empty(CAP)


def _batch_worlds(table, empty):
    return [table.world, table.world, table.world, empty]


@pytest.fixture(scope="module")
def pose_batch(franka, table, empty):
    p0, p1, p2 = table.problems[0], table.problems[1], table.problems[2]
    starts = np.array([p0["start"], [0.0, 0.9, 0.0, -0.5, 0.0, 1.0, 0.0], p1["start"],  # 1: into the table
                       p2["start"]])  # 3: in the empty world
    goals = np.array([_pose(p0), _pose(p1), [2.5, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0], _pose(p2)])  # 2: unreachable
    res = jm.plan_batch(franka, _batch_worlds(table, empty), jnp.asarray(starts), jnp.asarray(goals), CFG)
    return starts, goals, res


def _check_feasible(robot, world, res, i, start, goal_pose=None, goal_q=None):
    n = int(res.length[i])
    q, qd, qdd, qddd = (np.asarray(getattr(res, k)[i])[:n] for k in ("q", "qd", "qdd", "qddd"))
    lim = 1.0 + 1e-3
    vl, al, jl = (np.asarray(x) for x in (robot.velocity_limit, robot.acceleration_limit, robot.jerk_limit))
    assert np.all(np.abs(qd) <= vl * lim)
    assert np.all(np.abs(qdd) <= al * lim)
    assert np.all(np.abs(qddd) <= jl * lim), np.abs(qddd).max(0)
    # retimed exactly on this interpolated trajectory: some limit is (nearly) active - acceleration and
    # jerk at their exact maxima between samples (at a knot, where the samples need not fall), velocity
    # on a 20x finer grid
    coarse, cdt = jnp.asarray(res.coarse[i]), float(res.coarse_dt[i])
    k = 20
    use = float(_RATIO(coarse, cdt, cdt / k, (coarse.shape[0] - 1) * k + 1, robot.velocity_limit,
                       robot.acceleration_limit, robot.jerk_limit))
    assert 0.9 <= use <= 1.0 + 1e-3, use
    # at rest at both ends, and the held knots' standstill is not part of the returned motion: it moves
    # from the first sample on and lasts the coarse trajectory's moving segments
    assert np.abs(qd[[0, -1]]).max() < 1e-4 and np.abs(qdd[[0, -1]]).max() < 1e-3
    assert np.abs(q[1] - q[0]).max() > 1e-6
    mt, out_dt = float(res.motion_time[i]), float(np.asarray(res.dt).reshape(-1)[0])
    np.testing.assert_allclose(mt, (coarse.shape[0] - 1 - 2 * HOLD) * cdt, rtol=1e-5)
    assert (n - 2) * out_dt < mt <= (n - 1) * out_dt + 1e-5
    assert np.all(q >= np.asarray(robot.lower) - 1e-5) and np.all(q <= np.asarray(robot.upper) + 1e-5)
    np.testing.assert_allclose(q[0], start, atol=1e-5)
    for end in (0, -1):
        np.testing.assert_allclose(qd[end], 0.0, atol=1e-6)
        np.testing.assert_allclose(qdd[end], 0.0, atol=1e-6)
    # the whole fixed-shape output (it holds the final state after `length`): one compile for every plan
    assert not np.any(np.asarray(IN_COLLISION(robot, world, res.q[i]))), "output trajectory collides"
    if goal_pose is not None:
        tool = np.asarray(_TOOLS(robot, jnp.asarray(q[-1])))[0]
        assert np.linalg.norm(tool[:3] - goal_pose[:3]) <= 0.005
        assert 2 * np.arccos(min(1.0, abs(float(np.dot(tool[3:], goal_pose[3:]))))) <= 0.05
    if goal_q is not None:
        np.testing.assert_allclose(q[-1], goal_q, atol=1e-3)


@pytest.mark.parametrize("i", [0, 3], ids=["table", "empty_world"])
def test_pose_goal_plan_is_feasible(franka, table, empty, pose_batch, i):
    starts, goals, res = pose_batch
    assert bool(res.success[i]), st.name(res.status[i])
    assert int(res.status[i]) == st.SUCCESS
    _check_feasible(franka, _batch_worlds(table, empty)[i], res, i, starts[i], goal_pose=goals[i])
    assert 0.0 < float(res.motion_time[i]) < 10.0
    assert int(res.seed_source[i]) in (SEED_LINE, 1) and not bool(res.graph_success[i])  # no graph configured


def test_invalid_start_and_unreachable_goal_statuses(pose_batch):
    _, _, res = pose_batch
    assert int(res.status[1]) == st.INVALID_START_COLLISION and not bool(res.success[1])
    assert int(res.attempts[1]) == 0, "a start in collision must not be planned"
    assert not bool(res.success[2]) and int(res.status[2]) in (st.IK_FAIL, st.TRAJOPT_FAIL)
    for k in ("q", "qd", "qdd", "qddd", "position_error", "motion_time"):
        assert np.all(np.isfinite(np.asarray(getattr(res, k)))), k


def test_deterministic_and_one_compile_per_shape(franka, empty, pose_batch):
    starts, goals, res = pose_batch
    n0 = compile_count()
    # one call: row 0 repeats pose_batch's row 0 (same world, start, goal and key fold_in(key, 0)), rows
    # 1..3 are MotionBenchMaker scenes (same capacity) with new starts / goals: new data, no new compile
    table = read_scene("franka_table", capacity=CAP)
    mbm = [table] + [read_scene(n, capacity=CAP) for n in ("mbm_bookshelf_small_0", "mbm_cage_0",
                                                           "mbm_bookshelf_small_0")]
    s = np.stack([starts[0]] + [sc.problems[0]["start"] for sc in mbm[1:]])
    g = np.array(_TOOLS(franka, jnp.asarray([sc.problems[0]["goal"] for sc in mbm], jnp.float32)))[:, 0]
    g[0] = goals[0]
    res2 = jm.plan_batch(franka, [sc.world for sc in mbm], jnp.asarray(s), jnp.asarray(g), CFG)
    assert compile_count() == n0, "new data of the same shapes recompiled"
    for k in ("q", "status", "attempts", "motion_time"):  # deterministic for a fixed key
        np.testing.assert_array_equal(np.asarray(getattr(res2, k))[0], np.asarray(getattr(res, k))[0], err_msg=k)
    # with this CPU-sized config these goals are not always solved (the default config is checked by
    # hand, see the session report); a success must be feasible, a failure must say why, outputs finite
    for i in range(1, 4):
        if bool(res2.success[i]):
            _check_feasible(franka, mbm[i].world, res2, i, s[i], goal_pose=g[i])
        else:
            assert int(res2.status[i]) in (st.IK_FAIL, st.TRAJOPT_FAIL)
    assert np.all(np.isfinite(np.asarray(res2.q)))


def test_compacted_retries_match_one_vmapped_loop(franka, table, empty, pose_batch):
    """plan_batch retrying only the failed problems (here the unreachable goal, row 2, in a call of
    ceil(4 x 0.25) = 1 problem) returns what the one vmapped attempts loop returned (pose_batch)."""
    starts, goals, res = pose_batch
    # a retry call of one problem, not two: its program compiles at level 0 (tests/conftest.py), in
    # under 40 s of tracing and compiling where the 2-problem one took 90 s at level 2 (2-core CPU);
    # the unvmapped program of one problem is the one `plan` runs
    cfg = dataclasses.replace(CFG, retry_fraction=0.25, retry_min_batch=2)
    assert cfg == CFG  # host-side fields: the same compiled first-attempt program
    n0 = compile_count()
    res2 = jm.plan_batch(franka, _batch_worlds(table, empty), jnp.asarray(starts), jnp.asarray(goals), cfg)
    assert compile_count() == n0 + 1, "only the retry batch's shape should compile"
    assert int(res2.attempts[2]) == CFG.max_attempts and int(res2.attempts[1]) == 0
    for k in ("status", "attempts", "success"):
        np.testing.assert_array_equal(np.asarray(getattr(res2, k)), np.asarray(getattr(res, k)), err_msg=k)
    # the rows done in attempt 1 come from the same program: identical; the retried row's failed,
    # best-effort trajectory comes from a 1-problem program, whose rounding the optimiser amplifies
    for k in ("q", "length", "motion_time", "position_error", "seed_source", "goal_q"):
        np.testing.assert_array_equal(np.asarray(getattr(res2, k))[[0, 1, 3]], np.asarray(getattr(res, k))[[0, 1, 3]],
                                      err_msg=k)
    assert np.all(np.isfinite(np.asarray(res2.q)))


def test_joint_goals_under_user_jit_and_vmap(franka, table):
    """`plan` composes with a user's `jax.jit` and `jax.vmap` over problems (two joint goals)."""
    ps = [table.problems[1], table.problems[0]]
    starts = jnp.asarray([p["start"] for p in ps], jnp.float32)
    goal_qs = jnp.asarray([p["goal"] for p in ps], jnp.float32)

    @jax.jit
    def user_fn(world, starts, goal_qs):
        return jax.vmap(lambda s, g: jm.plan(franka, world, s, jm.JointGoal(g), CFG))(starts, goal_qs)

    res = user_fn(table.world, starts, goal_qs)
    for i, p in enumerate(ps):
        assert bool(res.success[i]), st.name(res.status[i])
        _check_feasible(franka, table.world, res, i, np.asarray(p["start"]), goal_q=np.asarray(p["goal"]))


@pytest.fixture(scope="module")
def graph_plan(franka, table):
    p = table.problems[1]  # over the divider
    start, goal = jnp.asarray(p["start"], jnp.float32), jnp.asarray(_pose(p), jnp.float32)
    # a goal set: an unreachable pose and the problem's goal; reaching either one succeeds
    goals = jm.GoalSet(jnp.stack([jnp.asarray([2.5, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0]), goal]))
    key = jax.random.PRNGKey(3)
    return start, goal, goals, key, jm.plan(franka, table.world, start, goals, GRAPH_CFG, key=key)


def test_graph_seeds_and_goal_set(franka, table, graph_plan):
    start, goal, _, _, res = graph_plan  # the reachable member of the goal set is the one reached
    assert bool(res.success), st.name(res.status)
    assert bool(res.graph_success), "the geometric planner found no path"
    assert int(res.seed_source) in (SEED_LINE, SEED_GRAPH)
    _check_feasible(franka, table.world, jax.tree_util.tree_map(lambda a: a[None], res), 0, np.asarray(start),
                    goal_pose=np.asarray(goal))


def test_plan_timed_matches_plan(franka, table, graph_plan):
    start, _, goals, key, res = graph_plan
    # no warm-up run: the times then include the compiles, which this test does not judge
    timed, times = jm.plan_timed(franka, table.world, start, goals, GRAPH_CFG, key=key, warmup=False)
    for k in ("start_validation", "ik", "seeding", "trajopt_stage1", "trajopt_stage2", "finish", "total"):
        assert times[k] > 0.0, k
    stages = sum(times[k] for k in ("start_validation", "ik", "seeding", "trajopt_stage1", "trajopt_stage2", "finish"))
    assert stages <= times["total"] * (1 + 1e-6) and times["attempts"] == 1
    for k in ("success", "status", "attempts", "graph_success", "ik_success"):
        assert int(getattr(timed, k)) == int(getattr(res, k)), k
    # separately compiled programs round differently. Here the line seed and the graph seed end within
    # rounding of each other (both collision-free, near-equal cost), so the two programs may keep
    # different ones; when they keep the same one, its optimised waypoints agree up to what the optimiser
    # makes of rounding differences, and the retimed dt (hence the sample count) by a few percent (140
    # vs 146 samples with XLA:CPU's fusion emitters off, 130 vs 137 with the cost on interpolated
    # samples; as the motion times, compared at 10% below)
    assert int(timed.seed_source) in (SEED_LINE, SEED_GRAPH)
    if int(timed.seed_source) == int(res.seed_source):
        assert abs(int(timed.length) - int(res.length)) <= max(2, 0.1 * int(res.length)), (
            int(timed.length), int(res.length))
        np.testing.assert_allclose(np.asarray(timed.coarse), np.asarray(res.coarse), atol=5e-2)
    _check_feasible(franka, table.world, jax.tree_util.tree_map(lambda a: a[None], timed), 0, np.asarray(start))
    # sample k of the outputs is not the same time when dt differs, so compare the end state and the
    # motion time
    # a pose goal fixes the end state only up to the arm's redundancy: both reach the goal (checked
    # below), their joint-space end states agree to ~1e-2 rad (2.3e-3 seen in CI)
    np.testing.assert_allclose(np.asarray(timed.q)[int(timed.length) - 1], np.asarray(res.q)[int(res.length) - 1],
                               atol=1e-2)
    np.testing.assert_allclose(np.asarray(timed.goal_q), np.asarray(res.goal_q), atol=1e-2)
    assert float(timed.position_error) <= 0.005 and float(timed.rotation_error) <= 0.05
    np.testing.assert_allclose(float(timed.motion_time), float(res.motion_time), rtol=0.1)


def test_fk_layout_choice_reaches_the_program(franka, monkeypatch):
    """PlanConfig.fk_layout: "auto" is the FK kernel for small batches on a GPU and the backend's
    default otherwise; the choice is in force while plan's program is traced. (And the checks of
    PlanConfig.retry_clearance, which grows the spheres of the links whose meshes touched.)"""
    from jaxmotion.planning import motion_gen as mg
    from jaxmotion.robot.kinematics import KERNEL_FK_MAX_BATCH, fk_layout, layout_for_batch

    with pytest.raises(ValueError, match="fk_layout"):
        jm.PlanConfig(fk_layout="sparse")
    with pytest.raises(ValueError, match="fk_layout"):
        jm.IKConfig(fk_layout="sparse")
    with pytest.raises(ValueError, match="retry_clearance"):
        jm.PlanConfig(retry_clearance=-0.01)
    for bad in (dict(mesh_block=0), dict(mesh_chunk=-1), dict(mesh_block=2.5)):
        with pytest.raises(ValueError, match="mesh_"):
            jm.PlanConfig(**bad)
    assert jm.PlanConfig().trajopt.refine_iterations == 25  # the re-optimisation stages run shorter
    from jaxmotion.robot.meshes import load_collision_meshes

    meshes = load_collision_meshes(franka)
    on = jm.PlanConfig(retry_clearance=0.02)
    link5 = franka.link_names.index("panda_link5")
    parts = jnp.asarray([n == "panda_link5" for n in meshes.part_names])
    got = np.asarray(mg._sphere_clearance(franka, meshes, parts, on))
    want = np.where(np.asarray(franka.sphere_link.array) == link5, 0.02, 0.0)
    assert want.max() == 0.02 and want.min() == 0.0
    np.testing.assert_allclose(got, want)
    np.testing.assert_allclose(np.asarray(mg._sphere_clearance(franka, meshes, jnp.zeros_like(parts), on)), 0.0)
    assert jm.PlanConfig().retry_clearance == 0.02  # on by default
    assert mg._sphere_clearance(franka, meshes, parts, jm.PlanConfig(retry_clearance=0.0)) == 0.0  # off
    assert mg._sphere_clearance(franka, None, jnp.zeros((0,), bool), on) == 0.0  # no mesh check
    assert layout_for_batch("auto", 1) == "dense"  # this CPU
    assert layout_for_batch("linkwise", 1) == "linkwise"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert layout_for_batch("auto", 1) == "kernel"
    assert layout_for_batch("auto", KERNEL_FK_MAX_BATCH + 1) == "linkwise"
    monkeypatch.undo()
    seen = []

    def spy(robot, world, start, goal_pose, goal_q, key, cfg, joint_goal, attempts, meshes):
        seen.append(fk_layout())
        return start

    monkeypatch.setattr(mg, "_plan_one", spy)
    B = 3
    args = (franka, None, jnp.zeros((B, 7)), jnp.zeros((B, 1, 1, 7)), jnp.zeros((B, 7)),
            jax.random.split(jax.random.PRNGKey(0), B))
    for choice, want in (("auto", "dense"), ("linkwise", "linkwise"), ("kernel", "kernel")):
        mg._plan_batch(*args, cfg=jm.PlanConfig(fk_layout=choice), joint_goal=False, batched_world=False)
        assert seen[-1] == want
    assert fk_layout() == "dense"  # the scope ends with the trace


def test_plan_is_plan_batch_of_one_in_one_program(franka, table, monkeypatch):
    """`plan`'s program hands `_plan_batch` the batch of one that `plan_batch` would (start, goal, key
    fold_in(key, 0), attempts from 0) and unbatches its result; a list of Worlds still goes through
    `plan_batch`. `_plan_batch` is replaced by a probe: no planning program compiles."""
    from jaxmotion.planning import motion_gen as mg

    seen = {}

    def probe(robot, worlds, starts, gp, gq, keys, cfg, joint_goal, batched_world, attempts=None, meshes=None):
        seen.update(joint_goal=joint_goal, batched_world=batched_world, attempts=attempts, world=worlds is not None)
        return {"starts": starts, "gp": gp, "gq": gq, "keys": keys}

    monkeypatch.setattr(mg, "_plan_batch", probe)
    single = jax.jit(mg._plan_single, static_argnames=("cfg",))  # its own cache: the library's keeps real plans
    key = jax.random.PRNGKey(5)
    pose = np.array([0.4, 0.1, 0.5, 0.0, 1.0, 0.0, 0.0], np.float32)
    want_keys = np.asarray(mg._problem_keys(key, 1))[0]
    for goal, joint in ((jnp.asarray(pose), False), (jm.JointGoal(franka.retract), True)):
        out = single(franka, table.world, franka.retract, goal, key, CFG)
        gp, gq, _, _ = mg._split_goal(franka, mg._as_batch_of_one(jax.tree_util.tree_map(np.asarray, goal)))
        np.testing.assert_array_equal(np.asarray(out["keys"]), want_keys)
        np.testing.assert_array_equal(np.asarray(out["starts"]), np.asarray(franka.retract))
        np.testing.assert_array_equal(np.asarray(out["gp"]), gp[0])
        np.testing.assert_array_equal(np.asarray(out["gq"]), gq[0])
        assert seen == dict(joint_goal=joint, batched_world=False, attempts=None, world=True)
    calls = []
    monkeypatch.setattr(mg, "_plan_single_jit", lambda *a: calls.append("single") or "single")
    monkeypatch.setattr(mg, "plan_batch", lambda *a: calls.append("batch") or {"x": jnp.zeros((1, 2))})
    assert jm.plan(franka, table.world, franka.retract, pose, CFG) == "single"
    assert jm.plan(franka, None, franka.retract, pose, CFG) == "single"
    assert jm.plan(franka, [table.world], franka.retract, pose, CFG)["x"].shape == (2,)
    assert calls == ["single", "single", "batch"]


def test_bad_inputs_are_clear_errors(franka, table):
    with pytest.raises(ValueError, match="start"):
        jm.plan(franka, table.world, jnp.zeros(6), jnp.zeros(7), CFG)
    with pytest.raises(ValueError, match="JointGoal"):
        jm.plan(franka, table.world, franka.retract, jnp.zeros(5), CFG)
    with pytest.raises(ValueError, match="use plan_batch"):
        jm.plan(franka, table.world, franka.retract, jnp.zeros((2, 7)), CFG)
    with pytest.raises(ValueError, match="JointGoal.q"):
        jm.plan(franka, None, franka.retract, jm.JointGoal(jnp.zeros(6)), CFG)
