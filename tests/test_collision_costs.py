"""Collision costs: sphere-world distance vs trimesh, the activation penalty, swept cost vs a loop
reference of the seed's algorithm, self collision vs brute force, gradients, in_collision."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from jaxmotion._pytree import StaticArray
from jaxmotion.costs import collision as C
from jaxmotion.world import FAR_DISTANCE, World, WorldCapacity, load_scene

CAP = WorldCapacity(cuboids=4, cylinders=2, capsules=2, spheres=2)
ETA = 0.025
# jitted once per shape and shared: eager dispatch of these many small ops is far slower on CPU
dist = jax.jit(C.sphere_world_distance)
cost_fn = jax.jit(C.world_collision_cost)
swept_fn = jax.jit(C.swept_world_collision_cost, static_argnames=("sweep_steps", "speed_metric"))
self_cost = jax.jit(C.self_collision_cost, static_argnums=1, static_argnames="layout")
in_collision = jax.jit(C.in_collision, static_argnames=("self_collision",))
swept_vg = jax.jit(jax.value_and_grad(lambda tr, w, dt: jnp.sum(C.swept_world_collision_cost(w, tr, dt))))
cost_vg = jax.jit(jax.value_and_grad(lambda s, w: jnp.sum(C.world_collision_cost(w, s))))


@pytest.fixture
def x64():
    prev = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", prev)


@pytest.fixture(scope="module")
def robot():
    from jaxmotion.robot import load_robot

    return load_robot("franka_panda")


def _penalty_np(p, eta):
    """Independent numpy copy of cuRobo's scale_eta_metric on a penetration p."""
    p = np.asarray(p, float)
    return np.where(p <= 0, 0.0, np.where(p <= eta, p * p / (2 * eta), p - eta / 2))


def _box_sdf_np(x, centre, R, half):
    q = np.abs((x - centre) @ R) - half
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


# ---- distance ----

def test_sphere_world_distance_matches_trimesh_on_the_default_scene(x64):
    scene_world = load_scene("franka_table", dtype=jnp.float64)
    meshes = []
    for kind, names in scene_world.names.items():
        for i, _ in enumerate(names):
            if kind == "cuboid":
                m = trimesh.creation.box(extents=np.asarray(scene_world.cuboid_dims[i]))
                pose = np.asarray(scene_world.cuboid_pose[i])
            elif kind == "cylinder":
                m = trimesh.creation.cylinder(radius=float(scene_world.cylinder_radius[i]),
                                              height=float(scene_world.cylinder_height[i]), sections=128)
                pose = np.asarray(scene_world.cylinder_pose[i])
            elif kind == "capsule":
                m = trimesh.creation.capsule(height=float(scene_world.capsule_length[i]),
                                             radius=float(scene_world.capsule_radius[i]), count=[64, 64])
                pose = np.asarray(scene_world.capsule_pose[i])
            else:
                m = trimesh.creation.icosphere(subdivisions=4, radius=float(scene_world.sphere_radius[i]))
                pose = np.concatenate([np.asarray(scene_world.sphere_center[i]), [1, 0, 0, 0]])
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat([*pose[4:], pose[3]]).as_matrix()
            T[:3, 3] = pose[:3]
            m.apply_transform(T)
            meshes.append(m)
    rng = np.random.default_rng(0)
    # spheres near the obstacles: surface samples pushed in and out
    centres = np.concatenate([trimesh.sample.sample_surface(m, 40, seed=k)[0] for k, m in enumerate(meshes)])
    centres = centres + rng.normal(0, 0.03, centres.shape)
    radii = rng.uniform(0.01, 0.06, len(centres))
    ref = np.min([-trimesh.proximity.signed_distance(m, centres) for m in meshes], axis=0) - radii
    spheres = jnp.asarray(np.concatenate([centres, radii[:, None]], -1))
    got = np.asarray(dist(scene_world, spheres))
    np.testing.assert_allclose(got, ref, atol=2e-4)  # mesh facet error of the curved meshes
    assert np.sum(got < 0) > 20 and np.sum(got > 0) > 20


