"""The LM IK kernel (jaxmotion_kernels/lm_ik.py, Pallas interpret mode on the CPU) against its
reference `ik.refine_pose`: iterates on random seeds and goals (Franka, the dual UR10e's two tools, a
chain with a prismatic and a mimic joint), the untweaked Triton code path, batch shapes under jit and
vmap, the implicit-differentiation VJP against finite differences of converged solves, bad input,
and IK with the LM pose phase.

Each interpret-mode kernel takes ~10-25 s of CPU to compile, so every robot / iteration count is
compiled once, in a module-scoped fixture."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_kinematics import MIMIC_URDF

import jaxmotion as jm
from jaxmotion.planning.ik import _pose_residual
from jaxmotion_kernels import kinematics as FK
from jaxmotion_kernels import lm_ik as LM

B = 37  # two 32-seed programs, the second one masked


def _problems(robot, n, seed):
    """Random reachable goals (FK of random configurations) and random seeds, (n, nt, 7), (n, dof)."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    q = jax.random.uniform(k1, (n, robot.dof), minval=robot.lower, maxval=robot.upper)
    goals = jax.vmap(lambda x: jm.forward_kinematics(robot, x).tool_poses)(q)
    q0 = jax.random.uniform(k2, (n, robot.dof), minval=robot.lower, maxval=robot.upper)
    return q, goals, q0


def _residual_norm(robot, q, goals):
    return np.asarray(jax.vmap(lambda x, g: jnp.sum(_pose_residual(robot, x, g) ** 2))(q, goals))


@pytest.fixture(scope="module")
def franka():
    return jm.load_robot("franka_panda")


@pytest.fixture(scope="module")
def mimic(tmp_path_factory):
    p = tmp_path_factory.mktemp("urdf") / "mimic.urdf"
    p.write_text(MIMIC_URDF)
    return jm.Robot.from_urdf(p, tool_frames=["tip"])  # j1, j2 (prismatic), j4; j3 mimics j1


_FNS = {}


def _fns(robot, iterations: int):
    """Jitted (kernel, reference), one compile per robot and iteration count for the module."""
    key = (robot.name, robot.dof, iterations)
    if key not in _FNS:
        _FNS[key] = (jax.jit(lambda q, g: LM.pose_lm(robot, q, g, iterations, impl="kernel")),
                     jax.jit(lambda q, g: LM.pose_lm_reference(robot, q, g, iterations)))
    return _FNS[key]


@pytest.mark.parametrize("name,iterations", [("franka_panda", 3), ("dual_ur10e", 4), ("mimic", 4)])
def test_kernel_matches_reference(name, iterations, franka, mimic):
    robot = {"franka_panda": franka, "mimic": mimic}.get(name) or jm.load_robot(name)
    _, goals, q0 = _problems(robot, B, seed=iterations)
    kernel, ref = _fns(robot, iterations)
    got, want = np.asarray(kernel(q0, goals)), np.asarray(ref(q0, goals))
    assert got.shape == (B, robot.dof)
    assert np.all(got >= np.asarray(robot.lower) - 1e-6) and np.all(got <= np.asarray(robot.upper) + 1e-6)
    # a few steps from the same seed: the same iterates up to rounding (over many steps from far off the
    # iterates are chaotic; test_batch_shapes_vmap_and_convergence and the IK test check convergence)
    np.testing.assert_allclose(got, want, atol=2e-4)
    # the kernel's iterate is never worse than its seed (it keeps the best)
    assert np.all(_residual_norm(robot, got, goals) <= _residual_norm(robot, np.asarray(q0), goals) + 1e-6)


def test_triton_code_path_in_interpret_mode(mimic, monkeypatch):
    """The exact Triton code path (masked stores, scalar leaf loads, no fences) on the small robot."""
    monkeypatch.setattr(FK, "_INTERPRET_TWEAKS", False)
    _, goals, q0 = _problems(mimic, B, seed=1)
    got = jax.jit(lambda q, g: LM.pose_lm(mimic, q, g, 3, impl="kernel"))(q0, goals)
    want = LM.pose_lm_reference(mimic, q0, goals, 3)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-4)


def test_batch_shapes_vmap_and_convergence(franka):
    """(P, N) seeds under jit and vmap: the kernel's batching rule; from seeds 0.05 rad off a solution
    40 steps reach float32 precision."""
    q, goals, _ = _problems(franka, 6, seed=5)
    rng = np.random.default_rng(0)
    seeds = jnp.clip(q[:, None] + 0.05 * rng.standard_normal((6, 4, franka.dof)), franka.lower, franka.upper)
    g = jnp.broadcast_to(goals[:, None], (6, 4) + goals.shape[1:])
    kernel = jax.jit(lambda q, g: LM.pose_lm(franka, q, g, 40, impl="kernel"))
    out = jax.vmap(kernel)(seeds, g)
    assert out.shape == (6, 4, franka.dof)
    direct = LM.pose_lm(franka, seeds, g, 40, impl="kernel")
    # a 7-dof arm's solutions form a manifold: rounding moves the converged point along it (by mm), so
    # both are held to the residual
    for res in (out, direct):
        e = _residual_norm(franka, res.reshape(-1, franka.dof), g.reshape((-1,) + g.shape[2:]))
        assert np.all(e < 1e-9)
    np.testing.assert_allclose(np.asarray(out), np.asarray(direct), atol=0.02)


