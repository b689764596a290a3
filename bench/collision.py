"""Collision costs: Pallas kernels (jaxmotion_kernels) vs the plain-jnp references under jit.

(a) self + world collision cost per configuration: Franka Panda (61 spheres, 694 self-collision
    pairs) vs 50 cuboids, batch 1k / 100k / 1M configurations, value and value+gradient (w.r.t.
    the spheres), in ns per configuration. The robot's spheres come from `forward_kinematics` of
    uniformly random joint configurations, computed once beforehand (FK is not timed).
(b) swept world cost value+gradient for 12 seeds x 32 timesteps x 61 spheres vs 20 cuboids
    (sweep_steps 4, speed metric): us per call.
(c) self-collision value+gradient at the same size (384 configurations): us per call.

Both implementations run in the same process on the same inputs; the table also gives their
largest difference. `--quick` runs tiny sizes on the CPU (kernels in Pallas interpret mode, the swept
kernel left out and 1 sweep step for compile time; tests/test_kernels.py covers the kernel) to check that the script
works; only GPU results are kept.

Usage: python bench/collision.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import time_fn, write_table  # noqa: E402
from jaxmotion.robot import forward_kinematics, load_robot  # noqa: E402
from jaxmotion.world import World, WorldCapacity  # noqa: E402
from jaxmotion_kernels import config as kcfg  # noqa: E402
from jaxmotion_kernels.self_collision import self_collision  # noqa: E402
from jaxmotion_kernels.swept_collision import swept_world_collision, world_collision  # noqa: E402

ETA = 0.025  # activation distance (cuRobo's trajopt default)


def random_cuboid_world(n: int, seed: int) -> World:
    """`n` cuboids (5-40 cm sides, random orientation) in the Panda's reach, [-0.9, 0.9]^2 x
    [0, 1.1] m, none overlapping the base column |x|, |y| < 0.25 m."""
    rng = np.random.default_rng(seed)
    cuboids = []
    while len(cuboids) < n:
        pos = rng.uniform([-0.9, -0.9, 0.0], [0.9, 0.9, 1.1])
        if max(abs(pos[0]), abs(pos[1])) < 0.25:
            continue
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        cuboids.append({"name": f"box{len(cuboids)}", "dims": rng.uniform(0.05, 0.4, 3).tolist(),
                        "pose": pos.tolist() + q.tolist()})
    return World.from_obstacles({"cuboid": cuboids},
                                WorldCapacity(cuboids=n, cylinders=0, capsules=0, spheres=0))


def random_configs(robot, n: int, seed: int) -> jax.Array:
    u = jax.random.uniform(jax.random.PRNGKey(seed), (n, robot.dof))
    return robot.lower + u * (robot.upper - robot.lower)


def seed_trajectories(robot, seeds: int, T: int, seed: int) -> jax.Array:
    """Joint-space straight lines between random configurations with a smooth bump: (seeds, T, dof)."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    q0, q1 = random_configs(robot, seeds, seed), random_configs(robot, seeds, seed + 1)
    s = jnp.linspace(0.0, 1.0, T)[None, :, None]
    bump = 0.3 * jnp.sin(jnp.pi * s) * jax.random.normal(k1, (seeds, 1, robot.dof))
    return jnp.clip(q0[:, None] + s * (q1 - q0)[:, None] + bump, robot.lower, robot.upper)


def _oom(e: Exception) -> bool:
    msg = str(e)
    return "RESOURCE_EXHAUSTED" in msg or "out of memory" in msg.lower()


TIMING = {}  # time_fn keyword overrides (--quick: fewer repeats)


def _measure(f, x, impl: str, want_grad_value: bool = False):
    """(value, grad or None, t_value, t_value_and_grad) of `f(x, impl)`; None where it ran out of
    memory (the reference's intermediates at batch 1M)."""
    val = jax.jit(lambda s: f(s, impl))
    vg = jax.jit(jax.value_and_grad(lambda s: jnp.sum(f(s, impl))))
    out = grad = t_v = t_g = None
    try:
        out = jax.block_until_ready(val(x))
        t_v = time_fn(val, x, **TIMING)["median"]
    except Exception as e:
        if not _oom(e):
            raise
        print(f"  {impl} value: out of memory")
    try:
        if want_grad_value:
            grad = jax.block_until_ready(vg(x)[1])
        t_g = time_fn(vg, x, **TIMING)["median"]
    except Exception as e:
        if not _oom(e):
            raise
        print(f"  {impl} value+grad: out of memory")
    return out, grad, t_v, t_g


def _err(a, b):
    return "-" if a is None or b is None else f"{float(jnp.max(jnp.abs(a - b))):.1e}"


def _winner(t_kernel, t_ref) -> str:
    if t_kernel is None and t_ref is None:
        return "-"
    if t_ref is None:
        return "kernel (reference failed)"
    if t_kernel is None:
        return "reference (kernel failed)"
    return f"kernel x{t_ref / t_kernel:.2f}" if t_kernel < t_ref else f"reference x{t_kernel / t_ref:.2f}"