def test_empty_world_and_disabled_spheres_give_large_finite_distances():
    spheres = jnp.array([[0.0, 0.0, 0.0, 0.05], [1.0, 2.0, 3.0, -1.0]])
    d = dist(World.empty(CAP), spheres)
    assert np.all(np.isfinite(d)) and np.all(np.asarray(d) > 1e3)
    traj = jnp.zeros((6, 1, 4), jnp.float32).at[..., 3].set(0.05)  # the shape other tests compile for
    v, g = cost_vg(traj, World.empty(CAP))
    assert float(v) == 0.0 and np.all(np.isfinite(g))
    w = World.from_obstacles({"cuboid": {"b": {"dims": [1, 1, 1], "pose": [1, 2, 3, 1, 0, 0, 0]}}}, capacity=CAP)
    d = dist(w, spheres)
    assert float(d[1]) == FAR_DISTANCE, "a sphere with r <= 0 is disabled, even inside an obstacle"
    assert float(cost_fn(w, spheres)[1]) == 0.0
    dd, direction = jax.jit(C.point_world_distance_and_direction)(w, jnp.array([[1.0, 2.0, 4.0], [3.0, 2.0, 3.0]]))
    np.testing.assert_allclose(dd, [0.5, 1.5], atol=1e-6)
    np.testing.assert_allclose(direction, [[0, 0, 1], [1, 0, 0]], atol=1e-6)


def test_masked_slots_contribute_nothing():
    base = {"cuboid": {"wall": {"dims": [0.1, 1, 1], "pose": [0.5, 0, 0, 1, 0, 0, 0]}}}
    w1 = World.from_obstacles(base, capacity=CAP)
    # the same world with a second, overlapping box in slot 1 and a sphere in slot 0, both masked out
    ghost = {"dims": [2, 2, 2], "pose": [0, 0, 0, 1, 0, 0, 0]}
    w2 = World.from_obstacles(dict(base, cuboid=dict(base["cuboid"], ghost=ghost),
                                   sphere={"ball": {"radius": 1.0, "position": [0, 0, 0]}}), capacity=CAP)
    w2 = w2.set_enabled("ghost", False).set_enabled("ball", False)
    spheres = jnp.asarray(np.random.default_rng(1).uniform(-0.5, 0.5, (30, 4)) * [1, 1, 1, 0.2] + [0, 0, 0, 0.1])
    for fn in (dist, cost_fn):
        np.testing.assert_array_equal(fn(w1, spheres), fn(w2, spheres))
    traj = spheres.reshape(5, 6, 4)
    np.testing.assert_array_equal(swept_fn(w1, traj, 0.1), swept_fn(w2, traj, 0.1))
    assert float(jnp.sum(cost_fn(w2.set_enabled("ghost", True), spheres))) > float(
        jnp.sum(cost_fn(w1, spheres))) + 1.0


# ---- discrete cost ----

def test_world_cost_is_zero_far_away_and_grows_with_penetration(x64):
    w = World.from_obstacles({"cuboid": {"b": {"dims": [0.2, 0.2, 0.2], "pose": [0, 0, 0, 1, 0, 0, 0]}},
                              "cylinder": {"c": {"radius": 0.1, "height": 0.2, "pose": [0, 1, 0, 1, 0, 0, 0]}}},
                             capacity=CAP, dtype=jnp.float64)
    r = 0.05
    gap = np.linspace(-0.12, 0.2, 321)  # sphere surface distance to the box's +x face
    spheres = jnp.asarray(np.stack([0.1 + r + gap, 0 * gap, 0 * gap, np.full_like(gap, r)], -1))
    cost = np.asarray(cost_fn(w, spheres))
    np.testing.assert_allclose(cost, _penalty_np(ETA - gap, ETA), atol=1e-12)
    assert np.all(cost[gap >= ETA - 1e-9] == 0) and np.all(cost[gap < ETA - 1e-9] > 0)
    assert np.all(np.diff(cost[::-1]) >= 0), "monotone in penetration"
    # quadratic below eta, linear beyond; C1 at both joints: the slope never jumps by more than its
    # steady change in the quadratic part (step / eta)
    slope = np.diff(cost) / np.diff(gap)
    assert np.max(np.abs(np.diff(slope))) <= (gap[1] - gap[0]) / ETA + 1e-9
    np.testing.assert_allclose(slope[gap[1:] < -0.01], -1.0, atol=1e-9)  # linear beyond eta
    # the cylinder's rim is exact: 5 mm outside it diagonally is inside eta but not touching
    c45 = np.array([(0.1 + 0.005 + r) / np.sqrt(2), 1 + (0.1 + 0.005 + r) / np.sqrt(2), 0.1 + 0.0, r])
    c45[2] = 0.0
    assert float(dist(w, jnp.asarray(c45[None]))[0]) == pytest.approx(0.005, abs=1e-12)


