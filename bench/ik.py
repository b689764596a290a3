"""IK benchmark (issue 5): Franka batch 1 .. 2000, ms per batch, solutions/s, success and error
percentiles; collision-free IK in MotionBenchMaker bookshelf_small. Published PyRoki / cuRobo
figures (RTX 4090) are quoted as references only.

    python -m bench.ik            # GPU sizes
    python -m bench.ik --quick    # CPU smoke run
    python -m bench.ik --mbm 1    # collision-free IK on the 700 MotionBenchMaker goals (ik_mbm.md)
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import numpy as np

from bench._common import LiveRows, time_fn, write_table


def main(argv=None):
    import jaxmotion as jm

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    ap.add_argument("--cpu", action="store_true", help="CPU run (batch <= 100) with the pinocchio peer; ik_cpu.md")
    ap.add_argument("--peer-problems", type=int, default=200)
    ap.add_argument("--sizes", default=None, help="comma-separated batch sizes (default 1,10,100,1000,2000)")
    ap.add_argument("--no-world", action="store_true", help="only the rows without a world")
    ap.add_argument("--name", default=None, help="result name (default ik; ik_cpu on a CPU)")
    ap.add_argument("--mbm", type=int, default=0, metavar="K",
                    help="instead: collision-free IK on every K-th MotionBenchMaker goal, each in its own world")
    ap.add_argument("--repeat", type=int, default=5, help="--mbm: timed calls")
    ap.add_argument("--overhead", action="store_true",
                    help="also a tiny query (4 seeds, 2 LM steps, no world) as called and inside the caller's jit: "
                         "the host's share of a call")
    ap.add_argument("--lm-seeds", type=int, default=None, metavar="K",
                    help="--mbm: also a row with IKConfig(lm_seeds=K) (K LM seeds, the num_seeds nearest the goal go on)")
    ap.add_argument("--collision-seeds", default=None, metavar="K[,K...]",
                    help="also rows with IKConfig(collision_seeds=K) (the collision phase on K of the num_seeds "
                         "seeds): bookshelf rows, or with --mbm rows of their own")
    ap.add_argument("--lm", type=int, default=None, metavar="K",
                    help="also rows with IKConfig(lm_iterations=K, lm_impl='auto') (K LM steps in the pose phase, "
                         "the kernel on a GPU; 0: the particle + L-BFGS pose phase); with --mbm in place of the "
                         "pose_first_fraction=0 row")
    ap.add_argument("--values-first", action="store_true",
                    help="also bookshelf rows with the L-BFGS line search values-first (LBFGSConfig.trial_gradients="
                         "False: values at every trial, one gradient at the chosen one) instead of the GPU default "
                         "(every trial's gradient)")
    ap.add_argument("--compact", action="store_true",
                    help="also bookshelf rows without the collision-phase compaction (IKConfig."
                         "collision_batch_fraction=0: the phase vmapped over the batch) and without the skip "
                         "(collision_skip_at=0: every problem's phase runs)")
    ap.add_argument("--only", default=None, metavar="TEXT",
                    help="run only the rows whose world label contains TEXT (e.g. 'values-first')")
    ap.add_argument("--skip", default=None, metavar="TEXT",
                    help="leave out the rows whose world label contains TEXT (e.g. 'Pallas')")
    args = ap.parse_args(argv)
    robot = jm.load_robot("franka_panda")
    if args.mbm:
        return _mbm(robot, args)
    sizes = [1, 10] if args.quick else ([1, 10, 100] if args.cpu else [1, 10, 100, 1000, 2000])
    if args.sizes:
        sizes = [int(v) for v in args.sizes.split(",")]
    cfg = jm.IKConfig(num_seeds=8) if args.quick else jm.IKConfig()
    tools = jax.jit(lambda r, q: jm.forward_kinematics(r, q).tool_poses[:, 0])
    name = args.name or ("ik_cpu" if (args.quick or args.cpu) else "ik")
    rows = LiveRows(name, TITLE, HEADER, _notes(cfg))
    shelf = bookshelf_world()
    # bookshelf: batches 1, 10, 1000 of the default sizes, or every size --sizes names
    shelf_sizes = sizes if args.sizes else [n for n in sizes if n in (1, 10, 1000)]
    runs = [("none", None, cfg, sizes), ("bookshelf_small", shelf, cfg, shelf_sizes)]
    if args.no_world:
        runs = runs[:1]
    elif not (args.quick or args.cpu):  # the Pallas collision kernels inside IK, same problems
        runs.append(("bookshelf_small, Pallas kernels", shelf, dataclasses.replace(cfg, collision_impl="kernel"),
                     [n for n in sizes if n == 1000]))
    for k in _ks(args.collision_seeds):
        runs += [(f"{w}, collision_seeds={k}", wd, dataclasses.replace(c, collision_seeds=k), sz)
                 for w, wd, c, sz in runs[:] if wd is not None and c.collision_seeds == cfg.collision_seeds]
    if args.compact:
        base = [r for r in runs if r[1] is not None and r[2] == cfg]
        runs += [(f"{w}, collision_batch_fraction=0 (skip at {c.collision_skip_at}, phase vmapped)", wd,
                  dataclasses.replace(c, collision_batch_fraction=0.0), sz) for w, wd, c, sz in base]
        runs += [(f"{w}, collision_skip_at=0 (every problem's phase)", wd, dataclasses.replace(c, collision_skip_at=0),
                  sz) for w, wd, c, sz in base]
    if args.values_first:
        runs += [(f"{w}, values-first line search", wd, dataclasses.replace(
                     c, lbfgs=dataclasses.replace(c.lbfgs, trial_gradients=False)), sz)
                 for w, wd, c, sz in runs[:] if wd is not None and c.collision_impl == cfg.collision_impl]
    if args.lm is not None:
        lm_cfg = dataclasses.replace(cfg, lm_iterations=args.lm, lm_impl="auto")  # the kernel on a GPU
        what = f"LM pose phase ({args.lm} steps, lm_impl auto)" if args.lm else "particle + L-BFGS pose phase"
        runs += [(f"{w}, {what}", wd, lm_cfg, sz) for w, wd, c, sz in runs if c.collision_impl == cfg.collision_impl]
    if args.only:
        runs = [r for r in runs if args.only in r[0]]
    if args.skip:
        runs = [r for r in runs if args.skip not in r[0]]
    for world_name, world, run_cfg, run_sizes in runs:
        for n in run_sizes:
            goals = random_goals(robot, n, world)
            fn = lambda g: jm.solve_ik(robot, g, world, run_cfg)  # noqa: E731
            t = time_fn(fn, goals, repeat=5)["median"]
            res = fn(goals)
            ok = np.asarray(res.success)
            rows.append(_row(world_name, len(goals), t, ok, np.asarray(res.position_error)[ok] * 1e3,
                             np.asarray(res.rotation_error)[ok]))
    if args.overhead:  # the host's share of one query: a tiny solve as a user calls it, and inside one jit
        tiny = jm.IKConfig(num_seeds=4, lm_iterations=2)
        q = jax.random.uniform(jax.random.PRNGKey(3), (1, 7), minval=robot.lower, maxval=robot.upper)
        goals = tools(robot, q)
        in_jit = jax.jit(lambda r, g: jm.solve_ik(r, g, None, tiny))
        for label, fn in (("solve_ik as called", lambda g: jm.solve_ik(robot, g, None, tiny)),
                          ("inside the caller's jit (one dispatch: the floor)", lambda g: in_jit(robot, g))):
            t = time_fn(fn, goals, repeat=200)["median"]
            rows.append([f"none, 4 seeds x 2 LM steps (host overhead), {label}", 1, t * 1e3, 1 / t, "-", "-", "-",
                         "-", "-"])
    _pinocchio_rows(robot, 10 if args.quick else args.peer_problems, rows)
    _tracik_rows(robot, 10 if args.quick else args.peer_problems, rows)
    write_table(name, TITLE, HEADER, rows, notes=_notes(cfg))


TITLE = "Inverse kinematics: Franka panda_hand, random reachable poses"
HEADER = ["world", "batch", "ms/batch", "solutions/s", "success %", "pos err median mm", "pos err p98 mm",
          "rot err median rad", "rot err p98 rad"]


def bookshelf_world():
    """mbm_bookshelf_small_0 with its own obstacle counts as the capacity: the default capacity's empty
    slots would be most of the collision cost's work."""
    import jaxmotion as jm
    from jaxmotion.world import load_scene
    from jaxmotion.world.world import world_to_obstacles

    full = load_scene("mbm_bookshelf_small_0")
    return jm.World.from_obstacles(world_to_obstacles(full), capacity=jm.WorldCapacity(0, 0, 0, 0).fits(full.counts()))


