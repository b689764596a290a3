"""World pytree, builders (MotionBenchMaker JSON and robometrics forms), scene files, capacity."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxmotion.costs.collision import obstacle_sdf
from jaxmotion.world import (FAR_DISTANCE, OBSTACLE_TYPES, PAD_POSITION, PRIMITIVE_TYPES, World, WorldCapacity, available_scenes,
                             dump_scene, load_scene, parse_obstacles, read_scene, stack_worlds)

_sdf = jax.jit(obstacle_sdf)  # one compile per capacity and point shape, shared by the tests
Q = [0.8521017127688338, 0.0, 0.0, -0.5233762232815127]
# MotionBenchMaker JSON, bookshelf_small problem 1 (panda_mbm.json), verbatim
MBM_BOOKSHELF_1 = {
    "cuboid": [
        {"name": "shelf_bottom", "dims": [1.2, 1, 0.04],
         "pose": [0.5896088862799895, -1.012333107355894, 0.2179866994332423, *Q]},
        {"name": "shelf_top", "dims": [1.2, 1, 0.04],
         "pose": [0.5896088862799895, -1.012333107355894, 0.5179866994332424, *Q]},
        {"name": "side_left", "dims": [1.2, 0.04, 0.34],
         "pose": [0.1436391099993291, -1.238410436259474, 0.3679866994332422, *Q]},
        {"name": "side_right", "dims": [1.2, 0.04, 0.34],
         "pose": [1.03557866256065, -0.7862557784523139, 0.3679866994332422, *Q]},
    ],
    "cylinder": [
        {"name": "Can1", "height": 0.14, "radius": 0.03,
         "pose": [0.2477726773362563, -1.073506349336661, 0.2979866994332424, *Q]},
        {"name": "Can2", "height": 0.14, "radius": 0.03,
         "pose": [0.7393954056403611, -0.6000555361353568, 0.2979866994332424, *Q]},
        {"name": "Can3", "height": 0.14, "radius": 0.03,
         "pose": [0.1560952268922272, -0.6715198999901434, 0.2979866994332424, *Q]},
    ],
    "sphere": [],
}
# robometrics demo_set.yaml, bookshelf_small_panda[0] (the same scene, cuRobo's benchmark form), verbatim
ROBOMETRICS_BOOKSHELF_0 = {
    "cuboid": {
        "cube0": {"dims": [1.2, 1.0, 0.04], "pose": [0.5896088862799895, -1.012333107355894, 0.2179866994332423, *Q]},
        "cube1": {"dims": [1.2, 1.0, 0.04], "pose": [0.5896088862799895, -1.012333107355894, 0.5179866994332424, *Q]},
        "cube2": {"dims": [1.2, 0.04, 0.34], "pose": [0.1436391099993291, -1.238410436259474, 0.3679866994332422, *Q]},
        "cube3": {"dims": [1.2, 0.04, 0.34], "pose": [1.03557866256065, -0.7862557784523139, 0.3679866994332422, *Q]},
        "cube_robot_stand": {"dims": [0.3, 0.25, 0.8], "pose": [-0.05, 0.0, -0.4, 1.0, 0.0, 0, 0.0]},
    },
    "cylinder": {
        "cylinder0": {"height": 0.14, "pose": [0.2477726773362563, -1.073506349336661, 0.2979866994332424, *Q],
                      "radius": 0.009999999999999998},
        "cylinder1": {"height": 0.14, "pose": [0.7393954056403611, -0.6000555361353568, 0.2979866994332424, *Q],
                      "radius": 0.009999999999999998},
        "cylinder2": {"height": 0.14, "pose": [0.1560952268922272, -0.6715198999901434, 0.2979866994332424, *Q],
                      "radius": 0.009999999999999998},
    },
}


def test_empty_world_is_masked_far_and_zero_sized():
    cap = WorldCapacity(cuboids=5, cylinders=3, capsules=2, spheres=4)
    w = World.empty(cap)
    assert w.capacity == cap
    assert w.cuboid_pose.shape == (5, 7) and w.cuboid_dims.shape == (5, 3) and w.cuboid_mask.dtype == jnp.bool_
    assert w.cylinder_radius.shape == (3,) and w.capsule_length.shape == (2,) and w.sphere_center.shape == (4, 3)
    assert int(w.n_obstacles) == 0 and w.counts() == {k: 0 for k in OBSTACLE_TYPES}
    for k in PRIMITIVE_TYPES:
        assert not np.any(np.asarray(w.mask(k)))
        np.testing.assert_allclose(np.asarray(w.pose(k))[:, :3], PAD_POSITION)
    assert np.all(np.asarray(w.cuboid_dims) == 0) and np.all(np.asarray(w.sphere_radius) == 0)
    # even with the masks ignored, padding is over a kilometre away
    unmasked = w.replace(**{f"{k}_mask": jnp.ones_like(w.mask(k)) for k in PRIMITIVE_TYPES})
    assert float(jnp.min(_sdf(unmasked, jnp.zeros(3)))) > PAD_POSITION
    np.testing.assert_allclose(_sdf(w, jnp.zeros(3)), FAR_DISTANCE)
    with pytest.raises(ValueError, match="non-negative"):
        WorldCapacity(cuboids=-1)


def test_mbm_json_and_robometrics_forms_build_the_same_obstacles():
    mbm = World.from_obstacles(MBM_BOOKSHELF_1)
    rm = World.from_obstacles(ROBOMETRICS_BOOKSHELF_0)
    assert mbm.counts() == {"cuboid": 4, "cylinder": 3, "capsule": 0, "sphere": 0, "voxel": 0}
    assert rm.counts() == {"cuboid": 5, "cylinder": 3, "capsule": 0, "sphere": 0, "voxel": 0}
    assert int(mbm.n_obstacles) == 7 and int(rm.n_obstacles) == 8
    assert mbm.names["cuboid"] == ("shelf_bottom", "shelf_top", "side_left", "side_right")
    assert rm.names["cuboid"][-1] == "cube_robot_stand"
    assert rm.names["cylinder"] == ("cylinder0", "cylinder1", "cylinder2")
    np.testing.assert_allclose(mbm.cuboid_pose[:4], rm.cuboid_pose[:4])
    np.testing.assert_allclose(mbm.cuboid_dims[:4], rm.cuboid_dims[:4])
    np.testing.assert_allclose(mbm.cylinder_pose[:3], rm.cylinder_pose[:3])
    np.testing.assert_allclose(mbm.cylinder_height[:3], 0.14)
    np.testing.assert_allclose(mbm.cylinder_radius[:3], 0.03)
    np.testing.assert_allclose(rm.cylinder_radius[:3], 0.01, rtol=1e-6)  # cuRobo's set uses thinner cans
    # the shelf is where the JSON says: the centre of shelf_bottom is inside it, 2 cm from its faces
    c = jnp.asarray(MBM_BOOKSHELF_1["cuboid"][0]["pose"][:3], jnp.float32)
    assert float(_sdf(mbm, c)[0]) == pytest.approx(-0.02, abs=1e-6)


def test_bundled_scenes_load_and_mbm_scenes_match_the_json():
    names = available_scenes()
    assert {"franka_table", "mbm_bookshelf_small_0", "mbm_cage_0", "franka_arch"} <= set(names)
    for n in names:
        s = read_scene(n)
        voxels = s.world.counts()["voxel"]  # the default capacity plus a slot per mesh / voxel entry
        assert int(s.world.n_obstacles) > 0 and s.world.capacity == WorldCapacity(voxels=voxels), n
    arch = read_scene("franka_arch")
    assert arch.world.counts()["voxel"] == 1 and arch.world.meshes[0]["faces"].shape == (28, 3)
    assert len(arch.problems) == 3 and arch.robot == "franka_panda"
    table = read_scene("franka_table")
    assert all(table.world.counts()[k] > 0 for k in PRIMITIVE_TYPES), "the default scene uses every primitive type"
    assert table.robot == "franka_panda" and len(table.problems) >= 3
    for p in table.problems:
        assert len(p["start"]) == 7 and len(p["goal"]) == 7 and p["goal_pose"]["frame"] == "panda_hand"
    ref = World.from_obstacles(MBM_BOOKSHELF_1)
    got = load_scene("mbm_bookshelf_small_0")
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_array_equal(a, b)
    assert got.names == ref.names
    cage = read_scene("mbm_cage_0")
    assert cage.world.counts()["cuboid"] == 8 and "Cube1" in cage.names["cuboid"]
    assert load_scene(Path(cage.path)).counts() == cage.world.counts()  # by path, too
    with pytest.raises(FileNotFoundError, match="franka_table"):
        load_scene("no_such_scene")


def test_capacity_overflow_names_the_type_and_the_counts(tmp_path):
    cubes = {"cuboid": [{"name": f"c{i}", "dims": [0.1] * 3, "pose": [i, 0, 0, 1, 0, 0, 0]} for i in range(5)]}
    with pytest.raises(ValueError, match=r"5 cuboids but capacity 4 \(WorldCapacity.cuboids\)"):
        World.from_obstacles(cubes, capacity=WorldCapacity(cuboids=4))
    both = dict(cubes, sphere=[{"name": f"s{i}", "radius": 0.1, "position": [0, 0, i]} for i in range(3)])
    with pytest.raises(ValueError, match=r"5 cuboids but capacity 2.*3 spheres but capacity 1"):
        World.from_obstacles(both, capacity=WorldCapacity(cuboids=2, spheres=1))
    assert World.from_obstacles(cubes, capacity=WorldCapacity(cuboids=5)).counts()["cuboid"] == 5
    assert WorldCapacity(cuboids=2).fits({"cuboid": 5}) == WorldCapacity(cuboids=5)
    path = dump_scene(tmp_path / "many.yml", both, name="many")
    with pytest.raises(ValueError, match=r"many.yml: scene exceeds.*5 cuboids but capacity 3"):
        load_scene(path, capacity=WorldCapacity(cuboids=3))
    assert load_scene(path, capacity=WorldCapacity(cuboids=5, spheres=3)).counts()["sphere"] == 3


P7 = [0, 0, 0, 1, 0, 0, 0]


@pytest.mark.parametrize("obstacles, message", [
    ({"box": {"a": {"dims": [1, 1, 1], "pose": P7}}}, "unknown obstacle type 'box'"),
    ({"mesh": {"a": {"file_path": "x.obj", "pose": P7}}}, "mesh 'a'.file_path: no such file 'x.obj'"),
    ({"cuboid": {"a": {"dims": [1, 1], "pose": P7}}}, r"cuboid 'a'.dims must be 3 numbers"),
    ({"cuboid": {"a": {"dims": [1, 1, 1]}}}, r"cuboid 'a': missing \['pose'\]"),
    ({"cuboid": {"a": {"dims": [1, 1, 1], "pose": [0, 0, 0, 1]}}}, r"cuboid 'a'.pose .* must be 7 numbers"),
    ({"cuboid": {"a": {"dims": [1, 1, 1], "pose": [0, 0, 0, 0, 0, 0, 0]}}}, "zero quaternion"),
    ({"cuboid": {"a": {"dims": [1, -1, 1], "pose": P7}}}, r"dims must be >= 0"),
    ({"cuboid": {"a": {"dims": [1, 1, 1], "pose": P7, "size": 3}}}, r"cuboid 'a': unknown keys \['size'\]"),
    ({"cuboid": [{"name": "a", "dims": ["x", 1, 1], "pose": P7}]}, r"cuboid 'a'.dims must be 3 numbers"),
    ({"cuboid": [{"dims": [1, 1, 1], "pose": [0, 0, float("nan"), 1, 0, 0, 0]}]}, r"cuboid 'cuboid0'.pose .*finite"),
    ({"cylinder": {"c": {"radius": 0.1, "pose": P7}}}, r"cylinder 'c': missing \['height'\]"),
    ({"cylinder": {"c": {"radius": -0.1, "height": 1, "pose": P7}}}, r"cylinder 'c'.radius must be a finite number"),
    ({"sphere": {"s": {"radius": 0.1}}}, "exactly one of pose or position"),
    ({"capsule": {"k": {"radius": 0.1, "base": [0, 0, 0]}}}, "either"),
    ({"cuboid": {"a": {"dims": [1, 1, 1], "pose": P7}}, "sphere": {"a": {"radius": 1, "position": [0, 0, 0]}}},
     "duplicate obstacle name"),
    ({"cuboid": 3}, "cuboid must be a list of obstacles or a name -> obstacle mapping"),
    ([1, 2], "obstacles must be a mapping"),
])
def test_malformed_obstacles_raise_clear_errors(obstacles, message):
    with pytest.raises(ValueError, match=message):
        World.from_obstacles(obstacles)


def test_scene_file_errors_name_the_file(tmp_path):
    def write(text):
        p = tmp_path / "s.yml"
        p.write_text(text)
        return p

    with pytest.raises(ValueError, match=r"s.yml: unknown keys \['obstacle'\]"):
        load_scene(write("obstacle: {}\n"))
    with pytest.raises(ValueError, match="s.yml: missing the 'obstacles' section"):
        load_scene(write("name: x\n"))
    with pytest.raises(ValueError, match="s.yml: malformed yml"):
        load_scene(write("obstacles: [\n"))
    with pytest.raises(ValueError, match=r"s.yml: capacity: unknown keys \['boxes'\]"):
        load_scene(write("capacity: {boxes: 3}\nobstacles: {}\n"))
    with pytest.raises(ValueError, match=r"s.yml: cuboid 't'.dims"):
        load_scene(write("obstacles:\n  cuboid:\n    t: {dims: [1, 2], pose: [0, 0, 0]}\n"))
    w = load_scene(write("capacity: {cuboids: 3}\nobstacles:\n  cuboid:\n    t: {dims: [1, 2, 3], pose: [0, 0, 1]}\n"))
    assert w.capacity.cuboids == 3 and w.names["cuboid"] == ("t",)
    np.testing.assert_allclose(w.cuboid_pose[0], [0, 0, 1, 1, 0, 0, 0])  # position-only pose


def test_local_transforms_invert_the_poses():
    rng = np.random.default_rng(0)
    obs = {"cuboid": [], "cylinder": [], "capsule": [], "sphere": []}
    for i in range(6):
        q = Rotation.random(random_state=rng).as_quat()
        pose = [*rng.uniform(-1, 1, 3), -3 * q[3], -3 * q[0], -3 * q[1], -3 * q[2]]  # unnormalised, flipped sign
        obs["cuboid"].append({"name": f"b{i}", "dims": [0.1, 0.2, 0.3], "pose": pose})
        obs["cylinder"].append({"name": f"y{i}", "radius": 0.1, "height": 0.2, "pose": pose})
        obs["sphere"].append({"name": f"s{i}", "radius": 0.1, "pose": pose})
    w = World.from_obstacles(obs, capacity=WorldCapacity(cuboids=8, cylinders=8, capsules=1, spheres=8))
    np.testing.assert_allclose(np.linalg.norm(w.cuboid_pose[:6, 3:], axis=-1), 1.0, rtol=1e-6)
    assert np.all(np.asarray(w.cuboid_pose[:6, 3]) >= 0)
    frames = jax.jit(lambda w: w.local_transforms())(w)
    p_local = rng.normal(size=(6, 3))
    for kind in ("cuboid", "cylinder"):
        R, t = (np.asarray(a) for a in frames[kind])
        assert R.shape == (8, 3, 3) and t.shape == (8, 3)
        for i in range(6):
            pose = obs[kind][i]["pose"]
            rot = Rotation.from_quat([pose[4], pose[5], pose[6], pose[3]])
            x = rot.apply(p_local[i]) + pose[:3]
            np.testing.assert_allclose(R[i] @ x + t[i], p_local[i], atol=1e-5)
    R, t = frames["sphere"]
    np.testing.assert_allclose(R[0], np.eye(3))
    np.testing.assert_allclose(t[:6], -np.asarray([o["pose"][:3] for o in obs["sphere"]]), atol=1e-6)


def test_new_scenes_are_new_data_not_a_new_compile():
    traces = []

    @jax.jit
    def nearest(world, p):
        traces.append(1)
        return jnp.min(obstacle_sdf(world, p))

    p = jnp.array([0.5, 0.0, 0.3])
    worlds = [load_scene(n) for n in ("franka_table", "mbm_bookshelf_small_0", "mbm_cage_0")]
    worlds.append(World.empty())
    moved = worlds[0].set_pose("divider", [0.5, 0.0, 0.3, 1, 0, 0, 0])
    values = [float(nearest(w, p)) for w in worlds + [moved]]
    assert len(traces) == 1, "same capacity -> one compile"
    assert values[-1] < 0 < values[0], "moving the divider onto the point puts it in collision"
    assert values[3] == pytest.approx(FAR_DISTANCE)
    nearest(World.empty(WorldCapacity(cuboids=8)), p)
    assert len(traces) == 2, "a different capacity is a different shape"


def test_vmap_over_stacked_worlds():
    worlds = [load_scene(n) for n in ("franka_table", "mbm_bookshelf_small_0", "mbm_cage_0")]
    batch = stack_worlds(worlds)
    assert batch.cuboid_pose.shape == (3, 64, 7)
    assert [int(n) for n in batch.n_obstacles] == [int(w.n_obstacles) for w in worlds]
    pts = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (20, 3)), jnp.float32)
    fn = jax.jit(jax.vmap(obstacle_sdf, in_axes=(0, None)))
    got = fn(batch, pts)
    for i, w in enumerate(worlds):
        np.testing.assert_allclose(got[i], _sdf(w, pts), atol=1e-6)
    with pytest.raises(ValueError, match="one capacity"):
        stack_worlds([worlds[0], World.empty(WorldCapacity(cuboids=1))])


def test_names_are_host_metadata():
    w = load_scene("franka_table")
    assert w.find("can") == ("cylinder", 0) and w.find("ball") == ("sphere", 0)
    w2 = w.set_pose("ball", [0.1, 0.2, 0.3, 1, 0, 0, 0])
    np.testing.assert_allclose(w2.sphere_center[0], [0.1, 0.2, 0.3])
    assert w2.names == w.names
    w3 = w2.set_enabled("block", False)
    assert int(w3.n_obstacles) == int(w.n_obstacles) - 1 and w3.find("block") == ("cuboid", 2)
    with pytest.raises(KeyError, match="no obstacle named 'chair'"):
        w.find("chair")
    # a World rebuilt by a transform carries no names; renaming can therefore never recompile
    assert jax.tree_util.tree_map(lambda x: x, w).names == {}


def test_capsule_base_tip_form_equals_centred_form():
    rng = np.random.default_rng(2)
    q = Rotation.random(random_state=rng).as_quat()
    pose = [0.3, -0.2, 0.5, q[3], q[0], q[1], q[2]]
    base, tip = np.array([0.1, 0.0, -0.2]), np.array([-0.1, 0.3, 0.1])
    spec = {"radius": 0.05, "base": base.tolist(), "tip": tip.tolist(), "pose": pose}
    a = World.from_obstacles({"capsule": {"k": spec}})
    rot = Rotation.from_quat(q)
    b_w, t_w = rot.apply(base) + pose[:3], rot.apply(tip) + pose[:3]
    pts = rng.uniform(-0.5, 1.0, (200, 3))
    # reference: distance to the world-frame segment
    s = np.clip(((pts - b_w) @ (t_w - b_w)) / np.sum((t_w - b_w) ** 2), 0, 1)
    ref = np.linalg.norm(pts - (b_w + s[:, None] * (t_w - b_w)), axis=-1) - 0.05
    got = np.asarray(_sdf(a, jnp.asarray(pts, jnp.float32)))[:, 64 + 16]
    np.testing.assert_allclose(got, ref, atol=2e-6)
    np.testing.assert_allclose(a.capsule_length[0], np.linalg.norm(tip - base), rtol=1e-6)
    # a segment along -z flips the frame by a half turn
    flip = World.from_obstacles({"capsule": {"k": {"radius": 0.05, "base": [0, 0, 0.2], "tip": [0, 0, -0.2]}}})
    np.testing.assert_allclose(_sdf(flip, jnp.array([0.0, 0.0, 0.3]))[80], 0.05, atol=1e-6)


def test_dump_scene_round_trip(tmp_path):
    s = read_scene("franka_table")
    path = dump_scene(tmp_path / "copy.yml", s.world, name="copy", problems=s.problems)
    again = read_scene(path)
    for a, b in zip(jax.tree_util.tree_leaves(again.world), jax.tree_util.tree_leaves(s.world)):
        np.testing.assert_allclose(a, b, atol=1e-7)
    assert again.names == s.names and again.name == "copy" and len(again.problems) == len(s.problems)


def _mbm_json():
    here = Path(__file__).resolve().parents[1]
    for p in (here / "bench/data/panda_mbm.json", here / "bench/data/mbm/panda_mbm.json",
              here.parent / "shared/data/mbm/panda/panda_mbm.json"):
        if p.is_file():
            return p
    return None


@pytest.mark.skipif(_mbm_json() is None, reason="MotionBenchMaker JSON not present (bench/data/panda_mbm.json)")
def test_every_motionbenchmaker_problem_parses_within_the_default_capacity():
    data = json.loads(_mbm_json().read_text())
    n = 0
    cap = WorldCapacity()
    for scene, problems in data["problems"].items():
        for prob in problems:
            parsed = parse_obstacles(prob["obstacles"], where=f"{scene}[{prob['index']}]: ")
            assert all(len(parsed[k]) <= cap.of(k) for k in PRIMITIVE_TYPES)
            n += 1
    assert n == 700