def test_world_cost_sums_over_obstacles():
    a = {"dims": [0.2, 0.2, 0.2], "pose": [0, 0, 0, 1, 0, 0, 0]}
    b = {"dims": [0.2, 0.2, 0.2], "pose": [0.05, 0.05, 0, 0.9238795, 0, 0, 0.3826834]}
    spheres = jnp.asarray(np.random.default_rng(2).uniform(-0.2, 0.2, (50, 4)) * [1, 1, 1, 0.1] + [0, 0, 0, 0.03])
    wa = World.from_obstacles({"cuboid": {"a": a}}, capacity=CAP)
    wb = World.from_obstacles({"cuboid": {"b": b}}, capacity=CAP)
    wab = World.from_obstacles({"cuboid": {"a": a, "b": b}}, capacity=CAP)
    np.testing.assert_allclose(cost_fn(wab, spheres),
                               cost_fn(wa, spheres) + cost_fn(wb, spheres), rtol=1e-6)
    np.testing.assert_allclose(dist(wab, spheres),
                               np.minimum(dist(wa, spheres), dist(wb, spheres)))


def test_world_cost_gradients_match_finite_differences(x64):
    w = load_scene("franka_table", dtype=jnp.float64)
    rng = np.random.default_rng(3)
    centres = np.asarray(w.cuboid_pose[:3, :3]).repeat(8, 0) + rng.normal(0, 0.08, (24, 3))
    spheres = jnp.asarray(np.concatenate([centres, rng.uniform(0.02, 0.06, (24, 1))], -1))
    # the masks are bool leaves: differentiating w.r.t. a whole World needs allow_int (float0 cotangents)
    vg = jax.jit(jax.value_and_grad(lambda s, w: jnp.sum(C.world_collision_cost(w, s)), argnums=(0, 1), allow_int=True))
    f = lambda s, pose: vg(s, w.replace(cuboid_pose=pose))[0]  # noqa: E731
    v, (g_s, g_world) = vg(spheres, w)
    g_pose = g_world.cuboid_pose
    assert float(v) > 0.01, "the test must touch obstacles"
    eps = 1e-6
    for k in rng.choice(spheres.size, 30, replace=False):
        e = jnp.zeros(spheres.size).at[k].set(eps).reshape(spheres.shape)
        fd = (f(spheres + e, w.cuboid_pose) - f(spheres - e, w.cuboid_pose)) / (2 * eps)
        assert float(g_s.reshape(-1)[k]) == pytest.approx(float(fd), abs=1e-5)
    for k in range(3):  # obstacle positions of the table, divider, block
        for j in range(3):
            e = jnp.zeros_like(w.cuboid_pose).at[k, j].set(eps)
            fd = (f(spheres, w.cuboid_pose + e) - f(spheres, w.cuboid_pose - e)) / (2 * eps)
            assert float(g_pose[k, j]) == pytest.approx(float(fd), abs=1e-5)
    # sizes too: the divider's and the can's
    for field, k in (("cuboid_dims", 1), ("cylinder_radius", 0), ("cylinder_height", 0)):
        arr = getattr(w, field)
        for j in range(arr.shape[-1] if arr.ndim > 1 else 1):
            idx = (k, j) if arr.ndim > 1 else (k,)
            e = jnp.zeros_like(arr).at[idx].set(eps)
            fd = (vg(spheres, w.replace(**{field: arr + e}))[0]
                  - vg(spheres, w.replace(**{field: arr - e}))[0]) / (2 * eps)
            assert float(getattr(g_world, field)[idx]) == pytest.approx(float(fd), abs=1e-5), field


