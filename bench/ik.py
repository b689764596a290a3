"""IK benchmark (issue 5): Franka batch 1 .. 2000, ms per batch, solutions/s, success and error
percentiles; collision-free IK in MotionBenchMaker bookshelf_small. Published PyRoki / cuRobo
figures (RTX 4090) are quoted as references only.

    python -m bench.ik            # GPU sizes
    python -m bench.ik --quick    # CPU smoke run
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import numpy as np

from bench._common import LiveRows, time_fn, write_table


def main(argv=None):
    import jaxmotion as jm
    from jaxmotion.world import load_scene
    from jaxmotion.world.world import world_to_obstacles

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    ap.add_argument("--cpu", action="store_true", help="CPU run (batch <= 100) with the pinocchio peer; ik_cpu.md")
    ap.add_argument("--peer-problems", type=int, default=200)
    ap.add_argument("--sizes", default=None, help="comma-separated batch sizes (default 1,10,100,1000,2000)")
    ap.add_argument("--no-world", action="store_true", help="only the rows without a world")
    ap.add_argument("--name", default=None, help="result name (default ik; ik_cpu on a CPU)")
    args = ap.parse_args(argv)
    robot = jm.load_robot("franka_panda")
    sizes = [1, 10] if args.quick else ([1, 10, 100] if args.cpu else [1, 10, 100, 1000, 2000])
    if args.sizes:
        sizes = [int(v) for v in args.sizes.split(",")]
    cfg = jm.IKConfig(num_seeds=8) if args.quick else jm.IKConfig()
    tools = jax.jit(lambda r, q: jm.forward_kinematics(r, q).tool_poses[:, 0])
    name = args.name or ("ik_cpu" if (args.quick or args.cpu) else "ik")
    rows = LiveRows(name, TITLE, HEADER, _notes(cfg))
    # the scene's own obstacle counts as its capacity: the default capacity's empty slots would be most
    # of the collision cost's work
    full = load_scene("mbm_bookshelf_small_0")
    shelf = jm.World.from_obstacles(world_to_obstacles(full), capacity=jm.WorldCapacity(0, 0, 0, 0).fits(full.counts()))
    runs = [("none", None, cfg, sizes), ("bookshelf_small", shelf, cfg, [n for n in sizes if n in (1, 10, 1000)])]
    if args.no_world:
        runs = runs[:1]
    elif not (args.quick or args.cpu):  # the Pallas collision kernels inside IK, same problems
        runs.append(("bookshelf_small, Pallas kernels", shelf, dataclasses.replace(cfg, collision_impl="kernel"),
                     [n for n in sizes if n == 1000]))
    for world_name, world, cfg, run_sizes in runs:
        for n in run_sizes:
            m = n if world is None else 8 * n + 64
            q = jax.random.uniform(jax.random.PRNGKey(n), (m, 7), minval=robot.lower, maxval=robot.upper)
            if world is not None:  # collision-free targets only (most samples collide with the shelf)
                q = q[~jax.jit(jm.in_collision)(robot, world, q)][:n]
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
    _pinocchio_rows(robot, 10 if args.quick else args.peer_problems, rows)
    write_table(name, TITLE, HEADER, rows, notes=_notes(cfg))


TITLE = "Inverse kinematics: Franka panda_hand, random reachable poses"
HEADER = ["world", "batch", "ms/batch", "solutions/s", "success %", "pos err median mm", "pos err p98 mm",
          "rot err median rad", "rot err p98 rad"]


def _notes(cfg):
    from jaxmotion.robot.kinematics import fk_layout

    return (f"FK layout: {fk_layout()}. IKConfig: {cfg.num_seeds} seeds, {cfg.lbfgs.max_iterations} L-BFGS iterations, particle warm start, "
            f"{cfg.refine_iterations} Levenberg-Marquardt steps; "
            "bookshelf rows: collision-free IK in mbm_bookshelf_small_0 (world capacity = its obstacle counts; "
            "targets from collision-free random configurations), success includes collision-free; 'Pallas kernels': the same with IKConfig(collision_impl='kernel').\n"
            "References (published, RTX 4090, PyRoki's benchmark, not measured here): batch 1000 "
            "PyRoki 14.2 ms, cuRobo 26.0 ms.\n"
            "Peer: pinocchio damped-least-squares IK with random restarts (TRAC-IK's recipe; pytracik "
            "has no wheel), one problem at a time on the host CPU, no collision model; its ms/batch is "
            "the median time per problem. Where pinocchio is not installed (the GPU image) the row says so.")


def _pinocchio_rows(robot, n, rows):
    import jaxmotion as jm
    from bench.peers import pinocchio_ik
    from jaxmotion.robot.config import ROBOTS_DIR

    if not pinocchio_ik.AVAILABLE:
        rows.append([f"pinocchio DLS IK (not installed here: {pinocchio_ik.IMPORT_ERROR})"] + ["-"] * 8)
        return
    solver = pinocchio_ik.PinocchioIK(str(ROBOTS_DIR / "franka_panda" / "franka_panda.urdf"), "panda_hand", robot.dof)
    q = jax.random.uniform(jax.random.PRNGKey(7), (n, robot.dof), minval=robot.lower, maxval=robot.upper)
    goals = np.asarray(jm.forward_kinematics(robot, q).tool_poses[:, 0])
    rng = np.random.default_rng(0)
    out = [solver.solve(g, rng) for g in goals]
    ok = np.array([o[1] for o in out])
    t = np.median([o[4] for o in out])
    pe = np.array([o[2] for o in out])[ok] * 1e3
    re = np.array([o[3] for o in out])[ok]
    pct = lambda a, p: float(np.percentile(a, p)) if a.size else float("nan")  # noqa: E731
    rows.append([f"pinocchio DLS IK, CPU, 1 problem/call (none, {n} problems)", 1, t * 1e3, 1 / t, 100 * ok.mean(),
                 pct(pe, 50), pct(pe, 98), pct(re, 50), pct(re, 98)])


if __name__ == "__main__":
    main()
