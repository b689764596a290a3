"""Sphere fitting: fits of primitives, the quality measure vs analytic volumes and trimesh's sampler,
and the committed iiwa 14 sphere set (coverage of every link's meshes, self-collision at retract)."""

from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh
import yaml
from scipy.spatial import cKDTree

from jaxmotion.geometry.sphere_fit import SphereFit, fit_spheres, mjcf_body_meshes, sphere_fit_quality

ROOT = Path(__file__).resolve().parents[1]
IIWA = ROOT / "robots" / "kuka_iiwa_14"
TOL = 1e-3  # metres: the coverage tolerance


def _reference_coverage(mesh, centers, radii, n=20000, seed=123):
    """Coverage on trimesh's own surface sampler (independent of the module's)."""
    pts = trimesh.sample.sample_surface(mesh, n, seed=seed)[0]
    d = np.linalg.norm(pts[:, None, :] - centers[None], axis=-1) - radii[None]
    return float(np.mean(d.min(axis=1) <= TOL))


@pytest.fixture(scope="module")
def primitive_fits():
    box = trimesh.creation.box((0.2, 0.1, 0.08))
    capsule = trimesh.creation.capsule(height=0.2, radius=0.05)
    # an open tube (caps removed): not watertight, so inside tests use the filled voxelisation
    cyl = trimesh.creation.cylinder(radius=0.04, height=0.16, sections=48)
    side = np.abs(cyl.face_normals[:, 2]) < 0.5
    tube = trimesh.Trimesh(cyl.vertices, cyl.faces[side])
    return {
        "box": (box, fit_spheres(box, 6, n_surface_samples=2000, n_starts=1, seed=3)),
        "capsule": (capsule, fit_spheres(capsule, 4, n_surface_samples=2000, n_starts=1, seed=3)),
        "tube": (tube, fit_spheres(tube, 5, n_surface_samples=2000, n_starts=1, seed=3)),
    }


# over-volume bounds: a box's corners and an open tube's rims force spheres well outside; a capsule
# is almost a chain of spheres
@pytest.mark.parametrize("name, max_over", [("box", 1.2), ("capsule", 0.4), ("tube", 0.5)])
def test_fit_covers_primitive(primitive_fits, name, max_over):
    mesh, fit = primitive_fits[name]
    assert isinstance(fit, SphereFit)
    assert fit.centers.shape == (len(fit.radii), 3) and 1 <= len(fit.radii)
    assert np.all(fit.radii > 0) and np.all(np.isfinite(fit.centers))
    assert fit.coverage >= 0.99, fit.coverage
    assert _reference_coverage(mesh, fit.centers, fit.radii) >= 0.99
    assert 0.0 <= fit.over_volume <= max_over, fit.over_volume
    assert fit.spheres.shape == (len(fit.radii), 4)


def test_fit_uses_requested_count_and_centres_inside(primitive_fits):
    for name, n in (("box", 6), ("capsule", 4), ("tube", 5)):
        mesh, fit = primitive_fits[name]
        assert len(fit.radii) == n, name
        # candidate centres include the surface voxel layer (48 voxels along the longest side)
        solid = mesh if mesh.is_watertight else mesh.convex_hull
        depth = trimesh.proximity.signed_distance(solid, fit.centers)  # > 0 inside
        assert np.all(depth > -np.sqrt(3) / 2 * mesh.extents.max() / 48), (name, depth)


def test_fit_of_a_thin_plate():
    """Thinner than a voxel: no interior candidates, surface-centred spheres still cover it."""
    plate = trimesh.creation.box((0.1, 0.1, 0.001))
    fit = fit_spheres(plate, 4, n_surface_samples=1000, max_candidates=400, n_starts=1)
    assert fit.coverage >= 0.99 and _reference_coverage(plate, fit.centers, fit.radii) >= 0.99


def test_fit_of_a_sphere_is_the_sphere():
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    fit = fit_spheres(ball, 1, n_surface_samples=1000, max_candidates=400)
    np.testing.assert_allclose(fit.centers[0], 0.0, atol=0.006)
    np.testing.assert_allclose(fit.radii[0], 0.1, rtol=0.05)
    assert fit.coverage == 1.0 and fit.over_volume < 0.1


def test_fit_is_deterministic(primitive_fits):
    mesh, fit = primitive_fits["capsule"]
    again = fit_spheres(mesh, 4, n_surface_samples=2000, n_starts=1, seed=3)
    np.testing.assert_array_equal(fit.centers, again.centers)
    np.testing.assert_array_equal(fit.radii, again.radii)
    assert (fit.coverage, fit.over_volume) == (again.coverage, again.over_volume)