def test_world_cost_closed_form_gradient_is_autodiffs(x64):
    """world_collision_cost's sphere derivative is written in closed form (a custom JVP: -sum_o
    slope_o n_o for the centre, sum_o slope_o for the radius); it must equal autodiff of the same
    function (`_world_cost_autodiff`) for every primitive of the default scene, disabled spheres
    included, in reverse and forward mode, under vmap over worlds, and with the world / eta
    derivatives (which take the autodiff path)."""
    from jaxmotion.world import stack_worlds

    w = load_scene("franka_table", dtype=jnp.float64)
    assert all(int(w.mask(k).sum()) > 0 for k in ("cuboid", "cylinder", "capsule", "sphere")), w.counts()
    rng = np.random.default_rng(5)
    poses = np.concatenate([np.asarray(getattr(w, f"{k}_pose"))[np.asarray(w.mask(k))][:, :3]
                            for k in ("cuboid", "cylinder", "capsule")] + [np.asarray(w.sphere_center)[np.asarray(w.sphere_mask)]])
    centres = poses[rng.integers(0, len(poses), 300)] + rng.normal(0, 0.12, (300, 3))
    spheres = jnp.asarray(np.concatenate([centres, rng.uniform(-0.02, 0.12, (300, 1))], -1)).reshape(3, 100, 4)
    worlds = stack_worlds([w, w.replace(cuboid_pose=w.cuboid_pose.at[:, :3].add(0.03)),
                           w.replace(sphere_radius=w.sphere_radius * 1.5)])

    def total(f):
        return lambda wd, sp, eta: jnp.sum(f(wd, sp, eta) ** 1.5)  # nonlinear in the per-sphere costs
    closed = total(lambda wd, sp, eta: C.world_collision_cost(wd, sp, eta))
    auto = total(C._world_cost_autodiff)
    grads = lambda f: jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1, 2), allow_int=True),  # noqa: E731
                                       in_axes=(0, 0, None)))(worlds, spheres, ETA)
    (gw_c, gs_c, ge_c), (gw_a, gs_a, ge_a) = grads(closed), grads(auto)
    assert np.mean(np.abs(np.asarray(gs_a)) > 0) > 0.2, "the test must touch obstacles"
    np.testing.assert_allclose(np.asarray(gs_c), np.asarray(gs_a), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ge_c), np.asarray(ge_a), rtol=1e-10)
    for field in ("cuboid_pose", "cuboid_dims", "cylinder_radius", "capsule_length", "sphere_radius"):
        np.testing.assert_allclose(np.asarray(getattr(gw_c, field)), np.asarray(getattr(gw_a, field)),
                                   rtol=1e-10, atol=1e-12, err_msg=field)
    assert np.all(np.asarray(gs_c)[np.asarray(spheres[..., 3]) <= 0] == 0)  # disabled spheres
    # forward mode along a random sphere direction
    t = jnp.asarray(rng.normal(size=spheres.shape))
    jvp = lambda f: jax.jit(jax.vmap(lambda wd, sp, tt: jax.jvp(  # noqa: E731
        lambda x: f(wd, x, ETA), (sp,), (tt,))[1]))(worlds, spheres, t)
    np.testing.assert_allclose(np.asarray(jvp(closed)), np.asarray(jvp(auto)), rtol=1e-10)


def test_costs_take_any_batch_shape():
    w = load_scene("franka_table")
    rng = np.random.default_rng(4)
    batch, T, S = (3, 1, 2), 4, 5
    traj = jnp.asarray(rng.uniform([0.2, -0.5, -0.1, 0.02], [0.7, 0.5, 0.4, 0.08], batch + (T, S, 4)), jnp.float32)
    dts = np.array([0.05, 0.1, 0.2])  # one dt per leading index (e.g. per seed)
    swept = swept_fn(w, traj, jnp.asarray(dts).reshape(3, 1, 1))
    assert swept.shape == batch + (T, S) and float(jnp.sum(swept)) > 0
    for i in range(3):  # unbatched calls agree
        for j in range(2):
            np.testing.assert_allclose(swept[i, 0, j], swept_fn(w, traj[i, 0, j], dts[i]), rtol=1e-5)
    pairs = np.array([[0, 1], [0, 4], [2, 3]])
    assert self_cost(traj, StaticArray(pairs), jnp.zeros(S)).shape == batch + (T,)


# ---- swept cost ----

def _swept_loop_reference(boxes, balls, traj, dt, eta, steps):
    """The seed's swept check, written as loops (one sphere, timestep, obstacle at a time)."""
    sdfs = [lambda x, b=b: _box_sdf_np(x, b[0], b[1], b[2]) for b in boxes]
    sdfs += [lambda x, s=s: np.linalg.norm(x - s[0]) - s[1] for s in balls]
    T, S = traj.shape[:2]
    out = np.zeros((T, S))
    for t in range(T):
        for s in range(S):
            c1, r = traj[t, s, :3], traj[t, s, 3]
            if r <= 0:
                continue
            r1 = r + eta
            nbrs = []
            for off in (-1, 1):
                if 0 <= t + off < T:
                    cn = traj[t + off, s, :3]
                    L = np.linalg.norm(cn - c1)
                    if L > 2 * r1:
                        nbrs.append((cn, L))
            total = 0.0
            for f in sdfs:
                p0 = r1 - f(c1)
                total += _penalty_np(p0, eta)
                for cn, L in nbrs:
                    jump = max(-p0, r1)
                    for _ in range(steps):
                        if jump >= L / 2:
                            break
                        p = r1 - f(c1 + jump / L * (cn - c1))
                        total += _penalty_np(p, eta)
                        jump += max(-p, r1)
            if len(nbrs) == 2:
                total *= np.linalg.norm(traj[t + 1, s, :3] - traj[t - 1, s, :3]) / (2 * dt)
            out[t, s] = total
    return out


