"""Forward kinematics vs yourdfpy (URDF) and MuJoCo's C mj_kinematics (MJCF); gradients vs FD."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxmotion as jm
from jaxmotion.robot import RobotLoadError
from jaxmotion.robot.config import ROBOTS_DIR

N_RANDOM = 100
# the robot is a jit argument (not a closure constant): one compile per robot topology
_FK = jax.jit(jm.forward_kinematics)
_FK_LINKS = jax.jit(lambda robot, q: jm.forward_kinematics(robot, q).link_poses)


def _random_q(robot, n, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(robot.lower), np.asarray(robot.upper)
    return rng.uniform(lo, hi, size=(n, robot.dof))


def _quat_err(q1, q2):
    return 2 * np.arccos(np.clip(np.abs(np.sum(q1 * q2, -1)), 0, 1))


def _pose_of(T):
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return T[:3, 3], np.array([w, x, y, z])


@pytest.mark.parametrize("name", ["franka_panda", "ur10e", "dual_ur10e"])
def test_fk_matches_yourdfpy(name, x64):
    import yourdfpy

    robot = jm.load_robot(name)
    import yaml

    cfg = yaml.safe_load((ROBOTS_DIR / name / f"{name}.yml").read_text())
    urdf = yourdfpy.URDF.load(str((ROBOTS_DIR / name / cfg["model"]).resolve()), load_meshes=False,
                              build_collision_scene_graph=False, load_collision_meshes=False)
    q = _random_q(robot, N_RANDOM, seed=1)
    fk = _FK_LINKS(robot, jnp.asarray(q, jnp.float64))
    fk = np.asarray(fk)
    base = cfg["base_link"]
    locked = dict(robot.locked_joints)
    links = [l for l in robot.link_names if l in urdf.link_map]
    for n in range(N_RANDOM):
        values = dict(zip(robot.joint_names, q[n]))
        values.update(locked)
        urdf.update_cfg(np.array([values[j] for j in urdf.actuated_joint_names]))
        for l in links:
            T = urdf.get_transform(l, base)
            p, quat = _pose_of(T)
            i = robot.link_index(l)
            np.testing.assert_allclose(fk[n, i, :3], p, atol=1e-5, err_msg=f"{name} link {l} position")
            assert _quat_err(fk[n, i, 3:], quat) < 1e-5, f"{name} link {l} rotation"


def test_fk_matches_mujoco_iiwa(x64):
    import mujoco

    robot = jm.load_robot("kuka_iiwa_14")
    m = mujoco.MjModel.from_xml_path(str(ROBOTS_DIR / "kuka_iiwa_14" / "iiwa14.xml"))
    d = mujoco.MjData(m)
    q = _random_q(robot, N_RANDOM, seed=2)
    fk = np.asarray(_FK_LINKS(robot, jnp.asarray(q)))
    base_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
    for n in range(N_RANDOM):
        d.qpos[:] = q[n]
        mujoco.mj_kinematics(m, d)
        Rb, pb = d.xmat[base_id].reshape(3, 3), d.xpos[base_id]
        for b in range(1, m.nbody):
            name = m.body(b).name
            if name not in robot.link_names:
                continue
            R = Rb.T @ d.xmat[b].reshape(3, 3)
            p = Rb.T @ (d.xpos[b] - pb)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, p
            p, quat = _pose_of(T)
            i = robot.link_index(name)
            np.testing.assert_allclose(fk[n, i, :3], p, atol=1e-5, err_msg=f"iiwa body {name}")
            assert _quat_err(fk[n, i, 3:], quat) < 1e-5, f"iiwa body {name} rotation"


def test_franka_reference_pose():
    robot = jm.load_robot("franka_panda")
    k = _FK(robot, jnp.array([0, -0.785, 0, -2.356, 0, 1.571, 0.785]))
    np.testing.assert_allclose(np.asarray(k.tool_poses[0, :3]), [0.307, 0, 0.5903], atol=1e-3)
    assert k.spheres.shape == (61, 4) and robot.dof == 7 and robot.n_tools == 1


def test_gradients_match_finite_differences(x64):
    robot = jm.load_robot("franka_panda")
    q0 = jnp.asarray(_random_q(robot, 4, seed=3), jnp.float64)
    w = jnp.asarray(np.random.default_rng(4).normal(size=(61, 4)), jnp.float64)
    wt = jnp.asarray(np.random.default_rng(5).normal(size=(1, 7)), jnp.float64)

    def f(q):
        k = jm.forward_kinematics(robot, q)
        return jnp.sum(k.spheres * w) + jnp.sum(k.tool_poses * wt)

    g = jax.jit(jax.vmap(jax.grad(f)))(q0)
    eps = 1e-6
    E = eps * jnp.eye(7, dtype=jnp.float64)
    fv = jax.jit(jax.vmap(jax.vmap(f)))
    fd = (fv(q0[:, None] + E) - fv(q0[:, None] - E)) / (2 * eps)  # (n, 7)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)
    # jacfwd agrees with jacrev
    jf = jax.jacfwd(lambda q: jm.forward_kinematics(robot, q).tool_poses)(q0[0])
    jr = jax.jacrev(lambda q: jm.forward_kinematics(robot, q).tool_poses)(q0[0])
    np.testing.assert_allclose(jf, jr, atol=1e-9)


@pytest.mark.parametrize("layout", ["linkwise"])
def test_other_fk_layouts_match_dense(layout, monkeypatch):
    """The GPU-oriented layouts compute the same FK and gradients as the default (dense) one, under
    jit + vmap; the chosen layout is read at trace time."""
    robot = jm.load_robot("dual_ur10e")  # two branches from one base: parents are not always i - 1
    q = jnp.asarray(_random_q(robot, 16, seed=11), jnp.float32)
    w = jnp.asarray(np.random.default_rng(12).normal(size=(robot.sphere_radii.shape[0], 4)), jnp.float32)

    def run():
        f = lambda q: jnp.sum(jm.forward_kinematics(robot, q).spheres * w)  # noqa: E731
        k = jax.jit(lambda q: jm.forward_kinematics(robot, q))(q)
        return k, jax.jit(jax.vmap(jax.grad(f)))(q)

    ref = run()
    monkeypatch.setenv("JAXMOTION_FK_LAYOUT", layout)
    out = run()
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(out)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=2e-5)
    monkeypatch.setenv("JAXMOTION_FK_LAYOUT", "sparse")
    with pytest.raises(ValueError, match="JAXMOTION_FK_LAYOUT"):
        jm.forward_kinematics(robot, q)


def test_fk_layout_scope(monkeypatch):
    """`fk_layout_scope` sets the layout of the FK traced inside it (the backend's default outside);
    JAXMOTION_FK_LAYOUT overrides it; a bad layout is a clear error."""
    from jaxmotion.robot.kinematics import default_layout, fk_layout, fk_layout_scope

    robot = jm.load_robot("franka_panda")
    q = jnp.asarray(_random_q(robot, 4, seed=3), jnp.float32)

    def primitives():
        jaxpr = jax.make_jaxpr(lambda q: jm.forward_kinematics(robot, q).spheres)(q).jaxpr
        return {e.primitive.name for e in jaxpr.eqns}

    assert fk_layout() == default_layout() == "dense"
    assert "optimization_barrier" not in primitives()
    with fk_layout_scope("linkwise"):
        assert fk_layout() == "linkwise"
        assert "optimization_barrier" in primitives()  # linkwise's barrier after every link
        with fk_layout_scope(None):  # None keeps the enclosing choice
            assert fk_layout() == "linkwise"
        monkeypatch.setenv("JAXMOTION_FK_LAYOUT", "dense")
        assert fk_layout() == "dense" and "optimization_barrier" not in primitives()
        monkeypatch.delenv("JAXMOTION_FK_LAYOUT")
    assert fk_layout() == "dense"
    with pytest.raises(ValueError, match="FK layout"):
        with fk_layout_scope("sparse"):
            pass


def test_gradients_wrt_robot_leaves():
    robot = jm.load_robot("franka_panda")
    q = robot.retract
    g = jax.jit(jax.grad(lambda r: jnp.sum(jm.forward_kinematics(r, q).spheres[:, 3])))(robot)
    np.testing.assert_allclose(np.asarray(g.sphere_radii), np.ones(61))
    assert np.all(np.isfinite(np.asarray(g.joint_origin_pos)))


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_batch_shapes_jit_vmap(shape):
    robot = jm.load_robot("franka_panda")
    q = jnp.asarray(_random_q(robot, int(np.prod(shape)) or 1, seed=6).reshape(shape + (7,)), jnp.float32)
    k = _FK(robot, q)
    assert k.link_poses.shape == shape + (robot.n_links, 7)
    assert k.tool_poses.shape == shape + (1, 7)
    assert k.spheres.shape == shape + (61, 4)
    flat = q.reshape(-1, 7)
    kv = jax.jit(jax.vmap(lambda x: jm.forward_kinematics(robot, x)))(flat)
    np.testing.assert_allclose(np.asarray(kv.spheres).reshape(k.spheres.shape), np.asarray(k.spheres), atol=1e-6)
    # the robot itself can be vmapped (e.g. a batch of sphere radii)
    radii = jnp.stack([robot.sphere_radii, 2 * robot.sphere_radii])
    rs = jax.jit(jax.vmap(lambda r: jm.forward_kinematics(robot.replace(sphere_radii=r), flat[0]).spheres[:, 3]))(radii)
    np.testing.assert_allclose(np.asarray(rs[1]), 2 * np.asarray(robot.sphere_radii), rtol=1e-6)


def test_wrong_q_shape_is_a_clear_error():
    robot = jm.load_robot("franka_panda")
    with pytest.raises(ValueError, match=r"\(\.\.\., 7\)"):
        jm.forward_kinematics(robot, jnp.zeros(6))


MIMIC_URDF = """<?xml version="1.0"?>
<robot name="mimic_test">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" velocity="1" effort="1"/></joint>
  <joint name="j2" type="prismatic"><parent link="a"/><child link="b"/>
    <origin xyz="0.2 0 0" rpy="0.3 0.1 -0.2"/><axis xyz="1 0 0"/><limit lower="0" upper="0.5" velocity="1" effort="1"/></joint>
  <joint name="j3" type="revolute"><parent link="b"/><child link="c"/>
    <origin xyz="0 0.1 0" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" velocity="1" effort="1"/>
    <mimic joint="j1" multiplier="-2.0" offset="0.5"/></joint>
  <joint name="j4" type="continuous"><parent link="c"/><child link="tip"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 0 1"/></joint>
</robot>
"""


@pytest.fixture(scope="module")
def mimic_urdf(tmp_path_factory):
    p = tmp_path_factory.mktemp("urdf") / "mimic.urdf"
    p.write_text(MIMIC_URDF)
    return p


def test_mimic_and_locked_joints(mimic_urdf, x64):
    import yourdfpy

    robot = jm.Robot.from_urdf(mimic_urdf, tool_frames=["tip"], lock_joints={"j2": 0.25})
    assert robot.joint_names == ("j1", "j4")  # j3 mimics j1, j2 is locked
    urdf = yourdfpy.URDF.load(str(mimic_urdf), load_meshes=False)
    q = _random_q(robot, 20, seed=7)
    fk = np.asarray(_FK(robot, jnp.asarray(q)).tool_poses[:, 0])
    for n in range(len(q)):
        vals = {"j1": q[n, 0], "j2": 0.25, "j4": q[n, 1]}
        urdf.update_cfg(np.array([vals[j] for j in urdf.actuated_joint_names]))
        p, quat = _pose_of(urdf.get_transform("tip", "base"))
        np.testing.assert_allclose(fk[n, :3], p, atol=1e-5)
        assert _quat_err(fk[n, 3:], quat) < 1e-5


def test_load_errors(tmp_path, mimic_urdf):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/><joint name='j' type='revolute'>")
    with pytest.raises(RobotLoadError, match="bad.urdf"):
        jm.Robot.from_urdf(bad)
    with pytest.raises(RobotLoadError, match="no_such_link"):
        jm.Robot.from_urdf(mimic_urdf, tool_frames=["no_such_link"])
    floating = tmp_path / "floating.urdf"
    floating.write_text(MIMIC_URDF.replace('name="j4" type="continuous"', 'name="j4" type="floating"'))
    with pytest.raises(RobotLoadError, match="j4"):
        jm.Robot.from_urdf(floating)
    with pytest.raises(RobotLoadError, match="unknown robot"):
        jm.load_robot("no_such_robot")
    with pytest.raises(RobotLoadError, match="not found"):
        jm.Robot.from_urdf(tmp_path / "missing.urdf")


def test_mjcf_free_joint_rejected(tmp_path):
    xml = tmp_path / "free.xml"
    xml.write_text("<mujoco><worldbody><body name='b'><freejoint name='fj'/><geom size='0.1'/></body>"
                   "</worldbody></mujoco>")
    with pytest.raises(RobotLoadError, match="fj"):
        jm.Robot.from_mjcf(xml)


def test_self_collision_pairs_respect_ignores():
    robot = jm.load_robot("franka_panda")
    links = np.asarray(robot.sphere_link)[np.asarray(robot.self_collision_pairs)]
    names = {(robot.link_names[a], robot.link_names[b]) for a, b in links}
    assert ("panda_link0", "panda_link1") not in names and ("panda_link1", "panda_link0") not in names
    assert all(a != b for a, b in links)
    assert ("panda_link0", "panda_hand") in names or ("panda_hand", "panda_link0") in names


def test_matrix_to_quat_matches_scipy(x64):
    """Every Shepperd branch (random rotations, the half-turns about each axis, identity), w >= 0,
    unit norm, finite gradients vs central differences, and a degenerate matrix gives identity."""
    from jaxmotion.geometry.rotation import matrix_to_quat

    M = np.concatenate([Rotation.random(2000, random_state=7).as_matrix(),
                        np.stack([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                                  np.diag([-1.0, -1, 1])])])
    q = np.asarray(jax.jit(matrix_to_quat)(jnp.asarray(M)))
    ref = Rotation.from_matrix(M).as_quat()[:, [3, 0, 1, 2]]
    assert np.all(_quat_err(q, ref) < 1e-6)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    # branch coverage: each of the four candidates is the selected one somewhere
    t = np.stack([1 + M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2], 1 + M[:, 0, 0] - M[:, 1, 1] - M[:, 2, 2],
                  1 - M[:, 0, 0] + M[:, 1, 1] - M[:, 2, 2], 1 - M[:, 0, 0] - M[:, 1, 1] + M[:, 2, 2]], -1)
    assert set(np.argmax(t, -1)) == {0, 1, 2, 3}
    w = jnp.asarray(np.random.default_rng(8).normal(size=4))
    f = lambda R: jnp.sum(matrix_to_quat(R) * w)  # noqa: E731
    R0 = jnp.asarray(M[:20])
    g = jax.vmap(jax.grad(f))(R0)
    eps = 1e-6
    E = eps * jnp.eye(9).reshape(9, 3, 3)
    fd = (jax.vmap(jax.vmap(f))(R0[:, None] + E) - jax.vmap(jax.vmap(f))(R0[:, None] - E)) / (2 * eps)
    np.testing.assert_allclose(g.reshape(20, 9), fd, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(matrix_to_quat(jnp.zeros((3, 3)))), [1.0, 0, 0, 0])
    assert np.all(np.isfinite(np.asarray(jax.grad(f)(jnp.zeros((3, 3))))))
