"""IK: round trips on random reachable poses, failure statuses, collision-free IK, goal sets, dual arm."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _loops import eqns

import jaxmotion as jm
from jaxmotion import status as st
from jaxmotion.world import load_scene

N_ROUND_TRIP = 1000
CFG = jm.IKConfig(num_seeds=16)
_TOOLS = jax.jit(lambda r, q: jm.forward_kinematics(r, q).tool_poses)
_IN_COLLISION = jax.jit(jm.in_collision)


@pytest.fixture(scope="module")
def franka():
    return jm.load_robot("franka_panda")


@pytest.fixture(scope="module")
def round_trip(franka):
    rng = np.random.default_rng(0)
    q = rng.uniform(np.asarray(franka.lower), np.asarray(franka.upper), (N_ROUND_TRIP, 7))
    goals = np.array(_TOOLS(franka, jnp.asarray(q, jnp.float32))[:, 0])
    goals[-2] = [3.0, 0.0, 0.5, 1, 0, 0, 0]  # two unreachable poses ride in the same batch
    goals[-1] = [0.0, 0.0, -2.0, 0, 1, 0, 0]
    # the default config (32 seeds): with 16 the LM pose phase solved 99.3% (the particle + L-BFGS
    # phase reached >= 99.5%); the shelf tests keep 16
    res = jm.solve_ik(franka, jnp.asarray(goals), config=jm.IKConfig(), key=jax.random.PRNGKey(0))
    return goals, res


def test_round_trip_success_and_precision(franka, round_trip):
    goals, res = round_trip
    ok = np.asarray(res.success)[:-2]
    assert ok.mean() >= 0.995, f"success {ok.mean():.4f}"
    pe = np.asarray(res.position_error)[:-2][ok]
    assert np.median(pe) <= 1e-5, f"median position error {np.median(pe) * 1e3:.4f} mm"
    # the Levenberg-Marquardt polish takes the tail to float32 precision too (it was ~1 mm at p98)
    assert np.percentile(pe, 98) <= 1e-5, f"p98 position error {np.percentile(pe, 98) * 1e3:.4f} mm"
    assert np.all(pe <= CFG.position_tolerance) and np.all(np.asarray(res.rotation_error)[:-2][ok] <= 0.05)
    # independent check: FK of the returned q reaches the goal, within the limits
    q = np.asarray(res.q)[:-2][ok]
    reached = np.asarray(_TOOLS(franka, jnp.asarray(q))[:, 0, :3])
    np.testing.assert_allclose(reached, goals[:-2][ok][:, :3], atol=CFG.position_tolerance)
    assert np.all(q >= np.asarray(franka.lower) - 1e-6) and np.all(q <= np.asarray(franka.upper) + 1e-6)


def test_particle_lbfgs_pose_phase(franka, round_trip):
    """IKConfig(lm_iterations=0): the particle warm start + L-BFGS pose phase (the default until the LM
    phase) still solves the round trip's goals, to the polish's precision."""
    goals, _ = round_trip
    res = jm.solve_ik(franka, jnp.asarray(goals[:64]), config=jm.IKConfig(num_seeds=16, lm_iterations=0))
    ok = np.asarray(res.success)
    assert ok.mean() >= 0.97
    assert np.median(np.asarray(res.position_error)[ok]) <= 1e-5


def test_refine_pose_converges_against_fk(franka):
    """`refine_pose` (jit + vmap, 6 steps) from configurations 0.05 rad off ones whose FK is the goal: pose
    errors (measured by FK of the result) fall below 1e-6 m / 1e-5 rad, within the joint limits."""
    from jaxmotion.planning.ik import refine_pose

    rng = np.random.default_rng(3)
    lo, up = np.asarray(franka.lower), np.asarray(franka.upper)
    q = rng.uniform(lo + 0.1, up - 0.1, (64, 7)).astype(np.float32)
    goals = _TOOLS(franka, jnp.asarray(q))  # (64, 1, 7)
    q0 = q + rng.uniform(-0.05, 0.05, q.shape).astype(np.float32)
    out = jax.jit(jax.vmap(lambda x, g: refine_pose(franka, x, g, 6)))(jnp.asarray(q0), goals)
    reached = np.asarray(_TOOLS(franka, out))[:, 0]
    g = np.asarray(goals)[:, 0]
    assert np.max(np.linalg.norm(reached[:, :3] - g[:, :3], axis=-1)) <= 1e-6
    a, b = g[:, 3:].astype(np.float64), reached[:, 3:].astype(np.float64)  # wxyz
    w = np.sum(a * b, -1)  # conj(a) b: scalar part, and the vector part below (stable at small angles)
    v = a[:, :1] * b[:, 1:] - b[:, :1] * a[:, 1:] - np.cross(a[:, 1:], b[:, 1:])
    ang = 2 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w))
    assert np.max(ang) <= 1e-5
    assert np.all(np.asarray(out) >= lo - 1e-6) and np.all(np.asarray(out) <= up + 1e-6)


def test_wider_lm_phase_keeps_the_seeds_nearest_the_goal(franka, round_trip):
    """IKConfig.lm_seeds: the LM phase runs 4x the seeds (a Halton superset of num_seeds' draw with the
    same key) and keeps the num_seeds nearest the goal, so at least as many reach it. From uniform seeds
    about a third reach a Franka pose (9 of 4 x 8 here), so the best 8 of 32 reach it at least twice as often."""
    goals = jnp.asarray(round_trip[0][:4])
    counts = []
    for cfg in (jm.IKConfig(num_seeds=8, return_seeds=True), jm.IKConfig(num_seeds=8, lm_seeds=32, return_seeds=True)):
        res = jm.solve_ik(franka, goals, config=cfg, key=jax.random.PRNGKey(1))
        assert res.seeds.shape == (4, 8, 7)
        counts.append(np.asarray(res.seed_success).sum(-1))
    assert np.all(counts[1] >= counts[0]) and counts[1].sum() >= 2 * counts[0].sum() > 0, counts
    with pytest.raises(ValueError, match="lm_seeds"):
        jm.IKConfig(num_seeds=8, lm_seeds=4)
    with pytest.raises(ValueError, match="lm_seeds"):
        jm.IKConfig(num_seeds=8, lm_seeds=16, lm_iterations=0)


def test_unreachable_pose_reports_status_without_nan(round_trip):
    _, res = round_trip
    assert not np.any(np.asarray(res.success)[-2:])
    assert np.all(np.asarray(res.status)[-2:] == st.POSE_NOT_REACHED)
    assert np.all(np.isfinite(np.asarray(res.q))) and np.all(np.isfinite(np.asarray(res.position_error)))


def test_bad_goals_are_clear_errors(franka):
    with pytest.raises(ValueError, match="NaN"):
        jm.solve_ik(franka, jnp.array([jnp.nan, 0, 0.5, 1, 0, 0, 0]), config=CFG)
    with pytest.raises(ValueError, match="shape"):
        jm.solve_ik(franka, jnp.zeros(6), config=CFG)
    with pytest.raises(ValueError, match="pose_first_fraction"):
        jm.IKConfig(pose_first_fraction=1.0)
    assert jm.IKConfig(lbfgs=jm.LBFGSConfig(max_iterations=1)).pose_first_iterations() == 0


@pytest.fixture(scope="module")
def shelf():
    return load_scene("mbm_bookshelf_small_0", capacity=jm.WorldCapacity(cuboids=8, cylinders=4, capsules=2,
                                                                        spheres=2))


@pytest.fixture(scope="module")
def shelf_ik(franka, shelf):
    rng = np.random.default_rng(1)
    q = rng.uniform(np.asarray(franka.lower), np.asarray(franka.upper), (64, 7))
    free = ~np.asarray(_IN_COLLISION(franka, shelf, jnp.asarray(q, jnp.float32)))
    q = q[free][:16]
    goals = np.asarray(_TOOLS(franka, jnp.asarray(q, jnp.float32))[:, 0])
    # goal sets of 2: a reachable collision-free pose and an unreachable one, in random order
    far = np.tile([[3.0, 0, 0.5, 1, 0, 0, 0]], (len(goals), 1))
    flip = rng.random(len(goals)) < 0.5
    sets = np.where(flip[:, None, None], np.stack([far, goals], 1), np.stack([goals, far], 1))
    res = jm.solve_ik(franka, jnp.asarray(sets), shelf, config=CFG, goal_set=True, key=jax.random.PRNGKey(5))
    return sets, flip, res


def test_collision_free_ik_never_collides_and_goal_sets(franka, shelf, shelf_ik):
    sets, flip, res = shelf_ik
    ok = np.asarray(res.success)
    assert ok.mean() >= 0.8
    hit = np.asarray(_IN_COLLISION(franka, shelf, res.q))
    assert not np.any(hit & ok), "a successful collision-free IK solution collides"
    np.testing.assert_array_equal(np.asarray(res.goal_index)[ok], flip[ok].astype(int))
    bad = ~ok
    assert np.all(np.asarray(res.status)[bad] != st.SUCCESS)


@pytest.fixture(scope="module")
def shelf_ik_all(franka, shelf, shelf_ik):
    """The shelf goal sets solved with the collision phase on 4 of the 16 seeds of every problem
    (collision_skip_at=0: never skipped, one vmapped call): (config, result)."""
    import dataclasses

    sets = shelf_ik[0]
    cfg = dataclasses.replace(CFG, collision_seeds=4, collision_skip_at=0, return_seeds=True)
    return cfg, jm.solve_ik(franka, jnp.asarray(sets), shelf, config=cfg, goal_set=True, key=jax.random.PRNGKey(5))


def test_collision_phase_on_some_of_the_seeds(franka, shelf, shelf_ik, shelf_ik_all):
    """IKConfig.collision_seeds: the collision phase's L-BFGS runs on 4 of the 16 seeds (its loop
    carries (B, 4, dof) iterates, not (B, 16, dof)), the rest keep their pose-phase result; the solutions stay collision-free and
    the goal sets' answers right."""
    import dataclasses

    sets, flip, _ = shelf_ik
    cfg, res = shelf_ik_all
    with pytest.raises(ValueError, match="collision_seeds"):
        dataclasses.replace(CFG, collision_seeds=-1)
    jaxpr = jax.make_jaxpr(lambda g: jm.solve_ik(franka, g, shelf, cfg, goal_set=True).q)(jnp.asarray(sets))
    n_rest = CFG.lbfgs.max_iterations - CFG.pose_first_iterations()
    carries = {tuple(v.aval.shape) for e in eqns(jaxpr.jaxpr)
               if e.primitive.name == "scan" and e.params["length"] == n_rest for v in e.outvars}
    B = len(sets)
    assert (B, 4, 7) in carries and (B, 16, 7) not in carries, sorted(carries)
    ok = np.asarray(res.success)
    assert ok.mean() >= 0.8 and res.seeds.shape == (B, 16, 7)
    assert not np.any(np.asarray(_IN_COLLISION(franka, shelf, res.q)) & ok)
    np.testing.assert_array_equal(np.asarray(res.goal_index)[ok], flip[ok].astype(int))
    seed_hit = np.asarray(_IN_COLLISION(franka, shelf, res.seeds))
    assert not np.any(seed_hit & np.asarray(res.seed_success))


