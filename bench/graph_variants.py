"""Benchmark: GraphPlannerConfig variants side by side on MotionBenchMaker problems (joint goals).

Each variant is a set of `GraphPlannerConfig` overrides; every variant plans the same problems one
query per call (`plan_path`, the same key per problem), so a variant that changes nothing the
solved problems use returns the same paths. Reports per variant: success over valid problems, the
median time per query and path length. The first variant is the peer: the setting before the
change being judged.

    python -m bench.graph_variants --scenes cage --per-scene 60 \\
        --variant "previous=rounds=10" --variant "default="

Writes bench/results/graph_variants[_cpu].md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_variant(spec: str, base=None):
    """'name=field=value,field=value' -> (name, overrides typed as the fields of `base` (default
    GraphPlannerConfig()), `bench._common.field_overrides`)."""
    from bench._common import field_overrides
    from jaxmotion.planning.graph_core import GraphPlannerConfig

    name, _, rest = spec.partition("=")
    return name, field_overrides(GraphPlannerConfig() if base is None else base, [rest], spec)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    ap.add_argument("--per-scene", type=int, default=10)
    ap.add_argument("--variant", action="append", required=True, help="name=field=value,... (GraphPlannerConfig)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--name", default=None)
    args = ap.parse_args(argv)

    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxmotion as jm
    from bench._common import device_name, write_table
    from bench.graph import load_problems, problem_validity, world_capacity
    from jaxmotion.planning.graph_core import GraphPlannerConfig
    from jaxmotion.world import World, stack_worlds

    variants = [parse_variant(v) for v in args.variant]
    robot = jm.load_robot("franka_panda")
    allp = load_problems(None, cage_fix=True)
    cap = world_capacity(allp)
    scenes = args.scenes.split(",") if args.scenes else sorted({p["scene"] for p in allp})
    problems = [p for s in scenes for p in [q for q in allp if q["scene"] == s][:args.per_scene]]
    if not problems:
        raise SystemExit(f"no problems in scenes {scenes}")
    worlds = [World.from_obstacles(p["obstacles"], cap) for p in problems]
    starts = [jnp.asarray(p["start"], jnp.float32) for p in problems]
    goals = [jnp.asarray(p["goal"], jnp.float32) for p in problems]
    valid = problem_validity(robot, stack_worlds(worlds), jnp.stack(starts), jnp.stack(goals))
    rows, first_paths = [], None
    for spec, (name, kw) in zip(args.variant, variants):
        cfg = dataclasses.replace(GraphPlannerConfig(), **kw)
        t0 = time.perf_counter()
        jax.block_until_ready(jm.plan_path(robot, worlds[0], starts[0], goals[0], cfg, jax.random.PRNGKey(0)))
        compile_s = time.perf_counter() - t0
        ok, times, lengths, paths = [], [], [], []
        for i in range(len(problems)):
            key = jax.random.fold_in(jax.random.PRNGKey(args.seed), i)
            t0 = time.perf_counter()
            r = jax.block_until_ready(jm.plan_path(robot, worlds[i], starts[i], goals[i], cfg, key))
            times.append(time.perf_counter() - t0)
            ok.append(bool(r.success))
            paths.append((int(r.status), int(r.n_waypoints), np.asarray(r.waypoints)))
            if r.success:
                lengths.append(float(r.length))
        first_paths = first_paths if rows else paths
        same = sum(a[0] == b[0] and a[1] == b[1] and np.allclose(a[2], b[2], atol=1e-5)
                   for a, b in zip(paths, first_paths))
        ok = np.array(ok)
        n_valid = int(valid.sum())
        rows.append([name, spec.partition("=")[2] or "(default as is)", f"{int((ok & valid).sum())}/{n_valid}",
                     f"{np.median(times) * 1e3:.4g}", f"{np.mean(lengths):.3f}" if lengths else "-",
                     f"{cfg.node_capacity(1)}", f"{compile_s:.0f}", f"{same}/{len(problems)}"])
        print(rows[-1], flush=True)
    on_cpu = jax.default_backend() == "cpu"
    notes = (f"Measured on {device_name()}. Franka Panda, 61 spheres + self-collision, joint goals; "
             f"{len(problems)} MotionBenchMaker problems (the first {args.per_scene} of {', '.join(scenes)}), "
             f"{int(valid.sum())} valid (start and goal collision-free and within the joint limits); cage Cube1 shrunk 4 cm per edge. "
             f"One `plan_path` call per problem after a warm-up call, key fold_in(PRNGKey({args.seed}), i) for "
             "problem i in every variant. Success over valid problems; time per query (median, the warm-up "
             "excluded); path length (rad, L2) mean over successes; node capacity for one goal; compile: the "
             "warm-up call's wall time; same result: problems whose status and waypoints (to 1e-5) equal the first "
             "variant's." + (" CPU times: this machine's, not the targets' hardware." if on_cpu else ""))
    write_table(args.name or ("graph_variants_cpu" if on_cpu else "graph_variants"),
                "Geometric-planner variants on MotionBenchMaker",
                ["variant", "overrides", "success (valid)", "time / query median (ms)", "path length mean (rad)",
                 "node capacity", "compile (s)", "same result as the first variant"], rows, notes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
