"""Particle-based optimizer (cuRobo's "Particle-Based Optimization", an MPPI-style update).

Each iteration draws P Gaussian particles around the mean with a per-variable (diagonal)
covariance, evaluates them in one vmapped call, and moves the distribution toward the
exponential-utility average (Williams et al., MPPI; cuRobo tech report, particle update):

    theta_i ~ N(mu_k, diag(sigma_k^2)),            i = 1..P   (clipped into the bounds)
    w_i = exp(-c_i / beta) / sum_j exp(-c_j / beta)           (temperature beta)
    mu_{k+1}      = (1 - k_mu) mu_k + k_mu sum_i w_i theta_i
    sigma_{k+1}^2 = (1 - k_sigma) sigma_k^2 + k_sigma sum_i w_i (theta_i - mu_k)^2
    sigma_{k+1}   = max(sigma_{k+1}, min_std)

The last particle is the mean itself (zero noise, as in cuRobo), so the best-so-far record and
the weights always see the current mean. Particles with a NaN/inf cost get zero weight; if none
is finite the distribution is left as it was. Sampling is keyed (`jax.random`), so a fixed key
gives the same run. Used to warm start L-BFGS (IK, trajopt) and, with `particle_shift` and a
per-step `particle_step`, as a receding-horizon MPC optimizer.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax import lax

from jaxmotion._pytree import pytree_dataclass, static_field
from jaxmotion.optim.line_search import as_float_array, check_bounds, project
from jaxmotion.optim.result import MAX_ITERATIONS, NONFINITE, OptResult


@pytree_dataclass
class ParticleConfig:
    """Particle optimizer settings (static: sizes and loop bounds; leaves: the tunable floats).

    Attributes:
        num_particles: (static) particles per iteration P (>= 2 with `include_mean`).
        iterations: (static) iterations run by `particle_minimize`.
        include_mean: (static) the last particle is the current mean.
        beta: temperature of the exponential-utility weights (smaller: greedier).
        k_mu, k_sigma: mean and variance step sizes in (0, 1].
        init_std: starting standard deviation (float or array broadcasting to x).
        min_std: floor on the standard deviation (keeps exploring; also broadcasts to x).
    """

    num_particles: int = static_field(default=64)
    iterations: int = static_field(default=25)
    include_mean: bool = static_field(default=True)
    beta: float = 1.0
    k_mu: float = 0.9
    k_sigma: float = 0.9
    init_std: float = 0.1
    min_std: float = 1e-3

    def __post_init__(self):
        if not isinstance(self.num_particles, int) or self.num_particles < 1 + int(self.include_mean):
            raise ValueError(f"num_particles must be an int >= {1 + int(self.include_mean)}, "
                             f"got {self.num_particles!r}")
        if not isinstance(self.iterations, int) or self.iterations < 0:
            raise ValueError(f"iterations must be a non-negative int, got {self.iterations!r}")
        for name in ("beta", "k_mu", "k_sigma"):
            v = getattr(self, name)
            if isinstance(v, (int, float)) and not (v > 0 and (name == "beta" or v <= 1)):
                raise ValueError(f"{name} out of range: {v}")


@pytree_dataclass
class ParticleState:
    """Sampling distribution and best-so-far for one problem (x-shaped arrays unless noted).

    Attributes:
        mean, std: the Gaussian's mean and per-variable standard deviation.
        key: PRNG key for the next iteration.
        best_x, best_value: best particle seen and its cost (inf if none was finite).
        iteration: int32 iterations taken.
    """

    mean: jax.Array
    std: jax.Array
    key: jax.Array
    best_x: jax.Array
    best_value: jax.Array
    iteration: jax.Array


def particle_init(mean0, key, *, config: ParticleConfig = ParticleConfig(), lower=None, upper=None,
                  std0=None) -> ParticleState:
    """Start distribution: mean `mean0` (clipped into the bounds), std `std0` or `config.init_std`."""
    mean = as_float_array(mean0)
    lower, upper = check_bounds(mean, lower, upper)
    mean = project(mean, lower, upper)
    std = jnp.broadcast_to(jnp.asarray(config.init_std if std0 is None else std0, mean.dtype), mean.shape)
    return ParticleState(mean=mean, std=std, key=key, best_x=mean,
                         best_value=jnp.asarray(jnp.inf, mean.dtype), iteration=jnp.int32(0))


def particle_samples(state: ParticleState, config: ParticleConfig, lower=None, upper=None):
    """The next iteration's particles (P, ...) and the advanced key."""
    key, sub = jax.random.split(state.key)
    shape = (config.num_particles,) + state.mean.shape
    noise = jax.random.normal(sub, shape, state.mean.dtype)
    if config.include_mean:
        noise = noise.at[-1].set(0.0)
    return project(state.mean[None] + state.std[None] * noise, lower, upper), key


