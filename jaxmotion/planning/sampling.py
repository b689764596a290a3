"""Quasi-random joint-space samples (Halton with a keyed Cranley-Patterson shift)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79, 83, 89)


@functools.lru_cache(maxsize=64)
def halton(n: int, dim: int, skip: int = 1) -> np.ndarray:
    """(n, dim) Halton points in [0, 1) (host-side, cached)."""
    if dim > len(_PRIMES):
        raise ValueError(f"halton supports up to {len(_PRIMES)} dimensions, got {dim}")
    out = np.zeros((n, dim))
    for d in range(dim):
        b = _PRIMES[d]
        for i in range(n):
            k, f, x = i + skip, 1.0, 0.0
            while k > 0:
                f /= b
                x += f * (k % b)
                k //= b
            out[i, d] = x
    out.setflags(write=False)
    return out


def sample_configurations(key, n: int, lower, upper) -> jax.Array:
    """n joint configurations (n, dof) spread over [lower, upper]: Halton shifted by a random offset
    drawn from `key`, so each key gives a different, still low-discrepancy, set."""
    dof = lower.shape[-1]
    u = jnp.asarray(halton(n, dof), lower.dtype)
    shift = jax.random.uniform(key, (dof,), lower.dtype)
    u = jnp.mod(u + shift, 1.0)
    return lower + u * (upper - lower)
