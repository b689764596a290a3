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

