"""The fused FK kernel (jaxmotion_kernels/kinematics.py, Pallas interpret mode on the CPU) against
the plain-jnp FK: frames, spheres, gradients (vs the reference's and vs float64 finite
differences), the "kernel" FK layout, batch shapes, jit / vmap, robot-leaf gradients.

Each interpret-mode kernel program takes seconds to compile (~20 s for the Franka's forward +
backward), so every robot / batch combination is compiled once, in a module-scoped fixture."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_kinematics import MIMIC_URDF, _random_q

import jaxmotion as jm
from jaxmotion._pytree import StaticArray
from jaxmotion.robot import kinematics as kin
from jaxmotion.validate import numpy_link_frames
from jaxmotion_kernels import kinematics as K

B = 37  # not a multiple of the 32-configuration block: two programs, the second one masked
# An interpret-mode kernel is a long straight-line XLA program; LLVM's default optimisation of it
# was 2/3 of its compile (the Franka's forward + backward: 21 s -> 7 s of CPU at level 0).
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def _weights(shapes, seed):
    rng = np.random.default_rng(seed)
    return [jnp.asarray(rng.normal(size=s.shape), s.dtype) for s in shapes]


def _values_and_grad(fk, robot, links, w):
    """q -> (fk outputs, d/dq of sum_k <w_k, output_k>) for `fk(robot, q, links)`."""

    def loss(q):
        out = [o for o in fk(robot, q, links) if o is not None]
        return sum(jnp.sum(o * wk) for o, wk in zip(out, w)), out

    def run(q):
        (_, out), g = jax.value_and_grad(loss, has_aux=True)(q)
        return out, g

    return run


def _kernel(robot, q, links, **kw):
    return K.frames_and_spheres(robot, q, links, True, impl="kernel", **kw)


def _reference(robot, q, links):
    return K.frames_and_spheres_reference(robot, q, links, True)


def _assert_close(got, want, atol, what):
    for k, (a, b) in enumerate(zip(got, want)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=atol, rtol=0,
                                   err_msg=f"{what}: output {k}")


# ----------------------------------------------------------------------------- Franka, dual arm
# Against jaxmotion.validate's independent float64 numpy FK and its central differences (no
# reference program to compile for the two large robots; the small robot below is checked against
# the jnp reference's gradients).


def _numpy_fk(robot, q, links):
    R, t = numpy_link_frames(robot, q)
    L = np.asarray(robot.sphere_link)
    c = np.einsum("nsij,sj->nsi", R[:, L], np.asarray(robot.sphere_centers, np.float64)) + t[:, L]
    r = np.broadcast_to(np.asarray(robot.sphere_radii, np.float64)[:, None], c.shape[:-1] + (1,))
    idx = list(range(robot.n_links)) if links is None else list(links)
    return R[:, idx], t[:, idx], np.concatenate([c, r], axis=-1)


def _numpy_grad(robot, q, links, w, eps=1e-6):
    """Central differences (float64) of sum_k <w_k, output_k> per configuration."""
    q = np.asarray(q, np.float64)
    n, d = q.shape
    E = eps * np.eye(d)

    def f(qs):  # (n, d, d) -> (n, d)
        out = _numpy_fk(robot, qs.reshape(-1, d), links)
        return sum(np.sum(o.reshape(n, d, -1) * np.asarray(wk, np.float64).reshape(n, 1, -1), -1)
                   for o, wk in zip(out, w))

    return (f(q[:, None] + E) - f(q[:, None] - E)) / (2 * eps)


def _check_against_numpy(robot, q, links, out, g, w, what):
    want = _numpy_fk(robot, q, links)
    assert [o.shape for o in out] == [o.shape for o in want]
    _assert_close(out, want, 2e-6, f"{what} frames / spheres")
    fd = _numpy_grad(robot, q, links, w)
    np.testing.assert_allclose(np.asarray(g), fd, atol=1e-5 * np.abs(fd).max(), rtol=0,
                               err_msg=f"{what} gradient")


def test_franka_link_frames_spheres_and_gradient():
    """Every link frame + the 61 spheres, and the gradient of a random weighted sum of all of them
    (every cotangent input of the backward kernel), for 37 random configurations."""
    robot = jm.load_robot("franka_panda")
    q = jnp.asarray(_random_q(robot, B, seed=21), jnp.float32)
    w = _weights(jax.eval_shape(lambda q: _reference(robot, q, None), q), 22)
    out, g = _jit(_values_and_grad(_kernel, robot, None, w))(q)
    assert [o.shape for o in out] == [(B, 15, 3, 3), (B, 15, 3), (B, 61, 4)]
    _check_against_numpy(robot, q, None, out, g, w, "franka")


def test_dual_ur10e_tool_frames_and_spheres_through_the_kernel_layout(monkeypatch):
    """Two arms on one base (parents are not i - 1, the backward's pass branches), through the
    costs' entry point `tool_frames_and_spheres` with `JAXMOTION_FK_LAYOUT=kernel`."""
    robot = jm.load_robot("dual_ur10e")
    q = jnp.asarray(_random_q(robot, B, seed=23), jnp.float32)
    monkeypatch.setenv("JAXMOTION_FK_LAYOUT", "kernel")
    fk = lambda r, q, links: kin.tool_frames_and_spheres(r, q)  # noqa: E731
    w = _weights(jax.eval_shape(lambda q: fk(robot, q, None), q), 24)
    run = _values_and_grad(fk, robot, None, w)
    assert "jaxmotion_fk_bwd" in str(jax.make_jaxpr(run)(q))  # the layout is read at trace time
    out, g = _jit(run)(q)
    assert [o.shape for o in out] == [(B, 2, 3, 3), (B, 2, 3), (B, 40, 4)]
    _check_against_numpy(robot, q, robot.tool_links, out, g, w, "dual_ur10e")


def _sign_aligned(P, P_ref):
    """Poses (..., 7) with each quaternion's sign matched to the reference's (q and -q are one
    rotation; both sides pick w >= 0, which is ambiguous only at w ~ 0)."""
    d = np.sum(np.asarray(P)[..., 3:] * np.asarray(P_ref)[..., 3:], axis=-1, keepdims=True)
    return np.concatenate([np.asarray(P)[..., :3], np.where(d < 0, -1.0, 1.0) * np.asarray(P)[..., 3:]], -1)


def test_franka_poses_kernel_values_and_gradient(monkeypatch):
    """`forward_kinematics` in the kernel layout (the kernel writes the 15 link poses as [t, quat]
    itself, `poses_and_spheres`) against the XLA layout: poses, spheres, and the gradient of a random
    weighted sum of all of them (its backward runs through the frames kernel)."""
    robot = jm.load_robot("franka_panda")
    q = jnp.asarray(_random_q(robot, B, seed=25), jnp.float32)
    fk = lambda r, q, links: (lambda k: (k.link_poses, k.spheres))(jm.forward_kinematics(r, q))  # noqa: E731
    w = _weights(jax.eval_shape(lambda q: fk(robot, q, None), q), 26)
    out_r, g_r = _jit(_values_and_grad(fk, robot, None, w))(q)
    monkeypatch.setenv("JAXMOTION_FK_LAYOUT", "kernel")
    run = _values_and_grad(fk, robot, None, w)
    jaxpr = str(jax.make_jaxpr(run)(q))
    assert "jaxmotion_fk_bwd" in jaxpr and f"f32[{B},105]" in jaxpr  # a kernel writes the (B, 7 x 15) poses
    out_k, g_k = _jit(run)(q)
    assert [o.shape for o in out_k] == [(B, 15, 7), (B, 61, 4)]
    np.testing.assert_allclose(_sign_aligned(out_k[0], out_r[0]), np.asarray(out_r[0]), atol=2e-6, rtol=0)
    np.testing.assert_allclose(np.asarray(out_k[1]), np.asarray(out_r[1]), atol=2e-6, rtol=0)
    np.testing.assert_allclose(np.asarray(g_k), np.asarray(g_r), atol=2e-5 * np.abs(np.asarray(g_r)).max(), rtol=0)


def test_in_kernel_quaternion_matches_matrix_to_quat():
    """The kernel's entry-wise `_quat` (run here on plain arrays) against `matrix_to_quat` on random
    rotations and on rotations that select each Shepperd branch, ties between branches included
    (180 degrees about x, y, z and about diagonals), and w < 0 (the flip)."""
    from scipy.spatial.transform import Rotation

    from jaxmotion.geometry.rotation import matrix_to_quat

    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1], [1, 1, 1]], float)
    rots = [Rotation.random(200, random_state=5), Rotation.from_rotvec(np.pi * axes / np.linalg.norm(axes, axis=1)[:, None]),
            Rotation.identity(1)]
    R = jnp.asarray(np.concatenate([r.as_matrix() for r in rots]), jnp.float32)
    got = jnp.stack(K._quat([[R[:, a, b] for b in range(3)] for a in range(3)], lambda v: v), axis=-1)
    want = matrix_to_quat(R)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-7, rtol=0)
    assert np.all(np.asarray(got)[:, 0] >= 0)


