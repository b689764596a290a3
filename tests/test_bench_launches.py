"""bench.plan_launches' launch counter on compiled programs whose launches are known by construction."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.plan_launches import launch_counts  # noqa: E402


def _program(trips: int, inner: int):
    def f(x, n):
        def body(i, x):  # an inner loop of known trips inside the outer loop's body
            x = jax.lax.fori_loop(0, inner, lambda j, y: jnp.tanh(y @ y.T * 0.01 + 0.1), x)
            return jnp.sin(x) + i
        x = jax.lax.fori_loop(0, trips, body, x)
        # a loop XLA cannot bound: its trips are data
        return jax.lax.while_loop(lambda c: c[0] < n, lambda c: (c[0] + 1, c[1] * 1.1), (0, x))[1]
    return jax.jit(f).lower(jnp.ones((8, 8)), jnp.int32(3)).compile().as_text()


def test_launch_counts_scale_with_trips_and_locate_loops():
    base = launch_counts(_program(6, 4))
    outer, inner, dyn = base["loops"]
    assert (outer["trips"], inner["trips"], dyn["trips"]) == (6, 4, None)
    assert (outer["depth"], inner["depth"], dyn["depth"]) == (0, 1, 0)
    assert inner["calls"] == 6  # runs once per outer trip
    # the outer body holds the whole inner loop: its launches per trip include all inner trips
    assert outer["per_trip"] > inner["launches"] >= 4 * inner["per_trip"]
    assert all("test_bench_launches.py" in lp["where"] for lp in base["loops"])
    # doubling a loop's trips adds exactly its launches per trip once more per added trip
    more_outer = launch_counts(_program(12, 4))
    assert more_outer["launches"] - base["launches"] == 6 * outer["per_trip"]
    more_inner = launch_counts(_program(6, 8))
    assert more_inner["launches"] - base["launches"] == 6 * 4 * inner["per_trip"]
    # a dynamic loop is counted at the trips asked for; every loop trip syncs with the host once
    three = launch_counts(_program(6, 4), dynamic_trips=3)
    assert three["launches"] - base["launches"] == 2 * dyn["per_trip"]
    assert three["syncs"] - base["syncs"] == 2
