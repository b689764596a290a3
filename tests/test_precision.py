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
# small sizes: the program's structure, not its result, is under test
CFG = jm.PlanConfig(ik=jm.IKConfig(num_seeds=4, lbfgs=jm.LBFGSConfig(max_iterations=3, history=3)),
                    trajopt=jm.TrajOptConfig(horizon=12, lbfgs=jm.LBFGSConfig(max_iterations=3, history=3)),
                    max_attempts=1, num_goal_seeds=1, graph_seeds_after=0,
                    graph=GraphPlannerConfig(rounds=2, samples=16, k=4, max_waypoints=8, shortcut_iters=1,
                                             shortcut_candidates=4, post_budget=512, check_chunk=512))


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


def test_planning_program_has_no_default_precision_dot(monkeypatch):
    """The whole motion-generation program (IK with a world, graph-planner seeds, trajopt, retiming),
    traced with the dense FK layout (the one with dots; the linkwise layout has none in FK)."""
    assert "dense" in LAYOUTS
    monkeypatch.setenv("JAXMOTION_FK_LAYOUT", "dense")
    robot = jm.load_robot("franka_panda")
    world = load_scene("franka_table", capacity=CAP)
    goal = jnp.array([[0.45, 0.2, 0.4, 0.0, 1.0, 0.0, 0.0]])
    dots, loose = _loose_dots(lambda s, g: jm.plan_batch(robot, world, s, g, CFG), robot.retract[None], goal)
    assert dots, "the dense FK layout should contain dots (else this test checks nothing)"
    assert not loose, f"{len(loose)} of {len(dots)} float32 dots at a precision other than HIGHEST: {loose[:3]}"


def test_checker_sees_a_default_precision_dot():
    """The walker finds a default-precision dot nested in jit and a while loop."""
    def f(a):
        return jax.jit(lambda a: jax.lax.fori_loop(0, 2, lambda i, x: x @ x, a))(a)
    dots, loose = _loose_dots(f, jnp.eye(3))
    assert len(dots) == 1 and len(loose) == 1