# ------------------------------------------------------ a small robot: prismatic, mimic, locked


@pytest.fixture(scope="module")
def mimic_robot(tmp_path_factory):
    """The mimic / prismatic URDF of test_kinematics with spheres on four of its links: j1
    revolute, j2 prismatic, j3 mimics j1 (x -2, +0.5), j4 continuous; tools "tip" and "b"."""
    path = tmp_path_factory.mktemp("urdf") / "mimic.urdf"
    path.write_text(MIMIC_URDF)
    rng = np.random.default_rng(31)
    spheres = {link: [(rng.uniform(-0.1, 0.1, 3).tolist(), 0.02 + 0.01 * k) for k in range(n)]
               for link, n in (("base", 1), ("a", 2), ("b", 3), ("tip", 2))}
    robot = jm.Robot.from_urdf(path, tool_frames=["tip", "b"], spheres=spheres)
    assert robot.joint_names == ("j1", "j2", "j4") and robot.n_spheres == 8
    return robot


def test_mimic_prismatic_values_and_gradients(mimic_robot):
    """Every frame and sphere and the gradient against the jnp reference's (the Franka's locked
    finger joints cover a prismatic joint driven by its offset alone)."""
    robot = mimic_robot
    q = jnp.asarray(_random_q(robot, B, seed=32), jnp.float32)
    shapes = jax.eval_shape(lambda q: _reference(robot, q, None), q)
    w = _weights(shapes, 33)
    out_k, g_k = _jit(_values_and_grad(_kernel, robot, None, w))(q)
    out_r, g_r = _jit(_values_and_grad(_reference, robot, None, w))(q)
    _assert_close(out_k, out_r, 2e-6, "mimic frames / spheres")
    np.testing.assert_allclose(np.asarray(g_k), np.asarray(g_r), atol=1e-5, rtol=0)