def test_collision_phase_skipped_when_enough_seeds_succeed(franka, shelf, shelf_ik, shelf_ik_all):
    """IKConfig.collision_skip_at: a problem with that many successful seeds after the pose phase keeps
    the pose phase's seeds (those of the same solve without a world), the others get the collision
    phase; solutions stay collision-free, goal sets' answers right. The batch's needing problems are
    gathered into calls of ceil(B x collision_batch_fraction) problems (several loop trips here), and
    get what the one vmapped phase over every problem gives them (shelf_ik_all, never skipped)."""
    import dataclasses

    sets, flip, _ = shelf_ik
    g = jnp.asarray(sets)
    B = len(sets)
    key = jax.random.PRNGKey(5)
    with pytest.raises(ValueError, match="collision_skip_at"):
        dataclasses.replace(CFG, collision_skip_at=-1)
    with pytest.raises(ValueError, match="collision_batch_fraction"):
        dataclasses.replace(CFG, collision_batch_fraction=-0.5)
    # the pose phase's seeds: the solve without a world (same keys, same LM phase)
    free = jm.solve_ik(franka, g, None, config=dataclasses.replace(CFG, return_seeds=True), goal_set=True, key=key)
    seeds = np.asarray(free.seeds)
    hit = np.asarray(_IN_COLLISION(franka, shelf, jnp.asarray(seeds)))
    count = np.sum(np.asarray(free.seed_success) & ~hit, -1)
    k = int(np.median(count)) + 1  # a threshold some problems reach and some do not
    skipped = count >= k
    cap = int(np.ceil(B * CFG.collision_batch_fraction))
    assert 0 < skipped.sum() < len(sets) and (~skipped).sum() > cap, (count, cap)  # several trips of cap problems
    cfg = dataclasses.replace(CFG, collision_skip_at=k, return_seeds=True)
    # the compacted phase's L-BFGS carries (cap, collision_seeds, dof) iterates, not (B, ...)
    jaxpr = jax.make_jaxpr(lambda g: jm.solve_ik(franka, g, shelf, cfg, goal_set=True).q)(g)
    n_rest = CFG.lbfgs.max_iterations - CFG.pose_first_iterations()
    carries = {tuple(v.aval.shape) for e in eqns(jaxpr.jaxpr)
               if e.primitive.name == "scan" and e.params["length"] == n_rest for v in e.outvars}
    assert (cap, CFG.collision_seeds, 7) in carries and (B, CFG.collision_seeds, 7) not in carries, sorted(carries)
    res = jm.solve_ik(franka, g, shelf, config=cfg, goal_set=True, key=key)
    # (the two programs' LM phases agree to rounding, which a redundant arm's null space can grow to
    # ~5 mrad at the tests' XLA optimisation level 0; the collision phase moves seeds by up to radians)
    moved = np.abs(np.asarray(res.seeds) - seeds).max(axis=(1, 2))
    assert np.all(moved[skipped] < 0.02) and np.all(moved[~skipped] > 0.1), (moved, skipped)
    ok = np.asarray(res.success)
    assert ok.mean() >= 0.8
    assert not np.any(np.asarray(_IN_COLLISION(franka, shelf, res.q)) & ok)
    np.testing.assert_array_equal(np.asarray(res.goal_index)[ok], flip[ok].astype(int))
    # the problems that needed the phase: as in the one vmapped phase over every problem (same keys;
    # programs of other batch sizes round differently)
    vm = shelf_ik_all[1]
    need = ~skipped
    for name in ("success", "status", "goal_index"):
        np.testing.assert_array_equal(np.asarray(getattr(res, name))[need], np.asarray(getattr(vm, name))[need],
                                      err_msg=name)
    np.testing.assert_allclose(np.asarray(res.seeds)[need], np.asarray(vm.seeds)[need], atol=0.02)
    np.testing.assert_allclose(np.asarray(res.q)[need], np.asarray(vm.q)[need], atol=0.02)
    # the skipped ones succeed on the pose phase's seeds alone
    assert np.all(np.asarray(res.success)[skipped])


