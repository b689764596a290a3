"""Command line: `jaxmotion plan ...`, `jaxmotion demo`, `jaxmotion bench mbm ...`."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def _load_problem(args):
    import jax.numpy as jnp

    import jaxmotion as jm
    from jaxmotion.world import read_scene

    robot = jm.load_robot(args.robot)
    scene = read_scene(args.scene) if args.scene else None
    if scene is not None:  # a one-off plan needs no spare slots: the smallest capacity is the fastest program
        scene = read_scene(args.scene, capacity=jm.WorldCapacity(0, 0, 0, 0).fits(scene.world.counts()))
    world = scene.world if scene is not None else None
    problems = (scene.problems if scene is not None else None) or []
    if args.start is not None:
        start = np.asarray(args.start, float)
    elif problems:
        start = np.asarray(problems[args.problem]["start"], float)
    else:
        start = np.asarray(robot.retract)
    if args.goal is not None:
        goal = jnp.asarray(args.goal, jnp.float32)
    elif args.goal_joints is not None:
        goal = jm.JointGoal(jnp.asarray(args.goal_joints, jnp.float32))
    elif problems:
        p = problems[args.problem]
        gp = p.get("goal_pose")
        goal = (jnp.asarray(list(gp["position_xyz"]) + list(gp["quaternion_wxyz"]), jnp.float32) if gp else
                jm.JointGoal(jnp.asarray(p["goal"], jnp.float32)))
    else:
        raise SystemExit("give --goal x y z qw qx qy qz or --goal-joints ... (or a scene with problems)")
    return robot, world, start, goal


def _print_plan(res, robot, elapsed: float):
    from jaxmotion import status

    print(f"status        {status.name(res.status)} (success={bool(res.success)})")
    print(f"attempts      {int(res.attempts)}")
    print(f"motion time   {float(res.motion_time):.3f} s  ({int(res.length)} samples at {float(res.dt):.3f} s)")
    print(f"position err  {1000 * float(res.position_error):.3f} mm")
    print(f"rotation err  {float(res.rotation_error):.4f} rad")
    print(f"wall time     {elapsed:.2f} s (includes compilation on first call)")
    if bool(res.success):
        tr = res.trajectory()
        for k, lim in (("qd", robot.velocity_limit), ("qdd", robot.acceleration_limit), ("qddd", robot.jerk_limit)):
            print(f"max |{k}|/limit {np.max(np.abs(tr[k]) / np.asarray(lim)):.3f}")


def cmd_plan(args) -> int:
    import jax

    import jaxmotion as jm

    robot, world, start, goal = _load_problem(args)
    meshes = None
    if world is not None and world.capacity.voxels > 0 and not args.no_mesh_check:
        print("mesh check    off (the robot-mesh check covers analytic obstacles only; this scene has voxel "
              "grids or meshes: the sphere model checks them)")
    elif world is not None and not args.no_mesh_check:
        try:  # the URDF's collision meshes: a plan whose meshes touch the world is retried, never returned
            meshes = jm.load_collision_meshes(robot)
        except ValueError as e:  # an MJCF robot: spheres only
            print(f"mesh check    off ({e})")
    t0 = time.perf_counter()
    res = jm.plan(robot, world, start, goal, key=jax.random.PRNGKey(args.seed), meshes=meshes)
    jax.block_until_ready(res)
    elapsed = time.perf_counter() - t0
    _print_plan(res, robot, elapsed)
    if args.output:
        out = Path(args.output)
        out.parent.mkdir(parents=True, exist_ok=True)
        tr = res.trajectory()
        if out.suffix == ".csv":
            cols = np.concatenate([tr["t"][:, None], tr["q"], tr["qd"], tr["qdd"], tr["qddd"]], 1)
            hdr = ["t"] + [f"{k}_{j}" for k in ("q", "qd", "qdd", "qddd") for j in robot.joint_names]
            np.savetxt(out, cols, delimiter=",", header=",".join(hdr), comments="")
        else:
            np.savez(out, **tr, joint_names=np.array(robot.joint_names), status=int(res.status))
        print(f"trajectory    {out}")
    if args.plot:
        from jaxmotion.viz import plot_trajectory

        print(f"plot          {plot_trajectory(res, robot, args.plot)}")
    return 0 if bool(res.success) else 1


def cmd_bench(args) -> int:
    """Run a benchmark script from bench/ of a source checkout (bench/ is not an installed package)."""
    import jaxmotion

    scripts = {"mbm": "motion_gen"}
    candidates = [Path(jaxmotion.__file__).resolve().parents[1], Path.cwd()]
    root = next((c for c in candidates if (c / "bench" / f"{scripts[args.bench]}.py").is_file()), None)
    if root is None:
        print(f"jaxmotion bench {args.bench}: bench/{scripts[args.bench]}.py not found next to the jaxmotion "
              f"package or in the current directory; run it from a source checkout of jaxmotion "
              f"(git clone ... && pip install -e .)", file=sys.stderr)
        return 2
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    import importlib

    mod = importlib.import_module(f"bench.{scripts[args.bench]}")
    return int(mod.main(args.bench_args) or 0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="jaxmotion", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("plan", help="plan one motion and print / save it")
    p.add_argument("--robot", default="franka_panda")
    p.add_argument("--scene", default=None, help="scene yml (path or bundled name)")
    p.add_argument("--problem", type=int, default=0, help="index of the scene's demo problem (start / goal)")
    p.add_argument("--start", type=float, nargs="+", default=None)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--goal", type=float, nargs=7, default=None, metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"))
    g.add_argument("--goal-joints", type=float, nargs="+", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-mesh-check", action="store_true",
                   help="skip the check of the robot's collision meshes against the scene (spheres only)")
    p.add_argument("--output", default=None, help="trajectory file (.npz or .csv)")
    p.add_argument("--plot", default=None, help="PNG of q / qd / qdd / qddd profiles")
    p.set_defaults(fn=cmd_plan)
    d = sub.add_parser("demo", help="the README's main job: plan for the bundled Franka in the bundled scene")
    d.set_defaults(fn=lambda a: cmd_plan(argparse.Namespace(
        robot="franka_panda", scene="franka_table", problem=0, start=None, goal=None, goal_joints=None, seed=0,
        no_mesh_check=False, output="out/demo_trajectory.npz", plot="out/demo_trajectory.png")))
    b = sub.add_parser("bench", help="run a benchmark from bench/ (source checkout only)")
    b.add_argument("bench", choices=["mbm"], help="mbm: motion generation on MotionBenchMaker (bench/motion_gen.py)")
    b.add_argument("bench_args", nargs=argparse.REMAINDER,
                   help="options of the benchmark (see `jaxmotion bench mbm --help`)")
    b.set_defaults(fn=cmd_bench)
    args = ap.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