def test_symbolic_zero_cotangents_and_single_columns(mimic_robot):
    """Only the spheres (no frame outputs) or only the frames feed the loss (the other outputs'
    cotangents are symbolic zeros, which the backward kernel does not read); single-column stores
    / loads (`chunk=1`, no joins / splits) compute what the tiles do."""
    robot = mimic_robot
    q = jnp.asarray(_random_q(robot, 9, seed=36), jnp.float32)
    tools = robot.tool_links
    ws = jnp.asarray(np.random.default_rng(37).normal(size=(robot.n_spheres, 4)), jnp.float32)
    one = K.FKKernelConfig(chunk=1)

    def spheres_only(fk):  # links=(): no frame outputs at all (`sphere_positions`)
        return jax.grad(lambda q: jnp.sum(fk(robot, q, ())[2] * ws))(q)

    def frames_only(fk):
        out = fk(robot, q, tools)
        return out, jax.grad(lambda q: jnp.sum(fk(robot, q, tools)[0][..., 0, :]))(q)

    want = _jit(lambda q: (spheres_only(_reference), frames_only(_reference)))(q)
    got_s = _jit(lambda q: spheres_only(_kernel))(q)
    got_f = _jit(lambda q: frames_only(lambda r, q, links: _kernel(r, q, links, config=one)))(q)
    np.testing.assert_allclose(np.asarray(got_s), np.asarray(want[0]), atol=1e-5)
    _assert_close(jax.tree_util.tree_leaves(got_f), jax.tree_util.tree_leaves(want[1]), 1e-5,
                  "chunk=1 values and frames-only gradient")


