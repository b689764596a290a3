"""Benchmark: batched motion planning sharded over 1, 2, ... all local devices (`plan_batch_sharded`).

Problems: the 700 MotionBenchMaker Panda problems (bench/data/mbm/panda_mbm.json, loaded by
bench/graph.py's `load_problems`, cage fix on), one World per problem (one capacity), pose goals
(FK of the goal joints, as cuRobo's benchmark) or joint goals (--goal joint). Sizes: the 700, and
7000 = the set repeated 10 times; the repeats get new keys (problem b plans with fold_in(key, b)).

Per device count n and size: `jaxmotion.plan_batch_sharded(..., devices=n)` (the batch split over a
1-D mesh of n devices, padded to a multiple of n), one warm-up call (compile), then --repeats timed
calls (wall time to the blocked result, inputs from the host each call, as a user calls it).
Optionally in chunks of --chunk problems per call (0: everything in one call). Reports throughput
(problems / s), speed-up over one device, success over all problems and whether the statuses equal
the one-device run's.

    python bench/multi_gpu.py              # GPU host: every local GPU, 700 and 7000 problems
    python bench/multi_gpu.py --quick      # CPU smoke run: 4 forced host devices, tiny config, 8 / 16 problems
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

QUICK_DEVICES = 4


def _force_cpu_devices(n: int) -> None:
    """--quick: n host devices on the CPU (before jax starts a backend); keeps the user's other flags."""
    os.environ["JAX_PLATFORMS"] = "cpu"
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
             if f.startswith("--") and not f.startswith("--xla_force_host_platform_device_count")]
    os.environ["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n}"])


def device_counts(n_local: int, requested: str | None) -> list[int]:
    """1, 2, 4, ... up to n_local, and n_local itself (or the --devices list)."""
    if requested:
        out = sorted({int(x) for x in requested.split(",")})
        bad = [d for d in out if not 1 <= d <= n_local]
        if bad:
            raise SystemExit(f"--devices {bad}: there are {n_local} local device(s)")
        return out
    out, d = [], 1
    while d < n_local:
        out.append(d)
        d *= 2
    return out + [n_local]