@pytest.mark.parametrize("n", [0, -2, 1.5, True, "3"])
def test_bad_sphere_count_raises(n):
    with pytest.raises(ValueError, match="n_spheres"):
        fit_spheres(trimesh.creation.box((0.1, 0.1, 0.1)), n)


def test_bad_mesh_raises():
    with pytest.raises(ValueError, match="empty mesh"):
        fit_spheres(trimesh.Trimesh(), 3)
    with pytest.raises(TypeError, match="Trimesh"):
        fit_spheres(np.zeros((10, 3)), 3)
    with pytest.raises(ValueError, match="coverage_target"):
        fit_spheres(trimesh.creation.box((0.1, 0.1, 0.1)), 3, coverage_target=1.5)
    with pytest.raises(ValueError, match="centres"):
        sphere_fit_quality(trimesh.creation.box((0.1, 0.1, 0.1)), np.zeros((2, 3)), np.ones(3))


@pytest.mark.parametrize("watertight", [True, False])
def test_quality_matches_analytic_volumes(watertight):
    """A cube of side 2a: a ball inside it has no outside volume; a ball around it has
    (4/3 pi r^3 - 8 a^3) / 8 a^3; half-covered spheres cover the matching area fraction."""
    a = 0.05
    cube = trimesh.creation.box((2 * a,) * 3)
    if not watertight:  # drop the +z face: the voxel fill leaks, the convex hull (= cube) takes over
        cube = trimesh.Trimesh(cube.vertices, cube.faces[cube.face_normals[:, 2] < 0.5])
    cov, over = sphere_fit_quality(cube, [[0, 0, 0]], [0.9 * a], 5000, n_volume_samples=20000)
    assert cov == 0.0 and over == 0.0
    r = 1.9 * a
    cov, over = sphere_fit_quality(cube, [[0, 0, 0]], [r], 5000, n_volume_samples=100000)
    expected = (4 / 3 * np.pi * r**3 - 8 * a**3) / (8 * a**3)
    assert cov == 1.0
    np.testing.assert_allclose(over, expected, rtol=0.03)
    # a ball on the +x face centre reaching (radius + tolerance = a) the face's edge midpoints but not
    # its corners: the covered area is the disc of radius a inscribed in that face
    cov, _ = sphere_fit_quality(cube, [[a, 0, 0]], [a - TOL], 40000, n_volume_samples=1000)
    face_area = (6 if watertight else 5) * (2 * a) ** 2
    np.testing.assert_allclose(cov, np.pi * a**2 / face_area, atol=0.006)


def test_quality_of_an_open_mesh_matches_the_closed_one():
    """A closed mesh with one triangle removed takes the filled-voxel inside test: volumes and
    over-volumes match the exact (ray-parity) ones of the closed mesh."""
    closed = trimesh.creation.capsule(height=0.12, radius=0.04)
    holed = trimesh.Trimesh(closed.vertices, closed.faces[1:])
    assert closed.is_watertight and not holed.is_watertight
    c = np.array([[0.0, 0.0, -0.05], [0.0, 0.01, 0.0], [0.02, 0.0, 0.06]])
    r = np.array([0.045, 0.05, 0.035])
    q_closed = sphere_fit_quality(closed, c, r, 5000, n_volume_samples=40000, seed=2)
    q_holed = sphere_fit_quality(holed, c, r, 5000, n_volume_samples=40000, seed=2)
    assert abs(q_closed[0] - q_holed[0]) < 0.01
    np.testing.assert_allclose(q_holed[1], q_closed[1], rtol=0.01)


def test_quality_coverage_matches_reference_sampler():
    mesh = trimesh.creation.capsule(height=0.1, radius=0.03)
    rng = np.random.default_rng(5)
    for _ in range(5):
        c = rng.uniform(-0.05, 0.05, (4, 3))
        r = rng.uniform(0.01, 0.05, 4)
        cov, _ = sphere_fit_quality(mesh, c, r, 20000, n_volume_samples=2000, seed=int(rng.integers(1 << 30)))
        assert abs(cov - _reference_coverage(mesh, c, r)) < 0.015


# ---------------------------------------------------------------------------------------------------
# the committed KUKA iiwa 14 sphere set


@pytest.fixture(scope="module")
def iiwa():
    cfg = yaml.safe_load((IIWA / "kuka_iiwa_14.yml").read_text())
    model = mujoco.MjModel.from_xml_path(str(IIWA / cfg["model"]))
    spheres = {link: (np.array([s["center"] for s in items], dtype=float),
                      np.array([s["radius"] for s in items], dtype=float))
               for link, items in cfg["collision_spheres"].items()}
    return cfg, model, mjcf_body_meshes(IIWA / cfg["model"]), spheres