def test_triton_code_path_in_interpret_mode(mimic_robot, monkeypatch):
    """Without interpret mode's compile tweaks the kernels run the code Triton compiles (masked
    stores, stack / unstack joins, scalar leaf loads, no fences); same values and gradient."""
    monkeypatch.setattr(K, "_INTERPRET_TWEAKS", False)
    robot = mimic_robot
    q = jnp.asarray(_random_q(robot, B, seed=40), jnp.float32)
    w = _weights(jax.eval_shape(lambda q: _reference(robot, q, None), q), 41)
    run = _values_and_grad(_kernel, robot, None, w)
    assert "cond" not in str(jax.make_jaxpr(run)(q))
    out_k, g_k = _jit(run)(q)
    out_r, g_r = _jit(_values_and_grad(_reference, robot, None, w))(q)
    _assert_close(out_k, out_r, 2e-6, "untweaked kernel frames / spheres")
    np.testing.assert_allclose(np.asarray(g_k), np.asarray(g_r), atol=1e-5, rtol=0)


def test_column_groups_write_what_one_program_does(mimic_robot, monkeypatch):
    """`FKKernelConfig.max_groups`: the forward kernel's second grid axis splits the output tiles
    into groups, each program running the chain only up to its group's links. Frames, poses and
    spheres equal the one-group kernel's and the reference's to float rounding, every tile belongs to one group,
    and the group count follows the grid rule."""
    robot = mimic_robot
    q = jnp.asarray(_random_q(robot, B, seed=42), jnp.float32)
    cfg = K.FKKernelConfig(max_groups=4, chunk=4)  # small tiles: the mimic robot's outputs span several
    tools = robot.tool_links

    def run(q):
        return (K.frames_and_spheres(robot, q, None, True, impl="kernel", config=cfg),
                K.poses_and_spheres(robot, q, tools, True, impl="kernel", config=cfg),
                K.frames_and_spheres(robot, q, None, True, impl="kernel", config=K.FKKernelConfig(max_groups=1)),
                K.poses_and_spheres_reference(robot, q, tools, True))

    # interpret mode's tweaks run one group (compile time): the grouped code is the untweaked path
    # (another config than cfg: traces of the kernel functions are cached by their static arguments)
    tweaked = dataclasses.replace(cfg, min_programs=512)
    assert "program_id[axis=1" not in str(jax.make_jaxpr(
        lambda q: K.frames_and_spheres(robot, q, None, True, impl="kernel", config=tweaked))(q))
    monkeypatch.setattr(K, "_INTERPRET_TWEAKS", False)  # the code Triton compiles: masked stores, joins
    jaxpr = str(jax.make_jaxpr(run)(q))
    assert "program_id[axis=1" in jaxpr  # the grouped kernel was traced
    grouped, grouped_p, one, ref_p = _jit(run)(q)
    _assert_close(grouped, one, 1e-6, "grouped frames / spheres")  # float rounding: XLA may contract differently
    _assert_close(grouped, _reference(robot, q, None), 2e-6, "grouped vs reference")
    np.testing.assert_allclose(_sign_aligned(grouped_p[0], ref_p[0]), np.asarray(ref_p[0]), atol=2e-6, rtol=0)
    np.testing.assert_allclose(np.asarray(grouped_p[1]), np.asarray(ref_p[1]), atol=2e-6, rtol=0)
    spec = K._Spec(parent=tuple(robot.parent), joint_type=tuple(robot.joint_type),
                   joint_source=tuple(robot.joint_source), sphere_link=tuple(np.asarray(robot.sphere_link).tolist()),
                   dof=robot.dof, links=tuple(range(robot.n_links)), cfg=cfg, interpret=True, tweaks=True)
    n_tiles = [len(K._chunks(n, cfg.chunk)) for n in K._output_columns(spec)]
    groups = K._group_tiles(spec, 4)
    for o, n in enumerate(n_tiles):
        owners = [g for g in range(4) for t in groups[g][o]]
        assert sorted(t for g in range(4) for t in groups[g][o]) == list(range(n)), owners
    assert cfg.groups(B, sum(n_tiles)) == 4 and cfg.groups(10**6, sum(n_tiles)) == 1
    assert K.FKKernelConfig().groups(B, sum(n_tiles)) == 1  # off by default
    assert dataclasses.replace(K.FKKernelConfig(), max_groups=8).groups(1000, 64) == 8  # 1000: 32 programs