def random_goals(robot, n: int, world=None):
    """(n, 7) tool poses: FK of random configurations (key n), with a world only collision-free ones."""
    import jaxmotion as jm

    m = n if world is None else 8 * n + 64
    q = jax.random.uniform(jax.random.PRNGKey(n), (m, robot.dof), minval=robot.lower, maxval=robot.upper)
    if world is not None:  # collision-free targets only (most samples collide with the shelf)
        q = q[~jax.jit(jm.in_collision)(robot, world, q)][:n]
    return jax.jit(lambda r, q: jm.forward_kinematics(r, q).tool_poses[:, 0])(robot, q)


def _notes(cfg):
    from jaxmotion.robot.kinematics import fk_layout

    pose = (f"{cfg.lm_iterations} Levenberg-Marquardt steps from the seeds (lm_impl '{cfg.lm_impl}'; "
            "no world: the whole solve)" if cfg.lm_iterations else "particle warm start and L-BFGS")
    return (f"FK layout: {fk_layout()}. IKConfig: {cfg.num_seeds} seeds; pose phase: {pose}; with a world then "
            f"{cfg.lbfgs.max_iterations - cfg.pose_first_iterations()} L-BFGS iterations on the full cost and "
            f"{cfg.refine_iterations} LM polish steps for {cfg.collision_seeds or 'all'} of the seeds (collision_seeds), "
            f"skipped for problems with >= {cfg.collision_skip_at} successful seeds after the pose phase "
            f"(collision_skip_at; 0: never), the others gathered into calls of ceil(batch x "
            f"{cfg.collision_batch_fraction}) problems (collision_batch_fraction); rows naming a pose phase: IKConfig(lm_iterations=K, lm_impl='auto') "
            "(jaxmotion_kernels.pose_lm, the kernel on a GPU; K = 0: the particle + L-BFGS pose phase); "
            "bookshelf rows: collision-free IK in mbm_bookshelf_small_0 (world capacity = its obstacle counts; "
            "targets from collision-free random configurations), success includes collision-free; 'Pallas kernels': the same with IKConfig(collision_impl='kernel').\n"
            "References (published, RTX 4090, PyRoki's benchmark, not measured here): batch 1000 "
            "PyRoki 14.2 ms, cuRobo 26.0 ms.\n"
            "Peer: pinocchio damped-least-squares IK with random restarts (TRAC-IK's recipe), one problem at a "
            "time on the host CPU, no collision model; its ms/batch is "
            "the median time per problem. Where pinocchio is not installed (the GPU image) the row says so.\n"
            "Peer: TRAC-IK (pytracik: KDL Newton + SQP from one random seed within the limits, random restarts "
            "until its 5 ms timeout, epsilon 1e-5), one problem at a time on the host CPU, no collision model; "
            "success and errors with jaxmotion's tolerances and FK of its answer; ms/batch is the median time "
            "per problem, failures included. Where pytracik is not installed the row says so.")