def particle_update(state: ParticleState, samples: jax.Array, costs: jax.Array,
                    config: ParticleConfig = ParticleConfig()) -> ParticleState:
    """The distribution / best-so-far update from evaluated particles (pure; no sampling).

    Args:
        state: the state the particles were drawn from.
        samples: (P, ...) particles.
        costs: (P,) their costs (NaN/inf allowed: weight zero).
    """
    dt = state.mean.dtype
    costs = jnp.asarray(costs, dt)
    finite = jnp.isfinite(costs)
    c = jnp.where(finite, costs, jnp.inf)
    c_min = jnp.min(c)
    any_finite = jnp.isfinite(c_min)
    beta = jnp.asarray(config.beta, dt)
    logits = jnp.where(finite, -(c - jnp.where(any_finite, c_min, 0.0)) / beta, -jnp.inf)
    w = jnp.exp(logits)  # the best particle has weight exp(0) = 1 before normalising: no 0/0
    w = w / jnp.where(any_finite, jnp.sum(w), 1.0)
    wb = w.reshape((-1,) + (1,) * state.mean.ndim)
    safe = jnp.where(finite.reshape(wb.shape), samples, 0.0)
    new_mean = jnp.sum(wb * safe, axis=0)
    new_var = jnp.sum(wb * jnp.where(finite.reshape(wb.shape), (samples - state.mean[None]) ** 2, 0.0), axis=0)
    k_mu, k_sigma = jnp.asarray(config.k_mu, dt), jnp.asarray(config.k_sigma, dt)
    mean = (1 - k_mu) * state.mean + k_mu * new_mean
    var = (1 - k_sigma) * state.std ** 2 + k_sigma * new_var
    std = jnp.maximum(jnp.sqrt(var), jnp.asarray(config.min_std, dt))
    mean = jnp.where(any_finite, mean, state.mean)
    std = jnp.where(any_finite, std, state.std)
    i = jnp.argmin(c)
    improved = c[i] < state.best_value
    return state.replace(mean=mean, std=std,
                         best_x=jnp.where(improved, samples[i], state.best_x),
                         best_value=jnp.where(improved, c[i], state.best_value),
                         iteration=state.iteration + 1)


def particle_step(state: ParticleState, fun: Callable, *args, config: ParticleConfig = ParticleConfig(),
                  lower=None, upper=None) -> ParticleState:
    """Sample, evaluate `fun(x, *args)` on all particles in one vmapped call, update."""
    lower, upper = check_bounds(state.mean, lower, upper)
    samples, key = particle_samples(state, config, lower, upper)
    costs = jax.vmap(lambda x: fun(x, *args))(samples)
    return particle_update(state.replace(key=key), samples, costs, config)


def particle_shift(state: ParticleState, steps: int = 1, *, config: ParticleConfig = ParticleConfig(),
                   std0=None) -> ParticleState:
    """Receding-horizon shift along axis 0 (time) by `steps` (static): the mean moves forward and
    its tail repeats the last row; the tail's std restarts at `std0` / `config.init_std`. The
    best-so-far is reset (it scored the old horizon) to the shifted mean with cost inf."""
    if not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps must be a non-negative int, got {steps!r}")
    mean, std = state.mean, state.std
    if mean.ndim == 0:
        raise ValueError("particle_shift needs a time axis (axis 0)")
    horizon = mean.shape[0]
    steps = min(steps, horizon)
    if steps == 0:
        return state
    tail = jnp.repeat(mean[-1:], steps, axis=0)
    new_mean = jnp.concatenate([mean[steps:], tail], axis=0)
    init = jnp.broadcast_to(jnp.asarray(config.init_std if std0 is None else std0, mean.dtype), mean.shape)
    new_std = jnp.concatenate([std[steps:], init[horizon - steps:]], axis=0)
    return state.replace(mean=new_mean, std=new_std, best_x=new_mean,
                         best_value=jnp.asarray(jnp.inf, mean.dtype))


def particle_minimize(fun: Callable, mean0, key, *args, config: ParticleConfig = ParticleConfig(),
                      lower=None, upper=None, std0=None, return_state: bool = False):
    """Run `config.iterations` particle iterations from `mean0`; returns an `OptResult` with the
    best particle seen (status MAX_ITERATIONS, or NONFINITE if no particle had a finite cost) and
    with `return_state` also the final `ParticleState`. Batch with vmap over means and keys."""
    state = particle_init(mean0, key, config=config, lower=lower, upper=upper, std0=std0)
    state = lax.fori_loop(0, config.iterations,
                          lambda _, s: particle_step(s, fun, *args, config=config, lower=lower, upper=upper),
                          state)
    finite = jnp.isfinite(state.best_value)
    status = jnp.where(finite, MAX_ITERATIONS, NONFINITE).astype(jnp.int32)
    result = OptResult(x=state.best_x, value=state.best_value, iterations=state.iteration,
                       converged=jnp.zeros((), bool), status=status)
    return (result, state) if return_state else result
