"""Voxel distance fields and mesh obstacles: the mesh SDF against trimesh and the analytic box, the
grid lookup and its gradient, worlds with grids against the same obstacle as a cuboid (costs, swept
costs, kernel path, IK), scene files, ESDFs from occupancy, and the errors for bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxmotion as jm
from jaxmotion.costs.collision import obstacle_sdf, sphere_world_distance
from jaxmotion.geometry.voxel import grid_points, voxel_sdf, voxel_sdf_and_grad
from jaxmotion.world import OBSTACLE_TYPES, PRIMITIVE_TYPES, World, WorldCapacity, dump_scene, read_scene
from jaxmotion.world import world_to_obstacles

BOX = np.array([0.3, 0.2, 0.5])  # full extents
POSE = [0.45, 0.1, 0.35, 0.9238795, 0.0, 0.0, 0.3826834]  # 45 degrees about z
RES = 32
PAD = 0.15
SPACING = (BOX + 2 * PAD) / (RES - 1)  # per axis


def box_sdf_np(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def box_mesh():
    m = trimesh.creation.box(extents=BOX)
    return np.asarray(m.vertices), np.asarray(m.faces)


def worlds():
    v, f = box_mesh()
    cap = WorldCapacity(cuboids=2, cylinders=0, capsules=0, spheres=0, voxels=1, voxel_resolution=RES)
    other = {"name": "wall", "dims": [0.05, 0.6, 0.6], "pose": [-0.4, 0.0, 0.4, 1, 0, 0, 0]}
    mesh = World.from_obstacles({"cuboid": [other], "mesh": {"box": {"pose": POSE, "vertices": v, "faces": f,
                                                                      "padding": PAD}}}, cap)
    cub = World.from_obstacles({"cuboid": [other, {"name": "box", "dims": BOX.tolist(), "pose": POSE}]},
                               WorldCapacity(cuboids=2, cylinders=0, capsules=0, spheres=0))
    return mesh, cub


@pytest.fixture(scope="module")
def pair():
    return worlds()


def near_box_points(rng, n, spread=0.2):
    """Points around the box (world frame), many within a few cm of its surface."""
    local = rng.uniform(-0.5 * BOX - spread, 0.5 * BOX + spread, (n, 3))
    R = trimesh.transformations.quaternion_matrix(POSE[3:])[:3, :3]
    return local @ R.T + np.asarray(POSE[:3]), local


# ---------------------------------------------------------------- mesh signed distance

def test_mesh_signed_distance_matches_trimesh_and_the_box():
    rng = np.random.default_rng(0)
    v, f = box_mesh()
    p = rng.uniform(-0.6, 0.6, (2000, 3))
    want = box_sdf_np(p, 0.5 * BOX)
    np.testing.assert_allclose(jm.mesh_signed_distance(v, f, p), want, atol=2e-6)
    # winding flipped: the winding number changes sign, |w| and so the distance sign do not
    np.testing.assert_allclose(jm.mesh_signed_distance(v, f[:, ::-1], p), want, atol=2e-6)
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    q = rng.normal(size=(500, 3)) * 0.25
    # trimesh's sign convention is positive inside
    ref = -trimesh.proximity.signed_distance(s, q)
    d, wn = jm.mesh_signed_distance(s.vertices, s.faces, q, return_winding=True)
    np.testing.assert_allclose(d, ref, atol=1e-5)
    inside = np.linalg.norm(q, axis=-1) < 0.18
    assert np.all(np.abs(wn[inside] - 1) < 1e-3) and np.all(np.abs(wn[np.linalg.norm(q, axis=-1) > 0.22]) < 1e-3)


def test_mesh_input_errors():
    v, f = box_mesh()
    with pytest.raises(ValueError, match="vertices must have shape"):
        jm.mesh_signed_distance(v[:, :2], f, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="index vertices outside"):
        jm.mesh_signed_distance(v, f + 100, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="finite"):
        jm.mesh_signed_distance(np.where(v > 0, np.nan, v), f, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="resolution must be >= 2"):
        jm.voxel_grid_from_mesh(v, f, resolution=1)


# ---------------------------------------------------------------- grid lookup

@pytest.fixture(scope="module")
def box_grid():
    v, f = box_mesh()
    return jm.voxel_grid_from_mesh(v, f, RES, PAD)


def test_grid_is_exact_at_its_samples_and_close_between(box_grid):
    g = box_grid
    half = 0.5 * np.asarray(g["dims"])
    lattice = grid_points(half, g["sdf"].shape)
    look = jax.jit(jm.voxel_distance)
    np.testing.assert_allclose(np.asarray(look(jnp.asarray(lattice, jnp.float32), half, g["sdf"])), g["sdf"],
                               atol=2e-6)
    np.testing.assert_allclose(g["sdf"], box_sdf_np(lattice + g["center"], 0.5 * BOX), atol=2e-6)
    rng = np.random.default_rng(1)
    p = rng.uniform(-half, half, (20000, 3))
    err = np.asarray(look(jnp.asarray(p, jnp.float32), half, g["sdf"])) - box_sdf_np(p + g["center"], 0.5 * BOX)
    # trilinear interpolation of a 1-Lipschitz field: bounded by the cell size
    assert np.max(np.abs(err)) < 0.5 * SPACING.max(), np.max(np.abs(err))
    assert np.percentile(np.abs(err), 99) < 0.25 * SPACING.max()
    # outside the grid box: the box-clamped value plus the offset, an upper bound of the distance
    far = rng.uniform(-3 * half, 3 * half, (5000, 3))
    far = far[np.any(np.abs(far) > half, axis=-1)]
    d = np.asarray(look(jnp.asarray(far, jnp.float32), half, g["sdf"]))
    assert np.all(d >= box_sdf_np(far + g["center"], 0.5 * BOX) - 0.5 * SPACING.max())
    assert np.all(d > PAD - 0.5 * SPACING.max())  # never reports contact outside the padding


def test_grid_gradient_is_the_interpolants_and_matches_finite_differences(box_grid):
    g = box_grid
    half = jnp.asarray(0.5 * np.asarray(g["dims"]), jnp.float32)
    sdf = jnp.asarray(g["sdf"], jnp.float32)[None]
    rng = np.random.default_rng(2)
    p = jnp.asarray(rng.uniform(-1.3 * np.asarray(half), 1.3 * np.asarray(half), (400, 3)), jnp.float32)

    def f(x):
        return voxel_sdf(x[..., 0:1], x[..., 1:2], x[..., 2:3], half[0:1], half[1:2], half[2:3], sdf)[..., 0]

    auto = jax.jit(jax.vmap(jax.grad(f)))(p)
    _, gx, gy, gz = voxel_sdf_and_grad(p[:, 0:1], p[:, 1:2], p[:, 2:3], half[0:1], half[1:2], half[2:3], sdf)
    analytic = jnp.concatenate([gx, gy, gz], -1)
    np.testing.assert_allclose(np.asarray(analytic), np.asarray(auto), atol=1e-4)
    eps = 1e-3
    fd = np.stack([(np.asarray(f(p + eps * e)) - np.asarray(f(p - eps * e))) / (2 * eps)
                   for e in jnp.eye(3, dtype=jnp.float32)], -1)
    # the interpolant is C0 across cell faces: most points are in one cell over +-eps
    close = np.all(np.abs(fd - np.asarray(analytic)) < 2e-2, axis=-1)
    assert close.mean() > 0.9, close.mean()
    # a true distance field: about unit gradients
    assert np.median(np.linalg.norm(np.asarray(analytic), axis=-1)) == pytest.approx(1.0, abs=0.05)


# ---------------------------------------------------------------- worlds with grids

def test_world_layout_meshes_metadata_and_only(pair):
    mesh, cub = pair
    assert mesh.capacity.voxels == 1 and mesh.voxel_sdf.shape == (1, RES, RES, RES)
    assert mesh.counts() == {"cuboid": 1, "cylinder": 0, "capsule": 0, "sphere": 0, "voxel": 1}
    assert mesh.names["voxel"] == ("box",) and mesh.find("box") == ("voxel", 0)
    assert set(mesh.meshes) == {0} and mesh.meshes[0]["faces"].shape == (12, 3)
    prim = mesh.only(PRIMITIVE_TYPES)
    assert prim.capacity.voxels == 0 and prim.counts()["cuboid"] == 1
    assert mesh.replace(cuboid_mask=mesh.cuboid_mask).meshes, "metadata survives replace"
    assert obstacle_sdf(mesh, jnp.zeros((5, 3))).shape == (5, sum(mesh.capacity.of(k) for k in OBSTACLE_TYPES))


def test_mesh_obstacle_matches_the_same_cuboid(pair):
    mesh, cub = pair
    rng = np.random.default_rng(3)
    pts, local = near_box_points(rng, 3000)
    d_mesh = np.asarray(jax.jit(obstacle_sdf)(mesh, jnp.asarray(pts, jnp.float32)))[:, 2]
    d_cub = np.asarray(jax.jit(obstacle_sdf)(cub, jnp.asarray(pts, jnp.float32)))[:, 1]
    np.testing.assert_allclose(d_cub, box_sdf_np(local, 0.5 * BOX), atol=1e-5)
    near = np.abs(d_cub) < 0.1
    assert np.max(np.abs(d_mesh - d_cub)[near]) < 0.5 * SPACING.max()
    # costs of spheres: vmapped over batches, jitted, with gradients
    spheres = jnp.asarray(np.concatenate([pts[:512], rng.uniform(0.01, 0.06, (512, 1))], 1), jnp.float32)
    spheres = spheres.reshape(8, 64, 4)
    cost = jax.jit(jax.vmap(jm.world_collision_cost, in_axes=(None, 0)))
    c_mesh, c_cub = np.asarray(cost(mesh, spheres)), np.asarray(cost(cub, spheres))
    assert c_cub.max() > 0.05 and np.max(np.abs(c_mesh - c_cub)) < 0.5 * SPACING.max()
    grad = jax.jit(jax.grad(lambda w, s: jnp.sum(jm.world_collision_cost(w, s)), argnums=1))
    g_mesh, g_cub = np.asarray(grad(mesh, spheres)), np.asarray(grad(cub, spheres))
    assert np.all(np.isfinite(g_mesh))
    hot = np.linalg.norm(g_cub[..., :3], axis=-1) > 0.2
    cos = np.sum(g_mesh[..., :3] * g_cub[..., :3], -1)[hot] / (
        np.linalg.norm(g_mesh[..., :3], axis=-1)[hot] * np.linalg.norm(g_cub[..., :3], axis=-1)[hot])
    assert np.median(cos) > 0.98 and np.mean(cos > 0.5) > 0.95
    # distance of spheres to the world
    sd_mesh = np.asarray(sphere_world_distance(mesh, spheres))
    sd_cub = np.asarray(sphere_world_distance(cub, spheres))
    assert np.max(np.abs(sd_mesh - sd_cub)) < 0.5 * SPACING.max()


def test_swept_cost_and_kernel_path_with_a_grid(pair):
    from jaxmotion_kernels.swept_collision import swept_world_collision, world_collision

    mesh, cub = pair
    rng = np.random.default_rng(4)
    T, S = 6, 8
    start, _ = near_box_points(rng, S, 0.15)
    vel = rng.normal(size=(S, 3)) * 0.1
    c = start[None] + np.arange(T)[:, None, None] * vel[None]
    traj = jnp.asarray(np.concatenate([c, np.full((T, S, 1), 0.04)], -1), jnp.float32)[None]
    sw = jax.jit(lambda w, s: jm.swept_world_collision_cost(w, s, 0.05))
    s_mesh, s_cub = np.asarray(sw(mesh, traj)), np.asarray(sw(cub, traj))
    assert s_cub.max() > 0.01
    assert np.max(np.abs(s_mesh - s_cub)) < 0.05 * s_cub.max() + 0.02
    # the Pallas kernel (interpret mode here) takes the primitives, the reference the grid
    k_sw = swept_world_collision(mesh, traj, 0.05, impl="kernel", interpret=True)
    np.testing.assert_allclose(np.asarray(k_sw), s_mesh, rtol=1e-4, atol=1e-5)
    k_d = world_collision(mesh, traj[:, 0], impl="kernel", interpret=True)
    np.testing.assert_allclose(np.asarray(k_d), np.asarray(jm.world_collision_cost(mesh, traj[:, 0])),
                               rtol=1e-4, atol=1e-5)


def test_moving_or_swapping_a_mesh_does_not_recompile(pair):
    mesh, _ = pair
    traces = []

    @jax.jit
    def f(w, s):
        traces.append(1)
        return jm.world_collision_cost(w, s)

    s = jnp.asarray([[[0.45, 0.1, 0.35, 0.05]]], jnp.float32)
    inside = float(f(mesh, s).sum())
    moved = mesh.set_pose("box", [1.5, 0.0, 0.3, 1, 0, 0, 0])
    assert inside > 0.1 and float(f(moved, s).sum()) == 0.0
    other = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    swapped = World.from_obstacles({"mesh": {"ball": {"pose": [0.45, 0.1, 0.35, 1, 0, 0, 0],
                                                      "vertices": other.vertices, "faces": other.faces}}},
                                   mesh.capacity)
    assert float(f(swapped, s).sum()) > 0.05
    assert len(traces) == 1


def test_ik_avoids_a_mesh_obstacle():
    robot = jm.load_robot("franka_panda")
    v, f = box_mesh()
    cap = WorldCapacity(cuboids=0, cylinders=0, capsules=0, spheres=0, voxels=1, voxel_resolution=RES)
    # a box right above the retract hand: goals on either side of it
    box_pose = [0.45, 0.0, 0.75, 1, 0, 0, 0]
    mesh = World.from_obstacles({"mesh": {"box": {"pose": box_pose, "vertices": v, "faces": f}}}, cap)
    cub = World.from_obstacles({"cuboid": {"box": {"dims": BOX.tolist(), "pose": box_pose}}},
                               WorldCapacity(cuboids=1, cylinders=0, capsules=0, spheres=0))
    goals = jnp.asarray([[0.45, y, z, 0, 1, 0, 0] for y in (-0.35, 0.35) for z in (0.3, 0.5)], jnp.float32)
    res = jm.solve_ik(robot, goals, mesh, config=jm.IKConfig(num_seeds=16), key=jax.random.PRNGKey(0))
    ok = np.asarray(res.success)
    assert ok.mean() >= 0.75
    # independent check: the exact cuboid sees no contact at the solutions
    assert not np.any(np.asarray(jm.in_collision(robot, cub, res.q))[ok])


# ---------------------------------------------------------------- scenes, ESDFs, errors

def test_scene_with_a_mesh_file_round_trips(tmp_path, pair):
    mesh_world, _ = pair
    v, f = box_mesh()
    trimesh.Trimesh(v, f).export(tmp_path / "box.stl")
    (tmp_path / "scene.yml").write_text(
        "name: mesh_demo\nobstacles:\n  cuboid:\n    wall: {dims: [0.05, 0.6, 0.6], pose: [-0.4, 0, 0.4, 1, 0, 0, 0]}\n"
        f"  mesh:\n    box: {{file_path: box.stl, pose: {POSE}, padding: {PAD}}}\n")
    sc = read_scene(tmp_path / "scene.yml", capacity=mesh_world.capacity)
    np.testing.assert_allclose(np.asarray(sc.world.voxel_sdf), np.asarray(mesh_world.voxel_sdf), atol=1e-6)
    assert sc.world.meshes[0]["file_path"] == str((tmp_path / "box.stl").resolve())
    # default capacity: one voxel slot per mesh
    assert read_scene(tmp_path / "scene.yml").world.capacity.voxels == 1
    out = dump_scene(tmp_path / "copy" / "again.yml", sc.world, name="again")
    back = read_scene(out, capacity=mesh_world.capacity)
    np.testing.assert_allclose(np.asarray(back.world.voxel_sdf), np.asarray(sc.world.voxel_sdf), atol=1e-6)
    np.testing.assert_allclose(np.asarray(back.world.voxel_pose), np.asarray(sc.world.voxel_pose), atol=1e-6)
    assert "mesh" in world_to_obstacles(back.world)


def test_esdf_from_occupancy_and_npy_entries(tmp_path):
    from scipy.ndimage import distance_transform_edt

    n, size = 24, 0.02
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1)
    occ = np.linalg.norm(idx - 11.5, axis=-1) < 5.0
    entry = jm.voxel_grid_from_occupancy(occ, size, origin=(0.2, -0.23, 0.1))
    sdf = entry["sdf"]
    assert np.all(sdf[occ] < 0) and np.all(sdf[~occ] > 0)
    np.testing.assert_allclose(sdf[~occ], distance_transform_edt(~occ)[~occ] * size - 0.5 * size)
    np.save(tmp_path / "ball.npy", sdf)
    cap = WorldCapacity(cuboids=0, cylinders=0, capsules=0, spheres=0, voxels=2, voxel_resolution=n)
    w = World.from_obstacles({"voxel": {"a": entry, "b": {**entry, "sdf": "ball.npy"}}}, cap, base_dir=tmp_path)
    np.testing.assert_allclose(np.asarray(w.voxel_sdf[0]), np.asarray(w.voxel_sdf[1]))
    centre = np.array([0.2, -0.23, 0.1]) + 11.5 * size  # the ball's centre, radius ~ 5 voxels
    d = np.asarray(obstacle_sdf(w, jnp.asarray([centre, centre + [0, 0, 0.3]], jnp.float32)))[:, 0]
    assert d[0] < -0.07 and d[1] == pytest.approx(0.3 - 5.0 * size, abs=1.5 * size)
    # a grid of another resolution is resampled to the capacity's
    w16 = World.from_obstacles({"voxel": {"a": entry}}, WorldCapacity(voxels=1, voxel_resolution=16))
    assert w16.voxel_sdf.shape == (1, 16, 16, 16)
    with pytest.raises(ValueError, match="3-D bool array"):
        jm.voxel_grid_from_occupancy(occ[0], size)
    with pytest.raises(ValueError, match="voxel_size"):
        jm.voxel_grid_from_occupancy(occ, -1.0)


@pytest.mark.parametrize("obstacles, message", [
    ({"voxel": {"a": {"pose": POSE, "dims": [1, 1, 1], "sdf": np.zeros((4, 4))}}}, "every side >= 2"),
    ({"voxel": {"a": {"pose": POSE, "dims": [1, 1, 1], "sdf": np.full((4, 4, 4), np.nan)}}}, "finite"),
    ({"voxel": {"a": {"pose": POSE, "dims": [1, 0, 1], "sdf": np.zeros((4, 4, 4))}}}, r"dims must be > 0"),
    ({"voxel": {"a": {"pose": POSE, "dims": [1, 1, 1], "sdf": "missing.npy"}}}, "no such file"),
    ({"mesh": {"a": {"pose": POSE}}}, "exactly one of file_path"),
    ({"mesh": {"a": {"pose": POSE, "file_path": "box.stl", "vertices": [[0, 0, 0]] * 3, "faces": [[0, 1, 2]]}}},
     "exactly one of file_path"),
    ({"mesh": {"a": {"pose": POSE, "vertices": [[0, 0, 0]] * 3, "faces": [[0, 1, 5]]}}}, "index vertices outside"),
    ({"mesh": {"a": {"pose": POSE, "vertices": np.eye(3), "faces": [[0, 1, 2]], "scale": -1}}}, "scale must be"),
    ({"mesh": {"a": {"pose": POSE, "vertices": np.eye(3), "faces": [[0, 1, 2]], "oops": 1}}}, "oops"),
    ({"voxels": {}}, "not supported"),
])
def test_bad_voxel_and_mesh_entries_raise(obstacles, message):
    with pytest.raises(ValueError, match=message):
        World.from_obstacles(obstacles)


def test_capacity_and_check_errors(pair, tmp_path):
    mesh, _ = pair
    v, f = box_mesh()
    with pytest.raises(ValueError, match="voxels=1"):
        World.from_obstacles({"mesh": {"a": {"pose": POSE, "vertices": v, "faces": f}}},
                             WorldCapacity(voxels=0))
    with pytest.raises(ValueError, match="voxel_resolution must be >= 2"):
        WorldCapacity(voxel_resolution=1)
    (tmp_path / "junk.stl").write_text("not a mesh")
    with pytest.raises(ValueError, match="cannot read mesh file|has no triangles"):
        World.from_obstacles({"mesh": {"a": {"pose": POSE, "file_path": str(tmp_path / "junk.stl")}}})
    robot = jm.load_robot("franka_panda")
    with pytest.raises(ValueError, match="meshes=None"):
        jm.mesh_world_collision(jm.load_collision_meshes(robot), robot, mesh, jnp.asarray(robot.retract)[None])


def test_validate_checks_mesh_obstacles_exactly(pair):
    pytest.importorskip("fcl")
    from jaxmotion.validate import MeshValidator

    mesh, cub = pair
    robot = jm.load_robot("franka_panda")
    val = MeshValidator(robot)
    rng = np.random.default_rng(5)
    q = rng.uniform(np.asarray(robot.lower), np.asarray(robot.upper), (40, 7))
    hit_mesh = np.asarray(val.in_collision(mesh, q))
    hit_cub = np.asarray(val.in_collision(cub, q))
    np.testing.assert_array_equal(hit_mesh, hit_cub)  # the same triangles as the box
    assert hit_cub.any() and not hit_cub.all()
    esdf = World.from_obstacles({"voxel": {"blob": {"pose": POSE, "dims": [0.2] * 3, "sdf": np.ones((4, 4, 4))}}})
    with pytest.raises(ValueError, match="without a source mesh"):
        val.in_collision(esdf, q[:1])


def test_esdf_from_a_point_cloud():
    m = trimesh.creation.box(extents=BOX)
    cloud, _ = trimesh.sample.sample_surface_even(m, 20000, seed=0)
    size = 0.02
    entry = jm.voxel_grid_from_points(cloud, size, padding=0.12)
    shape = entry["sdf"].shape
    w = World.from_obstacles({"voxel": {"cloud": {**entry, "pose": [*entry["pose"][:3], 1, 0, 0, 0]}}},
                             WorldCapacity(cuboids=0, cylinders=0, capsules=0, spheres=0, voxels=1,
                                           voxel_resolution=max(shape)))
    rng = np.random.default_rng(6)
    p = rng.uniform(-0.5 * BOX - 0.1, 0.5 * BOX + 0.1, (4000, 3))
    exact = box_sdf_np(p, 0.5 * BOX)
    out = (exact > 0.03) & (exact < 0.1)
    d = np.asarray(obstacle_sdf(w, jnp.asarray(p, jnp.float32)))[:, 0]
    # distances to the sampled surface's voxel shell (centres within half a voxel of the surface,
    # less half a voxel): conservative by up to a voxel outside, about contact on the surface
    err = d[out] - exact[out]
    assert np.all(err < 0.25 * size) and np.all(err > -1.25 * size), (err.min(), err.max())
    assert np.all(d[np.abs(exact) < 0.005] < 0.5 * size)
    with pytest.raises(ValueError, match="finite"):
        jm.voxel_grid_from_points(np.array([[0.0, np.nan, 0.0]]), size)
    with pytest.raises(ValueError, match="max_voxels"):
        jm.voxel_grid_from_points(cloud, 1e-4)
    with pytest.raises(ValueError, match=r"shape \(P >= 1, 3\)"):
        jm.voxel_grid_from_points(np.zeros((0, 3)), size)


def test_a_coarse_grid_warns():
    big = trimesh.creation.box(extents=[2.0, 0.3, 0.3])
    with pytest.warns(UserWarning, match="cm spacing"):
        World.from_obstacles({"mesh": {"bench": {"pose": POSE, "vertices": big.vertices, "faces": big.faces}}})
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # fine enough at 96 samples per axis: no warning
        World.from_obstacles({"mesh": {"bench": {"pose": POSE, "vertices": big.vertices, "faces": big.faces}}},
                             WorldCapacity(voxels=1, voxel_resolution=96))


def test_gradients_with_respect_to_the_grid_and_its_box(pair):
    """World tangents (samples, extents, pose) through the custom JVP match central differences."""
    mesh, _ = pair
    rng = np.random.default_rng(7)
    pts = jnp.asarray(near_box_points(rng, 64, 0.1)[0], jnp.float32)

    def total(sdf, dims, pose):
        return jnp.sum(obstacle_sdf(mesh.replace(voxel_sdf=sdf, voxel_dims=dims, voxel_pose=pose), pts)[:, 2])

    args = (mesh.voxel_sdf, mesh.voxel_dims, mesh.voxel_pose)
    grads = jax.jit(jax.grad(total, argnums=(0, 1, 2)))(*args)
    assert float(jnp.sum(jnp.abs(grads[0]))) > 0
    for k, eps in ((0, 1e-2), (1, 1e-3), (2, 1e-3)):
        direction = jnp.asarray(rng.normal(size=args[k].shape), jnp.float32)
        if k == 2:
            direction = direction.at[..., 3:].set(0.0)  # position only
        plus = [a + eps * direction if i == k else a for i, a in enumerate(args)]
        minus = [a - eps * direction if i == k else a for i, a in enumerate(args)]
        fd = (float(total(*plus)) - float(total(*minus))) / (2 * eps)
        assert float(jnp.sum(grads[k] * direction)) == pytest.approx(fd, rel=2e-2, abs=2e-3), k


def test_mesh_grid_cache_reuses_and_stays_bounded(monkeypatch):
    import jaxmotion.world.world as wmod

    monkeypatch.setattr(wmod, "_GRID_CACHE", type(wmod._GRID_CACHE)())
    monkeypatch.setattr(wmod, "_GRID_CACHE_SIZE", 2)
    cap = WorldCapacity(voxels=1, voxel_resolution=8)
    boxes = [trimesh.creation.box(extents=[0.1 * (i + 1), 0.1, 0.1]) for i in range(3)]

    def load(m):
        return World.from_obstacles({"mesh": {"m": {"pose": POSE, "vertices": m.vertices, "faces": m.faces}}}, cap)

    first = load(boxes[0])
    np.testing.assert_array_equal(load(boxes[0]).voxel_sdf, first.voxel_sdf)  # a cache hit
    assert len(wmod._GRID_CACHE) == 1
    for m in boxes[1:]:
        load(m)
    assert len(wmod._GRID_CACHE) == 2  # the oldest grid was dropped
    np.testing.assert_array_equal(load(boxes[0]).voxel_sdf, first.voxel_sdf)  # recomputed, the same
