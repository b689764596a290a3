"""Benchmark: the MPC controller (jaxmotion.planning.mpc) in closed loop, and its control-step time.

Scenarios, each simulated with `mpc_rollout` (perfect tracking, dt 0.02 s) from rest:
  reach: random Franka pose goals in free space (goal = FK of the start + U(-0.6, 0.6) rad per joint);
  ball:  a swing of joint 0 by 0.8-1.4 rad past a ball (radius 4-10 cm) placed on the hand's arc
         halfway, kept only where the straight swing collides and start and goal are free.
Per scenario: reached (within tolerance and at rest by the last step), executed states in collision
(sphere model), time to reach, final position / rotation error, smallest clearance.
Timing: one `mpc_step` per call (what a control loop sees, blocked each call) at batch 1, and a
vmapped batch; the peer measured in the same run is replanning with `jaxmotion.plan` (one call).
cuRobo's published MPPI rate (500 Hz, RTX 4090) is quoted as a reference.

    python -m bench.mpc            # default MPCConfig, 20 problems per scenario
    python -m bench.mpc --quick    # CPU smoke sizes
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxmotion as jm
from bench._common import time_fn, write_table

CAP = jm.WorldCapacity(cuboids=1, cylinders=1, capsules=1, spheres=2)
BASE = np.array([-0.6, 0.5, 0.0, -1.6, 0.0, 2.1, 0.785], np.float32)


def reach_problems(robot, n, rng):
    lo, up = np.asarray(robot.lower), np.asarray(robot.upper)
    free = jax.jit(lambda q: ~jm.in_collision(robot, jm.World.empty(CAP), q))
    out = []
    while len(out) < n:
        q0 = np.clip(np.asarray(robot.retract) + rng.uniform(-0.8, 0.8, 7), lo + 0.1, up - 0.1).astype(np.float32)
        qg = np.clip(q0 + rng.uniform(-0.6, 0.6, 7), lo + 0.1, up - 0.1).astype(np.float32)
        if bool(free(jnp.asarray(q0))) and bool(free(jnp.asarray(qg))):
            out.append((q0, qg, jm.World.empty(CAP)))
    return out


def ball_problems(robot, n, rng):
    tool = jax.jit(lambda q: jm.tool_poses(robot, q))
    hits = jax.jit(lambda w, q: jm.in_collision(robot, w, q))
    out = []
    while len(out) < n:
        q0 = BASE + rng.uniform(-0.3, 0.3, 7).astype(np.float32) * np.array([1, 0.5, 1, 0.5, 1, 0.5, 1], np.float32)
        d0 = rng.uniform(0.8, 1.4) * rng.choice([-1, 1])
        qg, qm = q0.copy(), q0.copy()
        qg[0] += d0
        qm[0] += d0 / 2
        if not (robot.lower[0] + 0.05 < qg[0] < robot.upper[0] - 0.05):
            continue
        mid = np.asarray(tool(jnp.asarray(qm)))[0][:3]
        w = jm.World.from_obstacles({"sphere": {"ball": {"position": mid.tolist(), "radius": rng.uniform(0.04, 0.1)}}},
                                    CAP)
        line = np.asarray(hits(w, jnp.asarray(np.linspace(q0, qg, 21))))
        if line[0] or line[-1] or not line.any():
            continue
        out.append((q0, qg, w))
    return out


def run_scenario(robot, problems, cfg, steps):
    tool = jax.jit(lambda q: jm.tool_poses(robot, q))
    hits = jax.jit(lambda w, q: jm.in_collision(robot, w, q))
    dist = jax.jit(lambda w, q: jm.sphere_world_distance(w, jm.forward_kinematics(robot, q).spheres).min(-1))
    rows = []
    for i, (q0, qg, w) in enumerate(problems):
        goal = np.asarray(tool(jnp.asarray(qg)))[0]
        r = jm.mpc_rollout(robot, w, jnp.asarray(q0), jnp.asarray(goal), steps, cfg, key=jax.random.PRNGKey(i))
        q = np.asarray(r.q)
        end = np.asarray(tool(r.q[-1]))[0]
        pe = float(np.linalg.norm(end[:3] - goal[:3]))
        re = float(2 * np.arccos(min(1.0, abs(float(np.dot(end[3:], goal[3:]))))))
        reached = np.asarray(r.reached)
        first = int(np.argmax(reached)) if reached.any() else -1
        n_hit = int(np.asarray(hits(w, r.q)).sum())
        clearance = float(np.asarray(dist(w, r.q)).min()) if int(w.n_obstacles) else float("inf")
        rows.append(dict(reached=bool(reached[-1]) and n_hit == 0, hits=n_hit, t_reach=first * float(cfg.dt),
                         pe=pe, re=re, clearance=clearance, finite=bool(np.all(np.isfinite(q)))))
    return rows


def step_times(robot, world, cfg, batch, repeat):
    goal = np.asarray(jm.tool_poses(robot, jnp.asarray(BASE)))[0]
    q = jnp.asarray(np.asarray(robot.retract))
    if batch == 1:
        state = jm.mpc_init(robot, cfg)
        fn = lambda s: jm.mpc_step(robot, world, s, q, jnp.asarray(goal), config=cfg)  # noqa: E731
        return time_fn(fn, state, repeat=repeat)
    states = jax.vmap(lambda k: jm.mpc_init(robot, cfg, k))(jax.random.split(jax.random.PRNGKey(0), batch))
    qs = jnp.broadcast_to(q, (batch, robot.dof))
    gs = jnp.broadcast_to(jnp.asarray(goal), (batch, 7))
    fn = jax.jit(jax.vmap(lambda s, q, g: jm.mpc_step(robot, world, s, q, g, config=cfg)))
    return time_fn(fn, states, qs, gs, repeat=repeat)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="CPU smoke sizes")
    p.add_argument("--problems", type=int, default=None, help="problems per scenario")
    p.add_argument("--steps", type=int, default=150, help="control steps per rollout")
    p.add_argument("--batch", type=int, default=None, help="vmapped controllers in the batched timing row")
    p.add_argument("--no-peer", action="store_true", help="skip the replanning peer (jaxmotion.plan)")
    p.add_argument("--name", default=None)
    o = p.parse_args(argv)
    robot = jm.load_robot("franka_panda")
    cfg = jm.MPCConfig(horizon=16, num_particles=48) if o.quick else jm.MPCConfig()
    n = o.problems or (4 if o.quick else 20)
    batch = o.batch or (8 if o.quick else 256)
    rng = np.random.default_rng(0)
    scen = {"reach": reach_problems(robot, n, rng), "ball": ball_problems(robot, n, rng)}
    header = ["row", "problems", "reached (and never in collision)", "executed states in collision", "time to reach median (s)",
              "final position error median (mm)", "final rotation error median (rad)", "min clearance (m)",
              "ms per control step (median)", "p90 (ms)"]
    rows = []
    for name, probs in scen.items():
        t0 = time.perf_counter()
        res = run_scenario(robot, probs, cfg, o.steps)
        print(f"{name}: {time.perf_counter() - t0:.1f} s", flush=True)
        ok = [r for r in res if r["reached"]]
        rows.append([f"MPC closed loop: {name}", len(res), f"{len(ok)}/{len(res)}", sum(r["hits"] for r in res),
                     float(np.median([r["t_reach"] for r in ok])) if ok else "-",
                     float(np.median([r["pe"] for r in res]) * 1e3), float(np.median([r["re"] for r in res])),
                     float(min(r["clearance"] for r in res)), "-", "-"])
    world = scen["ball"][0][2]
    for b in (1, batch):
        t = step_times(robot, world, cfg, b, repeat=20 if o.quick else 100)
        rows.append([f"mpc_step, batch {b} ({'one call per step' if b == 1 else 'vmapped, per call'})", "-", "-", "-",
                     "-", "-", "-", "-", t["median"] * 1e3, t["p90"] * 1e3])
    if not o.no_peer:  # the alternative to a reactive controller: replan from scratch every cycle
        from bench.motion_gen import plan_config
        from jaxmotion.planning.motion_gen import PlanConfig

        pcfg = PlanConfig() if not o.quick else plan_config("cpu")[0]
        q0, qg, w = scen["ball"][0]
        goal = np.asarray(jm.tool_poses(robot, jnp.asarray(qg)))[0]
        fn = lambda: jm.plan(robot, w, jnp.asarray(q0), jnp.asarray(goal), pcfg)  # noqa: E731
        t = time_fn(fn, repeat=3 if o.quick else 20, warmup=2)
        rows.append(["peer: replanning with jaxmotion.plan (one call)" + (" (CPU test config)" if o.quick else ""),
                     "-", "-", "-", "-", "-", "-", "-", t["median"] * 1e3, t["p90"] * 1e3])
    rows.append(["cuRobo MPPI, published (RTX 4090; not run here)", "-", "-", "-", "-", "-", "-", "-", 2.0, "-"])
    notes = (f"Franka Panda, 61 spheres + self-collision. MPCConfig: {cfg}. {o.steps} control steps per rollout "
             f"({o.steps * float(cfg.dt):.1f} s simulated), perfect tracking (each command is the next measured state). "
             "reached: within 5 mm / 0.05 rad of the goal pose and at rest (0.05 rad/s) at the last step, with no "
             "executed state in collision. Step times: wall time of one jitted call, blocked (a control loop's latency).")
    write_table(o.name or ("mpc_cpu" if jax.default_backend() == "cpu" else "mpc"),
                "MPC (MPPI) in closed loop, and its control-step time", header, rows, notes)


if __name__ == "__main__":
    main()
