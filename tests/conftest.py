import os

# Tests run on the CPU (CI has no GPU); kernels run in interpret mode there.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite's time is mostly XLA:CPU compiling planning programs, and LLVM's optimisation passes are
# a large share of that: at level 0 a motion-generation test ran in 64 s instead of 91 s, and
# tests/test_trajectory.py in 205 s instead of 246 s (two runs side by side, 2-core CPU). Tests only:
# the library and the benchmarks keep XLA's default. A user's own level wins.
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
import jaxmotion  # noqa: E402,F401  (sets its XLA CPU flags and thread stacks before jax starts a backend)

if os.environ.get("JAXMOTION_TEST_BATCH_OPT", "1") != "0":
    # ...except the planning and IK programs of large batches, whose runs cost more than their
    # compiles: tests/test_motion_gen.py's plan_batch of 4 problems compiled in 55 s and ran in 38 s
    # (30 s warm) at level 0, in 65 s and 9 s at XLA's default level 2 set for that jit alone;
    # tests/test_ik.py's 1000-goal round trip compiled in 4 s and ran in 85 s at level 0, 8 s and 15 s
    # at level 2 (2-core CPU). A single plan with the geometric planner (GRAPH_CFG there) runs once
    # and compiled 2x longer at level 2, so smaller batches keep level 0, as do calls inside a user's
    # jit (where a nested jit cannot take compiler options)
    import jax  # noqa: E402

    from jaxmotion.planning import ik as _ik  # noqa: E402
    from jaxmotion.planning import motion_gen as _mg  # noqa: E402

    class _BatchesOptimised:
        """`lib_jit` (the library's jit of `fun`) at XLA's level 2 for concrete calls whose batch
        (leading axis of positional argument `batch_arg`) is at least `min_batch`."""

        def __init__(self, lib_jit, fun, static_argnames, batch_arg: int, min_batch: int):
            self._lib, self._batch_arg, self._min = lib_jit, batch_arg, min_batch
            self._o2 = jax.jit(fun, static_argnames=static_argnames,
                               compiler_options={"xla_backend_optimization_level": 2})

        def __call__(self, *args, **kwargs):
            traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs)))
            big = args[self._batch_arg].shape[0] >= self._min
            return (self._o2 if big and not traced else self._lib)(*args, **kwargs)

        def _cache_size(self):  # motion_gen.compile_count(): both programs' compiles
            return self._lib._cache_size() + self._o2._cache_size()

        def __getattr__(self, name):  # lower, ... (bench helpers)
            return getattr(self._lib, name)

    _mg._plan_batch_jit = _BatchesOptimised(_mg._plan_batch_jit, _mg._plan_batch, _mg._PLAN_BATCH_STATIC,
                                            batch_arg=2, min_batch=2)
    _ik._solve_shaped_jit = _BatchesOptimised(_ik._solve_shaped_jit, _ik._solve_shaped, _ik._SOLVE_SHAPED_STATIC,
                                              batch_arg=2, min_batch=256)

import pytest


def enable_x64():
    """float64 for finite-difference checks; jax>=0.10 spells it jax.enable_x64."""
    import jax

    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64 as ex  # older jax

    return ex()


@pytest.fixture(scope="module")
def x64():
    with enable_x64():
        yield


# pytest-xdist (--dist loadfile --no-loadscope-reorder, pyproject.toml) hands whole files to the two
# workers in collection order, the next file to a worker with at most two tests left. By default it
# would order files by their test count: test_motion_gen.py (10 tests, ~11 of ~31 CPU-minutes) then
# started late and ended alone (18-22 min wall). The heaviest files go first; the rest keep their order.
_HEAVY_FIRST = ("test_motion_gen.py", "test_mpc.py", "test_sharding.py", "test_mesh_collision.py",
                "test_trajectory.py", "test_pose_lm.py", "test_ik.py", "test_graph.py", "test_voxel_world.py",
                "test_kernels.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: in-file order kept