def _row(label, batch: int, seconds: float, ok, pe_mm, re):
    """A table row: ms per batch, solutions/s, success % of `ok`, median / p98 of the successful
    problems' position (mm) and rotation errors."""
    pct = lambda a, p: float(np.percentile(a, p)) if a.size else float("nan")  # noqa: E731
    return [label, batch, seconds * 1e3, batch / seconds, 100 * np.mean(ok), pct(pe_mm, 50), pct(pe_mm, 98),
            pct(re, 50), pct(re, 98)]


def _peer_goals(robot, n: int) -> np.ndarray:
    """(n, 7) reachable tool poses for the CPU peers (FK of random configurations, key 7)."""
    import jaxmotion as jm

    q = jax.random.uniform(jax.random.PRNGKey(7), (n, robot.dof), minval=robot.lower, maxval=robot.upper)
    return np.asarray(jm.forward_kinematics(robot, q).tool_poses[:, 0])


def _pinocchio_rows(robot, n, rows):
    from bench.peers import pinocchio_ik
    from jaxmotion.robot.config import ROBOTS_DIR

    if not pinocchio_ik.AVAILABLE:
        rows.append([f"pinocchio DLS IK (not installed here: {pinocchio_ik.IMPORT_ERROR})"] + ["-"] * 8)
        return
    solver = pinocchio_ik.PinocchioIK(str(ROBOTS_DIR / "franka_panda" / "franka_panda.urdf"), "panda_hand", robot.dof)
    rng = np.random.default_rng(0)
    out = [solver.solve(g, rng) for g in _peer_goals(robot, n)]
    ok = np.array([o[1] for o in out])
    rows.append(_row(f"pinocchio DLS IK, CPU, 1 problem/call (none, {n} problems)", 1,
                     np.median([o[4] for o in out]), ok, np.array([o[2] for o in out])[ok] * 1e3,
                     np.array([o[3] for o in out])[ok]))


