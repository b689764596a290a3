"""The LM IK kernel (jaxmotion_kernels/lm_ik.py, Pallas interpret mode on the CPU) against its
reference `ik.refine_pose`: iterates on random seeds and goals (Franka, the dual UR10e's two tools, a
chain with a prismatic and a mimic joint), the active set at a joint limit against numpy, the untweaked Triton code path, batch shapes under jit and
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


def _reduced_step(robot, x, goals, damping=1.0, floor=1e-6):
    """One LM step by hand (numpy float64 on jax's float32 Jacobian): joints at a limit whose descent
    direction points out of range leave the system; the others take the reduced Gauss-Newton step."""
    res = lambda y: _pose_residual(robot, y, goals)  # noqa: E731
    r = np.asarray(res(x), np.float64)
    J = np.asarray(jax.jacfwd(res)(x), np.float64)
    g = J.T @ r
    lo, hi, xn = np.asarray(robot.lower), np.asarray(robot.upper), np.asarray(x)
    free = ~(((xn >= hi - 1e-6) & (g < 0)) | ((xn <= lo + 1e-6) & (g > 0)))
    Jf = J * free
    A = Jf.T @ Jf + (damping * (r @ r) + floor) * np.eye(len(xn))
    dq = -np.linalg.solve(A, g * free)
    return np.clip(xn + np.clip(dq, -0.2, 0.2), lo, hi), free


def test_joints_at_a_limit_leave_the_system(franka):
    """Seeds with joint 2 at its upper limit and a goal beyond it (FK of joint 2 pushed past the limit):
    one step of the kernel and of the reference holds joint 2 and moves the rest by the reduced system's
    Gauss-Newton step, the same as numpy's; a seed whose descent points back into range keeps all joints."""
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(franka.lower), np.asarray(franka.upper)
    qg = rng.uniform(lo + 0.3, hi - 0.3, (8, 7)).astype(np.float32)
    qg[:, 1] = hi[1]
    x0 = qg + rng.normal(0, 0.05, qg.shape).astype(np.float32)
    x0[:, 1] = hi[1]
    beyond = qg.copy()
    beyond[:, 1] = hi[1] + 0.2  # FK beyond the limit: descent pushes joint 2 up, out of range
    inside = qg.copy()
    inside[:, 1] = hi[1] - 0.3  # inside: descent pulls joint 2 back into range
    kernel = jax.jit(lambda q, g: LM.pose_lm(franka, q, g, 1, step_clamp=0.2, impl="kernel"))
    ref = jax.jit(lambda q, g: LM.pose_lm_reference(franka, q, g, 1, step_clamp=0.2))
    for target, held in ((beyond, True), (inside, False)):
        goals = jax.vmap(lambda q: jm.forward_kinematics(franka, q).tool_poses)(jnp.asarray(target))
        want, free = zip(*(_reduced_step(franka, jnp.asarray(x), g) for x, g in zip(x0, goals)))
        want, free = np.stack(want), np.stack(free)
        assert np.all(free[:, 1] == (not held)) and np.all(free[:, [0, 2, 3, 4, 5, 6]])
        for fn in (kernel, ref):
            # one step returns the better of seed and step: the residual check keeps this honest
            got = np.asarray(fn(jnp.asarray(x0), goals))
            moved = _residual_norm(franka, want, goals) < _residual_norm(franka, x0, goals)
            assert moved.all()
            np.testing.assert_allclose(got, want, atol=5e-4)
            if held:
                assert np.all(got[:, 1] == np.float32(hi[1]))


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
