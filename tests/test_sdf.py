"""Signed distances to primitives: vs trimesh, analytic cases and dense sampling; gradients vs
finite differences; NaN-free values and gradients at every special point; kernel-safe form."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from jaxmotion.costs.collision import obstacle_sdf, obstacle_sdf_and_grad
from jaxmotion.geometry import sdf
from jaxmotion.world import World, WorldCapacity


@pytest.fixture(scope="module", autouse=True)
def x64():
    prev = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", prev)


CAP = WorldCapacity(cuboids=2, cylinders=2, capsules=2, spheres=2)
_sdf_world = jax.jit(obstacle_sdf)
_sdf_and_grad_world = jax.jit(obstacle_sdf_and_grad)


def _random_pose(rng):
    q = Rotation.random(random_state=rng).as_quat()  # xyzw
    return np.concatenate([rng.uniform(-1, 1, 3), [q[3], q[0], q[1], q[2]]])


def _transform(pose):
    T = np.eye(4)
    x, y, z, w = pose[4], pose[5], pose[6], pose[3]
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = pose[:3]
    return T


def _sample_points(rng, mesh, n):
    """Points around a mesh: uniform in its inflated bounds, near the surface, deep inside."""
    lo, hi = mesh.bounds
    c, ext = 0.5 * (lo + hi), hi - lo
    uni = c + (rng.uniform(-0.75, 0.75, (n // 2, 3)) * ext)
    surf, _ = trimesh.sample.sample_surface(mesh, n // 2, seed=int(rng.integers(1 << 30)))
    near = surf + rng.normal(0, 0.01, surf.shape)
    return np.concatenate([uni, near, c[None] + 1e-3 * rng.normal(size=(4, 3))])


def _one_obstacle_world(kind, pose, size):
    if kind == "cuboid":
        spec = {"dims": size, "pose": pose}
    elif kind == "cylinder":
        spec = {"radius": size[0], "height": size[1], "pose": pose}
    elif kind == "capsule":
        spec = {"radius": size[0], "length": size[1], "pose": pose}
    else:
        spec = {"radius": size[0], "position": pose[:3]}
    return World.from_obstacles({kind: {"obj": spec}}, capacity=CAP, dtype=jnp.float64)


def _mesh(kind, size):
    if kind == "cuboid":
        return trimesh.creation.box(extents=size), 1e-9
    if kind == "cylinder":
        n = 128  # polygon sagitta r (1 - cos(pi / n))
        tol = 1.2 * size[0] * (1 - np.cos(np.pi / n)) + 1e-9
        return trimesh.creation.cylinder(radius=size[0], height=size[1], sections=n), tol
    if kind == "capsule":
        return trimesh.creation.capsule(height=size[1], radius=size[0], count=[64, 64]), 2e-3 * size[0]
    return trimesh.creation.icosphere(subdivisions=4, radius=size[0]), 1.5e-3 * size[0]


@pytest.mark.parametrize("kind", ["cuboid", "cylinder", "capsule", "sphere"])
def test_signed_distance_matches_trimesh_on_random_poses_and_sizes(kind):
    rng = np.random.default_rng({"cuboid": 0, "cylinder": 1, "capsule": 2, "sphere": 3}[kind])
    for _ in range(2):
        size = rng.uniform(0.05, 0.5, 3)
        pose = _random_pose(rng)
        if kind == "sphere":
            pose[3:] = [1, 0, 0, 0]
        mesh, tol = _mesh(kind, size)
        mesh.apply_transform(_transform(pose))
        pts = _sample_points(rng, mesh, 200)
        ref = -trimesh.proximity.signed_distance(mesh, pts)  # trimesh: positive inside
        world = _one_obstacle_world(kind, pose, size)
        ours = np.asarray(_sdf_world(world, jnp.asarray(pts)))
        slot = {"cuboid": 0, "cylinder": 2, "capsule": 4, "sphere": 6}[kind]
        np.testing.assert_allclose(ours[:, slot], ref, atol=tol, err_msg=f"{kind} size {size} pose {pose}")
        assert np.all(ours[:, [i for i in range(8) if i != slot]] >= 1e3), "masked slots must read far"
        assert np.sum(ref < 0) > 10 and np.sum(ref > 0) > 10, "sample both inside and outside"


def test_cylinder_is_exact_at_the_rim_where_a_box_is_wrong():
    R, H = 0.1, 0.2  # radius, half height
    cyl, box = jax.jit(sdf.cylinder_sdf), jax.jit(sdf.box_sdf)
    rng = np.random.default_rng(4)
    n = 200
    phi = rng.uniform(0, 2 * np.pi, n)
    a, b = rng.uniform(0.001, 0.03, n), rng.uniform(0.001, 0.03, n)
    sz = rng.choice([-1.0, 1.0], n)
    R_, H_ = np.full(n, R), np.full(n, H)
    # outside both the side wall and a cap: the distance is to the rim circle
    d = np.asarray(cyl((R + a) * np.cos(phi), (R + a) * np.sin(phi), sz * (H + b), R_, H_))
    np.testing.assert_allclose(d, np.hypot(a, b), atol=1e-12)
    # beside the wall, between the caps; inside near the rim
    z_in = rng.uniform(-H, H, n)
    np.testing.assert_allclose(cyl((R + a) * np.cos(phi), (R + a) * np.sin(phi), z_in, R_, H_), a, atol=1e-12)
    rho_in = R - a
    np.testing.assert_allclose(cyl(rho_in * np.cos(phi), rho_in * np.sin(phi), sz * (H - b), R_, H_),
                               -np.minimum(a, b), atol=1e-12)
    # at 45 degrees, 5 mm outside the curved wall: free, but deep inside cuRobo's bounding box
    c = np.full(n, (R + 0.005) / np.sqrt(2))
    np.testing.assert_allclose(cyl(c, c, 0 * c, R_, H_), 0.005, atol=1e-12)
    assert np.all(np.asarray(box(c, c, 0 * c, R_, R_, H_)) < -0.02)


def test_cylinder_matches_dense_surface_sampling():
    """Unsigned distance to ~10^5 parametric surface samples (no mesh), sign by an inside test."""
    R, H = 0.15, 0.1
    n_phi, n_z, n_r = 720, 160, 120
    phi = np.linspace(0, 2 * np.pi, n_phi, endpoint=False)
    z = np.linspace(-H, H, n_z)
    side = np.stack(np.broadcast_arrays(R * np.cos(phi)[:, None], R * np.sin(phi)[:, None], z[None]), -1).reshape(-1, 3)
    rr = np.sqrt(np.linspace(0, 1, n_r)) * R
    caps = [np.stack(np.broadcast_arrays(rr[:, None] * np.cos(phi)[None], rr[:, None] * np.sin(phi)[None],
                                         np.full((n_r, n_phi), s * H)), -1).reshape(-1, 3) for s in (-1, 1)]
    tree = cKDTree(np.concatenate([side] + caps))
    rng = np.random.default_rng(5)
    pts = rng.uniform([-0.3, -0.3, -0.25], [0.3, 0.3, 0.25], (400, 3))
    dist, _ = tree.query(pts)
    inside = (np.hypot(pts[:, 0], pts[:, 1]) <= R) & (np.abs(pts[:, 2]) <= H)
    ref = np.where(inside, -dist, dist)
    ours = np.asarray(sdf.cylinder_sdf(pts[:, 0], pts[:, 1], pts[:, 2], R, H))
    spacing = 2 * np.pi * R / n_phi + 2 * H / n_z  # sampling resolution bound
    np.testing.assert_allclose(ours, ref, atol=spacing)
    assert np.all(ours <= np.where(inside, 0, dist) + 1e-12), "exact distance never exceeds a sampled one outside"


# ---- gradients ----

PRIMS = {
    "box": (sdf.box_sdf, sdf.box_sdf_and_grad, 3),
    "cylinder": (sdf.cylinder_sdf, sdf.cylinder_sdf_and_grad, 2),
    "capsule": (sdf.capsule_sdf, sdf.capsule_sdf_and_grad, 2),
    "sphere": (sdf.sphere_sdf, sdf.sphere_sdf_and_grad, 1),
}


@pytest.mark.parametrize("name", list(PRIMS))
def test_analytic_gradient_matches_finite_differences_and_jax_grad(name):
    f, fg, n_size = PRIMS[name]
    f, fg = jax.jit(f), jax.jit(fg)
    rng = np.random.default_rng(6)
    p = rng.uniform(-0.6, 0.6, (500, 3))
    size = rng.uniform(0.1, 0.4, (500, n_size))
    args = [size[:, i] for i in range(n_size)]
    d, gx, gy, gz = fg(p[:, 0], p[:, 1], p[:, 2], *args)
    g = np.stack([gx, gy, gz], -1)
    np.testing.assert_allclose(d, f(p[:, 0], p[:, 1], p[:, 2], *args), atol=1e-14)
    eps = 1e-6
    fd = np.stack([(np.asarray(f(*(p + eps * e).T, *args)) - np.asarray(f(*(p - eps * e).T, *args))) / (2 * eps)
                   for e in np.eye(3)], -1)
    np.testing.assert_allclose(g, fd, atol=1e-6)
    jg = jax.jit(jax.vmap(jax.grad(lambda q, s: f(q[0], q[1], q[2], *s), argnums=0)))(jnp.asarray(p), jnp.asarray(size))
    np.testing.assert_allclose(g, jg, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(g, axis=-1), 1.0, atol=1e-12)
    # the size gradient is right too (users may differentiate obstacle sizes)
    js = jax.jit(jax.vmap(jax.grad(lambda s, q: f(q[0], q[1], q[2], *s))))(jnp.asarray(size), jnp.asarray(p))
    fds = np.stack([(np.asarray(f(*p.T, *[size[:, i] + eps * (i == k) for i in range(n_size)]))
                     - np.asarray(f(*p.T, *[size[:, i] - eps * (i == k) for i in range(n_size)]))) / (2 * eps)
                    for k in range(n_size)], -1)
    np.testing.assert_allclose(js, fds, atol=1e-6)


def _special_points(name):
    """Centre, faces, edges, corners, axis, rim, surface, deep inside, far: (points, sizes)."""
    if name == "box":
        h = np.array([0.1, 0.2, 0.3])
        pts = [np.zeros(3)]
        for s in (-1, 1):
            for i in range(3):
                e = np.zeros(3)
                e[i] = s * h[i]
                pts += [e, 0.5 * e, 2 * e]  # face centre, inside on the axis, outside on the axis
        for sx in (-1, 1):
            for sy in (-1, 1):
                for sz in (-1, 1):
                    corner = h * [sx, sy, sz]
                    pts += [corner, 1.5 * corner, corner * [1, 1, 0], corner * [1, 0, 1], corner * [0, 1, 1]]
        pts += [[0.1, 0.1, 0.0], [0.05, 0.05, 0.05], [-0.0, -0.0, -0.0], [0.1, 0.2, 0.0]]
        return np.array(pts, float), [h]
    if name == "cylinder":
        r, hh = 0.1, 0.2
        pts = [[0, 0, 0], [0, 0, hh], [0, 0, -hh], [0, 0, 2 * hh], [0, 0, 0.5 * hh], [r, 0, 0], [0, -r, 0],
               [r, 0, hh], [0, r, -hh], [2 * r, 0, 2 * hh], [r / 2, 0, 0], [r * 0.7071, r * 0.7071, hh],
               [0.0, 0.0, 0.1], [-0.0, 0.0, 0.0], [0.1, 0.0, 0.1], [1e-30, 0, 0]]
        return np.array(pts, float), [np.array([r, hh])]
    if name == "capsule":
        r, L = 0.1, 0.2
        pts = [[0, 0, 0], [0, 0, L], [0, 0, -L], [0, 0, L + r], [r, 0, 0], [r, 0, L], [0, 0, 3 * L],
               [0.05, 0, 0.1], [-0.0, 0.0, 0.0], [1e-30, 0, 0]]
        return np.array(pts, float), [np.array([r, L])]
    r = 0.1
    pts = [[0, 0, 0], [r, 0, 0], [0, 0, -r], [2 * r, 0, 0], [1e-30, 0, 0], [-0.0, 0, 0]]
    return np.array(pts, float), [np.array([r])]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("name", list(PRIMS))
def test_no_nan_at_centre_faces_edges_corners_and_axes(name, dtype):
    f, fg, n_size = PRIMS[name]
    pts, (size,) = _special_points(name)
    # every special point with the real sizes and with degenerate zero sizes (padding slots)
    pts = np.concatenate([pts, pts])
    sizes = np.concatenate([np.tile(size, (len(pts) // 2, 1)), np.zeros((len(pts) // 2, n_size))])
    p = jnp.asarray(pts, dtype)
    args = [jnp.asarray(sizes[:, i], dtype) for i in range(n_size)]

    @jax.jit
    def run(p, *args):
        value_and_dirs = fg(p[:, 0], p[:, 1], p[:, 2], *args)
        val = lambda q, *a: f(q[0], q[1], q[2], *a)  # noqa: E731
        grads = jax.vmap(jax.grad(val, argnums=tuple(range(1 + n_size))))(p, *args)
        return value_and_dirs, grads

    (d, gx, gy, gz), jg = run(p, *args)
    g = np.stack([gx, gy, gz], -1)
    assert np.all(np.isfinite(d)) and np.all(np.isfinite(g)), name
    np.testing.assert_allclose(np.linalg.norm(g, axis=-1), 1.0, atol=1e-6, err_msg=name)
    # jax.grad of the plain value, w.r.t. the point and the sizes, is finite everywhere
    for leaf in jg:
        assert np.all(np.isfinite(np.asarray(leaf))), name
    # and agrees with the analytic direction wherever the SDF is differentiable: off the ties
    # (the medial axis inside) the two must match; check the unambiguous outside points
    out = np.asarray(d) > 1e-3
    np.testing.assert_allclose(np.asarray(jg[0])[out], g[out], atol=1e-5)


def test_vector_forms_and_world_frame_directions():
    rng = np.random.default_rng(7)
    pose = _random_pose(rng)
    world = World.from_obstacles({"cuboid": {"b": {"dims": [0.2, 0.4, 0.6], "pose": pose}}}, capacity=CAP,
                                 dtype=jnp.float64)
    pts = jnp.asarray(rng.uniform(-1.5, 1.5, (300, 3)))
    d, g = _sdf_and_grad_world(world, pts)
    np.testing.assert_allclose(d, _sdf_world(world, pts), atol=1e-14)
    eps = 1e-6  # world-frame finite differences (checks the local -> world rotation of directions)
    fd = np.stack([(_sdf_world(world, pts + eps * e)[:, 0] - _sdf_world(world, pts - eps * e)[:, 0]) / (2 * eps)
                   for e in np.eye(3)], -1)
    np.testing.assert_allclose(g[:, 0], fd, atol=1e-6)
    R = Rotation.from_quat([pose[4], pose[5], pose[6], pose[3]]).as_matrix()
    local = (np.asarray(pts) - pose[:3]) @ R
    np.testing.assert_allclose(d[:, 0], jax.jit(sdf.box_distance)(jnp.asarray(local), jnp.array([0.1, 0.2, 0.3])),
                               atol=1e-12)
    # walking along the direction by the distance lands on the surface (outside points)
    out = np.asarray(d[:, 0]) > 0
    proj = np.asarray(pts)[out] - np.asarray(d[:, 0])[out, None] * np.asarray(g[:, 0])[out]
    proj = np.concatenate([proj, np.zeros((300 - len(proj), 3))])  # keep the compiled shape
    np.testing.assert_allclose(_sdf_world(world, jnp.asarray(proj))[: out.sum(), 0], 0.0, atol=1e-10)

    @jax.jit
    def vector_forms(p):  # FULL height / segment length in, half lengths in the component form
        return (sdf.cylinder_distance(p, 0.1, 0.4) - sdf.cylinder_sdf(p[:, 0], p[:, 1], p[:, 2], 0.1, 0.2),
                sdf.capsule_distance(p, 0.1, 0.4) - sdf.capsule_sdf(p[:, 0], p[:, 1], p[:, 2], 0.1, 0.2),
                sdf.sphere_distance_and_direction(p, 0.1)[1] - jnp.stack(sdf.sphere_sdf_and_grad(*p.T, 0.1)[1:], -1))

    for diff in vector_forms(pts):
        np.testing.assert_allclose(diff, 0.0, atol=1e-14)


# ---- kernel-safe form ----

_ELEMENTWISE = {"add", "sub", "mul", "div", "neg", "sqrt", "abs", "max", "min", "select_n", "ge", "gt", "le", "lt",
                "eq", "ne", "and", "or", "not", "convert_element_type", "broadcast_in_dim", "clamp", "square",
                "integer_pow", "copy", "copy_p"}


def _primitives(jaxpr):
    """Primitive names in a jaxpr, looking through nested jit calls (jnp.where is one)."""
    out = set()
    for e in jaxpr.eqns:
        subs = [v for v in e.params.values() if hasattr(v, "jaxpr") or hasattr(v, "eqns")]
        if e.primitive.name in ("jit", "pjit") and subs:
            for sub in subs:
                out |= _primitives(getattr(sub, "jaxpr", sub))
        else:
            out.add(e.primitive.name)
    return out


@pytest.mark.parametrize("name", list(PRIMS))
def test_component_functions_use_only_elementwise_ops(name):
    f, fg, n_size = PRIMS[name]
    x = jnp.ones(8, jnp.float32)
    for fn in (f, fg):
        prims = _primitives(jax.make_jaxpr(fn)(*([x] * (3 + n_size))).jaxpr)
        assert prims <= _ELEMENTWISE, f"{name}: non-elementwise primitives {prims - _ELEMENTWISE}"


def test_component_functions_run_inside_a_pallas_kernel():
    from jax.experimental import pallas as pl

    rng = np.random.default_rng(8)
    n = 64
    p = rng.uniform(-0.4, 0.4, (3, n)).astype(np.float32)
    s = rng.uniform(0.05, 0.3, (3, n)).astype(np.float32)
    p[:, :4] = 0.0  # centre / axis points

    def kernel(px_ref, py_ref, pz_ref, a_ref, b_ref, c_ref, out_ref):
        px, py, pz, a, b, c = px_ref[...], py_ref[...], pz_ref[...], a_ref[...], b_ref[...], c_ref[...]
        rows = [sdf.box_sdf_and_grad(px, py, pz, a, b, c), sdf.cylinder_sdf_and_grad(px, py, pz, a, b),
                sdf.capsule_sdf_and_grad(px, py, pz, a, b), sdf.sphere_sdf_and_grad(px, py, pz, a)]
        for k, row in enumerate(rows):
            for m, v in enumerate(row):
                out_ref[4 * k + m, :] = v

    out = pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((16, n), jnp.float32), interpret=True)(
        *[jnp.asarray(v) for v in (*p, *s)])
    ref = [sdf.box_sdf_and_grad(*p, *s), sdf.cylinder_sdf_and_grad(*p, s[0], s[1]),
           sdf.capsule_sdf_and_grad(*p, s[0], s[1]), sdf.sphere_sdf_and_grad(*p, s[0])]
    np.testing.assert_allclose(out, np.concatenate([np.stack(r) for r in ref]), atol=1e-6)
    assert np.all(np.isfinite(out))
