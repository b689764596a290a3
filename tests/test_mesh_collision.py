"""The jitted mesh check (jaxmotion.costs.mesh_collision) against python-fcl (jaxmotion.validate's
MeshValidator) on random worlds and configurations, its fine grid against the validator's, jit / vmap,
and `plan(..., meshes=...)`: a trajectory whose meshes touch the world fails with MESH_COLLISION."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmotion as jm
from jaxmotion import status as st
from jaxmotion.costs.mesh_collision import fine_samples, mesh_world_collision, trajectory_mesh_collision
from jaxmotion.robot.meshes import _triangulate, load_collision_meshes
from jaxmotion.validate import FCL_AVAILABLE, quintic_resample
from test_motion_gen import CAP, CFG, _pose

needs_fcl = pytest.mark.skipif(not FCL_AVAILABLE, reason="python-fcl not installed")

# meshes are jit arguments (as in plan), not constants folded into the program
CHECK = jax.jit(lambda m, r, w, q, margin: mesh_world_collision(m, r, w, q, margin=margin), static_argnums=(4,))
CHECK_EACH = jax.jit(lambda m, r, w, q, g: jax.vmap(lambda qq, gg: mesh_world_collision(m, r, w, qq[None], gg)[0])(q, g))


@pytest.fixture(scope="module")
def franka():
    return jm.load_robot("franka_panda")


@pytest.fixture(scope="module")
def meshes(franka):
    return load_collision_meshes(franka)


@pytest.fixture(scope="module")
def validator(franka):
    if not FCL_AVAILABLE:
        pytest.skip("python-fcl not installed")
    return jm.MeshValidator(franka)


def _quat(rng):
    x = rng.normal(size=4)
    return list(x / np.linalg.norm(x))


def _world(rng, kind, n=6):
    lo, hi = [-0.6, -0.6, 0.0], [0.8, 0.6, 1.0]
    make = {"cuboid": lambda i: {"name": f"b{i}", "dims": list(rng.uniform(0.05, 0.4, 3))},
            "cylinder": lambda i: {"name": f"c{i}", "radius": float(rng.uniform(0.03, 0.15)),
                                   "height": float(rng.uniform(0.1, 0.5))},
            "capsule": lambda i: {"name": f"k{i}", "radius": float(rng.uniform(0.03, 0.1)),
                                  "length": float(rng.uniform(0.1, 0.4))},
            "sphere": lambda i: {"name": f"s{i}", "radius": float(rng.uniform(0.03, 0.15))}}[kind]
    obs = []
    for i in range(n):
        o = make(i)
        pos = rng.uniform(lo, hi)
        while np.hypot(pos[0], pos[1]) < 0.25:  # off the base column, which every configuration touches
            pos = rng.uniform(lo, hi)
        o["pose"] = list(pos) + (_quat(rng) if kind != "sphere" else [1.0, 0.0, 0.0, 0.0])
        obs.append(o)
    return jm.World.from_obstacles({kind: obs}, jm.WorldCapacity(cuboids=n, cylinders=n, capsules=n, spheres=n))


def _configs(robot, rng, n):
    return rng.uniform(np.asarray(robot.lower), np.asarray(robot.upper), (n, robot.dof)).astype(np.float32)


@needs_fcl
@pytest.mark.parametrize("kind", ["cuboid", "cylinder", "capsule", "sphere"])
def test_matches_fcl_on_random_worlds(franka, meshes, validator, kind):
    """Never misses a mesh contact fcl finds; cuboids exact, cylinders within the 16-gon's 2% of r,
    capsules and spheres (bounded by their enclosing cylinders) within that cylinder's reach."""
    rng = np.random.default_rng(["cuboid", "cylinder", "capsule", "sphere"].index(kind))
    w = _world(rng, kind, 6 if kind in ("cuboid", "cylinder") else 12)  # smaller shapes: more of them
    q = _configs(franka, rng, 200)
    hit = np.asarray(CHECK(meshes, franka, w, q, 0.0))
    ref = validator.in_collision(w, q, self_collision=False)
    assert 20 < ref.sum() < 180  # both outcomes well represented
    assert not np.any(ref & ~hit), np.nonzero(ref & ~hit)
    extra = np.nonzero(hit & ~ref)[0]
    if kind == "cuboid":
        assert len(extra) == 0, extra
    else:
        d = validator.distance(w, q[extra])
        bound = {"cylinder": 0.021 * 0.15, "capsule": 0.1, "sphere": 0.15}[kind]
        assert np.all(d <= bound), (extra, d)


