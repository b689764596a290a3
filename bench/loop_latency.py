"""Benchmark: the per-iteration cost of jitted loops on the device, and single-query IK / plan latency,
under several XLA flag sets (e.g. CUDA-graph command buffers for while loops).

One-problem latency (issue 5's single IK query, issue 8's single plan) is a chain of solver
iterations, each a `lax.while_loop` / `scan` trip of a few small kernels: the GPU is mostly idle and
the wall time is launches and, for a while loop, the predicate's copy to the host on every trip.
Command buffers (`--xla_gpu_enable_command_buffer=...,WHILE,CONDITIONAL`) can keep the loop on the
device. Each flag set runs in its own process (XLA reads XLA_FLAGS once), the first one being the
baseline with the flags the process was started with, all in the same run.

    python -m bench.loop_latency --variant "default=" \
        --variant "command buffers=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUSTOM_CALL,WHILE,CONDITIONAL"
    python -m bench.loop_latency --preset command-buffers --ik    # the GPU run's variants
    python -m bench.loop_latency --preset compile --compile=ik    # XLA:GPU compile parallelism
    python -m bench.loop_latency --preset cmdbuf-update --plan    # command-buffer update modes

Writes bench/results/loop_latency.md (or --name).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TRIPS = 200
CMDBUF = "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
PARALLEL = "--xla_gpu_enable_llvm_module_compilation_parallelism"
# (the parallelism flag is unknown to the jax 0.11.2 image's XLA, which aborts on it: bench/results/
# loop_latency_compile.md)
UPDATE_NEVER = "--xla_gpu_command_buffer_update_mode=NEVER_UPDATE"  # jaxlib 0.10.2 parses it; the jax
# 0.11.2 GPU image's XLA does not know it and aborts (bench/results/h200_2026-12-25_s39_a.log)
UNROLL = "--xla_gpu_command_buffer_unroll_loops=true"
CMDBUF_NEVER, CMDBUF_UNROLL = "graphs never updated (VA remapping)", "known-trip loops unrolled into graphs"
PRESETS = {"command-buffers": ["default=", f"command buffers with while/conditional={CMDBUF}",
                               f"same, graphs of any size={CMDBUF} --xla_gpu_graph_min_graph_size=1"],
           # command buffers are re-recorded / updated on the host when the buffers they reference move
           # (a plan's inputs and outputs do every call): NEVER_UPDATE keeps their addresses stable by
           # virtual-address remapping instead; unroll_loops records known-trip loops into one graph.
           # Both flags parse in jaxlib 0.10.2 (the CPU). On the jax 0.11.2 GPU image NEVER_UPDATE aborts
           # (see UPDATE_NEVER) and unrolled loops made the planner slower (bench/results/graph_s39_unroll.md)
           "cmdbuf-update": ["default=", f"{CMDBUF_NEVER}={UPDATE_NEVER}", f"{CMDBUF_UNROLL}={UNROLL}",
                             f"{CMDBUF_NEVER} + {CMDBUF_UNROLL}={UPDATE_NEVER} {UNROLL}"],
           # XLA:GPU compiles a program's kernels as one LLVM module unless told to split it over threads
           "compile": [f"one LLVM module={PARALLEL}=false", f"modules in parallel={PARALLEL}=true",
                       f"modules in parallel, 16 parts={PARALLEL}=true --xla_gpu_force_compilation_parallelism=16"]}


def _child(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from bench._common import device_name, time_fn

    if args.compile:  # before the first compile (jax decides once whether it uses the cache)
        jax.config.update("jax_enable_compilation_cache", False)  # a hit would time a load, not a compile
    out = {"device": device_name()}

    def failed(e):  # a flag set that breaks a program is a result, not a crash of the run
        return f"failed: {type(e).__name__}: {str(e)[:120]}"

    def body(x):  # a few dependent small kernels, like a solver step
        for _ in range(4):
            x = jnp.tanh(x @ x.T * 0.01 + 0.1)
        return x

    x0 = jnp.ones((64, 64), jnp.float32)
    wl = jax.jit(lambda x, n: jax.lax.while_loop(lambda c: c[0] < n, lambda c: (c[0] + 1, body(c[1])),
                                                 (jnp.int32(0), x))[1])
    sc = jax.jit(lambda x: jax.lax.scan(lambda c, _: (body(c), None), x, None, length=TRIPS)[0])
    one = jax.jit(body)
    for name, fn, a in (("while_loop (dynamic trips)", wl, (x0, jnp.int32(TRIPS))), ("scan", sc, (x0,)),
                        ("body alone", one, (x0,))):
        try:
            t = time_fn(fn, *a, repeat=20)["median"]
            out[name] = t * 1e6 / (1 if name == "body alone" else TRIPS)
        except Exception as e:
            out[name] = failed(e)
    if args.ik or args.plan or args.compile or args.host:
        import jaxmotion as jm
        robot = jm.load_robot("franka_panda")
    if args.compile:  # lowering and XLA compile of two large programs, timed apart from any run
        from bench.motion_gen import capacity_for, load_dataset
        from jaxmotion.planning.motion_gen import _plan_batch_jit, _split_goal

        problems, allp = load_dataset("mbm", 1, cage_fix=True)
        pr = problems[0]
        w = jm.World.from_obstacles(pr["obstacles"], capacity_for(allp))
        g = jm.forward_kinematics(robot, jnp.asarray(pr["goal"], jnp.float32)).tool_poses[0]
        s = jnp.asarray(pr["start"], jnp.float32)[None]
        gp, gq, _, _ = _split_goal(robot, g[None])
        keys = jax.random.split(jax.random.PRNGKey(0), 1)
        programs = {"ik": ("IK with a world", jax.jit(lambda g, k: jm.solve_ik(robot, g, w, jm.IKConfig(), key=k)),
                           (g, keys[0]), {}),
                    "plan": ("plan", _plan_batch_jit, (robot, w, s, gp, gq, keys),
                             dict(cfg=jm.PlanConfig(), joint_goal=False, batched_world=False))}
        for name, fn, a, kw in (programs[c] for c in args.compile.split(",")):
            try:
                t0 = time.perf_counter()
                low = fn.lower(*a, **kw)
                t1 = time.perf_counter()
                low.compile()
                out[f"{name}: lower (s)"] = t1 - t0
                out[f"{name}: compile (s)"] = time.perf_counter() - t1
            except Exception as e:
                out[f"{name}: compile (s)"] = failed(e)
    if args.host:  # plan's host share: the wall time until jm.plan returns (it dispatches and returns)
        from bench.motion_gen import plan_config
        import dataclasses

        cfg, _ = plan_config("cpu")
        cfg = dataclasses.replace(cfg, max_attempts=1)
        world = jm.load_scene("franka_table")
        s = robot.retract
        g = jm.forward_kinematics(robot, robot.retract + 0.2).tool_poses[0]
        from bench._common import plan_via_batch

        for label, fn in (("plan host", jm.plan), ("plan_batch of one host", plan_via_batch)):
            jax.block_until_ready(fn(robot, world, s, g, cfg))
            ret, total = [], []
            for _ in range(7):
                t0 = time.perf_counter()
                r = fn(robot, world, s, g, cfg)
                t1 = time.perf_counter()
                jax.block_until_ready(r)
                ret.append(t1 - t0)
                total.append(time.perf_counter() - t0)
            out[f"{label}: call returns after (ms)"] = float(np.median(ret)) * 1e3
            out[f"{label}: blocked total (ms)"] = float(np.median(total)) * 1e3
    if args.ik:
        q = jax.random.uniform(jax.random.PRNGKey(1), (1, 7), minval=robot.lower, maxval=robot.upper)
        goal = jm.forward_kinematics(robot, q).tool_poses[:, 0]
        fn = jax.jit(lambda g: jm.solve_ik(robot, g, None, jm.IKConfig()))
        try:
            t0 = time.perf_counter()
            t = time_fn(fn, goal, repeat=10)["median"]
            out["IK, 1 query (ms)"] = t * 1e3
            out["IK success"] = bool(np.asarray(fn(goal).success)[0])
            out["IK wall incl. compile (s)"] = time.perf_counter() - t0
        except Exception as e:
            out["IK, 1 query (ms)"] = failed(e)
    if args.plan:
        from bench.motion_gen import capacity_for, load_dataset
        problems, allp = load_dataset("mbm", 1, cage_fix=True)
        cap = capacity_for(allp)
        meshes = jm.load_collision_meshes(robot)
        fk_hand = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[..., 0, :])
        cfg = jm.PlanConfig()
        times, ok = [], 0
        t0 = time.perf_counter()
        try:
            for i, pr in enumerate(problems):
                w = jm.World.from_obstacles(pr["obstacles"], cap)
                s = jnp.asarray(pr["start"], jnp.float32)
                g = fk_hand(jnp.asarray(pr["goal"], jnp.float32))  # panda_hand pose (7,)
                if i == 0:
                    jax.block_until_ready(jm.plan(robot, w, s, g, cfg, None, meshes))
                t1 = time.perf_counter()
                r = jax.block_until_ready(jm.plan(robot, w, s, g, cfg, None, meshes))
                times.append(time.perf_counter() - t1)
                ok += bool(r.success)
            out["plan, 1 problem, median (ms)"] = float(np.median(times)) * 1e3
            out["plan success"] = f"{ok}/{len(times)}"
            out["plan wall incl. compile (s)"] = time.perf_counter() - t0
        except Exception as e:
            out["plan, 1 problem, median (ms)"] = failed(e)
    print("RESULT " + json.dumps(out), flush=True)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--variant", action="append", default=[],
                   help='"label=flags" (flags appended to XLA_FLAGS; "default=" for the baseline)')
    p.add_argument("--preset", choices=sorted(PRESETS), help="a named list of variants (added to --variant)")
    p.add_argument("--ik", action="store_true", help="also single-query IK (default IKConfig, no world)")
    p.add_argument("--plan", action="store_true",
                   help="also single-problem plan latency (default PlanConfig, mesh check on) on the first "
                        "MotionBenchMaker problem of each scene")
    p.add_argument("--compile", nargs="?", const="ik,plan", default=None,
                   help="also the lowering and XLA compile times of these programs (comma list; default ik,plan): "
                        "ik = solve_ik with a world, plan = plan's program (no mesh check)")
    p.add_argument("--host", action="store_true",
                   help="also plan's host time: how long jm.plan takes to return (it returns once dispatched), "
                        "CPU-sized config, one attempt, franka_table")
    p.add_argument("--timeout", type=float, default=240.0, help="s per variant")
    p.add_argument("--name", default="loop_latency")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return _child(args)

    from bench._common import LiveRows, write_table

    specs = args.variant + (PRESETS[args.preset] if args.preset else [])
    variants = [v.split("=", 1) for v in (specs or ["default="])]
    keys = ["while_loop (dynamic trips)", "scan", "body alone"] + (["IK, 1 query (ms)", "IK success"] if args.ik else []) \
        + (["plan, 1 problem, median (ms)", "plan success"] if args.plan else []) \
        + ([f"{n}: {k} (s)" for n in ("IK with a world", "plan") for k in ("lower", "compile")] if args.compile else []) \
        + ([f"{w}: {k} (ms)" for w in ("plan host", "plan_batch of one host")
            for k in ("call returns after", "blocked total")] if args.host else [])
    if args.compile and not set(args.compile.split(",")) <= {"ik", "plan"}:
        raise SystemExit(f"--compile takes a comma list of ik, plan; got {args.compile!r}")
    header = ["variant", "extra XLA flags", "device"] + [k + (" (us per trip)" if k in keys[:2] else
                                                              " (us)" if k == "body alone" else "") for k in keys]
    notes = (f"Each variant runs in its own process with its flags appended to the XLA_FLAGS the run started "
             f"with (the device column shows the --xla_gpu flags in effect). Loop rows: a body of 4 dependent "
             f"(64x64) matmul + tanh steps, {TRIPS} trips, median wall time per trip; 'body alone' is one jitted "
             f"body call (launch + sync included). IK: jm.solve_ik, default IKConfig, one random reachable pose, no "
             f"world, median of 10 warm calls. Plan: jm.plan, default PlanConfig with the mesh check, the first "
             f"MotionBenchMaker problem of each scene (pose goals), one warm call each, median. Compile: "
             f"jit(...).lower() and .compile() wall times of solve_ik with the first bookshelf world (default "
             f"IKConfig, one pose) and of plan's program (default PlanConfig, no mesh check, one problem). Plan host: "
             f"jm.plan on franka_table (CPU-sized PlanConfig, one attempt, a pose goal), median of 7 warm calls of "
             f"the time until the call returns (argument shaping, key folding, dispatch, unbatching) and of the "
             f"blocked total; 'plan_batch of one': the same problem as `plan` ran it up to session 40 (plan_batch "
             f"of one problem, then a jitted slice of its result).")
    title = "Loop overhead and one-query latency under XLA flag sets"
    rows = LiveRows(args.name, title, header, notes)
    base = os.environ.get("XLA_FLAGS", "")
    for label, flags in variants:
        env = dict(os.environ, XLA_FLAGS=(base + " " + flags).strip())
        cmd = [sys.executable, "-m", "bench.loop_latency", "--child"] + (["--ik"] if args.ik else []) \
            + (["--plan"] if args.plan else []) + ([f"--compile={args.compile}"] if args.compile else []) \
            + (["--host"] if args.host else [])
        try:
            r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout,
                               cwd=Path(__file__).resolve().parents[1])
            line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
            res = json.loads(line[-1][7:]) if line else {"device": f"failed (rc {r.returncode}): "
                                                                  f"{(r.stderr.strip().splitlines() or [''])[-1][:160]}"}
        except subprocess.TimeoutExpired:
            res = {"device": f"timed out after {args.timeout:.0f} s"}
        print(label, res, flush=True)
        rows.append([label, flags or "(none)", res.get("device", "-")] + [res.get(k, "-") for k in keys])
    write_table(args.name, title, header, list(rows), notes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
