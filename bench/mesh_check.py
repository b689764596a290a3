"""The planner's mesh check (jaxmotion.costs.mesh_collision) beside python-fcl on MotionBenchMaker.

Per problem, rest-to-rest minimum-jerk straight joint lines from the start to 10%, 30% and 100% of the
way to the goal (timed to the Franka's velocity / acceleration / jerk limits, sampled at 0.025 s: the
planner's output layout); the full lines mostly cut through obstacles, the short ones mostly stay
clear near them, so both answers occur. Each trajectory is checked for mesh-world collision
on the 1 ms quintic re-interpolation (the grid jaxmotion.validate uses):

* jaxmotion, one trajectory per jitted call (latency) and all of them in one vmapped call (batched);
* the peer, in the same run: jaxmotion.validate's MeshValidator (python-fcl BVH meshes against exact
  primitives, AABB broad phase) on the same 1 ms samples, one process, world collision only.

Reports agreement (the jitted check must flag every trajectory fcl flags; it may flag more where
capsules / spheres are bounded by cylinders or an obstacle sits inside a mesh), and timings.
`python -m bench.mesh_check [--limit N]` writes bench/results/mesh_check[_cpu].md.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def straight_lines(robot, starts, goals, dt: float = 0.025, cap: int = 400):
    """Rest-to-rest minimum-jerk straight joint lines, timed to the robot's velocity / acceleration /
    jerk limits (5% spare, at least 2 steps) and sampled at `dt`, holding the goal after the motion:
    float32 q, qd, qdd, qddd (B, cap, dof), lengths (B,) and durations (B,) s."""
    q0, q1 = np.asarray(starts, np.float64), np.asarray(goals, np.float64)
    B, dof = q0.shape
    d = np.abs(q1 - q0)
    v, a, j = (np.asarray(x, np.float64) for x in (robot.velocity_limit, robot.acceleration_limit, robot.jerk_limit))
    T = 1.05 * np.max(np.stack([1.875 * d / v, np.sqrt(5.78 * d / a), np.cbrt(60 * d / j)]), axis=(0, 2))
    n = np.minimum(np.maximum(np.ceil(T / dt).astype(int), 2) + 1, cap)
    T = (n - 1) * dt
    q, qd, qdd, qddd = (np.zeros((B, cap, dof)) for _ in range(4))
    for b in range(B):
        s = np.linspace(0.0, 1.0, n[b])[:, None]
        dq = (q1[b] - q0[b])[None]
        q[b, :n[b]] = q0[b] + (10 * s**3 - 15 * s**4 + 6 * s**5) * dq
        q[b, n[b]:] = q1[b]
        qd[b, :n[b]] = (30 * s**2 - 60 * s**3 + 30 * s**4) / T[b] * dq
        qdd[b, :n[b]] = (60 * s - 180 * s**2 + 120 * s**3) / T[b] ** 2 * dq
        qddd[b, :n[b]] = (60 - 360 * s + 360 * s**2) / T[b] ** 3 * dq
    return (*(x.astype(np.float32) for x in (q, qd, qdd, qddd)), n, T)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--limit", type=int, default=10, help="problems per scene (0: all 700)")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes (median)")
    ap.add_argument("--no-fcl", action="store_true")
    ap.add_argument("--name", default=None)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import jaxmotion as jm
    from bench._common import block, write_table
    from bench.motion_gen import capacity_for, load_dataset
    from jaxmotion.costs.mesh_collision import DEFAULT_MARGIN, trajectory_mesh_collision
    from jaxmotion.validate import FCL_AVAILABLE, quintic_resample
    from jaxmotion.world import stack_worlds

    on_cpu = jax.default_backend() == "cpu"
    name = args.name or ("mesh_check_cpu" if on_cpu else "mesh_check")
    problems, allp = load_dataset("mbm", args.limit or None, cage_fix=True)
    robot = jm.load_robot("franka_panda")
    meshes = jm.load_collision_meshes(robot)
    cap = capacity_for(allp)
    worlds = [jm.World.from_obstacles(p["obstacles"], cap) for p in problems]
    fracs = (0.1, 0.3, 1.0)
    s0 = np.asarray([p["start"] for p in problems for _ in fracs], np.float64)
    g0 = np.asarray([p["goal"] for p in problems for _ in fracs], np.float64)
    f = np.tile(fracs, len(problems))[:, None]
    q, qd, qdd, _, length, _ = straight_lines(robot, s0, s0 + f * (g0 - s0))
    worlds = [w for w in worlds for _ in fracs]
    n = len(worlds)
    dt = 0.025
    one = jax.jit(lambda m, w, a, b, c, ln: trajectory_mesh_collision(m, robot, w, a, b, c, dt, ln))
    many = jax.jit(jax.vmap(lambda m, w, a, b, c, ln: trajectory_mesh_collision(m, robot, w, a, b, c, dt, ln),
                            in_axes=(None, 0, 0, 0, 0, 0)))
    dq, dqd, dqdd, dlen = (jnp.asarray(x) for x in (q, qd, qdd, length))
    bw = stack_worlds(worlds)

    t0 = time.perf_counter()
    block(one(meshes, worlds[0], dq[0], dqd[0], dqdd[0], dlen[0]))
    compile_one = time.perf_counter() - t0
    lat, hits = [], np.zeros(n, bool)
    for rep in range(args.repeats):
        times = []
        for i in range(n):
            t1 = time.perf_counter()
            hits[i] = bool(block(one(meshes, worlds[i], dq[i], dqd[i], dqdd[i], dlen[i])))
            times.append(time.perf_counter() - t1)
        lat.append(times)
    lat = np.median(np.asarray(lat), axis=0)
    t0 = time.perf_counter()
    batched_hits = np.asarray(block(many(meshes, bw, dq, dqd, dqdd, dlen)))
    compile_many = time.perf_counter() - t0
    bt = []
    for rep in range(args.repeats):
        t1 = time.perf_counter()
        block(many(meshes, bw, dq, dqd, dqdd, dlen))
        bt.append(time.perf_counter() - t1)
    batched = float(np.median(bt))
    samples = int(sum((ln - 1) * 25 + 1 for ln in length))

    rows = [["jaxmotion trajectory_mesh_collision, one per call", n, samples, int(hits.sum()),
             f"{np.median(lat) * 1e3:.2f}", f"{np.percentile(lat, 98) * 1e3:.2f}", "-", f"{compile_one:.1f}"],
            [f"jaxmotion, all {n} in one vmapped call", n, samples, int(batched_hits.sum()),
             f"{batched / n * 1e3:.3f} (per trajectory)", "-", f"{batched * 1e3:.1f}", f"{compile_many:.1f}"]]
    notes = []
    if FCL_AVAILABLE and not args.no_fcl:
        V = jm.MeshValidator(robot)
        ref, ft = np.zeros(n, bool), []
        for i in range(n):
            _, x = quintic_resample(q[i, :length[i]], qd[i, :length[i]], qdd[i, :length[i]], dt)
            t1 = time.perf_counter()
            V.set_world(worlds[i])
            Ro, to = V._part_poses(x)  # float64 FK of every sample, then the scan up to its first hit
            ref[i] = bool(V._scan(Ro, to, world=True, self_collision=False, stop_at_first=True)[0].any())
            ft.append(time.perf_counter() - t1)
        rows.append(["python-fcl MeshValidator (CPU, one process), 1 ms samples up to the first hit", n, samples, int(ref.sum()),
                     f"{np.median(ft) * 1e3:.2f}", f"{np.percentile(ft, 98) * 1e3:.2f}", f"{sum(ft) * 1e3:.1f}", "-"])
        missed = int(np.sum(ref & ~hits))
        extra = int(np.sum(hits & ~ref))
        notes.append(f"Agreement with python-fcl: {int(np.sum(ref == hits))}/{n} trajectories; collisions fcl finds "
                     f"that the jitted check misses: {missed}; flagged by the jitted check only: {extra}.")
    notes.append(f"Batched and one-per-call verdicts agree on {int(np.sum(batched_hits == hits))}/{n}.")
    desc = (f"{len(problems)} MotionBenchMaker problems ({'all' if not args.limit else f'first {args.limit} per scene'}), "
            f"Franka Panda collision meshes (11 parts, up to 300 triangles), worlds of capacity {cap}; per problem "
            f"{len(fracs)} minimum-jerk straight joint lines from the start to {', '.join(f'{x:.0%}' for x in fracs)} "
            f"of the way to the goal, at the 0.025 s output dt, each checked on its 1 ms "
            f"quintic re-interpolation ({samples} samples in all), world collision only, margin "
            f"{DEFAULT_MARGIN * 1e3:g} mm. Times: median over {args.repeats} passes; the jitted check stops at the first "
            f"hit, and so does fcl (FK of all samples, then AABB-pruned BVH tests in time order).")
    write_table(name, "Mesh check: jitted (jaxmotion) vs python-fcl", ["check", "trajectories", "1 ms samples",
                "in collision", "time median (ms)", "p98 (ms)", "total (ms)", "compile (s)"], rows,
                notes=desc + "\n\n" + " ".join(notes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