def test_large_batches_store_large_chunk_tiles(mimic_robot, monkeypatch):
    """`FKKernelConfig.large_batch` / `large_chunk`: from `large_batch` configurations on the forward
    kernel stores `large_chunk`-column tiles (the backward kernel keeps `chunk`); the other tiles
    write the same values (here on the Triton code path, with the threshold lowered to the test batch)."""
    cfg = K.FKKernelConfig()
    assert cfg.forward(cfg.large_batch - 1) is cfg and cfg.forward(10**6).chunk == cfg.large_chunk == 16
    assert K.FKKernelConfig(chunk=16, large_chunk=16).forward(10**6).chunk == 16
    monkeypatch.setattr(K, "_INTERPRET_TWEAKS", False)
    robot = mimic_robot
    q = jnp.asarray(_random_q(robot, B, seed=44), jnp.float32)
    wide = K.FKKernelConfig(chunk=2, large_batch=B, large_chunk=8)
    narrow = K.FKKernelConfig(chunk=2, large_batch=2 * B, large_chunk=8)
    got = _jit(lambda q: [K.frames_and_spheres(robot, q, None, True, impl="kernel", config=c)
                          for c in (wide, narrow)])(q)
    _assert_close(got[0], got[1], 1e-6, "large_chunk tiles vs chunk tiles")
    _assert_close(got[0], _reference(robot, q, None), 2e-6, "large_chunk tiles vs reference")