@needs_fcl
def test_margin_is_a_sound_clearance_bound(franka, meshes, validator):
    """Against boxes, margin m reports a hit whenever the mesh distance d <= m, and none when
    d > sqrt(3) m (the support of box (+) ball(m) on the 13 axes bounds the box grown by m per axis)."""
    rng = np.random.default_rng(7)
    w = _world(rng, "cuboid")
    q = _configs(franka, rng, 200)
    d = validator.distance(w, q)
    sel = (d > 2e-3) & (d < 0.2)
    qs, ds = jnp.asarray(q[sel]), d[sel]
    assert len(ds) > 30
    assert np.all(np.asarray(CHECK_EACH(meshes, franka, w, qs, jnp.asarray(ds * 1.01, jnp.float32))))
    assert not np.any(np.asarray(CHECK_EACH(meshes, franka, w, qs, jnp.asarray(ds * 0.99 / np.sqrt(3), jnp.float32))))


def test_obstacle_inside_a_link_is_a_collision(franka, meshes):
    """A small box inside the base link's closed mesh touches no triangle (fcl's BVH test, triangle
    based, misses it): the containment test finds it; the same box beside the link is free."""
    m = np.asarray(meshes.triangles[0][np.asarray(meshes.triangle_mask[0])]).reshape(-1, 3)
    c = 0.5 * (m.min(0) + m.max(0))
    q = jnp.asarray(franka.retract)[None]
    for centre, expect in ((c, True), (c + [0.0, 0.5, 0.0], False)):
        w = jm.World.from_obstacles({"cuboid": [{"name": "inner", "dims": [0.01, 0.01, 0.01],
                                                 "pose": list(centre) + [1.0, 0.0, 0.0, 0.0]}]},
                                    jm.WorldCapacity(cuboids=1))
        assert bool(CHECK(meshes, franka, w, q, 0.0)[0]) == expect


def test_parts_hit_name_the_touching_link(franka, meshes):
    """`per_part`: a small box at the centroid of one part's vertices (inside its convex hull, so a
    hit by the containment test) reports that part as hit; the parts hit are a superset of it only
    where neighbouring parts' meshes reach the same spot, and a box far from the robot hits none."""
    from jaxmotion.costs.mesh_collision import _part_poses

    q = jnp.asarray(franka.retract)[None]
    Rp, tp = (np.asarray(a[0]) for a in _part_poses(franka, meshes, q))
    each = jax.jit(lambda w: mesh_world_collision(meshes, franka, w, q, per_part=True))
    cap = jm.WorldCapacity(cuboids=1)
    box = lambda c: jm.World.from_obstacles({"cuboid": [{"name": "b", "dims": [0.005] * 3,  # noqa: E731
                                                         "pose": list(map(float, c)) + [1.0, 0.0, 0.0, 0.0]}]}, cap)
    alone = 0
    for p in range(meshes.n_parts):
        v = np.asarray(meshes.triangles[p][np.asarray(meshes.triangle_mask[p])]).reshape(-1, 3).mean(0)
        hits, parts = (np.asarray(a) for a in each(box(Rp[p] @ v + tp[p])))
        assert hits[0] and parts[p], meshes.part_names[p]
        alone += int(parts.sum() == 1)
    assert alone >= meshes.n_parts // 2  # most centroids lie in one part only
    hits, parts = (np.asarray(a) for a in each(box([2.0, 2.0, 2.0])))
    assert not hits[0] and not parts.any()


