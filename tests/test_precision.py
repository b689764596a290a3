"""Every float32 dot in the planning programs asks for full float32 precision.

JAX's default precision lets a GPU compute float32 dots in TF32 (~1e-3 relative error: a millimetre
over a metre-long arm). The CPU ignores the setting, so a CPU test cannot see the error itself; it
checks instead that no dot in the traced programs is left at the default."""

import jax
import jax.numpy as jnp
from jax.extend import core as jex_core

import jaxmotion as jm
from jaxmotion.planning.graph_core import GraphPlannerConfig
from jaxmotion.robot.kinematics import LAYOUTS
from jaxmotion.world import load_scene

HIGHEST = jax.lax.Precision.HIGHEST
CAP = jm.WorldCapacity(cuboids=8, cylinders=4, capsules=2, spheres=2)
# small sizes: the programs' structure, not their results, is under test
IK_CFG = jm.IKConfig(num_seeds=4, lbfgs=jm.LBFGSConfig(max_iterations=3, history=3))
TRAJ_CFG = jm.TrajOptConfig(horizon=12, lbfgs=jm.LBFGSConfig(max_iterations=3, history=3))
GRAPH_CFG = GraphPlannerConfig(rounds=2, samples=16, k=4, max_waypoints=8, shortcut_iters=1, shortcut_candidates=4,
                               post_budget=512, check_chunk=512)


def _subjaxprs(value):
    if isinstance(value, jex_core.ClosedJaxpr):
        yield value.jaxpr
    elif isinstance(value, jex_core.Jaxpr):
        yield value
    elif isinstance(value, (tuple, list)):
        for v in value:
            yield from _subjaxprs(v)


def _dots(jaxpr):
    """(precision, operand dtypes) of every dot_general, recursively through sub-programs."""
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            yield eqn.params["precision"], tuple(v.aval.dtype for v in eqn.invars)
        for value in eqn.params.values():
            for sub in _subjaxprs(value):
                yield from _dots(sub)


def _loose_dots(fn, *args):
    dots = list(_dots(jax.make_jaxpr(fn)(*args).jaxpr))
    loose = [(p, d) for p, d in dots
             if any(x == jnp.float32 for x in d) and not (isinstance(p, tuple) and all(q == HIGHEST for q in p))]
    return dots, loose


def test_planning_programs_have_no_default_precision_dot(monkeypatch):
    """The stages motion generation chains: collision-free IK, trajectory optimisation with its
    retiming and final checks, and the geometric planner, traced with the dense FK layout (the one
    with dots; the linkwise layout has none in FK). Tracing the whole `plan` program instead would
    check the same functions at 3x the test time."""
    assert "dense" in LAYOUTS
    monkeypatch.setenv("JAXMOTION_FK_LAYOUT", "dense")
    robot = jm.load_robot("franka_panda")
    world = load_scene("franka_table", capacity=CAP)
    start = robot.retract
    goal = jnp.array([[0.45, 0.2, 0.4, 0.0, 1.0, 0.0, 0.0]])
    key = jax.random.PRNGKey(0)
    seeds = jnp.broadcast_to(start, (2, TRAJ_CFG.horizon, robot.dof))
    programs = {
        "solve_ik": (lambda g: jm.solve_ik(robot, g, world, IK_CFG, key), goal),
        "optimize_trajectory": (lambda s: jm.optimize_trajectory(robot, world, start, s, goal[:, None], start + 0.1,
                                                                 key, TRAJ_CFG, False), seeds),
        "plan_path": (lambda q: jm.plan_path(robot, world, start, q, GRAPH_CFG, key), (start + 0.3)[None]),
    }
    for name, (fn, arg) in programs.items():
        dots, loose = _loose_dots(fn, arg)
        assert not loose, f"{name}: {len(loose)} of {len(dots)} float32 dots not at HIGHEST: {loose[:3]}"
        if name != "plan_path":
            assert dots, f"{name}: the dense FK layout should put dots here (else this test checks nothing)"


def test_checker_sees_a_default_precision_dot():
    """The walker finds a default-precision dot nested in jit and a while loop."""
    def f(a):
        return jax.jit(lambda a: jax.lax.fori_loop(0, 2, lambda i, x: x @ x, a))(a)
    dots, loose = _loose_dots(f, jnp.eye(3))
    assert len(dots) == 1 and len(loose) == 1