def _tracik_rows(robot, n, rows):
    import jax.numpy as jnp

    import jaxmotion as jm
    from bench.peers import tracik_ik
    from jaxmotion.costs.pose import pose_errors
    from jaxmotion.robot.config import ROBOTS_DIR

    if not tracik_ik.AVAILABLE:
        rows.append([f"TRAC-IK (not installed here: {tracik_ik.IMPORT_ERROR})"] + ["-"] * 8)
        return
    solver = tracik_ik.TracIKPeer(str(ROBOTS_DIR / "franka_panda" / "franka_panda.urdf"), "panda_link0", "panda_hand",
                                  np.asarray(robot.lower), np.asarray(robot.upper))
    goals = _peer_goals(robot, n)
    rng = np.random.default_rng(0)
    out = [solver.solve(g, rng) for g in goals]
    found = np.array([o[0] is not None for o in out])
    qs = np.stack([o[0] if o[0] is not None else np.asarray(robot.retract) for o in out]).astype(np.float32)
    pe, re = (np.asarray(a) for a in pose_errors(jm.forward_kinematics(robot, jnp.asarray(qs)).tool_poses[:, 0],
                                                 jnp.asarray(goals)))
    within = np.all((qs >= np.asarray(robot.lower) - 1e-6) & (qs <= np.asarray(robot.upper) + 1e-6), axis=-1)
    ok = found & within & (pe <= 5e-3) & (re <= 0.05)
    rows.append(_row(f"TRAC-IK (pytracik), CPU, 1 problem/call (none, {n} problems)", 1,
                     np.median([o[1] for o in out]), ok, pe[ok] * 1e3, re[ok]))


def _ks(text):
    """'2,4' -> [4, 2] (most first: a run cut at its time limit keeps the rows nearest the default's
    seed count; 0 = all seeds counts as the most); None -> []."""
    return sorted((int(v) for v in text.split(",")), key=lambda k: (k != 0, -k)) if text else []


MBM_HEADER = ["config", "problems", "ms/batch", "success %", "bookshelf_small", "bookshelf_tall", "bookshelf_thin",
              "box", "cage", "table_pick", "table_under_pick", "pos err p98 mm", "rot err p98 rad",
              "ok seeds median", "ok seeds p10", "ok seeds min"]