def test_triangulated_primitives_enclose_the_shape():
    """URDF boxes, cylinders and spheres become meshes whose convex hull holds the exact primitive."""
    import trimesh

    rng = np.random.default_rng(3)
    origin = np.eye(4)
    origin[:3, 3] = [0.1, -0.2, 0.3]
    for d, inside in [({"box": np.array([0.2, 0.1, 0.3])}, lambda p: np.all(np.abs(p) <= [0.1, 0.05, 0.15], 1)),
                      ({"cylinder": (0.05, 0.2)}, lambda p: (np.hypot(p[:, 0], p[:, 1]) <= 0.05) & (np.abs(p[:, 2]) <= 0.1)),
                      ({"sphere": 0.07}, lambda p: np.linalg.norm(p, axis=1) <= 0.07)]:
        v, f = _triangulate(dict(d, origin=origin))
        hull = trimesh.convex.convex_hull(v)
        pts = rng.uniform(-0.16, 0.16, (20000, 3))
        pts = pts[inside(pts)]
        # boundary points too: scale onto the primitive's surface along rays from the centre
        pts = np.concatenate([pts, pts * 0.999999])
        lhs = np.einsum("hi,ni->nh", hull.face_normals, pts + origin[:3, 3])
        rhs = np.einsum("hi,hi->h", hull.face_normals, hull.vertices[hull.faces[:, 0]])
        assert np.all(lhs <= rhs + 1e-9), d


def test_fine_grid_is_the_validators(franka):
    rng = np.random.default_rng(5)
    n, dt = 12, 0.025
    q, qd, qdd = (rng.normal(size=(n, 7)).astype(np.float32) * s for s in (1.0, 0.5, 2.0))
    for length in (1, 5, n):
        x, valid = jax.jit(fine_samples, static_argnums=(3,))(q, qd, qdd, dt, length)
        _, ref = quintic_resample(q[:length], qd[:length], qdd[:length], dt)
        np.testing.assert_allclose(np.asarray(x)[np.asarray(valid)], ref, atol=1e-5)


def test_trajectory_check_under_jit_and_vmap(franka, meshes):
    """vmap over trajectories (and worlds) gives each one's own answer; `length` and `active` mask samples."""
    rng = np.random.default_rng(11)
    w = jm.World.from_obstacles({"cuboid": [{"name": "wall", "dims": [0.05, 2.0, 2.0],
                                             "pose": [0.55, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0]}]}, jm.WorldCapacity(cuboids=1))
    a = np.asarray(franka.retract)
    b = a.copy()
    b[[1, 3]] = 0.3, -1.0  # stretches the arm forward into the wall (hand at x = 0.63 m)
    s = np.linspace(0, 1, 10)[:, None]
    traj = (a + s * (b - a)).astype(np.float32)
    zeros = np.zeros_like(traj)
    free = np.repeat(a[None], 10, 0).astype(np.float32)
    # meshes, robot and world are arguments (vmapped over q, length and active only), as in plan: closed
    # over, XLA folds them into the program as constants (the test alone: 46 s closed over, 34 s so)
    fns = [jax.jit(jax.vmap(lambda m, r, ww, q, n, on, blk=blk, pp=pp: trajectory_mesh_collision(
        m, r, ww, q, zeros, zeros, 0.025, n, active=on, block=blk, per_part=pp), in_axes=(None, None, None, 0, 0, 0)))
        for blk, pp in ((1024, False), (16, False), (1024, True))]  # 1 and 15 blocks, per part
    direct = np.asarray(CHECK(meshes, franka, w, jnp.asarray(traj), 0.0))
    assert not direct[0] and direct[-1]
    first = int(np.argmax(direct))
    qs = jnp.asarray(np.stack([traj, traj, traj, free]))
    got, got_blocks, got_parts = (np.asarray(fn(meshes, franka, w, qs, jnp.asarray([10, first, 10, 10]),
                                                jnp.asarray([True, True, False, True]))) for fn in fns)
    np.testing.assert_array_equal(got, got_blocks)
    np.testing.assert_array_equal(got_parts.any(-1), got)
    # cut before its first colliding sample: only the grid up to sample `first - 1` counts
    x, valid = fine_samples(jnp.asarray(traj), jnp.asarray(zeros), jnp.asarray(zeros), 0.025, first)
    expect_cut = bool(np.any(np.asarray(CHECK(meshes, franka, w, x[np.asarray(valid)], 0.0))))
    np.testing.assert_array_equal(got, [True, expect_cut, False, False])