def test_swept_cost_matches_a_loop_reference_of_the_seed_algorithm(x64):
    rng = np.random.default_rng(5)
    boxes, obs = [], {"cuboid": {}, "sphere": {}}
    for i in range(3):
        q = Rotation.random(random_state=rng)
        centre, half = rng.uniform(-0.15, 0.15, 3), rng.uniform([0.005, 0.1, 0.1], [0.05, 0.3, 0.3])
        boxes.append((centre, q.as_matrix(), half))
        x, y, z, w_ = q.as_quat()
        obs["cuboid"][f"b{i}"] = {"dims": (2 * half).tolist(), "pose": [*centre, w_, x, y, z]}
    balls = [(rng.uniform(-0.15, 0.15, 3), 0.08)]
    obs["sphere"]["s"] = {"radius": 0.08, "position": balls[0][0].tolist()}
    world = World.from_obstacles(obs, capacity=CAP, dtype=jnp.float64)
    T, S = 7, 6
    # straight-ish paths through the obstacle cluster at the origin, ~0.2 m per step
    start = rng.uniform(-0.6, 0.6, (1, S, 3))
    end = -start + rng.normal(0, 0.1, (1, S, 3))
    centres = start + np.linspace(0, 1, T)[:, None, None] * (end - start) + rng.normal(0, 0.02, (T, S, 3))
    radii = np.broadcast_to(rng.uniform(0.01, 0.05, (1, S, 1)), (T, S, 1)).copy()
    radii[:, 0] = -1.0  # a disabled sphere
    traj = np.concatenate([centres, radii], -1)
    for dt, steps in ((0.05, 4), (0.2, 4), (0.1, 1)):
        ref = _swept_loop_reference(boxes, balls, traj, dt, ETA, steps)
        got = np.asarray(swept_fn(world, jnp.asarray(traj), dt, ETA, sweep_steps=steps))
        np.testing.assert_allclose(got, ref, atol=1e-10, err_msg=f"dt {dt} steps {steps}")
        assert np.sum(ref > 0) >= 5, "the random trajectories must hit something"
        disc = np.asarray(cost_fn(world, jnp.asarray(traj), ETA))
        assert np.sum(np.abs(got - disc) > 1e-6) >= 5, "and the sweep must matter"


@pytest.fixture(scope="module")
def wall_crossing():
    wall = World.from_obstacles({"cuboid": {"wall": {"dims": [0.01, 1.0, 1.0], "pose": [0, 0, 0, 1, 0, 0, 0]}}},
                                capacity=CAP)
    x = np.array([-0.45, -0.3, -0.15, 0.15, 0.3, 0.45])  # crosses the 1 cm wall between t=2 and t=3
    traj = jnp.asarray(np.stack([x, 0 * x, 0 * x, np.full_like(x, 0.02)], -1)[:, None, :], jnp.float32)  # (T, 1, 4)
    return wall, traj


def test_swept_cost_catches_a_thin_wall_the_discrete_cost_misses(wall_crossing):
    wall, traj = wall_crossing
    disc = np.asarray(cost_fn(wall, traj))
    swept = np.asarray(swept_fn(wall, traj, 0.1))
    assert np.all(disc == 0), "every timestep is free: the discrete cost misses the crossing"
    assert swept[2, 0] > 0 and swept[3, 0] > 0, "both timesteps beside the crossing are charged"
    assert np.all(swept[[0, 1, 4, 5], 0] == 0), "free segments cost nothing"
    # the speed metric: twice as fast (half the dt) costs twice as much at interior timesteps
    np.testing.assert_allclose(swept_fn(wall, traj, 0.05)[2:4], 2 * swept[2:4], rtol=1e-5)
    np.testing.assert_allclose(swept_fn(wall, traj, 0.1, speed_metric=False)[2:4] * 2.25,
                               swept[2:4], rtol=1e-5)  # central difference: 0.45 m / (2 * 0.1 s)
    # the same crossing far from the wall costs nothing
    far = traj.at[..., 1].add(5.0)
    assert float(jnp.sum(swept_fn(wall, far, 0.1))) == 0.0


def test_swept_gradient_descent_routes_the_path_around_a_wall(wall_crossing):
    _, traj = wall_crossing
    # a 10 cm wall crossed 3 cm inside its edge (y = 0.5): the discrete cost still sees nothing
    wall = World.from_obstacles({"cuboid": {"wall": {"dims": [0.1, 1.0, 1.0], "pose": [0, 0, 0, 1, 0, 0, 0]}}},
                                capacity=CAP)
    traj = traj.at[..., 1].set(0.47)
    assert float(jnp.sum(cost_fn(wall, traj))) == 0.0
    v0, g = swept_vg(traj, wall, 0.1)
    assert v0 > 0.1 and np.all(np.isfinite(g))
    assert float(g[2, 0, 1]) < 0 and float(g[3, 0, 1]) < 0, "pushes the crossing towards the edge (+y)"
    tr, v = traj, v0
    for _ in range(40):
        tr = tr.at[..., :3].add(-0.005 * g[..., :3])
        v_new, g = swept_vg(tr, wall, 0.1)
        assert v_new <= v + 1e-6, "monotone descent at this step size"
        v = v_new
    assert float(v) < 1e-6 and float(jnp.min(tr[2:4, 0, 1])) > 0.5 + 0.02, "the path now passes beside the wall"


