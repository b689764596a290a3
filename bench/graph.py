"""Benchmark: the parallel geometric planner on the 700 MotionBenchMaker Panda problems vs OMPL.

Problems: bench/data/mbm/panda_mbm.json (7 scenes x 100, joint-space goals), Franka Panda with
jaxmotion's 61-sphere model and self-collision pairs. The cage scene's grasped cube `Cube1` is
shrunk by 4 cm per edge (the documented adjustment, as in the cuRobo paper; `--no-cage-fix` keeps
it). A problem is *valid* when start and goal are collision-free under this model and within the
joint limits; success is counted over valid problems and over all.

Rows, all measured in this run:
  - jaxmotion `plan_path`, one problem per call after warm-up: wall time per problem.
  - jaxmotion `plan_path_batch`, all problems (one world each) in one call: wall time of the call.
  - OMPL 2.0.1 RRTConnect + simplifySolution on the CPU (one core per problem, problems spread
    over worker processes), with jaxmotion's collision check as state and motion validator at
    the same resolution (bench/peers/ompl_rrtconnect.py).
Path length is the c-space (L2, rad) length; "common" lengths are over problems both solved.
References (not measured here): cuRobo's graph planner 16-20 ms per problem (paper, RTX 4090),
VAMP RRTConnect 35 us per problem on one CPU core (its paper, same problem set).

    python bench/graph.py            # GPU: all 700 problems, OMPL on every problem
    python bench/graph.py --quick    # CPU smoke run: 2 problems, tiny planner, 1 OMPL problem
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DATA = Path(__file__).resolve().parent / "data" / "mbm" / "panda_mbm.json"
RESOLUTION = 0.05  # rad, steering / motion-validation resolution for both planners


def load_problems(limit: int | None = None, cage_fix: bool = True) -> list[dict]:
    """Flat list of problems with `scene` added; optionally only the first `limit` per scene."""
    data = json.loads(DATA.read_text())["problems"]
    out = []
    for scene, probs in data.items():
        for p in probs[:limit]:
            p = dict(p, scene=scene.replace("_panda", ""))
            if cage_fix and p["scene"] == "cage":
                obs = {k: [dict(o) for o in v] for k, v in p["obstacles"].items()}
                for o in obs.get("cuboid", []):
                    if o["name"] == "Cube1":
                        o["dims"] = [max(d - 0.04, 0.005) for d in o["dims"]]
                p["obstacles"] = obs
            out.append(p)
    return out


def problem_validity(robot, worlds, starts, goals) -> np.ndarray:
    """(n,) bool: start and goal (n, dof) collision-free in their worlds (stacked, n) and within the
    joint limits (4 of the 700 MotionBenchMaker goals lie up to 0.086 rad outside the URDF's; the
    planner reports INVALID_GOAL). Motion generation's start check, `_config_status`, at the
    planner's 1e-6 limit tolerance."""
    import jax
    import jax.numpy as jnp

    from jaxmotion import status as jm_status
    from jaxmotion.planning.motion_gen import _config_status

    codes = jax.jit(jax.vmap(jax.vmap(lambda w, q: _config_status(robot, w, q, 1e-6), (None, 0))))(
        worlds, jnp.stack([jnp.asarray(starts), jnp.asarray(goals)], axis=1))
    return (np.asarray(codes) == jm_status.SUCCESS).all(axis=1)


def world_capacity(problems):
    from jaxmotion.world import WorldCapacity

    n = {k: max(len(p["obstacles"].get(k, [])) for p in problems) for k in ("cuboid", "cylinder", "sphere")}
    return WorldCapacity(cuboids=max(n["cuboid"], 1), cylinders=max(n["cylinder"], 1), capsules=0,
                         spheres=max(n["sphere"], 0))


# ---- OMPL workers (CPU only, one thread each)

_PEER = None
_QUICK = False


def _ompl_init(resolution: float, cache_dir: str, quick: bool, robot_name: str = "franka_panda"):
    os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false"  # one thread per worker process
    os.environ["JAX_PLATFORMS"] = "cpu"  # workers never touch the GPU
    import jax

    jax.config.update("jax_platforms", "cpu")
    if cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    from bench.peers.ompl_rrtconnect import OMPLPeer
    from jaxmotion.robot import load_robot

    global _PEER, _QUICK
    _PEER = OMPLPeer(load_robot(robot_name), resolution=resolution)
    _QUICK = quick


