"""The validity checks' sphere-world distance at planner batch sizes: the jnp reference (as
`in_collision` ran it up to session 40, obstacle frames precomputed) against the `world_distance`
kernel (`jaxmotion_kernels.world_distance`, obstacle table precomputed), by profiler device time.

Franka Panda, 61 spheres from FK of uniform random configurations in a MotionBenchMaker scene. Two
functions: the distance (per sphere, clipped at the margin for the kernel) and the check itself, "any
sphere closer than the margin" (`in_collision`'s world half, margin 0). Columns: device busy time and
kernel span of one call and kernels per call from a profiler trace (`bench.kernel_profile.device_time`),
the wall time, and the answers' disagreement with the reference (configurations whose check differs;
for the distance, the largest difference of min(margin, distance)). `--quick` runs tiny sizes on the
CPU (interpret mode; device columns '-') to check the script.

Usage: python -m bench.world_distance [--quick] [--sizes 1024,4096,16384] [--scene mbm_cage_0]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import LiveRows, time_fn, write_table  # noqa: E402
from bench.kernel_profile import device_columns  # noqa: E402
from jaxmotion.costs.backend import world_table  # noqa: E402
from jaxmotion.costs.collision import sphere_world_distance  # noqa: E402
from jaxmotion.robot import forward_kinematics, load_robot  # noqa: E402
from jaxmotion.world import read_scene  # noqa: E402
from jaxmotion_kernels.world_distance import world_distance  # noqa: E402

HEADER = ["function", "implementation", "configurations", "device busy (us)", "kernel span (us)", "kernels",
          "wall (us)", "disagreement with the reference"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes on the CPU (interpret mode)")
    ap.add_argument("--sizes", default="1024,4096,16384")
    ap.add_argument("--scene", default="mbm_bookshelf_small_0")
    ap.add_argument("--name", default="world_distance")
    args = ap.parse_args(argv)
    robot = load_robot("franka_panda")
    world = read_scene(args.scene).world
    sizes = [int(v) for v in args.sizes.split(",")]
    timing = {}
    if args.quick:
        jax.config.update("jax_disable_most_optimizations", True)
        sizes, timing = [6], dict(warmup=1, repeat=2, min_time=0.0)
    margin = jnp.float32(0.0)
    frames = world.local_transforms()
    table = world_table(world, "kernel")
    fns = {
        "reference": {"distance": jax.jit(lambda s: jnp.minimum(sphere_world_distance(world, s, frames), margin)),
                      "check": jax.jit(lambda s: jnp.any(sphere_world_distance(world, s, frames) < margin, -1))},
        "kernel": {"distance": jax.jit(lambda s: world_distance(world, s, margin, impl="kernel", table=table)),
                   "check": jax.jit(lambda s: jnp.any(world_distance(world, s, margin, impl="kernel", table=table)
                                                      < margin, -1))},
    }
    rows = LiveRows(args.name, "Sphere-world distance at planner batch sizes", HEADER)
    fk = jax.jit(lambda q: forward_kinematics(robot, q).spheres)
    hit = {}
    for B in sizes:
        q = jax.random.uniform(jax.random.key(B), (B, robot.dof), minval=robot.lower, maxval=robot.upper)
        sph = jax.block_until_ready(fk(q))
        ref = {what: jax.block_until_ready(fn(sph)) for what, fn in fns["reference"].items()}
        hit[B] = float(jnp.mean(ref["check"]))
        for label, group in fns.items():
            for what, fn in group.items():
                out = jax.block_until_ready(fn(sph))
                err = (int(jnp.sum(out != ref[what])) if what == "check"
                       else float(jnp.max(jnp.abs(out - ref[what]))))
                wall = time_fn(fn, sph, **timing)["median"] * 1e6
                span, busy, kernels = device_columns(fn, (sph,))
                rows.append([what, label, B, busy, span, kernels, wall, err])
    notes = (f"Franka Panda, 61 spheres, scene {args.scene} ({int(world.cuboid_mask.sum())} cuboids, "
             f"{int(world.cylinder_mask.sum())} cylinders), uniform random configurations; fraction in "
             "collision with the world: " + ", ".join(f"{v:.2f} at {k}" for k, v in hit.items()) + ". Margin 0: "
             "the reference's distance is clipped at 0 for the comparison. Device columns from a profiler trace "
             "of 20 calls (median); '-' off the GPU. Disagreement: configurations whose check differs (check), "
             "largest |difference| (distance).")
    write_table(args.name, "Sphere-world distance at planner batch sizes", HEADER, rows, notes)


if __name__ == "__main__":
    main()