def test_swept_cost_of_a_slow_or_static_trajectory_is_the_discrete_cost(wall_crossing):
    wall, traj = wall_crossing
    # 1 cm per step through the wall: the inflated spheres of neighbouring timesteps overlap
    slow = traj.at[:, 0, 0].set(jnp.asarray(np.linspace(-0.03, 0.02, 6), jnp.float32))
    disc = cost_fn(wall, slow)
    assert float(jnp.sum(disc)) > 0
    np.testing.assert_allclose(swept_fn(wall, slow, 0.1), disc, atol=1e-7)
    # and so is its gradient
    (v, g), (vd, gd) = swept_vg(slow, wall, 0.1), cost_vg(slow, wall)
    np.testing.assert_allclose(v, vd, rtol=1e-6)
    np.testing.assert_allclose(g, gd, rtol=1e-5, atol=1e-7)


# ---- self collision ----

def _self_ref(spheres, pairs, buffer):
    c, r = spheres[..., :3], spheres[..., 3] + buffer
    best = np.zeros(spheres.shape[:-2])
    for i, j in pairs:
        pen = r[..., i] + r[..., j] - np.linalg.norm(c[..., i, :] - c[..., j, :], axis=-1)
        best = np.maximum(best, pen)
    return best


@pytest.mark.parametrize("layout", C.SELF_COLLISION_LAYOUTS)
def test_self_collision_matches_brute_force_and_grads_hit_the_worst_pair(x64, layout):
    cost = functools.partial(self_cost, layout=layout)
    rng = np.random.default_rng(7)
    S = 12
    spheres = np.concatenate([rng.uniform(-0.3, 0.3, (16, S, 3)), rng.uniform(0.02, 0.1, (16, S, 1))], -1)
    pairs = np.array([(i, j) for i in range(S) for j in range(i + 2, S)])  # skip neighbours, like ignored links
    buffer = rng.uniform(0, 0.02, S)
    pairs_s = StaticArray(pairs)
    got = cost(jnp.asarray(spheres), pairs_s, jnp.asarray(buffer))
    np.testing.assert_allclose(got, _self_ref(spheres, pairs, buffer), atol=1e-12)
    assert np.sum(np.asarray(got) > 0) >= 8
    g = jax.jit(jax.vmap(jax.grad(lambda s: C.self_collision_cost(s, pairs, buffer, layout))))(jnp.asarray(spheres))
    for b in range(16):
        if float(got[b]) == 0:
            assert np.all(g[b] == 0)
            continue
        nz = np.flatnonzero(np.abs(np.asarray(g[b, :, :3])).sum(-1))
        assert len(nz) == 2 and tuple(nz) in {tuple(p) for p in pairs}
        i, j = nz
        u = (spheres[b, i, :3] - spheres[b, j, :3]) / np.linalg.norm(spheres[b, i, :3] - spheres[b, j, :3])
        np.testing.assert_allclose(g[b, i, :3], -u, atol=1e-12)  # moving i towards j increases penetration
        np.testing.assert_allclose(g[b, j, :3], u, atol=1e-12)
        np.testing.assert_allclose(g[b, [i, j], 3], 1.0)  # radii
    # far apart -> zero; no pairs -> zero; coincident centres -> finite gradient; disabled -> zero
    far = spheres.copy()
    far[..., :3] *= 100
    disabled = spheres.copy()
    disabled[:, :, 3] = -1.0
    assert float(jnp.max(cost(jnp.asarray(far), pairs_s, buffer))) == 0.0
    assert float(jnp.max(cost(jnp.asarray(disabled), pairs_s, buffer))) == 0.0
    assert C.self_collision_cost(jnp.asarray(spheres), np.zeros((0, 2), int), layout=layout).shape == (16,)
    same = jnp.asarray(np.tile([[0.1, 0.2, 0.3, 0.05]], (S, 1)))
    v, g_same = jax.jit(jax.value_and_grad(lambda s: C.self_collision_cost(s, pairs, layout=layout)))(same)
    assert float(v) == pytest.approx(0.1) and np.all(np.isfinite(g_same))
    with pytest.raises(ValueError, match="outside"):
        C.self_collision_cost(jnp.asarray(spheres), np.array([[0, S]]))


