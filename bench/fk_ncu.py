"""Run the FK kernel (tool frames + spheres) a few times at one batch, for a profiler to attach to.

    ncu --clock-control none -k regex:jaxmotion_fk -c 1 --section SpeedOfLight ... \
        python -m bench.fk_ncu --batch 1000000 --config chunk=64

`--config`: FKKernelConfig fields overridden as 'name=value' pairs (comma-separated, `bench.fk_kernel_check.parse_fk_config`); `--variant`: one
of bench.fk_variants' variants ('+'-joined changes: const_leaves, no_chain, spheres_only, all_links, poses,
pad64, ...).
"""

from __future__ import annotations

import argparse

import jax


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1_000_000)
    ap.add_argument("--config", default="")
    ap.add_argument("--calls", type=int, default=3)
    ap.add_argument("--all-links", action="store_true", help="every link frame instead of the tool frames "
                    "(the all_links variant)")
    ap.add_argument("--variant", default="base", help="a bench.fk_variants variant")
    args = ap.parse_args(argv)

    import jaxmotion as jm
    from bench.fk_kernel_check import parse_fk_config
    from jaxmotion_kernels import kinematics as K

    cfg = parse_fk_config(args.config)
    from bench.fk_variants import _outputs, _patched

    changes = set(args.variant.split("+")) | ({"all_links"} if args.all_links else set())
    robot, links, _ = _outputs(jm.load_robot("franka_panda"), changes)
    run = K.poses_and_spheres if "poses" in changes else K.frames_and_spheres
    q = jax.random.uniform(jax.random.PRNGKey(0), (args.batch, robot.dof), minval=robot.lower,
                           maxval=robot.upper)
    with _patched(K, changes, robot):  # the robot closed over, as bench.fk_variants does
        f = jax.jit(lambda q: run(robot, q, links, True, impl="kernel", config=cfg))
        for _ in range(args.calls):
            jax.block_until_ready(f(q))
    print(f"ran {args.calls} calls at batch {args.batch}, {cfg.forward(args.batch)}, variant {args.variant}, "
          f"launch {cfg.launch(args.batch)}")


if __name__ == "__main__":
    main()