def quick_config():
    import jaxmotion as jm

    lb = jm.LBFGSConfig
    return jm.PlanConfig(
        ik=jm.IKConfig(num_seeds=4, lbfgs=lb(max_iterations=10, fixed_iterations=True, history=4), particle=None),
        trajopt=jm.TrajOptConfig(horizon=16, stages=1, max_output_steps=160, lbfgs=lb(
            max_iterations=15, fixed_iterations=True, history=4, gradient_tol=1e-9, cost_delta_tol=0.0,
            line_search_scales=(0.01, 0.1, 0.3, 0.6, 1.0), step_clamp=0.2)),
        max_attempts=1, num_goal_seeds=1, num_via_seeds=1, graph_seeds_after=-1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="CPU smoke run (4 forced host devices, tiny)")
    ap.add_argument("--sizes", default=None, help="comma-separated problem counts (default 700,7000; quick 8,16)")
    ap.add_argument("--devices", default=None, help="comma-separated device counts (default 1, 2, 4, ..., all)")
    ap.add_argument("--goal", choices=("pose", "joint"), default="pose")
    ap.add_argument("--chunk", type=int, default=0, help="problems per call (0: all in one call)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per point (default 3; quick 1)")
    ap.add_argument("--partition", choices=("spmd", "shard_map"), default="spmd",
                    help="plan_batch_sharded's partition: XLA's SPMD partitioner or jax.shard_map")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--name", default="multi_gpu")
    args = ap.parse_args(argv)
    if args.quick:
        _force_cpu_devices(QUICK_DEVICES)

    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxmotion as jm
    from bench._common import block, write_table
    from bench.graph import load_problems, world_capacity
    from jaxmotion.world import World

    sizes = [int(s) for s in (args.sizes or ("8,16" if args.quick else "700,7000")).split(",")]
    repeats = args.repeats or (1 if args.quick else 3)
    counts = device_counts(jax.local_device_count(), args.devices)
    chunk = args.chunk or (8 if args.quick else 0)

    problems = load_problems(None)
    if args.quick:  # the first problem of each scene, 8 in all
        firsts = {p["scene"]: p for p in reversed(problems)}
        problems = (list(firsts.values())[::-1] + problems)[:8]
    robot = jm.load_robot("franka_panda")
    cap = world_capacity(problems)
    worlds = [World.from_obstacles(p["obstacles"], cap) for p in problems]
    starts = np.asarray([p["start"] for p in problems], np.float32)
    goal_q = np.asarray([p["goal"] for p in problems], np.float32)
    tool = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[:, 0])
    goal_pose = np.asarray(tool(jnp.asarray(goal_q)), np.float32)
    cfg = quick_config() if args.quick else jm.PlanConfig()
    key = jax.random.PRNGKey(args.seed)
    print(f"{len(problems)} base problems, capacity {cap}, device counts {counts}, sizes {sizes}, "
          f"chunk {chunk or 'all'}", flush=True)

    def inputs(n):
        idx = np.arange(n) % len(problems)  # the set repeated; keys differ (fold_in(key, b))
        w = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *[worlds[i] for i in idx])
        g = jm.JointGoal(goal_q[idx]) if args.goal == "joint" else goal_pose[idx]
        return w, starts[idx], g

    def run(n_dev, data, n):
        w, s, g = data
        c = chunk or n
        outs = []
        for k, lo in enumerate(range(0, n, c)):
            sl = slice(lo, min(lo + c, n))
            gk = jm.JointGoal(g.q[sl]) if isinstance(g, jm.JointGoal) else g[sl]
            wk = jax.tree_util.tree_map(lambda a: a[sl], w)
            if sl.stop - sl.start < c:  # a short last chunk: pad to the chunk (one compile), cut after
                pad = c - (sl.stop - sl.start)
                rep = lambda a: np.concatenate([a, np.repeat(a[-1:], pad, 0)])  # noqa: E731
                wk, sk = jax.tree_util.tree_map(rep, wk), rep(s[sl])
                gk = jm.JointGoal(rep(gk.q)) if isinstance(gk, jm.JointGoal) else rep(gk)
            else:
                sk = s[sl]
            res = jm.plan_batch_sharded(robot, wk, sk, gk, cfg, jax.random.fold_in(key, k), devices=n_dev,
                                        return_padded=True, partition=args.partition)
            outs.append((res, sl.stop - sl.start))
        block([r for r, _ in outs])
        return np.concatenate([np.asarray(r.status)[:m] for r, m in outs])

    rows, base_status, base_tput = [], {}, {}
    for n in sizes:
        data = inputs(n)
        for n_dev in counts:
            t0 = time.perf_counter()
            status = run(n_dev, data, n)
            warm = time.perf_counter() - t0
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                status = run(n_dev, data, n)
                times.append(time.perf_counter() - t0)
            t = float(np.median(times))
            tput = n / t
            base_status.setdefault(n, status)
            base_tput.setdefault(n, tput)
            same = float(np.mean(status == base_status[n]))
            success = float(np.mean(status == 0))
            rows.append([n, n_dev, math.ceil(n / n_dev), warm, t, tput, tput / base_tput[n],
                         tput / base_tput[n] / n_dev, f"{100 * success:.1f}%", f"{100 * same:.1f}%"])
            print(f"n={n} devices={n_dev}: warm-up {warm:.1f}s, {t:.3f}s, {tput:.1f} problems/s, "
                  f"success {100 * success:.1f}%", flush=True)

    notes = (f"`jaxmotion.plan_batch_sharded(..., devices=n, partition={args.partition!r})` over the MotionBenchMaker Panda set "
             f"({len(problems)} problems{', quick subset' if args.quick else ''}; sizes above it repeat the set with "
             f"new keys), {args.goal} goals, {'tiny CPU' if args.quick else 'default'} PlanConfig, "
             f"{'all problems in one call' if not chunk else f'{chunk} problems per call'}; median of {repeats} "
             f"timed call(s) after one warm-up (compile) call; inputs sent from the host on every call. "
             f"'same status' = fraction of problems whose status equals the 1-device run's"
             + (" (CPU smoke run with forced host devices: the devices share the same cores, so no speed-up "
                "is expected)" if args.quick else "") + ".")
    write_table(args.name, "Sharded batch planning: throughput per device count",
                ["problems", "devices", "problems / device", "warm-up s", "wall s", "problems / s", "speed-up",
                 "efficiency", "success", "same status"], rows, notes=notes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