@pytest.mark.parametrize("layout", C.SELF_COLLISION_LAYOUTS)
def test_self_collision_custom_jvp_matches_autodiff(x64, layout):
    """The factored derivative (one-hot weights on the maximising pair) against autodiff of the plain
    formula: reverse mode w.r.t. spheres and buffer under jit and vmap, forward mode, and central
    differences; 200 random configurations, about half of them in self-collision. In both layouts
    (autodiff of the pair layout's formula is the reference for both)."""
    rng = np.random.default_rng(11)
    S, B = 10, 200
    spheres = np.concatenate([rng.uniform(-0.25, 0.25, (B, S, 3)), rng.uniform(0.02, 0.08, (B, S, 1))], -1)
    spheres[:7, 4, 3] = -1.0  # disabled spheres: no gradient
    pairs = np.array([(i, j) for i in range(S) for j in range(i + 2, S)])
    buffer = jnp.asarray(rng.uniform(0, 0.02, S))
    sph = jnp.asarray(spheres)

    def grads(fn):
        f = lambda s, b: fn(s, pairs, b)  # noqa: E731
        return jax.jit(jax.vmap(jax.value_and_grad(f, argnums=(0, 1)), in_axes=(0, None)))(sph, buffer)

    cost = functools.partial(C.self_collision_cost, layout=layout)
    (v, (gs, gb)), (v0, (gs0, gb0)) = grads(cost), grads(C.self_collision_cost_autodiff)
    hit = np.asarray(v0) > 0
    assert 0.3 < hit.mean() < 0.9, "inputs should mix hits and misses"
    np.testing.assert_allclose(v, v0, atol=1e-12)
    np.testing.assert_allclose(gs, gs0, atol=1e-12)
    np.testing.assert_allclose(gb, gb0, atol=1e-12)
    assert np.all(np.asarray(gs)[:7, 4] == 0)
    tangent = jnp.asarray(rng.normal(size=(B, S, 4)))
    jv = lambda fn: jax.jvp(lambda s: fn(s, pairs, buffer), (sph,), (tangent,))[1]  # noqa: E731
    np.testing.assert_allclose(jv(cost), jv(C.self_collision_cost_autodiff), atol=1e-12)
    eps = 1e-6
    f = lambda s: cost(s, pairs, buffer)  # noqa: E731
    fd = (f(sph + eps * tangent) - f(sph - eps * tangent)) / (2 * eps)
    np.testing.assert_allclose(jnp.sum(gs * tangent, axis=(-2, -1)), fd, atol=1e-6)


