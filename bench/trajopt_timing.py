"""Benchmark: trajectory-timing variants of the planner side by side on MotionBenchMaker problems.

Each variant is a set of `TrajOptConfig` overrides on one PlanConfig (`bench.motion_gen --config`),
run as one `plan_batch` call over the first problems of every scene, then checked by the mesh
validator (`jaxmotion.validate`). Reports per variant: success, validated plans, motion time, max
acceleration / jerk, and where the motion time goes (`bench.motion_time`: the endpoint and path lower
bounds, velocity-limit use, which limit the final retime binds). The baseline variant is the peer: the
timing before the change being judged.

    python -m bench.trajopt_timing --config cpu --per-scene 2 --goal joint \\
        --variant "previous=seed_timing=minimum_jerk,respace_timing=none" --variant "default=" \\
        --variant "finetune 0.85=finetune_dt_scale=0.85"

Writes bench/results/trajopt_timing[_cpu].md.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def parse_variant(spec: str, base_trajopt):
    """'name=field=value,field=value' -> (name, overrides dict typed as the TrajOptConfig's fields);
    'lbfgs.field=value' overrides a field of its LBFGSConfig."""
    from bench._common import typed_override

    name, _, rest = spec.partition("=")
    kw, lbfgs_kw = {}, {}
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        target, field, out = (base_trajopt.lbfgs, k[6:], lbfgs_kw) if k.startswith("lbfgs.") else (base_trajopt, k, kw)
        if not hasattr(target, field) or field == "lbfgs":
            raise SystemExit(f"unknown TrajOptConfig field {k!r} in --variant {spec!r}")
        out[field] = typed_override(getattr(target, field), v, spec)
    if lbfgs_kw:
        kw["lbfgs"] = dataclasses.replace(base_trajopt.lbfgs, **lbfgs_kw)
    return name, kw


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="cpu", help="bench.motion_gen's --config")
    ap.add_argument("--per-scene", type=int, default=2)
    ap.add_argument("--goal", default="joint", choices=["joint", "pose"])
    ap.add_argument("--variant", action="append", required=True, help="name=field=value,... (TrajOptConfig)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--name", default=None)
    args = ap.parse_args(argv)

    import jaxmotion as jm
    import jax
    import jax.numpy as jnp
    import numpy as np

    from bench._common import device_name, write_table
    from bench.motion_time import anatomy, summary
    from bench.motion_gen import capacity_for, load_dataset, plan_config, run_validation, trajectory_metrics
    from jaxmotion.validate import FCL_AVAILABLE, world_arrays
    from jaxmotion.world import World, stack_worlds

    base, label = plan_config(args.config)
    variants = [parse_variant(v, base.trajopt) for v in args.variant]
    robot = jm.load_robot("franka_panda")
    problems, allp = load_dataset("mbm", args.per_scene, cage_fix=True)
    cap = capacity_for(allp)
    worlds = [World.from_obstacles(p["obstacles"], cap) for p in problems]
    W = stack_worlds(worlds)
    starts = jnp.asarray([p["start"] for p in problems], jnp.float32)
    goal_q = jnp.asarray([p["goal"] for p in problems], jnp.float32)
    fk = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[..., 0, :])
    goal_pose = fk(goal_q)
    goals = jm.JointGoal(goal_q) if args.goal == "joint" else goal_pose
    warr = [world_arrays(w) for w in worlds]
    on_cpu = jax.default_backend() == "cpu"
    workers = 1 if on_cpu else max(1, (os.cpu_count() or 2) - 2)  # bench.motion_gen's validation workers
    n = len(problems)
    rows = []
    for spec, (name, kw) in zip(args.variant, variants):
        cfg = dataclasses.replace(base, trajopt=dataclasses.replace(base.trajopt, **kw))
        t0 = time.perf_counter()
        res = jax.block_until_ready(jm.plan_batch(robot, W, starts, goals, cfg, jax.random.PRNGKey(args.seed)))
        wall = time.perf_counter() - t0
        ok = np.asarray(res.success)
        length = np.maximum(np.asarray(res.length), 1)
        trajs = {i: tuple(np.asarray(getattr(res, k))[i, :length[i]] for k in ("q", "qd", "qdd", "qddd"))
                 for i in np.flatnonzero(ok)}
        metrics = [trajectory_metrics(*t) for t in trajs.values()]
        valid = {}
        if FCL_AVAILABLE:
            goal_arr = np.asarray(goal_q if args.goal == "joint" else goal_pose)
            jobs = [(i, t, float(res.dt[i]), warr[i], args.goal, goal_arr[i], np.asarray(starts[i]))
                    for i, t in trajs.items()]
            valid, _ = run_validation(jobs, workers, {}, math.inf)
        mt = np.asarray(res.motion_time)[ok]
        an = summary([anatomy(np.asarray(res.coarse[i]), float(res.coarse_dt[i]), robot) for i in trajs])
        mean = lambda x: f"{np.mean(x):.3g}" if len(x) else "-"  # noqa: E731
        rows.append([name, spec.partition("=")[2] or "(config as is)",
                     f"{ok.sum()}/{n}", f"{sum(r['valid'] for r in valid.values())}/{n}" if FCL_AVAILABLE else "not run",
                     mean(mt), f"{np.median(mt):.3g}" if len(mt) else "-", mean([m["max_acc"] for m in metrics]),
                     mean([m["max_jerk"] for m in metrics]), f"{an['endpoint_bound']:.3g}", f"{an['path_bound']:.3g}",
                     f"{an['over_path']:.3g}", f"{an['velocity_use']:.3g}", an["binding"], f"{wall:.0f}"])
        print(rows[-1], flush=True)
    notes = (f"Measured on {device_name()}. Config: {label}, TrajOptConfig overrides per variant. "
             f"{n} MotionBenchMaker problems (the first {args.per_scene} of each scene), "
             f"{args.goal} goals, one plan_batch call per variant (key {args.seed}). Success: the planner's "
             "flag; validated: the mesh validator passes (meshes at the output dt and at 1 ms, limits, goal). "
             "Motion time, max |acceleration| (rad/s^2) and max |jerk| (rad/s^3, at the output samples) are "
             "over successful plans. Where the motion time goes (bench/motion_time.py, means over successful plans): "
             "endpoint bound, the least rest-to-rest time between the plan's start and end under the limits (largest "
             "per-joint S-curve time); path bound, the plan's own path with some joint always at its velocity limit plus "
             "two S-curve speed ramps; motion / path, the mean ratio of the two; velocity use, the mean over the motion of "
             "max_j |qd_j| / vmax_j; binding, how many plans' final retime is tight on velocity (v), acceleration (a) or "
             "jerk (j). Wall time includes the variant's compile. A small sample with one key: "
             "differences of one problem are noise.")
    write_table(args.name or ("trajopt_timing_cpu" if on_cpu else "trajopt_timing"),
                "Trajectory-timing variants on MotionBenchMaker",
                ["variant", "overrides", "success", "validated", "motion time mean (s)", "median (s)",
                 "max acc mean", "max jerk mean", "endpoint bound (s)", "path bound (s)", "motion / path",
                 "velocity use", "binding", "wall (s)"], rows, notes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