def test_rows_store_from_sector_boundaries(mimic_robot, monkeypatch):
    """`FKKernelConfig.aligned_rows`: an output of n columns (n >= 16, not a multiple of 8) stores
    row b's tiles (b n) % 8 columns earlier, so each row's tiles start on a 32-byte sector (8 k + 4
    columns: odd rows 4 earlier; odd n: rows 0-7 columns earlier). Every column of every row is in
    exactly one tile window; the values (frames, poses, spheres) equal the unshifted kernel's and
    the reference's, with a masked last block (B = 37), two tile widths and column groups."""
    for n in (4, 12, 28, 36, 244, 105, 35, 45, 17, 22, 30):
        m = K._max_shift(n)
        for chunk in (8, 16, 32, 64):
            tiles = K._out_tiles(n, chunk, m)
            for b in range(16):
                s_b = (b * n) % 8
                assert s_b <= m and s_b & ~sum(K._shift_bits(n)) == 0  # the stages reach every shift
                cols = [st - s_b + j for st, size in tiles for j in range(size)]
                cols = [c for c in cols if 0 <= c < n]
                assert sorted(cols) == list(range(n)), (n, chunk, b)
                # flat float offset of every window start (row b of n columns starts at b n)
                assert all((b * n + st - s_b) % 8 == 0 for st, _ in tiles), (n, chunk, b)
    assert (K._max_shift(244), K._shift_bits(244)) == (4, [4])
    assert (K._max_shift(105), K._shift_bits(105)) == (7, [1, 2, 4])
    assert (K._max_shift(30), K._shift_bits(30)) == (6, [2, 4])
    monkeypatch.setattr(K, "_INTERPRET_TWEAKS", False)
    r = mimic_robot
    robot = dataclasses.replace(r, sphere_centers=r.sphere_centers[:7], sphere_radii=r.sphere_radii[:7],
                                self_collision_buffer=r.self_collision_buffer[:7],
                                sphere_link=StaticArray(np.asarray(r.sphere_link.array)[:7]))
    q = jnp.asarray(_random_q(robot, B, seed=46), jnp.float32)
    cfgs = [K.FKKernelConfig(chunk=c, aligned_rows=a) for c in (8, 32) for a in (True, False)]
    cfgs.append(K.FKKernelConfig(chunk=8, max_groups=4))  # column groups: tiles share edge columns
    spec = K._Spec(parent=tuple(robot.parent), joint_type=(), joint_source=(), sphere_link=(0,) * 7, dof=robot.dof,
                   links=tuple(range(robot.n_links)), cfg=cfgs[0], interpret=True, tweaks=False)
    # R (45) and the spheres (28) of the 5 links take shifted tiles, t (15, narrow) the plain ones;
    # as poses (35 columns) the frames shift by up to 7
    assert [(n, K._row_shift(spec, n)) for n in K._output_columns(spec)] == [(45, 7), (15, 0), (28, 4)]
    pspec = dataclasses.replace(spec, poses=True)
    assert [(n, K._row_shift(pspec, n)) for n in K._output_columns(pspec)] == [(35, 7), (28, 4)]
    assert K._row_shift(spec, 28) == 4 and K._row_shift(dataclasses.replace(spec, tweaks=True), 28) == 0
    run = lambda q: [(K.frames_and_spheres(robot, q, None, True, impl="kernel", config=c),  # noqa: E731
                      K.poses_and_spheres(robot, q, None, True, impl="kernel", config=c)) for c in cfgs]
    assert "program_id[axis=1" in str(jax.make_jaxpr(run)(q))  # the grouped kernel was traced
    got = _jit(run)(q)
    want = _reference(robot, q, None)
    want_poses = K.poses_and_spheres_reference(robot, q, None, True)
    for c, (g, gp) in zip(cfgs, got):
        _assert_close(g, want, 2e-6, f"{c} vs reference")
        _assert_close(gp, want_poses, 2e-6, f"{c} poses vs reference")
    with pytest.raises(ValueError, match="aligned_rows"):
        K.FKKernelConfig(aligned_rows=1)


# ------------------------------------------------------------------ the FK layout, shapes, vmap


@pytest.mark.parametrize("shape", [(), (1,), (3, 2)])
def test_layout_batch_shapes_jit_vmap(mimic_robot, shape, monkeypatch):
    robot = mimic_robot
    q = jnp.asarray(_random_q(robot, int(np.prod(shape)) or 1, seed=38).reshape(shape + (robot.dof,)),
                    jnp.float32)
    want = _jit(jm.forward_kinematics)(robot, q)  # dense (the CPU default)
    monkeypatch.setenv("JAXMOTION_FK_LAYOUT", "kernel")
    got = _jit(jm.forward_kinematics)(robot, q)
    assert got.spheres.shape == shape + (robot.n_spheres, 4)
    assert got.link_poses.shape == shape + (robot.n_links, 7)
    _assert_close(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), 2e-6, "layout")
    if shape == (3, 2):  # vmap over the leading axis batches the pallas_calls (fwd and bwd)
        def f(x):  # tool frames only, no spheres
            return jnp.sum(kin.tool_poses(robot, x))

        gv = _jit(jax.vmap(jax.grad(f)))(q)
        monkeypatch.delenv("JAXMOTION_FK_LAYOUT")
        gr = _jit(jax.vmap(jax.grad(f)))(q)
        np.testing.assert_allclose(np.asarray(gv), np.asarray(gr), atol=1e-5)


