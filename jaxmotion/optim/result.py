"""What every optimizer returns: the best point found, its cost, and a small-int status code.

Status codes are plain Python ints (usable inside traced code as constants and in `==` tests on
the int32 `status` leaves of states and results). A batched result carries one code per problem.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxmotion._pytree import pytree_dataclass


class Status:
    """Optimizer status codes (int32 in states and results).

    RUNNING: still iterating (only seen in states, never in a finished result).
    CONVERGED: a gradient or cost-change tolerance was met.
    MAX_ITERATIONS: the iteration budget ran out first (for the particle optimizer, which always
        runs its budget, this is the normal finish when a finite cost was seen).
    NONFINITE: no finite cost could be reached from the current point (the start was NaN/inf, or
        every trial of a steepest-descent line search was); the result holds the best finite point
        seen, or the start if there was none.
    """

    RUNNING = 0
    CONVERGED = 1
    MAX_ITERATIONS = 2
    NONFINITE = 3

    NAMES = {0: "RUNNING", 1: "CONVERGED", 2: "MAX_ITERATIONS", 3: "NONFINITE"}

    @classmethod
    def name(cls, code) -> str:
        """Human-readable name of one concrete status code."""
        return cls.NAMES.get(int(code), f"UNKNOWN({int(code)})")


RUNNING = Status.RUNNING
CONVERGED = Status.CONVERGED
MAX_ITERATIONS = Status.MAX_ITERATIONS
NONFINITE = Status.NONFINITE


@pytree_dataclass
class OptResult:
    """Result of one minimization (leading batch axes when vmapped).

    Attributes:
        x: best point found, the shape of the start point.
        value: cost at `x` (`inf` if no finite cost was ever seen).
        iterations: int32, iterations taken (frozen once a problem stops).
        converged: bool, `status == CONVERGED`.
        status: int32 `Status` code.
    """

    x: jax.Array
    value: jax.Array
    iterations: jax.Array
    converged: jax.Array
    status: jax.Array


def finish_status(status: jax.Array) -> jax.Array:
    """A state's status at the end of a run: still RUNNING means the budget ran out."""
    return jnp.where(status == RUNNING, jnp.int32(MAX_ITERATIONS), status).astype(jnp.int32)


def make_result(best_x, best_value, iterations, status) -> OptResult:
    status = finish_status(status)
    return OptResult(x=best_x, value=best_value, iterations=jnp.asarray(iterations, jnp.int32),
                     converged=status == CONVERGED, status=status)