def _ompl_solve(job):
    from jaxmotion.world import World

    i, obstacles, cap, start, goal, time_limit = job
    world = World.from_obstacles(obstacles, cap)
    if getattr(_PEER, "_warm_cap", None) != cap:
        _PEER.warmup(world, all_buckets=not _QUICK)
        _PEER._warm_cap = cap
    r = _PEER.plan(world, start, goal, time_limit=time_limit)
    r.pop("path")
    return i, r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="CPU smoke run (tiny)")
    ap.add_argument("--limit", type=int, default=None, help="problems per scene")
    ap.add_argument("--lanes", type=int, default=128,
                    help="batched call: queries advanced per iteration (0: all, plain vmap)")
    ap.add_argument("--no-ompl", action="store_true")
    ap.add_argument("--no-batch", action="store_true",
                    help="skip the batched call (on a 2-core CPU it compiles for minutes and runs for more)")
    ap.add_argument("--ompl-limit", type=int, default=None, help="OMPL: problems per scene")
    ap.add_argument("--ompl-workers", type=int, default=None)
    ap.add_argument("--ompl-time-limit", type=float, default=20.0)
    ap.add_argument("--ompl-budget-s", type=float, default=None,
                    help="stop OMPL this many s after it starts (the problems done by then are reported)")
    ap.add_argument("--no-cage-fix", action="store_true")
    ap.add_argument("--launches", action="store_true",
                    help="after the single queries, count the plan_path program's kernel launches (<name>_launches.md)")
    ap.add_argument("--name", default="graph")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from bench._common import block, time_fn, write_table
    from jaxmotion import status as jm_status
    from jaxmotion.costs.collision import self_collision_layout
    from jaxmotion.planning.graph import plan_path, plan_path_batch
    from jaxmotion.planning.graph_core import GraphPlannerConfig
    from jaxmotion.robot import load_robot
    from jaxmotion.world import World, stack_worlds

    limit = 1 if args.quick else args.limit
    problems = load_problems(limit, cage_fix=not args.no_cage_fix)
    if args.quick:
        problems = problems[:2]
    n = len(problems)
    robot = load_robot("franka_panda")
    cap = world_capacity(problems)
    worlds = [World.from_obstacles(p["obstacles"], cap) for p in problems]
    batch_world = stack_worlds(worlds)
    starts = jnp.asarray([p["start"] for p in problems], jnp.float32)
    goals = jnp.asarray([p["goal"] for p in problems], jnp.float32)
    scenes = [p["scene"] for p in problems]

    if args.quick:
        config = GraphPlannerConfig(rounds=2, samples=8, k=4, max_waypoints=8, shortcut_iters=1,
                                    shortcut_candidates=4, post_budget=256, heuristic_budget=64,
                                    resolution=RESOLUTION)
    else:
        config = GraphPlannerConfig(resolution=RESOLUTION)
    lanes = (args.lanes or None) if not args.quick else None

    valid = problem_validity(robot, batch_world, starts, goals)
    print(f"{n} problems, {valid.sum()} valid (start and goal collision-free and within the joint limits)",
          flush=True)

    # ---- single queries, after warm-up
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    from bench.plan_launches import capture
    from jaxmotion.planning import graph as graph_mod
    seen, originals = capture(graph_mod, ["_plan_path"])  # the program's arguments, for --launches
    t0 = time.perf_counter()
    block(plan_path(robot, worlds[0], starts[0], goals[0], config, keys[0]))
    compile_single = time.perf_counter() - t0
    graph_mod._plan_path = originals["_plan_path"]  # the timed calls run without the wrapper
    for i in range(min(3, n)):
        block(plan_path(robot, worlds[i], starts[i], goals[i], config, keys[i]))
    single = []
    for i in range(n):
        t0 = time.perf_counter()
        r = block(plan_path(robot, worlds[i], starts[i], goals[i], config, keys[i]))
        dt = time.perf_counter() - t0
        single.append(dict(time=dt, success=bool(r.success), status=int(r.status),
                           length=float(r.length), graph_length=float(r.graph_length),
                           rounds=int(r.rounds), n_waypoints=int(r.n_waypoints)))
    print(f"single: compile {compile_single:.1f}s, median {np.median([s['time'] for s in single])*1e3:.2f} ms",
          flush=True)
    if args.launches:
        from bench.plan_launches import write_launches
        write_launches(f"{args.name}_launches", originals["_plan_path"], seen["_plan_path"],
                       float(np.median([s["time"] for s in single])) * 1e3, "plan_path, one query",
                       program="plan_path (one query)", what="the geometric planner's program",
                       notes=f"The planner's round loop counts as one round; the median query here used "
                             f"{np.median([s['rounds'] for s in single]):g}.")

    # ---- all problems in one batched call
    batched = not args.no_batch
    if batched:
        bkey = jax.random.PRNGKey(1)
        t0 = time.perf_counter()
        rb = block(plan_path_batch(robot, batch_world, starts, goals, config, bkey, lanes=lanes))
        compile_batch = time.perf_counter() - t0
        tb = time_fn(lambda: plan_path_batch(robot, batch_world, starts, goals, config, bkey, lanes=lanes),
                     warmup=1, repeat=3 if args.quick else 5, min_time=0.0)
        b_success = np.asarray(rb.success)
        b_length = np.asarray(rb.length)
        b_rounds = np.asarray(rb.rounds)
        print(f"batch: compile {compile_batch:.1f}s, {tb['median']*1e3:.1f} ms", flush=True)

    def tables(ompl, ompl_note):
        """Write the table (again): first without OMPL, so that a run stopped during it keeps the rest."""
        s_succ = np.array([s["success"] for s in single])
        s_time = np.array([s["time"] for s in single])
        s_len = np.array([s["length"] for s in single])
        s_glen = np.array([s["graph_length"] for s in single])
        o_idx = sorted(ompl)
        o_succ = np.array([ompl[i]["success"] for i in o_idx], bool)
        o_time = np.array([ompl[i]["time"] for i in o_idx])
        o_len = np.array([ompl[i]["length"] for i in o_idx])
        both = [i for k, i in enumerate(o_idx) if o_succ[k] and s_succ[i]]

        def pct(mask, sel=None):
            mask = np.asarray(mask, bool)
            sel = np.ones_like(mask) if sel is None else np.asarray(sel, bool)
            return f"{100.0 * mask[sel].mean():.1f}% ({int(mask[sel].sum())}/{int(sel.sum())})" if sel.sum() else "-"

        def ms(x):
            return float(np.asarray(x) * 1e3)

        header = ["planner", "problems", "success (valid)", "success (all)", "time / problem median (ms)",
                  "mean (ms)", "p90 (ms)", "path length mean (rad)", "length on common (rad)"]
        rows = []
        rows.append(["jaxmotion plan_path (one query per call)", n, pct(s_succ, valid), pct(s_succ),
                     ms(np.median(s_time)), ms(s_time.mean()), ms(np.percentile(s_time, 90)),
                     float(s_len[s_succ].mean()) if s_succ.any() else "-",
                     float(np.mean([s_len[i] for i in both])) if both else "-"])
        if batched:
            rows.append([f"jaxmotion plan_path_batch (all {n} in one call, lanes={lanes})", n,
                         pct(b_success, valid), pct(b_success), f"{ms(tb['median']):.1f} per call",
                         ms(tb["median"] / n), "-", float(b_length[b_success].mean()) if b_success.any() else "-",
                         "-"])
        else:
            rows.append([f"jaxmotion plan_path_batch (all {n} in one call)", "not run (--no-batch)"] + ["-"] * 7)
        if ompl:
            valid_o = valid[o_idx]
            rows.append(["OMPL RRTConnect + simplify (CPU, 1 core per problem)", len(o_idx),
                         pct(o_succ, valid_o), pct(o_succ), ms(np.median(o_time)), ms(o_time.mean()),
                         ms(np.percentile(o_time, 90)),
                         float(o_len[o_succ].mean()) if o_succ.any() else "-",
                         float(np.mean([ompl[i]["length"] for i in both])) if both else "-"])
        rows.append(["cuRobo graph planner (published, not run here)", "-", "-", "-", "16-20", "-", "-", "-", "-"])
        rows.append(["VAMP RRTConnect (published, 1 CPU core, not run here)", "-", "-", "-", "0.035", "-", "-",
                     "-", "-"])

        # per-scene breakdown
        lines = ["## Per scene", "",
                 "| scene | valid | plan_path success | median ms | mean length | batch success | "
                 "OMPL success | OMPL median ms | OMPL mean length |", "|---|---|---|---|---|---|---|---|---|"]
        for sc in dict.fromkeys(scenes):
            sel = np.array([x == sc for x in scenes])
            osel = [i for i in o_idx if scenes[i] == sc]
            o_ok = [ompl[i]["success"] for i in osel]
            lines.append(
                f"| {sc} | {int(valid[sel].sum())}/{int(sel.sum())} | {pct(s_succ, sel)} | "
                f"{ms(np.median(s_time[sel])):.2f} | {s_len[sel & s_succ].mean() if (sel & s_succ).any() else float('nan'):.3f} | "
                f"{pct(b_success, sel) if batched else '-'} | "
                + (f"{100 * np.mean(o_ok):.0f}% | {ms(np.median([ompl[i]['time'] for i in osel])):.0f} | "
                   f"{np.mean([ompl[i]['length'] for i in osel if ompl[i]['success']]) if any(o_ok) else float('nan'):.3f} |"
                   if osel else "- | - | - |"))
        statuses = {jm_status.name(k): int(v) for k, v in
                    zip(*np.unique([s["status"] for s in single], return_counts=True))}
        rounds = np.array([s["rounds"] for s in single])
        shortcut_gain = float(np.mean(1 - s_len[s_succ] / np.maximum(s_glen[s_succ], 1e-9))) if s_succ.any() else 0.0
        lines += ["", "## Planner internals", "",
                  f"- statuses (plan_path): {statuses}",
                  f"- rounds used (plan_path): 0 (heuristics) {int((rounds == 0).sum())}, "
                  + ", ".join(f"{r}: {int((rounds == r).sum())}" for r in range(1, config.rounds + 1)),
                  f"- shortcutting shortens the graph path by {100 * shortcut_gain:.1f}% on average",
                  f"- compile: plan_path {compile_single:.1f} s (first call)"]
        if batched:
            lines += [f"- rounds used (batch): mean {b_rounds.mean():.2f}",
                      f"- compile: plan_path_batch {compile_batch:.1f} s (first call)",
                      f"- batch call timing: median {ms(tb['median']):.1f} ms, p10 {ms(tb['p10']):.1f}, "
                      f"p90 {ms(tb['p90']):.1f} over {tb['n']} calls"]
        if ompl:
            vc = np.array([ompl[i]["validity_calls"] for i in o_idx])
            st = np.array([ompl[i]["states_checked"] for i in o_idx])
            ps = np.array([ompl[i]["plan_time"] for i in o_idx])
            lines += [f"- OMPL: median plan {ms(np.median(ps)):.0f} ms + simplify "
                      f"{ms(np.median([ompl[i]['simplify_time'] for i in o_idx])):.0f} ms; median "
                      f"{int(np.median(vc))} state-validity calls and {int(np.median(st))} states checked per "
                      f"problem (the JAX-on-CPU checker costs tens of us per call, so OMPL's times here are "
                      f"dominated by it; VAMP's vectorised checker is ~1000x cheaper per state)"]
        notes = (f"Franka Panda, 61 spheres + self-collision, {n} MotionBenchMaker problems "
                 f"({int(valid.sum())} valid under this model), joint goals, resolution {RESOLUTION} rad "
                 f"(L2) for steering and OMPL's motion validator. Cage scene: Cube1 shrunk 4 cm per edge "
                 f"{'(off)' if args.no_cage_fix else '(on)'}. Planner config: {config}. Self-collision layout "
                 f"{self_collision_layout()!r} (JAXMOTION_SELF_COLLISION). {ompl_note}")
        write_table(args.name, "Parallel geometric planner on MotionBenchMaker (Panda, joint goals)", header,
                    rows, notes=notes, extra_sections="\n".join(lines))

    tables({}, "OMPL: not run (yet) when this table was written.")

    # ---- OMPL
    ompl = {}
    ompl_note = ""
    if not args.no_ompl:
        from bench.peers.ompl_rrtconnect import AVAILABLE, IMPORT_ERROR

        if AVAILABLE:
            olimit = 1 if args.quick else args.ompl_limit
            idx = [i for i in range(n) if olimit is None or
                   sum(1 for j in range(i) if scenes[j] == scenes[i]) < olimit]
            if args.quick:
                idx = idx[:1]
            workers = args.ompl_workers or max(1, min(len(idx), (os.cpu_count() or 2) - 2))
            from bench.motion_gen import run_ompl_peer

            t0 = time.perf_counter()
            deadline = math.inf if args.ompl_budget_s is None else t0 + args.ompl_budget_s
            ompl = run_ompl_peer(problems, idx, cap, workers, args.ompl_time_limit, deadline, args.quick)
            ompl_note = (f"OMPL: {len(ompl)}/{len(idx)} problems done on {workers} worker processes (one thread "
                         f"each), {time.perf_counter() - t0:.0f} s wall incl. start-up"
                         + (f" (stopped by --ompl-budget-s {args.ompl_budget_s:g})" if len(ompl) < len(idx) else "")
                         + "; time limit "
                         f"{args.ompl_time_limit:g} s per problem.")
        else:
            ompl_note = f"OMPL not available here ({IMPORT_ERROR}); peer rows left out."

    tables(ompl, ompl_note)


if __name__ == "__main__":
    main()