def test_clearance_grows_the_spheres_of_the_world_cost(franka, shelf):
    """IK's cost with `clearance` (motion generation's per-link retry clearance, () or per sphere) is the
    world term of a robot whose spheres are that much larger, value and gradient; without
    self-collision the whole cost agrees. At colliding configurations it raises the cost."""
    import dataclasses

    from jaxmotion.planning.ik import _ik_cost

    cfg = dataclasses.replace(CFG, self_collision_weight=0.0)
    rng = np.random.default_rng(3)
    q = rng.uniform(np.asarray(franka.lower), np.asarray(franka.upper), (256, 7)).astype(np.float32)
    q = jnp.asarray(q[np.asarray(_IN_COLLISION(franka, shelf, jnp.asarray(q)))][:16])  # world terms active
    assert q.shape[0] == 16
    goals = _TOOLS(franka, q[::-1])[:, None]  # (16, G=1, n_tools, 7)
    r = np.asarray(franka.sphere_radii)
    c = np.where(np.arange(r.shape[0]) % 3 == 0, 0.03, 0.0).astype(np.float32)  # some spheres only
    grown = franka.replace(sphere_radii=jnp.asarray(np.where(r > 0, r + c, r)))
    f = jax.jit(jax.vmap(jax.value_and_grad(lambda x, g, rb, k: _ik_cost(x, rb, shelf, g, franka.retract, cfg, k)),
                         in_axes=(0, 0, None, None)))
    (v, g), (v_ref, g_ref) = f(q, goals, franka, jnp.asarray(c)), f(q, goals, grown, jnp.zeros_like(c))
    np.testing.assert_allclose(v, v_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(g, g_ref, rtol=1e-4, atol=1e-3)
    v0 = jax.vmap(lambda x, gl: _ik_cost(x, franka, shelf, gl, franka.retract, cfg))(q, goals)
    assert np.all(np.asarray(v) >= np.asarray(v0) - 1e-5) and np.any(np.asarray(v) > np.asarray(v0) + 1e-3)


def test_deterministic_for_a_key(franka, shelf, shelf_ik):
    # the same compiled program as the goal-set problems (a 1000-problem rerun costs ~30 s on 2 cores)
    sets, _, res = shelf_ik
    again = jm.solve_ik(franka, jnp.asarray(sets), shelf, config=CFG, goal_set=True, key=jax.random.PRNGKey(5))
    for k in ("q", "success", "status", "goal_index", "position_error"):
        np.testing.assert_array_equal(np.asarray(getattr(again, k)), np.asarray(getattr(res, k)), err_msg=k)
    other = jm.solve_ik(franka, jnp.asarray(sets), shelf, config=CFG, goal_set=True, key=jax.random.PRNGKey(6))
    assert not np.array_equal(np.asarray(other.q), np.asarray(res.q)), "the key must change the seeds"


def test_dual_arm_two_tool_goals():
    robot = jm.load_robot("dual_ur10e")
    rng = np.random.default_rng(2)
    q = rng.uniform(-1.0, 1.0, (8, 12)) + np.asarray(robot.retract)
    q = np.clip(q, np.asarray(robot.lower), np.asarray(robot.upper))
    goals = np.asarray(_TOOLS(robot, jnp.asarray(q, jnp.float32)))  # (8, 2, 7)
    res = jm.solve_ik(robot, jnp.asarray(goals), config=jm.IKConfig(num_seeds=8))
    assert res.q.shape == (8, 12)
    assert np.asarray(res.success).mean() >= 0.75
    got = np.asarray(_TOOLS(robot, res.q))
    ok = np.asarray(res.success)
    np.testing.assert_allclose(got[ok][..., :3], goals[ok][..., :3], atol=0.005)


def test_traced_and_host_argument_paths_agree(franka):
    """solve_ik shapes concrete arguments in numpy and traced ones (inside a caller's jit) in jnp: the
    same solutions, statuses and batch shape either way, with user seeds and retract configs; inside
    jit a NaN goal cannot raise, so it comes back as INVALID_GOAL without NaNs."""
    tiny = jm.IKConfig(num_seeds=4, lm_iterations=8)
    rng = np.random.default_rng(3)
    q = rng.uniform(np.asarray(franka.lower), np.asarray(franka.upper), (6, 7)).astype(np.float32)
    goals = np.asarray(_TOOLS(franka, jnp.asarray(q))[:, 0]).reshape(2, 3, 7)
    seeds = q[:2] + 0.05  # (n, dof): tried first for every problem
    retract = np.asarray(franka.retract) + 0.1
    key = jax.random.PRNGKey(2)
    host = jm.solve_ik(franka, goals, config=tiny, key=key, seed_config=seeds, retract_config=retract)
    traced = jax.jit(lambda g, s, r, k: jm.solve_ik(franka, g, config=tiny, key=k, seed_config=s,
                                                     retract_config=r))(jnp.asarray(goals), seeds, retract, key)
    assert host.q.shape == traced.q.shape == (2, 3, 7) and host.success.shape == (2, 3)
    for k in ("success", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(host, k)), np.asarray(getattr(traced, k)), err_msg=k)
    # two programs (the caller's jit traces the shaping too): rounding differences only, where another
    # seed or key would land radians away
    np.testing.assert_allclose(np.asarray(host.q), np.asarray(traced.q), atol=1e-3)
    np.testing.assert_allclose(np.asarray(host.position_error), np.asarray(traced.position_error), atol=1e-4)
    bad = goals.copy()
    bad[1, 2, 0] = np.nan
    out = jax.jit(lambda g: jm.solve_ik(franka, g, config=tiny, key=key))(jnp.asarray(bad))
    assert int(out.status[1, 2]) == st.INVALID_GOAL and not bool(out.success[1, 2])
    assert np.all(np.isfinite(np.asarray(out.q)))


def test_fk_layout_of_the_ik_program(franka, monkeypatch):
    """IKConfig.fk_layout is the layout of solve_ik's whole program ("auto": the backend's default
    here, the FK kernel for a few goals on a GPU); JAXMOTION_FK_LAYOUT still overrides it."""
    goal = jm.forward_kinematics(franka, franka.retract).tool_poses[0]

    def traced(cfg):  # linkwise puts an optimization barrier after every link; dense has none
        return str(jax.make_jaxpr(lambda g: jm.solve_ik(franka, g, None, cfg).q)(goal))

    small = dict(num_seeds=4, lm_iterations=2, refine_iterations=0)
    assert "optimization_barrier" not in traced(jm.IKConfig(**small))
    assert "optimization_barrier" in traced(jm.IKConfig(fk_layout="linkwise", **small))
    monkeypatch.setenv("JAXMOTION_FK_LAYOUT", "dense")  # read at trace time: another config, a new trace
    assert "optimization_barrier" not in traced(jm.IKConfig(fk_layout="linkwise", **dict(small, num_seeds=5)))
