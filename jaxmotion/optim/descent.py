"""Bookkeeping shared by the line-search descent methods (L-BFGS, gradient descent).

Both keep, per problem, the current point / cost / gradient, the best point and cost seen (over
every finite trial of every line search), an iteration counter and a status code. A step on a
problem whose status is no longer RUNNING returns it unchanged, so in a batch a converged problem
stops changing while others run on, both in the `while_loop` driver (where vmap's batched
predicate also selects per element) and in the fixed-iteration `fori_loop` driver.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax import lax

from jaxmotion.optim.line_search import (COL_PG, LINE_SEARCH_MODES, ROW_PG, LineSearchResult,
                                         check_trial_gradients, projected_gradient)
from jaxmotion.optim.result import CONVERGED, NONFINITE, RUNNING, make_result


def validate_descent_config(config) -> None:
    """Static checks shared by `LBFGSConfig` and `GradientDescentConfig` (run before tracing)."""
    if config.line_search not in LINE_SEARCH_MODES:
        raise ValueError(f"line_search must be one of {LINE_SEARCH_MODES}, got {config.line_search!r}")
    scales = config.line_search_scales
    if len(scales) == 0:
        raise ValueError("line_search_scales must not be empty")
    if any((not isinstance(a, float)) or a <= 0 for a in scales):
        raise ValueError(f"line_search_scales must be positive numbers, got {scales}")
    if any(b <= a for a, b in zip(scales, scales[1:])):
        raise ValueError(f"line_search_scales must be strictly increasing, got {scales}")
    if not isinstance(config.max_iterations, int) or config.max_iterations < 0:
        raise ValueError(f"max_iterations must be a non-negative int, got {config.max_iterations!r}")
    if config.trial_gradients is not None and not isinstance(config.trial_gradients, bool):
        raise ValueError(f"trial_gradients must be None or a bool, got {config.trial_gradients!r}")
    check_trial_gradients(config.line_search, config.trial_gradients)
    c1, c2 = config.c1, config.c2
    if isinstance(c1, (int, float)) and isinstance(c2, (int, float)) and not 0 < c1 < c2 < 1:
        raise ValueError(f"need 0 < c1 < c2 < 1, got c1={c1}, c2={c2}")


def trial_gradients(config) -> bool:
    """Whether the line search evaluates every trial's gradient: `config.trial_gradients`, or with
    None where the test needs them (the Wolfe modes) and, for Armijo, off the CPU (decided at trace
    time by `jax.default_backend()`). On a CPU flops count: values at the trials and one gradient
    (the default Armijo search) made a trajopt stage 2.8x faster. On a GPU at motion generation's
    sizes launches count: one batched value-and-grad of every trial replaces the trials' forward
    pass plus the chosen one's value-and-grad, a plan's program went from 16.2k to 13.5k launches and
    its median from 53.6 to 49.7 ms on 56 MotionBenchMaker problems (H100,
    bench/results/motion_gen_latency_trialgrad8.md)."""
    if config.trial_gradients is not None:
        return config.trial_gradients
    return config.line_search != "armijo" or jax.default_backend() != "cpu"


def as_scale_tuple(scales) -> tuple:
    try:
        return tuple(float(a) for a in scales)
    except TypeError as e:
        raise ValueError(f"line_search_scales must be a sequence of numbers, got {scales!r}") from e


def tolerance_tests(pg_sq_norm, old_value, new_value, accepted, config) -> jax.Array:
    """Converged: ||projected gradient||_2 <= gradient_tol (tested on its square, which the line
    search already computed), or an accepted (Armijo) step changed the cost by <= cost_delta_tol
    relative to max(|f_old|, |f_new|, 1) (scipy's `ftol` test)."""
    dt = pg_sq_norm.dtype
    gtol = jnp.asarray(config.gradient_tol, dt)
    grad_ok = pg_sq_norm <= gtol * gtol
    scale = jnp.maximum(jnp.maximum(jnp.abs(old_value), jnp.abs(new_value)), 1.0)
    cost_ok = accepted & (jnp.abs(old_value - new_value) <= jnp.asarray(config.cost_delta_tol, dt) * scale)
    return grad_ok | cost_ok


def initial_fields(x, value, grad, config, lower, upper) -> dict:
    """Best-so-far, counter and status for a freshly evaluated start point."""
    pg = projected_gradient(x, grad, lower, upper)
    pg_sq = jnp.sum(pg * pg)
    finite = jnp.isfinite(value) & jnp.isfinite(pg_sq)
    converged = tolerance_tests(pg_sq, value, value, jnp.bool_(False), config)
    status = jnp.where(finite, jnp.where(converged, CONVERGED, RUNNING), NONFINITE).astype(jnp.int32)
    return dict(best_x=x, best_value=jnp.where(finite, value, jnp.inf).astype(x.dtype),
                iteration=jnp.int32(0), status=status)


def step_fields(state, ls: LineSearchResult, config, *, give_up) -> dict:
    """The shared fields after one line search.

    Args:
        state: the state before the step (fields x, value, grad, best_x, best_value, iteration).
        ls: the line search outcome.
        give_up: bool, a search with no finite trial ends the run (NONFINITE) rather than being
            retried (L-BFGS retries once along steepest descent with its history cleared).
    """
    improved = ls.min_value < state.best_value
    pg_sq = ls.products[ROW_PG, COL_PG]
    converged = ls.any_finite & tolerance_tests(pg_sq, state.value, ls.value, ls.accepted, config)
    status = jnp.where(converged, CONVERGED, RUNNING)
    status = jnp.where(ls.any_finite | ~give_up, status, NONFINITE).astype(jnp.int32)
    return dict(x=ls.x, value=ls.value, grad=ls.grad,
                best_x=jnp.where(improved, ls.min_x, state.best_x),
                best_value=jnp.where(improved, ls.min_value, state.best_value),
                iteration=state.iteration + 1, status=status)


def freeze_finished(old_state, new_state):
    """`new_state` where the problem was still running, else `old_state` unchanged."""
    running = old_state.status == RUNNING
    return jax.tree_util.tree_map(lambda n, o: jnp.where(running, n, o), new_state, old_state)


def run(state, step: Callable, config):
    """Iterate `step` to the end of the run and return the finished `OptResult`.

    `config.fixed_iterations`: exactly `max_iterations` steps (a `fori_loop` with a static trip
    count: no per-iteration host sync on GPU, the seed's graph-friendly mode; finished problems are
    frozen by `step`). Otherwise a `while_loop` that stops when no problem is RUNNING.
    """
    if config.fixed_iterations:
        # unroll k: one loop trip runs k steps, so the loop-carry copies XLA inserts at the trip
        # boundary (buffers a step rewrites out of place, e.g. L-BFGS's history) happen once per k steps
        unroll = getattr(config, "unroll", 1)
        state = lax.fori_loop(0, config.max_iterations, lambda _, s: step(s), state, unroll=unroll)
    else:
        state = lax.while_loop(
            lambda s: (s.status == RUNNING) & (s.iteration < config.max_iterations), step, state)
    return state, make_result(state.best_x, state.best_value, state.iteration, state.status)