def test_self_collision_dense_layout_is_the_pair_layout(robot, monkeypatch):
    """The 'dense' layout (all S x S combinations under the pair mask) returns the pair layout's
    distances, costs and gradients up to float32 rounding (XLA may contract the written-out squared
    distance into FMAs) on the Franka's 694 pairs (300 random configurations, some in self-collision,
    two spheres disabled), with the same maximising pairs, under jit and vmap, as the library's calls
    read it from JAXMOTION_SELF_COLLISION; a table out of row-major order falls back to pairs; a bad
    value is an error."""
    from jaxmotion.robot.kinematics import forward_kinematics

    q = jax.random.uniform(jax.random.PRNGKey(5), (300, robot.dof), minval=robot.lower, maxval=robot.upper)
    sph = forward_kinematics(robot, q).spheres.at[:, 3, 3].set(-1.0).at[:, 40, 3].set(0.0)
    pairs, buf = robot.self_collision_pairs, robot.self_collision_buffer
    dist = lambda s: C.self_collision_distance(s, pairs, buf)  # noqa: E731
    cost = jax.vmap(jax.value_and_grad(lambda s, b: C.self_collision_cost(s, pairs, b), argnums=(0, 1)),
                    in_axes=(0, None))
    out = {}
    for layout in C.SELF_COLLISION_LAYOUTS:
        monkeypatch.setenv("JAXMOTION_SELF_COLLISION", layout)
        assert C.self_collision_layout() == layout
        out[layout] = jax.jit(lambda s: (dist(s), cost(s, buf)))(sph)  # traced here: reads the layout
    (d0, (c0, (gs0, gb0))), (d1, (c1, (gs1, gb1))) = out["pairs"], out["dense"]
    assert 0.02 < float(jnp.mean(c0 > 0)) < 0.5
    for a, b in ((d0, d1), (c0, c1), (gs0, gs1), (gb0, gb1)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    # the gradient sits on the same two spheres (the same maximising pair)
    np.testing.assert_array_equal(np.asarray(gs0[..., 3]) != 0, np.asarray(gs1[..., 3]) != 0)
    p = np.asarray(pairs.array)
    assert C._dense_mask(p, 61, "dense") is not None
    assert C._dense_mask(p[::-1], 61, "dense") is None and C._dense_mask(p, 61, "pairs") is None
    np.testing.assert_allclose(C.self_collision_distance(sph[:5], p[::-1], buf, layout="dense"), d0[:5],
                               rtol=1e-6, atol=1e-7)
    monkeypatch.setenv("JAXMOTION_SELF_COLLISION", "tiles")
    with pytest.raises(ValueError, match="JAXMOTION_SELF_COLLISION"):
        C.self_collision_distance(sph[:2], pairs, buf)


# ---- in_collision ----

def test_in_collision_with_the_franka(robot):
    from jaxmotion.world import read_scene

    q_start = np.array([0, -0.785, 0, -2.356, 0, 1.571, 0.785])
    table = read_scene("franka_table")
    # one batch shape (M, 1, 7) for every call: the start, perturbations, the demo starts and goals
    qs = [q_start, q_start + 0.1, q_start - 0.1] + [np.asarray(p[k]) for p in table.problems for k in ("start", "goal")]
    Q = jnp.asarray(np.stack(qs)[:, None, :], jnp.float32)
    # at q_start panda_hand sits at [0.307, 0, 0.5903] (shared/data/README.md, checked with yourdfpy);
    # the lowest sphere surface is the base's, 5.5 cm above the base frame, whatever q
    hand, low = [0.307, 0.0, 0.5903], 0.055
    empty = World.empty()
    boxed = World.from_obstacles({"cuboid": {"box": {"dims": [0.1] * 3, "pose": [*hand, 1, 0, 0, 0]}}})
    floor = {"dims": [4, 4, 0.1], "pose": [0, 0, low - 0.03 - 0.05, 1, 0, 0, 0]}
    plane = World.from_obstacles({"cuboid": {"floor": floor}})
    hit = lambda rob, w, margin=0.0, self_collision=True: np.asarray(  # noqa: E731
        in_collision(rob, w, Q, margin, self_collision=self_collision))[:, 0]
    assert jax.eval_shape(C.in_collision, robot, empty, Q[0, 0]).shape == () and hit(robot, empty).shape == (len(qs),)
    assert not np.any(hit(robot, empty)), "start, perturbations and demo configurations are free"
    assert not np.any(hit(robot, table.world, 0.02)), "the demo problems are free with 2 cm clearance"
    assert hit(robot, boxed)[0], "a box around the hand"
    assert not np.any(hit(robot, plane, 0.02)) and np.all(hit(robot, plane, 0.04)), "margin is a clearance"
    # the obstacles' frames computed once by the caller (planner loops) give the same answers
    with_frames = jax.jit(lambda w, q: C.in_collision(robot, w, q, 0.0, True, w.local_transforms()))
    for w in (table.world, boxed, plane):
        np.testing.assert_array_equal(np.asarray(with_frames(w, Q))[:, 0], hit(robot, w))
    # self collision: huge per-link buffers make every configuration collide, unless not checked
    fat = robot.replace(self_collision_buffer=robot.self_collision_buffer + 0.5)
    assert np.all(hit(fat, empty)) and not np.any(hit(fat, empty, self_collision=False))


def test_grow_spheres_grows_real_spheres_only_under_jit_and_grad():
    from jaxmotion.costs.collision import grow_spheres

    rng = np.random.default_rng(3)
    s = rng.uniform(0.01, 0.2, (2, 6, 5, 4)).astype(np.float32)
    s[0, 1, 2, 3] = 0.0  # padding keeps radius 0
    per = rng.uniform(0.0, 0.05, 5).astype(np.float32)
    field = rng.uniform(0.0, 0.05, (2, 6, 5)).astype(np.float32)
    for c in (0.03, per, field):
        g = np.asarray(jax.jit(grow_spheres)(jnp.asarray(s), jnp.asarray(c)))
        want = s.copy()
        want[..., 3] = np.where(s[..., 3] > 0, s[..., 3] + np.broadcast_to(c, s.shape[:-1]), s[..., 3])
        np.testing.assert_allclose(g, want, rtol=1e-6)
    x = jnp.asarray(s)
    assert grow_spheres(x, 0) is x  # a Python 0: unchanged, no op traced
    # d/dc sum(radii) = the number of real spheres; centres pass their cotangent through unchanged
    dc = jax.grad(lambda c: jnp.sum(grow_spheres(jnp.asarray(s), c)[..., 3]))(0.01)
    assert float(dc) == float(np.sum(s[..., 3] > 0))
    ds = jax.grad(lambda x: jnp.sum(grow_spheres(x, 0.02) * jnp.arange(4.0)))(jnp.asarray(s))
    np.testing.assert_array_equal(np.asarray(ds)[..., :3], np.broadcast_to(np.arange(3.0), s.shape[:-1] + (3,)))
