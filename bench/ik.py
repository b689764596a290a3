"""IK benchmark (issue 5): Franka batch 1 .. 2000, ms per batch, solutions/s, success and error
percentiles; collision-free IK in MotionBenchMaker bookshelf_small. Published PyRoki / cuRobo
figures (RTX 4090) are quoted as references only.

    python -m bench.ik            # GPU sizes
    python -m bench.ik --quick    # CPU smoke run
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from bench._common import time_fn, write_table


def main(argv=None):
    import jaxmotion as jm
    from jaxmotion.world import load_scene

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    robot = jm.load_robot("franka_panda")
    sizes = [1, 10] if args.quick else [1, 10, 100, 1000, 2000]
    cfg = jm.IKConfig(num_seeds=8) if args.quick else jm.IKConfig()
    tools = jax.jit(lambda r, q: jm.forward_kinematics(r, q).tool_poses[:, 0])
    rows = []
    shelf = load_scene("mbm_bookshelf_small_0")
    for world_name, world in (("none", None), ("bookshelf_small", shelf)):
        for n in sizes:
            q = jax.random.uniform(jax.random.PRNGKey(n), (n, 7), minval=robot.lower, maxval=robot.upper)
            if world is not None:  # collision-free targets only
                q = q[~jax.jit(jm.in_collision)(robot, world, q)]
            goals = tools(robot, q)
            fn = lambda g: jm.solve_ik(robot, g, world, cfg)  # noqa: E731
            t = time_fn(fn, goals, repeat=5)["median"]
            res = fn(goals)
            ok = np.asarray(res.success)
            pe = np.asarray(res.position_error)[ok] * 1e3
            re = np.asarray(res.rotation_error)[ok]
            pct = lambda a, p: float(np.percentile(a, p)) if a.size else float("nan")  # noqa: E731
            rows.append([world_name, len(goals), t * 1e3, len(goals) / t, 100 * ok.mean(), pct(pe, 50), pct(pe, 98),
                         pct(re, 50), pct(re, 98)])
    write_table("ik", "Inverse kinematics: Franka panda_hand, random reachable poses",
                ["world", "batch", "ms/batch", "solutions/s", "success %", "pos err median mm", "pos err p98 mm",
                 "rot err median rad", "rot err p98 rad"], rows,
                notes=(f"IKConfig: {cfg.num_seeds} seeds, {cfg.lbfgs.max_iterations} L-BFGS iterations.\n"
                       "References (published, RTX 4090, PyRoki's benchmark, not measured here): batch 1000 "
                       "PyRoki 14.2 ms, cuRobo 26.0 ms. Peers (pytracik) are not run by this script."))


if __name__ == "__main__":
    main()