def _mbm(robot, args):
    """Collision-free IK on MotionBenchMaker goals (FK of each problem's goal joints, panda_hand), every
    problem in its own world, all in one vmapped call; the default IKConfig and the one without the
    pose-first phase. The goal joints themselves are a collision-free solution of every valid problem."""
    import jax.numpy as jnp

    import jaxmotion as jm
    from bench._common import device_name
    from bench.motion_gen import capacity_for, load_dataset
    from jaxmotion.world.world import World, stack_worlds

    problems, allp = load_dataset("mbm", None, cage_fix=True)
    problems = problems[::args.mbm]
    cap = capacity_for(allp)
    worlds = stack_worlds([World.from_obstacles(p["obstacles"], cap) for p in problems])
    goal_q = jnp.asarray(np.array([p["goal"] for p in problems], np.float32))
    goals = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[:, 0])(goal_q)
    scenes = [p["scene"] for p in problems]
    keys = jax.random.split(jax.random.PRNGKey(args.mbm), len(problems))
    name = args.name or ("ik_mbm_cpu" if jax.default_backend() == "cpu" else "ik_mbm")
    title = "Collision-free IK on MotionBenchMaker goals: Franka panda_hand, one world per problem"
    notes = (f"Every {args.mbm}-th of the 700 MotionBenchMaker problems (cage Cube1 shrunk 4 cm per edge, as in "
             f"bench/motion_gen.py), goal = FK of its goal joints; one WorldCapacity for all ({cap}); "
             "`jax.vmap` of `solve_ik` over (world, goal, key), one call for all problems, the median of "
             f"{args.repeat} warm calls on {device_name()}. Success: 5 mm / 0.05 rad, within limits, self- and "
             "world-collision-free under the sphere model (the goal joints are a solution of every problem "
             "valid under it). Scene columns: success % per scene. Errors over successes. ok seeds: per problem, "
             "how many of the num_seeds returned seeds succeed (what motion generation picks its trajopt targets "
             "from): median, 10th percentile and minimum over the problems.")
    rows = LiveRows(name, title, MBM_HEADER, notes)
    base = jm.IKConfig(return_seeds=True)
    variants = [(f"default (pose_first_fraction={base.pose_first_fraction}, lm_iterations={base.lm_iterations}, "
                 f"lm_seeds={base.lm_seeds}, collision_seeds={base.collision_seeds})", base)]
    if args.lm_seeds is not None:
        variants.append((f"lm_seeds={args.lm_seeds} (the {base.num_seeds} nearest the goal go on)",
                         dataclasses.replace(base, lm_seeds=args.lm_seeds)))
    for k in _ks(args.collision_seeds):
        variants += [(f"{label}, collision_seeds={k} (the collision phase on {k or 'all'} of the {c.num_seeds} seeds)",
                      dataclasses.replace(c, collision_seeds=k)) for label, c in variants[:]]
    if args.lm is not None:
        variants.append((f"lm_iterations={args.lm}, lm_impl auto (" + (
            "LM pose phase" if args.lm else "particle + L-BFGS pose phase") + f", then "
            f"{base.lbfgs.max_iterations - base.pose_first_iterations()} collision L-BFGS iterations)",
            dataclasses.replace(base, lm_iterations=args.lm, lm_impl="auto")))
    elif args.lm_seeds is None and not args.collision_seeds:
        variants.append(("pose_first_fraction=0 (collision costs from the start)",
                         dataclasses.replace(base, pose_first_fraction=0.0, lm_iterations=0)))
    for label, cfg in variants:
        fn = jax.jit(jax.vmap(lambda w, g, k: jm.solve_ik(robot, g, w, cfg, key=k)))
        t = time_fn(fn, worlds, goals, keys, warmup=1, repeat=args.repeat, min_time=0.0)["median"]
        res = fn(worlds, goals, keys)
        ok = np.asarray(res.success)
        per = [100 * ok[m].mean() if m.any() else "-" for m in (np.array(scenes) == sc for sc in MBM_HEADER[4:11])]
        pe = np.asarray(res.position_error)[ok] * 1e3
        re = np.asarray(res.rotation_error)[ok]
        n_ok = np.asarray(res.seed_success).sum(-1)
        rows.append([label, len(problems), t * 1e3, 100 * ok.mean()] + per +
                    [float(np.percentile(pe, 98)) if pe.size else float("nan"),
                     float(np.percentile(re, 98)) if re.size else float("nan"),
                     float(np.median(n_ok)), float(np.percentile(n_ok, 10)), int(n_ok.min())])
    write_table(name, title, MBM_HEADER, rows, notes=notes)
    return 0


if __name__ == "__main__":
    main()
