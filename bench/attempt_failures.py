"""Diagnosis: why a plan's first attempt fails, seed by seed, on MotionBenchMaker problems.

Runs attempt 1 of `plan` (pose goals) stage by stage with the programs `plan_timed` uses (the
same keys), then evaluates every optimised seed of the last trajopt stage and of the one before
(the two `finish_stages` chooses from) on each of the final checks: goal reached, waypoints
collision-free, interpolant collision-free, waypoints and interpolant within limits, motion fits
the output capacity. A seed fails on the first check it does not pass, in that order. The mesh
check of the chosen plan follows (`PlanConfig.mesh_*`).

    python -m bench.attempt_failures --problems 5,50,101,130,400

Writes bench/results/attempt_failures[_cpu].md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CHECKS = ("goal not reached", "waypoints in collision", "interpolant in collision", "waypoints off limits",
          "interpolant off limits", "too long")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--problems", required=True, help="data-set positions (\"3,17,40-45\")")
    p.add_argument("--config", default="default", help="bench.motion_gen's --config")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", default=None)
    args = p.parse_args(argv)

    import jaxmotion as jm
    import jax
    import jax.numpy as jnp
    import numpy as np

    from bench._common import device_name, write_table
    from bench.motion_gen import capacity_for, load_dataset, plan_config
    from jaxmotion.planning import motion_gen as mg
    from jaxmotion.planning import trajopt as to
    from jaxmotion.robot.meshes import load_collision_meshes
    from jaxmotion.world import World

    cfg, cfg_label = plan_config(args.config)
    tc = cfg.trajopt
    robot = jm.load_robot("franka_panda")
    meshes = load_collision_meshes(robot)
    problems, allp = load_dataset("mbm", None, cage_fix=True, only=args.problems)
    cap = capacity_for(allp)
    fk_hand = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[..., 0, :])
    layout = mg.layout_for_batch(cfg.fk_layout, 1)
    sources = [mg.SEED_SOURCES[s] for s in mg._seed_layout(cfg)]

    @jax.jit
    def seed_checks(traj2, dt1, goal_pose, goal_q, world):
        """(2N, 6) bool: each seed passes each of CHECKS (as finish_trajectories evaluates them)."""
        c = to.final_checks(robot, world, traj2, dt1, goal_pose, goal_q, tc, False)
        return jnp.stack([c[k] for k in ("reached", "free", "path_free", "within", "path_within", "fits")], -1)

    rows, first_fail = [], np.zeros((2, len(CHECKS)), int)
    by_source: dict = {}
    for pr in problems:
        world = World.from_obstacles(pr["obstacles"], cap)
        start = jnp.asarray(pr["start"], jnp.float32)
        gp, gq, _, _ = mg._split_goal(robot, mg._as_batch_of_one(fk_hand(jnp.asarray(pr["goal"], jnp.float32))[None]))
        code, start_c, goal_ok, goal_pose, goal_q = mg._t_prepare(robot, world, start, gp[0], gq[0], cfg=cfg,
                                                                  joint_goal=False, meshes=meshes, layout=layout)
        if int(code) != 0 or not bool(goal_ok):
            rows.append([pr["position"], pr["scene"], "invalid start or goal"] + ["-"] * 5)
            continue
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), 0)  # as plan's problem 0
        (res, _, aimed, _, _, mesh_hit), _, (last, last_dt, prev, prev_dt, target_ok) = mg._staged_attempt(
            robot, world, start_c, goal_pose, goal_q, key, 0, mg._no_parts(meshes, world), cfg, False, meshes, layout,
            lambda name, dt: None)
        checks = np.asarray(seed_checks(jnp.concatenate([last, prev]), jnp.concatenate([last_dt, prev_dt]),
                                        goal_pose, aimed, world))
        n = last.shape[0]
        cells = []
        for h in range(2):
            c = checks[h * n:(h + 1) * n]
            fail = [int(np.argmin(r)) if not r.all() else -1 for r in c]
            for f, src in zip(fail, sources):
                if f >= 0:
                    first_fail[h, f] += 1
                by_source.setdefault(src, [0, 0])
                by_source[src][0] += h == 0
                by_source[src][1] += h == 0 and f < 0
            cells.append(", ".join(f"{src}: {'ok' if f < 0 else CHECKS[f]}" for f, src in zip(fail, sources)))
        status = "SUCCESS" if bool(res.success) else ("mesh check" if bool(mesh_hit) else "TRAJOPT_FAIL")
        rows.append([pr["position"], pr["scene"], status, int(np.asarray(target_ok).sum()), cells[0], cells[1]])
        print(" | ".join(map(str, rows[-1])), flush=True)

    summary = ["", "## First failed check, over all seeds", "",
               "| stage | " + " | ".join(CHECKS) + " |", "|---|" + "---|" * len(CHECKS)]
    for h, name in enumerate(("last stage", "stage before")):
        summary.append(f"| {name} | " + " | ".join(str(v) for v in first_fail[h]) + " |")
    summary += ["", "## Last-stage seeds feasible, by seed kind", "", "| seed kind | seeds | feasible |", "|---|---|---|"]
    summary += [f"| {k} | {v[0]} | {v[1]} |" for k, v in by_source.items()]
    graph_note = ("" if cfg.graph_seeds_after <= 0 else " (the first attempt's graph slot holds a straight line to "
                                                         "the first IK target, as the first seed)")
    on_cpu = jax.default_backend() == "cpu"
    name = args.name or ("attempt_failures_cpu" if on_cpu else "attempt_failures")
    notes = (f"Measured on {device_name()}. Config: {cfg_label}; seeds per attempt: {', '.join(sources)}{graph_note}. MotionBenchMaker pose goals "
             f"(--problems {args.problems}), attempt 1 of `plan` with key {args.seed} run stage by stage as "
             "`plan_timed` does, mesh check on. Status: of the attempt (SUCCESS, the mesh check failed the chosen "
             "plan, or no seed passed the sphere-model checks). Per seed: the first of the final checks it fails "
             f"({'; '.join(CHECKS)}) or ok, for the last trajopt stage and the stage before (finish_stages picks "
             "from both).")
    write_table(name, "Why a plan's first attempt fails, seed by seed",
                ["problem", "scene", "attempt 1", "IK targets", "last stage seeds", "stage before seeds"], rows,
                notes, "\n".join(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
