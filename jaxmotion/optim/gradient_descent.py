"""Projected gradient descent with the same parallel noisy line search (the seed's ablation).

Direction `d = -learning_rate * projected_gradient`, optionally clamped, then the line search of
`line_search.py` over the same scale set; best-so-far, per-problem termination and the two loop
drivers are the ones L-BFGS uses (`descent.py`). It differs from L-BFGS only in the direction, so
comparing the two isolates the value of the curvature history.
"""

from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp

from jaxmotion._pytree import pytree_dataclass, static_field
from jaxmotion.optim import descent
from jaxmotion.optim.line_search import (as_float_array, check_bounds, clamp_direction, evaluate,
                                         line_search, project, projected_gradient,
                                         resolve_value_and_grad)
from jaxmotion.optim.result import CONVERGED


@pytree_dataclass
class GradientDescentConfig:
    """Gradient-descent settings; fields as in `LBFGSConfig` plus `learning_rate`, the step at
    magnitude 1 per unit of gradient (a pytree leaf: tunable without recompiling)."""

    max_iterations: int = static_field(default=100)
    line_search_scales: tuple = static_field(default=(0.01, 0.3, 0.7, 1.0))
    line_search: str = static_field(default="armijo")
    fixed_iterations: bool = static_field(default=False)
    trial_gradients: Optional[bool] = static_field(default=None)
    c1: float = 1e-4
    c2: float = 0.9
    gradient_tol: float = 1e-5
    cost_delta_tol: float = 2.2e-9
    step_clamp: Optional[float] = None
    learning_rate: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "line_search_scales", descent.as_scale_tuple(self.line_search_scales))
        descent.validate_descent_config(self)


@pytree_dataclass
class GradientDescentState:
    """x, value, grad: current point, cost, gradient; best_x / best_value: best finite point
    seen; iteration, status: int32 counters (see `LBFGSState`)."""

    x: jax.Array
    value: jax.Array
    grad: jax.Array
    best_x: jax.Array
    best_value: jax.Array
    iteration: jax.Array
    status: jax.Array

    @property
    def converged(self) -> jax.Array:
        return self.status == CONVERGED


def gradient_descent_init(x0, fun: Optional[Callable] = None, *args,
                          config: GradientDescentConfig = GradientDescentConfig(), lower=None, upper=None,
                          value_and_grad_fn: Optional[Callable] = None) -> GradientDescentState:
    """Start state at `x0` clipped into the bounds (arguments as in `lbfgs_init`)."""
    vg = resolve_value_and_grad(fun, value_and_grad_fn)
    x = as_float_array(x0)
    lower, upper = check_bounds(x, lower, upper)
    x = project(x, lower, upper)
    value, grad = evaluate(vg, x, args)
    return GradientDescentState(x=x, value=value, grad=grad,
                                **descent.initial_fields(x, value, grad, config, lower, upper))


def gradient_descent_step(state: GradientDescentState, fun: Optional[Callable] = None, *args,
                          config: GradientDescentConfig = GradientDescentConfig(), lower=None, upper=None,
                          value_and_grad_fn: Optional[Callable] = None) -> GradientDescentState:
    """One projected gradient step with the parallel line search; finished states are unchanged."""
    vg = resolve_value_and_grad(fun, value_and_grad_fn)
    x = state.x
    lower, upper = check_bounds(x, lower, upper)
    direction = -jnp.asarray(config.learning_rate, x.dtype) * projected_gradient(x, state.grad, lower, upper)
    direction = clamp_direction(direction, config.step_clamp)
    ls = line_search(vg, x, state.value, state.grad, direction, args,
                     scales=config.line_search_scales, mode=config.line_search,
                     c1=jnp.asarray(config.c1, x.dtype), c2=jnp.asarray(config.c2, x.dtype),
                     lower=lower, upper=upper, trial_gradients=descent.trial_gradients(config),
                     value_fn=fun)
    # the same point and gradient would give the same trials again: no finite trial ends the run
    fields = descent.step_fields(state, ls, config, give_up=jnp.bool_(True))
    return descent.freeze_finished(state, state.replace(**fields))


def gradient_descent_minimize(fun: Optional[Callable], x0, *args,
                              config: GradientDescentConfig = GradientDescentConfig(), lower=None,
                              upper=None, value_and_grad_fn: Optional[Callable] = None,
                              return_state: bool = False):
    """Minimize `fun(x, *args)` by projected gradient descent; returns an `OptResult` (and the
    final state with `return_state`). Batch with vmap as for `lbfgs_minimize`."""
    state = gradient_descent_init(x0, fun, *args, config=config, lower=lower, upper=upper,
                                  value_and_grad_fn=value_and_grad_fn)
    step = lambda s: gradient_descent_step(s, fun, *args, config=config, lower=lower,  # noqa: E731
                                           upper=upper, value_and_grad_fn=value_and_grad_fn)
    state, result = descent.run(state, step, config)
    return (result, state) if return_state else result