def test_gradients_wrt_robot_leaves(mimic_robot, monkeypatch):
    """Leaf cotangents on the kernel path come from the reference's VJP; q's from the kernel."""
    robot = mimic_robot
    q = jnp.asarray(_random_q(robot, 4, seed=39), jnp.float32)

    def f(r, q):
        k = jm.forward_kinematics(r, q)
        return jnp.sum(k.spheres * jnp.arange(4.0)) + jnp.sum(k.tool_poses[..., :3])

    leaves = ("sphere_radii", "sphere_centers", "joint_origin_pos", "joint_axis", "joint_multiplier",
              "joint_offset")
    want = _jit(jax.grad(f, argnums=(0, 1)))(robot, q)
    monkeypatch.setenv("JAXMOTION_FK_LAYOUT", "kernel")
    got = _jit(jax.grad(f, argnums=(0, 1)))(robot, q)
    for name in leaves:
        np.testing.assert_allclose(np.asarray(getattr(got[0], name)), np.asarray(getattr(want[0], name)),
                                   atol=1e-5, err_msg=name)
    np.testing.assert_allclose(np.asarray(got[1]), np.asarray(want[1]), atol=1e-5, err_msg="q")


def test_layout_registry_and_checks(mimic_robot, monkeypatch):
    assert "kernel" in kin.LAYOUTS
    monkeypatch.delenv("JAXMOTION_FK_LAYOUT", raising=False)
    assert kin.fk_layout() == kin.default_layout() == "dense"  # CPU default unchanged
    robot = mimic_robot
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        K.frames_and_spheres(robot, jnp.zeros(2), impl="kernel")
    with pytest.raises(ValueError, match="link index"):
        K.frames_and_spheres(robot, jnp.zeros(3), links=(99,), impl="kernel")
    with pytest.raises(ValueError, match="power of two"):
        K.FKKernelConfig(chunk=3)
    # empty batch: no launch
    R, t, s = K.frames_and_spheres(robot, jnp.zeros((0, 3)), impl="kernel")
    assert R.shape == (0, robot.n_links, 3, 3) and s.shape == (0, robot.n_spheres, 4)
    cfg = K.FKKernelConfig()
    assert cfg.launch(1) == (32, 1) and cfg.launch(1000) == (32, 1)
    assert cfg.launch(1_000_000) == (128, 4)


# last: the module-scoped x64 fixture keeps float64 on for the rest of the module
def test_gradients_match_float64_finite_differences(mimic_robot, x64):
    """The backward kernel against central differences of the forward kernel, in float64."""
    robot = mimic_robot
    q0 = jnp.asarray(_random_q(robot, 5, seed=34), jnp.float64)
    shapes = jax.eval_shape(lambda q: _reference(robot, q, None), q0)
    w = _weights([jax.ShapeDtypeStruct(x.shape[1:], x.dtype) for x in shapes], 35)  # per config

    def f(q):  # (n, dof) -> (n,): one weighted sum per configuration
        out = _kernel(robot, q, None)
        return sum(jnp.sum((o * wk).reshape(q.shape[0], -1), axis=1) for o, wk in zip(out, w))

    eps = 1e-6
    E = eps * jnp.eye(robot.dof, dtype=jnp.float64)
    qs = jnp.concatenate([q0[:, None] + E, q0[:, None] - E]).reshape(-1, robot.dof)
    g, fv = _jit(lambda q0, qs: (jax.grad(lambda q: jnp.sum(f(q)))(q0), f(qs)))(q0, qs)
    fv = fv.reshape(2, 5, robot.dof)
    fd = (fv[0] - fv[1]) / (2 * eps)
    assert g.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=1e-6, atol=1e-8)
