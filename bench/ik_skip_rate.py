"""How often motion generation's IK pose phase already leaves >= K successful, collision-free seeds
(`IKConfig.collision_skip_at`): PlanConfig().ik's LM pose phase on MotionBenchMaker pose goals (FK of
the goal joints), each problem's world checked on the seeds afterwards.

    python -m bench.ik_skip_rate --limit 10     # the first 10 problems per scene; writes ik_skip_rate_cpu.md
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from bench._common import write_table

KS = (1, 3, 4, 8, 12, 16)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--limit", type=int, default=10, help="problems per scene")
    ap.add_argument("--name", default=None, help="result name (default ik_skip_rate[_cpu])")
    args = ap.parse_args(argv)
    import jaxmotion as jm
    from bench.graph import load_problems
    from bench.motion_gen import capacity_for
    from jaxmotion.world import World
    from jaxmotion.world.world import stack_worlds

    robot = jm.load_robot("franka_panda")
    probs = load_problems(args.limit)
    cap = capacity_for(load_problems(None))
    worlds = stack_worlds([World.from_obstacles(p["obstacles"], cap) for p in probs])
    gq = jnp.asarray([p["goal"] for p in probs], jnp.float32)
    gp = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[..., 0, :])(gq)
    # the pose phase alone: the same IKConfig without a world ends after its LM phase (lm_seeds, top-k)
    cfg = dataclasses.replace(jm.PlanConfig().ik, return_seeds=True)
    res = jm.solve_ik(robot, gp, None, config=cfg, key=jax.random.PRNGKey(0))
    hit = jax.jit(jax.vmap(lambda w, q: jm.in_collision(robot, w, q)))(worlds, res.seeds)
    count = np.sum(np.asarray(res.seed_success) & ~np.asarray(hit), -1)
    scenes = [p["scene"] for p in probs]
    rows = []
    for s in list(dict.fromkeys(scenes)) + ["all"]:
        c = count if s == "all" else count[[i for i, x in enumerate(scenes) if x == s]]
        rows.append([s, len(c), float(np.min(c)), float(np.median(c))] + [100 * float(np.mean(c >= k)) for k in KS])
    header = ["scene", "problems", "ok seeds min", "ok seeds median"] + [f"skip % at K={k}" for k in KS]
    on_cpu = jax.default_backend() == "cpu"
    write_table(args.name or ("ik_skip_rate_cpu" if on_cpu else "ik_skip_rate"),
                "IK pose phase: successful collision-free seeds before the collision phase", header, rows,
                notes=(f"PlanConfig().ik ({cfg.lm_seeds} LM seeds, {cfg.num_seeds} go on, {cfg.lm_iterations} LM steps), "
                       f"the first {args.limit} MotionBenchMaker problems per scene (cage Cube1 shrunk 4 cm), pose "
                       "goal = FK of the goal joints, key 0 (plan draws other keys); 'ok seeds': of the "
                       f"{cfg.num_seeds}, at the pose (5 mm / 0.05 rad), within limits and collision-free in the "
                       "problem's world (jm.in_collision); 'skip % at K': problems whose collision phase "
                       "IKConfig.collision_skip_at=K skips."))


if __name__ == "__main__":
    main()