ref_leaf = jax.jit(lambda r, q, g: LM.pose_lm_reference(r, q, g, 40))


def test_implicit_vjp_matches_finite_differences(franka):
    """d(w . q*)/d goal by the implicit VJP against central differences of converged solves. The
    arm is redundant, so q* moves with the goal by the least-norm response (J^+): the differenced
    solves start at the unperturbed solution (away from the limits), where LM's steps are that
    response up to second order; from a seed farther off, drift along the self-motion manifold
    during the iterations adds to it."""
    q = jnp.asarray([[0.3, -0.4, 0.2, -2.0, 0.1, 1.8, 0.5], [-0.5, 0.3, -0.3, -1.5, 0.4, 2.2, -0.3]], jnp.float32)
    goals = jax.vmap(lambda x: jm.forward_kinematics(franka, x).tool_poses)(q)
    seeds = q
    w = jnp.asarray(np.random.default_rng(1).standard_normal((2, franka.dof)), jnp.float32)
    kernel = jax.jit(lambda q, g: LM.pose_lm(franka, q, g, 40, impl="kernel"))
    ref = lambda q, g: ref_leaf(franka, q, g)  # noqa: E731
    loss = lambda g: jnp.sum(w * kernel(seeds, g))  # noqa: E731
    grad = np.asarray(jax.grad(loss)(goals))
    eps = 3e-3  # at 1e-3 float32 rounding moves the solves along the self-motion manifold by ~1e-4 rad
    for b in range(2):
        for c in range(3):  # the position components (the quaternion is normalised: 4 dof for 3)
            d = jnp.zeros_like(goals).at[b, 0, c].set(eps)
            fd = (float(jnp.sum(w * ref(seeds, goals + d))) - float(jnp.sum(w * ref(seeds, goals - d)))) / (2 * eps)
            assert grad[b, 0, c] == pytest.approx(fd, rel=0.02, abs=0.03)
    # the seeds get no cotangent
    assert float(jnp.abs(jax.grad(lambda s: jnp.sum(w * kernel(s, goals)))(seeds)).max()) == 0.0
    # a robot leaf (the elbow joint's origin height) gets one: the tool moves with it
    g_robot = jax.jit(jax.grad(lambda r: jnp.sum(w * LM.pose_lm(r, seeds, goals, 40, impl="kernel"))))(franka)
    bump = lambda h: franka.replace(joint_origin_pos=franka.joint_origin_pos.at[4, 1].add(h))  # noqa: E731
    fd = (float(jnp.sum(w * ref_leaf(bump(eps), seeds, goals))) -
          float(jnp.sum(w * ref_leaf(bump(-eps), seeds, goals)))) / (2 * eps)
    assert float(g_robot.joint_origin_pos[4, 1]) == pytest.approx(fd, rel=0.02, abs=0.03)


def test_bad_input(franka):
    _, goals, q0 = _problems(franka, 3, seed=2)
    with pytest.raises(ValueError, match="goals must have shape"):
        LM.pose_lm(franka, q0, goals[:2], 3, impl="kernel")
    with pytest.raises(ValueError, match="q must have shape"):
        LM.pose_lm(franka, q0[:, :6], goals, 3, impl="kernel")
    kernel, _ = _fns(franka, 3)
    bad = goals.at[0, 0, 0].set(jnp.nan)
    out = np.asarray(kernel(q0, bad))  # a NaN goal: no step is taken, the seed comes back
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out[0], np.asarray(q0[0]), atol=1e-6)


def test_ik_with_lm_pose_phase(franka):
    """solve_ik with IKConfig(lm_iterations, lm_impl="kernel") (interpret mode) reaches the goals."""
    q, goals, _ = _problems(franka, 4, seed=9)
    tool = goals[:, 0]
    res = jm.solve_ik(franka, tool, None, jm.IKConfig(num_seeds=8, lm_iterations=40, lm_impl="kernel"))
    assert bool(jnp.all(res.success))
    assert float(jnp.max(res.position_error)) < 1e-4  # (the reference path: tests/test_ik.py, the default)
    with pytest.raises(ValueError, match="lm_iterations"):
        jm.IKConfig(lm_iterations=-1)


def test_kernels_package_imports_first():
    """`import jaxmotion_kernels` before jaxmotion (it imports jaxmotion, whose IK uses pose_lm)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", "import jaxmotion_kernels as k; print(k.pose_lm.__name__)"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "pose_lm", out.stderr[-2000:]