def bench_a(robot, sizes, rows, split: bool = True):
    world = random_cuboid_world(50, seed=0)
    pairs, buf = robot.self_collision_pairs, robot.self_collision_buffer
    fk = jax.jit(lambda q: forward_kinematics(robot, q).spheres)
    parts = {
        "self + world": lambda s, impl: (jnp.sum(world_collision(world, s, ETA, impl=impl), -1)
                                         + self_collision(s, pairs, buf, impl=impl)),
        "world": lambda s, impl: jnp.sum(world_collision(world, s, ETA, impl=impl), -1),
        "self": lambda s, impl: self_collision(s, pairs, buf, impl=impl),
    }
    if not split:
        parts = {"self + world": parts["self + world"]}
    for B in sizes:
        spheres = jax.block_until_ready(fk(random_configs(robot, B, seed=B)))
        for name, f in parts.items():
            res = {}
            for impl in ("kernel", "reference"):
                res[impl] = _measure(f, spheres, impl)
                print(f"(a) B={B} {name:12s} {impl:9s} value {_ns(res[impl][2], B)} ns/cfg, "
                      f"value+grad {_ns(res[impl][3], B)} ns/cfg", flush=True)
            (ok, _, kv, kg), (orf, _, rv, rg) = res["kernel"], res["reference"]
            rows.append([f"(a) {name}", B, "ns/config", _ns(kv, B), _ns(rv, B), _winner(kv, rv),
                         _ns(kg, B), _ns(rg, B), _winner(kg, rg), _err(ok, orf)])
        frac = float(jnp.mean(world_collision(world, spheres, ETA, impl="reference") > 0))
        print(f"(a) B={B}: fraction of spheres with world cost > 0: {frac:.3f}")


def _ns(t, B):
    return None if t is None else t * 1e9 / B


def _us(t):
    return None if t is None else t * 1e6


def bench_bc(robot, seeds, T, rows, swept_kernel: bool = True, sweep_steps: int = 4):
    world = random_cuboid_world(20, seed=1)
    q = seed_trajectories(robot, seeds, T, seed=2)
    traj = jax.block_until_ready(jax.jit(lambda q: forward_kinematics(robot, q).spheres)(q))
    dt = jnp.full((seeds,), 0.05, traj.dtype)
    pairs, buf = robot.self_collision_pairs, robot.self_collision_buffer
    cases = {
        "(b) swept world": lambda s, impl: swept_world_collision(world, s, dt, ETA, sweep_steps, True,
                                                                 impl=impl),
        "(c) self": lambda s, impl: self_collision(s, pairs, buf, impl=impl),
    }
    for name, f in cases.items():
        res = {"kernel": (None,) * 4}
        for impl in ("kernel", "reference"):
            if impl == "kernel" and name.startswith("(b)") and not swept_kernel:
                continue
            res[impl] = _measure(f, traj, impl, want_grad_value=True)
            print(f"{name} {impl:9s} value {_us(res[impl][2])} us, value+grad {_us(res[impl][3])} us",
                  flush=True)
        (ok, gk, kv, kg), (orf, gr, rv, rg) = res["kernel"], res["reference"]
        rows.append([name, f"{seeds}x{T}x{traj.shape[-2]}", "us/call", _us(kv), _us(rv),
                     _winner(kv, rv), _us(kg), _us(rg), _winner(kg, rg),
                     f"{_err(ok, orf)} / grad {_err(gk, gr)}"])
    frac = float(jnp.mean(swept_world_collision(world, traj, dt, ETA, impl="reference") > 0))
    print(f"(b) fraction of sphere-timesteps with swept cost > 0: {frac:.3f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes on the CPU (interpret mode)")
    args = ap.parse_args(argv)
    robot = load_robot("franka_panda")
    rows = []
    if args.quick:  # interpret-mode compiles dominate: one (a) case, no swept kernel, few repeats
        TIMING.update(warmup=1, repeat=2, min_time=0.0)
        jax.config.update("jax_disable_most_optimizations", True)  # CPU compile time, not speed
        bench_a(robot, [16], rows, split=False)
        bench_bc(robot, 2, 4, rows, swept_kernel=False, sweep_steps=1)
    else:
        bench_a(robot, [1_000, 100_000, 1_000_000], rows)
        bench_bc(robot, 12, 32, rows)
    gpu = kcfg.on_gpu()
    notes = (
        "Pallas kernels (Triton backend on GPU" + ("" if gpu else "; here Pallas INTERPRET mode on "
                                                   "the CPU, timings meaningless") +
        ") vs the same functions in plain jnp under jit (`impl=\"reference\"`), same inputs, same run. "
        "(a): Franka Panda 61 spheres from FK of uniform random configurations, 694 self pairs, "
        "50 random cuboids (5-40 cm) in reach, activation distance 2.5 cm; ns per configuration "
        "for the summed per-configuration cost; value+grad = `value_and_grad` of the batch sum "
        "w.r.t. the spheres. (b)/(c): 12 seeds x 32 steps joint-space trajectories, dt 0.05 s, "
        "20 cuboids, sweep_steps 4, speed metric. 'winner' compares medians. cuRobo reports ~10 ns "
        "per configuration for collision at batch 100k (RTX 4090); target here <= 3 ns at 100k.")
    header = ["case", "size", "unit", "kernel value", "reference value", "winner (value)",
              "kernel value+grad", "reference value+grad", "winner (value+grad)",
              "max |kernel - reference|"]
    write_table("collision", "Collision kernels vs jnp references", header, rows, notes)


if __name__ == "__main__":
    main()
