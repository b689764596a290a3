"""Self-collision at the batch sizes the solvers call it with: the jnp reference against the
pair-loop and gather kernels (`jaxmotion_kernels.self_collision`), by profiler device time.

Franka Panda, 61 spheres from FK of uniform random configurations, its 694 self-collision pairs and
buffers. Two functions:
- cost value+grad: `value_and_grad` of the summed `self_collision` cost w.r.t. the spheres (what
  trajopt and IK evaluate each iteration; 384 = trajopt's 12 seeds x 32 steps);
- distance: `self_collision_distance` (the validity checks of the planner, trajopt and motion_gen).
Columns: device busy time and kernel span of one call, and kernels per call, from a profiler trace
(`bench.kernel_profile.device_time`: no dispatch and no host sync, which dominate a wall time at
these sizes), plus the wall time; the largest difference from the reference. Gather variants are
named pairs-per-chunk x configurations-per-program / warps (`KernelConfig.self_gather_*`).
`--quick` runs tiny sizes on the CPU (interpret mode; device columns '-') to check the script.

Usage: python -m bench.self_collision [--quick] [--sizes 384,2048,16384]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import LiveRows, time_fn, write_table  # noqa: E402
from bench.kernel_profile import device_columns  # noqa: E402
from jaxmotion.robot import forward_kinematics, load_robot  # noqa: E402
from jaxmotion_kernels import config as kcfg  # noqa: E402
from jaxmotion_kernels.self_collision import self_collision, self_collision_distance  # noqa: E402

HEADER = ["function", "implementation", "configurations", "device busy (us)", "kernel span (us)",
          "kernels", "wall (us)", "max |diff| vs reference"]
GATHER = {  # label -> (pairs per chunk, configurations per program, warps)
    "gather 128x8/4": (128, 8, 4),
    "gather 64x16/4": (64, 16, 4),
    "gather 256x4/4": (256, 4, 4),
    "gather 128x4/2": (128, 4, 2),
    "gather 32x32/4": (32, 32, 4),
}


def variants(gather: dict) -> dict:
    """label -> (impl, KernelConfig or None, also the distance)."""
    out = {"reference": ("reference", None, True),
           "pair loop kernel": ("kernel", dataclasses.replace(kcfg.DEFAULT_CONFIG, self_gather_max_batch=0), False)}
    for label, (pc, bb, w) in gather.items():
        out[f"kernel ({label})"] = ("kernel", dataclasses.replace(
            kcfg.DEFAULT_CONFIG, self_gather_max_batch=1 << 30, self_gather_pairs=pc, self_gather_block_b=bb,
            self_gather_num_warps=w), True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes on the CPU (interpret mode)")
    ap.add_argument("--sizes", default="384,2048,16384")
    ap.add_argument("--name", default="self_collision")
    args = ap.parse_args(argv)
    robot = load_robot("franka_panda")
    pairs, buf = robot.self_collision_pairs, robot.self_collision_buffer
    sizes = [int(v) for v in args.sizes.split(",")]
    gather = GATHER
    timing = {}
    if args.quick:
        jax.config.update("jax_disable_most_optimizations", True)
        sizes, gather, timing = [5], {"gather 64x4/1": (64, 4, 1)}, dict(warmup=1, repeat=2, min_time=0.0)
    rows = LiveRows(args.name, "Self-collision at solver batch sizes", HEADER)
    fk = jax.jit(lambda q: forward_kinematics(robot, q).spheres)
    hit = {}
    for B in sizes:
        q = jax.random.uniform(jax.random.key(B), (B, robot.dof), minval=robot.lower, maxval=robot.upper)
        sph = jax.block_until_ready(fk(q))
        ref = {}
        hit[B] = float(jnp.mean(self_collision(sph, pairs, buf, impl="reference") > 0))
        for label, (impl, cfg, with_dist) in variants(gather).items():
            fns = {"cost value+grad": jax.jit(jax.value_and_grad(
                lambda s, impl=impl, cfg=cfg: jnp.sum(self_collision(s, pairs, buf, impl=impl, config=cfg))))}
            if with_dist:
                fns["distance"] = jax.jit(lambda s, impl=impl, cfg=cfg: self_collision_distance(
                    s, pairs, buf, impl=impl, config=cfg))
            for what, fn in fns.items():
                out = jax.block_until_ready(fn(sph))
                flat = jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(out)])
                ref.setdefault(what, flat)
                err = float(jnp.max(jnp.abs(flat - ref[what])))
                wall = time_fn(fn, sph, **timing)["median"] * 1e6
                span, busy, kernels = device_columns(fn, (sph,))
                rows.append([what, label, B, busy, span, kernels, wall, err])
    notes = ("Franka Panda, 61 spheres, 694 pairs, uniform random configurations; fraction with a "
             "nonzero cost: " + ", ".join(f"{v:.2f} at {k}" for k, v in hit.items()) + ". Device columns "
             "from a profiler trace of 20 calls (median); '-' off the GPU. The reference is the jnp "
             "'pairs' layout.")
    write_table(args.name, "Self-collision at solver batch sizes", HEADER, rows, notes)


if __name__ == "__main__":
    main()
