"""Collision costs: Pallas kernels (jaxmotion_kernels) vs the plain-jnp references under jit.

(a) self + world collision cost per configuration: Franka Panda (61 spheres, 694 self-collision
    pairs) vs 50 cuboids, batch 1k / 100k / 1M configurations, value and value+gradient (w.r.t.
    the spheres), in ns per configuration. The robot's spheres come from `forward_kinematics` of
    uniformly random joint configurations, computed once beforehand (FK is not timed).
(b) swept world cost value+gradient for 12 seeds x 32 timesteps x 61 spheres vs 20 cuboids
    (sweep_steps 4, speed metric): us per call.
(c) self-collision value+gradient at the same size (384 configurations): us per call.

Both implementations run in the same process on the same inputs; the table also gives their
largest difference. A second self-collision kernel (dense register tile, opt-in in KernelConfig)
is timed beside the default pair-loop kernel, and so is the jnp reference's 'dense' layout (all
S x S sphere combinations under the pair mask in one reduction, `JAXMOTION_SELF_COLLISION=dense`).
`--quick` runs tiny sizes on the CPU to check that the script works (kernels in Pallas interpret
mode; the swept kernel left out and 1 sweep step, for compile time; tests/test_kernels.py covers
the kernel); only GPU results are kept.

Usage: python bench/collision.py [--quick] [--sizes 1000,100000,1000000]
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import LiveRows, time_fn, write_table  # noqa: E402
from jaxmotion.costs import collision as C  # noqa: E402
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


TIMING = {}  # time_fn keyword overrides (--quick: fewer repeats)


def _oom(e: Exception) -> bool:
    msg = str(e)
    return "RESOURCE_EXHAUSTED" in msg or "out of memory" in msg.lower()


def _measure(f, x, tolerate: bool = False, want_grad: bool = False):
    """(value, grad or None, t_value, t_value_and_grad, note) of `f(x)`. Out of memory (the
    references' intermediates at batch 1M) gives None timings; with `tolerate`, so does any
    error (a kernel variant not yet validated on this GPU), noted in the table."""
    val = jax.jit(f)
    vg = jax.jit(jax.value_and_grad(lambda s: jnp.sum(f(s))))
    out = grad = t_v = t_g = None
    notes = []
    for what in ("value", "value+grad"):
        try:
            if what == "value":
                out = jax.block_until_ready(val(x))
                t_v = time_fn(val, x, **TIMING)["median"]
            else:
                if want_grad:
                    grad = jax.block_until_ready(vg(x)[1])
                t_g = time_fn(vg, x, **TIMING)["median"]
        except Exception as e:
            if not (_oom(e) or tolerate):
                raise
            note = "out of memory" if _oom(e) else f"{type(e).__name__}: {str(e).splitlines()[0][:120]}"
            print(f"  {what}: {note}")
            notes.append(f"{what}: {note}")
    return out, grad, t_v, t_g, "; ".join(notes)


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


def _compare(rows, name, size, unit, scale, x, reference, kernels, grads=False):
    """Time the reference once and each kernel variant; one table row per kernel variant."""
    ref = _measure(reference, x, want_grad=grads)
    print(f"{name} {size} reference: value {_fmt(ref[2], scale)} value+grad {_fmt(ref[3], scale)} {unit}",
          flush=True)
    for label, (f, tolerate) in kernels.items():
        k = _measure(f, x, tolerate=tolerate, want_grad=grads)
        print(f"{name} {size} {label}: value {_fmt(k[2], scale)} value+grad {_fmt(k[3], scale)} {unit}",
              flush=True)
        err = _err(k[0], ref[0]) + (f" / grad {_err(k[1], ref[1])}" if grads else "")
        note = "; ".join(n for n in (ref[4] and f"reference {ref[4]}", k[4] and f"kernel {k[4]}") if n)
        rows.append([name, label, size, unit, _scaled(k[2], scale), _scaled(ref[2], scale),
                     _winner(k[2], ref[2]), _scaled(k[3], scale), _scaled(ref[3], scale),
                     _winner(k[3], ref[3]), err, note or "-"])


def _scaled(t, scale):
    return None if t is None else t * scale


def _fmt(t, scale):
    return "n/a" if t is None else f"{t * scale:.4g}"


TILE = kcfg.KernelConfig(self_tile_max_spheres=128)


def dense_cost(pairs, buf, s):
    """The jnp reference's self-collision cost in its 'dense' layout (`costs.collision.self_collision_layout`)."""
    return C.self_collision_cost(s, pairs, buf, layout="dense")


def bench_a(robot, sizes, rows, split: bool = True):
    world = random_cuboid_world(50, seed=0)
    pairs, buf = robot.self_collision_pairs, robot.self_collision_buffer
    fk = jax.jit(lambda q: forward_kinematics(robot, q).spheres)

    def world_cost(s, impl):
        return jnp.sum(world_collision(world, s, ETA, impl=impl), -1)

    def self_cost(s, impl, config=None):
        return self_collision(s, pairs, buf, impl=impl, config=config)

    parts = {
        "(a) self + world": (lambda s, impl: world_cost(s, impl) + self_cost(s, impl),
                             {"kernel": (lambda s: world_cost(s, "kernel") + self_cost(s, "kernel"),
                                         False)}),
        "(a) world": (world_cost, {"kernel": (lambda s: world_cost(s, "kernel"), False)}),
        "(a) self": (self_cost, {"kernel (pair loop)": (lambda s: self_cost(s, "kernel"), False),
                                 "kernel (tile)": (lambda s: self_cost(s, "kernel", TILE), True),
                                 "jnp dense layout": (functools.partial(dense_cost, pairs, buf), False)}),
    }
    if not split:
        parts = {k: parts[k] for k in ("(a) self + world",)}
    for B in sizes:
        spheres = jax.block_until_ready(fk(random_configs(robot, B, seed=B)))
        # the per-term split only up to 100k: at 1M the reference's gradient does not fit in memory
        for name, (ref, kernels) in (parts if B <= 100_000 else {k: parts[k] for k in list(parts)[:1]}).items():
            _compare(rows, name, B, "ns/config", 1e9 / B, spheres,
                     lambda s, ref=ref: ref(s, "reference"), kernels)
        frac = float(jnp.mean(world_collision(world, spheres[:100_000], ETA, impl="reference") > 0))
        print(f"(a) B={B}: fraction of spheres with world cost > 0: {frac:.3f}")


def bench_bc(robot, seeds, T, rows, swept_kernel: bool = True, sweep_steps: int = 4):
    world = random_cuboid_world(20, seed=1)
    q = seed_trajectories(robot, seeds, T, seed=2)
    traj = jax.block_until_ready(jax.jit(lambda q: forward_kinematics(robot, q).spheres)(q))
    dt = jnp.full((seeds,), 0.05, traj.dtype)
    pairs, buf = robot.self_collision_pairs, robot.self_collision_buffer
    size = f"{seeds}x{T}x{traj.shape[-2]}"

    def swept(s, impl):
        return swept_world_collision(world, s, dt, ETA, sweep_steps, True, impl=impl)

    def self_cost(s, impl, config=None):
        return self_collision(s, pairs, buf, impl=impl, config=config)

    _compare(rows, "(b) swept world", size, "us/call", 1e6, traj, lambda s: swept(s, "reference"),
             {"kernel": (lambda s: swept(s, "kernel"), False)} if swept_kernel else {}, grads=True)
    _compare(rows, "(c) self", size, "us/call", 1e6, traj, lambda s: self_cost(s, "reference"),
             {"kernel (pair loop)": (lambda s: self_cost(s, "kernel"), False),
              "kernel (tile)": (lambda s: self_cost(s, "kernel", TILE), True),
              "jnp dense layout": (functools.partial(dense_cost, pairs, buf), False)},
             grads=True)
    frac = float(jnp.mean(swept(traj, "reference") > 0))
    print(f"(b) fraction of sphere-timesteps with swept cost > 0: {frac:.3f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes on the CPU (interpret mode)")
    ap.add_argument("--sizes", default="1000,100000,1000000",
                    help="comma-separated batch sizes of (a) (default: %(default)s)")
    args = ap.parse_args(argv)
    robot = load_robot("franka_panda")
    rows = LiveRows("collision", "Collision kernels vs jnp references", HEADER)
    if args.quick:  # interpret-mode compiles dominate: one (a) case, no swept kernel, few repeats
        TIMING.update(warmup=1, repeat=2, min_time=0.0)
        jax.config.update("jax_disable_most_optimizations", True)  # CPU compile time, not speed
        bench_a(robot, [16], rows, split=False)
        bench_bc(robot, 2, 4, rows, swept_kernel=False, sweep_steps=1)
    else:
        bench_bc(robot, 12, 32, rows)  # the trajopt-sized cases first: they are what IK / trajopt call
        bench_a(robot, [int(v) for v in args.sizes.split(",")], rows)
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
        "per configuration for collision at batch 100k (RTX 4090); target here <= 3 ns at 100k.\n\n"
        "Where the kernel is kept (`impl=\"auto\"` on a GPU): the sphere-vs-world kernels always; the "
        "self-collision pair-loop kernel for batches >= KernelConfig.self_auto_min_batch "
        f"({kcfg.DEFAULT_CONFIG.self_auto_min_batch}) configurations, the reference below; the "
        "dense-tile self-collision kernel only when enabled in KernelConfig (self_tile_max_spheres).")
    write_table("collision", "Collision kernels vs jnp references", HEADER, rows, notes,
                extra_sections=_policy_check(rows))


def _policy_check(rows) -> str:
    """Compare the auto policy with the measured value+grad winners (what optimisers call)."""
    lines = ["## auto policy vs this run (value+grad)", ""]
    for case, label, size, *_, winner_vg, _, _ in rows:
        if label not in ("kernel", "kernel (pair loop)") or case == "(a) self + world":
            continue
        configs = size if isinstance(size, int) else int(np.prod([int(v) for v in size.split("x")[:2]]))
        uses_kernel = "self" not in case or configs >= kcfg.DEFAULT_CONFIG.self_auto_min_batch
        measured = winner_vg.split(" ")[0]
        ok = measured == ("kernel" if uses_kernel else "reference") or measured == "-"
        lines.append(f"- {case} {label} at {size}: auto uses the {'kernel' if uses_kernel else 'reference'}"
                     f"; measured winner {winner_vg}{'' if ok else '  <-- policy disagrees'}")
    return "\n".join(lines)


HEADER = ["case", "kernel", "size", "unit", "kernel value", "reference value", "winner (value)",
          "kernel value+grad", "reference value+grad", "winner (value+grad)",
          "max |kernel - reference|", "notes"]


if __name__ == "__main__":
    main()
