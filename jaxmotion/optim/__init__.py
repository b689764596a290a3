"""Batched optimizers written for one problem and lifted with `jax.vmap`: L-BFGS with a parallel
noisy line search, projected gradient descent with the same line search, and a particle (MPPI)
optimizer. All are pure `init` / `step` functions over pytree states plus a `*_minimize` driver
that runs the whole loop inside `lax.while_loop` / `lax.fori_loop`."""

from jaxmotion.optim.gradient_descent import (GradientDescentConfig, GradientDescentState,
                                              gradient_descent_init, gradient_descent_minimize,
                                              gradient_descent_step)
from jaxmotion.optim.lbfgs import (LBFGSConfig, LBFGSState, lbfgs_direction, lbfgs_init, lbfgs_minimize,
                                   lbfgs_step)
from jaxmotion.optim.line_search import LINE_SEARCH_MODES, LineSearchResult, line_search, select_step
from jaxmotion.optim.particle import (ParticleConfig, ParticleState, particle_init, particle_minimize,
                                      particle_samples, particle_shift, particle_step, particle_update)
from jaxmotion.optim.result import (CONVERGED, MAX_ITERATIONS, NONFINITE, RUNNING, OptResult, Status)

__all__ = [
    "CONVERGED", "MAX_ITERATIONS", "NONFINITE", "RUNNING", "Status", "OptResult",
    "LINE_SEARCH_MODES", "LineSearchResult", "line_search", "select_step",
    "LBFGSConfig", "LBFGSState", "lbfgs_init", "lbfgs_step", "lbfgs_minimize", "lbfgs_direction",
    "GradientDescentConfig", "GradientDescentState", "gradient_descent_init", "gradient_descent_step",
    "gradient_descent_minimize",
    "ParticleConfig", "ParticleState", "particle_init", "particle_samples", "particle_update",
    "particle_step", "particle_shift", "particle_minimize",
]
