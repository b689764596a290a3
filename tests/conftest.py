import os

# Tests run on the CPU (CI has no GPU); kernels run in interpret mode there.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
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