def test_iiwa_body_meshes_are_in_the_body_frame(iiwa):
    """Body-frame mesh vertices mapped by the body pose equal MuJoCo's world-frame geom vertices."""
    _, model, meshes, _ = iiwa
    assert set(meshes) == {"base"} | {f"link{i}" for i in range(1, 8)}
    data = mujoco.MjData(model)
    data.qpos[:] = np.random.default_rng(0).uniform(model.jnt_range[:, 0], model.jnt_range[:, 1])
    mujoco.mj_kinematics(model, data)
    for link, mesh in meshes.items():
        b = model.body(link).id
        world = mesh.vertices @ data.xmat[b].reshape(3, 3).T + data.xpos[b]
        expected = []
        for g in np.flatnonzero((model.geom_bodyid == b) & (model.geom_type == mujoco.mjtGeom.mjGEOM_MESH)):
            m = model.geom_dataid[g]
            v = model.mesh_vert[model.mesh_vertadr[m]:model.mesh_vertadr[m] + model.mesh_vertnum[m]]
            expected.append(v @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
        expected = np.concatenate(expected)
        # trimesh merges duplicate vertices, so compare as point sets, both ways
        assert cKDTree(world).query(expected)[0].max() < 1e-6, link
        assert cKDTree(expected).query(world)[0].max() < 1e-6, link


def test_iiwa_spheres_cover_every_link(iiwa):
    _, _, meshes, spheres = iiwa
    assert set(spheres) == set(meshes)
    for link, mesh in meshes.items():
        c, r = spheres[link]
        cov, over = sphere_fit_quality(mesh, c, r, 10000, n_volume_samples=10000, seed=11)
        assert cov >= 0.99, (link, cov)
        assert over < 1.5, (link, over)


def _overlaps(model, q, spheres, skip):
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    w = {}
    for link, (c, r) in spheres.items():
        b = model.body(link).id
        w[link] = (c @ data.xmat[b].reshape(3, 3).T + data.xpos[b], r)
    bad = []
    links = list(w)
    for i, a in enumerate(links):
        for b in links[i + 1:]:
            if (a, b) in skip or (b, a) in skip:
                continue
            d = np.linalg.norm(w[a][0][:, None] - w[b][0][None], axis=-1)
            if np.any(d < w[a][1][:, None] + w[b][1][None]):
                bad.append((a, b))
    return bad


def test_iiwa_config_is_consistent(iiwa):
    cfg, model, _, spheres = iiwa
    q = np.asarray(cfg["retract"], dtype=float)
    assert q.shape == (model.nq,) and len(cfg["velocity_limit"]) == model.nq
    assert np.all(q >= model.jnt_range[:, 0]) and np.all(q <= model.jnt_range[:, 1])
    skip = {(a, b) for a, bs in cfg["self_collision_ignore"].items() for b in bs}
    # every parent-child pair is ignored (they always overlap at the joint) ...
    for link in spheres:
        parent = model.body(int(model.body_parentid[model.body(link).id])).name
        if parent in spheres:
            assert (parent, link) in skip or (link, parent) in skip, (parent, link)
    # ... and no checked pair is in collision at retract or at zero
    assert _overlaps(model, q, spheres, skip) == []
    assert _overlaps(model, np.zeros(model.nq), spheres, skip) == []
    # without the ignore list, the adjacent links do overlap: the check above can fail
    assert _overlaps(model, q, spheres, set())


def test_iiwa_loads_with_jaxmotion(iiwa):
    import jaxmotion as jm

    cfg, _, _, spheres = iiwa
    robot = jm.load_robot("kuka_iiwa_14")
    assert robot.dof == 7 and robot.n_spheres == sum(len(r) for _, r in spheres.values())
    assert robot.tool_names == tuple(cfg["tool_frames"])
    s = np.asarray(jm.sphere_positions(robot, robot.retract))
    i, j = np.asarray(robot.self_collision_pairs.array).T
    gap = np.linalg.norm(s[i, :3] - s[j, :3], axis=-1) - s[i, 3] - s[j, 3]
    assert gap.min() > 0.0


# ---------------------------------------------------------------------------------------------------
# the generated conservative Franka sphere set (bench/fit_franka_spheres.py)

FRANKA = ROOT / "robots" / "franka_panda"
FRANKA_LINKS = [f"panda_link{i}" for i in range(8)] + ["panda_hand", "panda_leftfinger", "panda_rightfinger"]


@pytest.fixture(scope="module")
def franka_fitted():
    import jax
    import yourdfpy

    import jaxmotion as jm

    robot = jm.load_robot("franka_panda_fitted")
    # each link's collision mesh in the link frame (collision <origin> applied), read independently of
    # the fitting script; trimesh's sampler, not the fit's
    urdf = FRANKA / "franka_panda.urdf"
    u = yourdfpy.URDF.load(str(urdf), load_meshes=False, build_scene_graph=False, load_collision_meshes=False)
    samples = {}
    for k, link in enumerate(FRANKA_LINKS):
        (col,) = u.link_map[link].collisions
        mesh = trimesh.load(str(urdf.parent / col.geometry.mesh.filename), force="mesh")
        if col.origin is not None:
            mesh.apply_transform(col.origin)
        pts = trimesh.sample.sample_surface(mesh, 20000, seed=100 + k)[0]
        samples[link] = np.concatenate([pts, mesh.vertices])
    # retract and random configurations within the limits; the robot's spheres there (jitted FK)
    lo, hi = np.asarray(robot.lower, np.float64), np.asarray(robot.upper, np.float64)
    q = np.concatenate([np.asarray(robot.retract, np.float64)[None],
                        np.random.default_rng(7).uniform(lo, hi, (20, robot.dof))])
    spheres = np.asarray(jax.jit(lambda x: jm.forward_kinematics(robot, x).spheres)(q.astype(np.float32)), np.float64)
    return robot, jm.load_robot("franka_panda"), samples, q, spheres


def _outside_union(points, spheres):
    """(P,) distance of each point outside the union of spheres (n, 4)."""
    c, r = spheres[:, :3], spheres[:, 3]
    d2 = np.sum(points**2, 1)[:, None] - 2.0 * points @ c.T + np.sum(c**2, 1)[None]
    return np.min(np.sqrt(np.maximum(d2, 0.0)) - r[None], axis=1)


def test_franka_fitted_spheres_contain_the_meshes(franka_fitted):
    """At retract and random configurations, every posed surface sample of every link's collision mesh
    lies inside the union of the robot's spheres (float32 FK tolerance)."""
    from jaxmotion.validate import numpy_link_frames

    robot, _, samples, q, S = franka_fitted
    R, t = numpy_link_frames(robot, q)
    assert set(samples) <= {robot.link_names[i] for i in np.asarray(robot.sphere_link)}
    for link, pts in samples.items():
        i = robot.link_names.index(link)
        mid = (pts.max(0) + pts.min(0)) / 2
        reach = np.linalg.norm(pts - mid, axis=1).max()
        worst = -np.inf
        for n in range(len(q)):
            # only spheres that can hold a point of this link (a fast prune; inf if none can)
            near = S[n, np.linalg.norm(S[n, :, :3] - (R[n, i] @ mid + t[n, i]), axis=1) < reach + S[n, :, 3]]
            out = _outside_union(pts @ R[n, i].T + t[n, i], near).max() if len(near) else np.inf
            worst = max(worst, float(out))
        assert worst <= 1e-4, (link, worst)


def test_franka_fitted_is_the_franka_with_other_spheres(franka_fitted):
    from jaxmotion.validate import FCL_AVAILABLE, MeshValidator, _urdf_for

    robot, peer, _, _, S = franka_fitted
    assert robot.name == "franka_panda_fitted"
    assert (robot.dof, robot.joint_names, robot.tool_names, robot.link_names, robot.locked_joints) == \
        (peer.dof, peer.joint_names, peer.tool_names, peer.link_names, peer.locked_joints)
    for field in ("lower", "upper", "retract", "velocity_limit", "acceleration_limit", "jerk_limit", "parent",
                  "tool_links", "joint_type", "joint_source", "joint_origin_pos", "joint_origin_rot", "joint_axis",
                  "joint_multiplier", "joint_offset"):
        np.testing.assert_array_equal(np.asarray(getattr(robot, field)), np.asarray(getattr(peer, field)), field)
    assert np.all(np.asarray(robot.self_collision_buffer) == 0.0)
    # no checked sphere pair overlaps at retract; the validator finds franka_panda's URDF
    i, j = np.asarray(robot.self_collision_pairs.array).T
    gap = np.linalg.norm(S[0, i, :3] - S[0, j, :3], axis=-1) - S[0, i, 3] - S[0, j, 3]
    assert gap.min() > 0.0
    assert _urdf_for(robot) == (FRANKA / "franka_panda.urdf").resolve()
    if FCL_AVAILABLE:
        assert len(MeshValidator(robot).parts) == len(FRANKA_LINKS)