@pytest.fixture(scope="module")
def mesh_plans(franka, meshes):
    from jaxmotion.world import read_scene

    table = read_scene("franka_table", capacity=CAP)
    p = table.problems[0]
    # one problem per call: the unvmapped program of `plan`, compiled at level 0 (tests/conftest.py);
    # two identical rows took 111 s here at level 2, most of it compiling (2-core CPU). The mesh check
    # under vmap is test_trajectory_check_under_jit_and_vmap's
    starts = jnp.asarray([p["start"]], jnp.float32)
    goals = jnp.asarray([_pose(p)], jnp.float32)
    from jaxmotion.planning.motion_gen import compile_count

    c0 = compile_count()
    ok = jm.plan_batch(franka, table.world, starts, goals, CFG, meshes=meshes)
    # the hand and fingers k times larger about their link origins (same shapes: the same program):
    # x3 is clear of the table at the start but not at the goal, x6 touches it at the start already
    bad, bad_start = (jm.plan_batch(franka, table.world, starts, goals, CFG, meshes=_grown(meshes, k)) for k in (3, 6))
    return table, p, ok, bad, bad_start, compile_count() - c0


def _grown(meshes, k):
    f = np.ones(meshes.n_parts, np.float32)
    f[[meshes.part_names.index(n) for n in ("panda_hand", "panda_leftfinger", "panda_rightfinger")]] = k
    f = jnp.asarray(f)
    return meshes.replace(triangles=meshes.triangles * f[:, None, None, None], center=meshes.center * f[:, None],
                          radius=meshes.radius * f, hull_offsets=meshes.hull_offsets * f[:, None])


def test_plan_with_meshes(franka, meshes, mesh_plans):
    table, p, ok, bad, bad_start, compiles = mesh_plans
    assert compiles == 1
    assert np.all(np.asarray(ok.success)), [st.name(s) for s in ok.status]
    # every IK solution puts the grown hand in the table: none is aimed at as a success (the sphere
    # model alone reaches the goal, ok.ik_success), and the status says the meshes block the goal
    assert not np.any(np.asarray(bad.success))
    assert np.all(np.asarray(bad.status) == st.MESH_COLLISION), [st.name(s) for s in bad.status]
    assert np.all(np.asarray(ok.ik_success)) and not np.any(np.asarray(bad.ik_success))
    assert np.all(np.asarray(bad.attempts) == CFG.max_attempts)
    # a start whose meshes touch the world is an invalid start, found before any attempt
    assert np.all(np.asarray(bad_start.status) == st.INVALID_START_COLLISION), [st.name(s) for s in bad_start.status]
    assert np.all(np.asarray(bad_start.attempts) == 0)
    if FCL_AVAILABLE:
        v = jm.validate_plan(jax.tree_util.tree_map(lambda a: a[0], ok), franka, table.world, goal=jnp.asarray(_pose(p)))
        assert v.valid, v.reasons


def test_meshes_of_another_robot_are_an_error(franka):
    ur = jm.load_robot("ur10e")
    with pytest.raises(ValueError, match="load_collision_meshes"):
        jm.plan(franka, None, franka.retract, jnp.asarray([0.4, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]), CFG,
                meshes=load_collision_meshes(ur))
    with pytest.raises(TypeError, match="CollisionMeshes"):
        jm.plan(franka, None, franka.retract, jnp.asarray([0.4, 0.0, 0.4, 0.0, 1.0, 0.0, 0.0]), CFG, meshes=object())
    with pytest.raises(ValueError, match="not a URDF robot"):
        load_collision_meshes(jm.load_robot("kuka_iiwa_14"))


def test_plan_timed_with_meshes(franka, meshes, mesh_plans):
    """`plan_timed(..., meshes=)` runs the same mesh rules stage by stage: with the x3 hand every IK
    solution touches the table, so it ends MESH_COLLISION after every attempt, as `plan_batch` did."""
    table, p, _, bad, _, _ = mesh_plans
    res, times = jm.plan_timed(franka, table.world, jnp.asarray(p["start"], jnp.float32),
                               jnp.asarray(_pose(p), jnp.float32), CFG, meshes=_grown(meshes, 3), warmup=False)
    assert int(res.status) == st.MESH_COLLISION == int(bad.status[0]), st.name(res.status)
    assert not bool(res.success) and not bool(res.ik_success)
    assert times["attempts"] == CFG.max_attempts and times["mesh_check"] > 0.0
