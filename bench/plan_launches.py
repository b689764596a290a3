"""Benchmark: where one problem's plan time goes on the device: each stage's warm wall time
(`jaxmotion.plan_timed`) beside the kernel launches and host syncs its program makes, counted from
the optimised HLO XLA compiled for this device.

One-problem latency on a GPU is launch-bound: each solver iteration is a few small kernels, and a
`while_loop` trip copies its predicate to the host. So the count of launches per stage, and where
they sit (which loop of which file, how many trips), says what to fuse or cut. Counting rules
(`launch_counts`): every instruction of a computation that runs on the device is one launch except
the no-op ones (parameter, constant, tuple plumbing, bitcast); a fusion is one launch (its fused
computation is not walked); a while loop costs trips x (body + condition) + one more condition, and
a host sync per condition; a conditional, its predicate's sync plus its largest branch; a call, its
callee. Loops with a trip count XLA cannot prove (early exits) are counted at `--dynamic-trips`
trips each. With command buffers (CUDA graphs) the launches group into fewer graph launches; the
counts are of the program's thunks either way.

    python -m bench.plan_launches --problems 7            # the first problem of each scene
    XLA_FLAGS=... python -m bench.plan_launches --name plan_launches_cmdbuf

Writes bench/results/plan_launches.md (or --name). On an H100 (2026-12-21) the stage programs of the
default config did not finish compiling within 215 s; `python -m bench.motion_gen --launches` counts
the one plan program that run compiles anyway (bench/results/*_launches_pose.md).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NO_LAUNCH = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "add-dependency",
             "opt-barrier", "partition-id", "replica-id", "domain"}
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+) = (.*?) ([a-z][a-z0-9\-]*)\((.*)$")
_COMP = re.compile(r"^(ENTRY\s+)?%([\w.\-]+) \(")


def parse_hlo(text: str):
    """Computations of an HLO module's text: ({name: [(opcode, rest of line)]}, entry name, frames)
    where frames maps a stack_frame_id to its (file, line, function) chain, innermost first."""
    comps, entry, cur = {}, None, None
    tables: dict = {"FileNames": {}, "FunctionNames": {}, "FileLocations": {}, "StackFrames": {}}
    table = None
    for line in text.splitlines():
        if cur is not None:
            if line.startswith("}"):
                cur = None
                continue
            m = _INSTR.match(line)
            if m:
                comps[cur].append((m.group(3), m.group(4)))
            continue
        m = _COMP.match(line)
        if m:
            cur = m.group(2)
            comps[cur] = []
            if m.group(1):
                entry = cur
            table = None
            continue
        if line.strip() in tables:
            table = line.strip()
        elif table and line.strip():
            k, _, v = line.strip().partition(" ")
            tables[table][k] = v
    files = {k: v.strip('"') for k, v in tables["FileNames"].items()}
    funcs = {k: v.strip('"') for k, v in tables["FunctionNames"].items()}
    locs = {}
    for k, v in tables["FileLocations"].items():
        f = dict(re.findall(r"(\w+)=(\d+)", v))
        locs[k] = (files.get(f.get("file_name_id"), "?"), int(f.get("line", 0)), funcs.get(f.get("function_name_id"), "?"))
    frames = {}
    for k, v in tables["StackFrames"].items():
        f = dict(re.findall(r"(\w+)=(\d+)", v))
        frames[k] = (f.get("file_location_id"), f.get("parent_frame_id"))

    def chain(fid):
        out, seen = [], set()
        while fid in frames and fid not in seen:
            seen.add(fid)
            loc, parent = frames[fid]
            if loc in locs:
                out.append(locs[loc])
            fid = parent
        return out
    return comps, entry, {k: chain(k) for k in frames}


def _where(rest: str, frames: dict, depth: int = 3) -> str:
    """'file:line function < ...' of the jaxmotion frames (innermost first) that made an instruction."""
    m = re.search(r"stack_frame_id=(\d+)", rest)
    if not m:
        op = re.search(r'op_name="([^"]*)"', rest)
        return op.group(1)[-80:] if op else "?"
    own = [f"{Path(f).name}:{ln} {fn}" for f, ln, fn in frames.get(m.group(1), [])
           if "jaxmotion" in f or "/bench/" in f or "/tests/" in f]
    return " < ".join(own[:depth]) or "?"


def launch_counts(text: str, dynamic_trips: int = 1) -> dict:
    """Launches and host syncs of one run of a compiled program, from its optimised HLO text.

    Returns {"launches", "syncs", "loops": [{"where", "trips" (None: not known to XLA), "per_trip"
    (launches of one body + condition, nested loops included), "launches" (all trips), "depth"}]},
    loops in program order. Rules in the module docstring."""
    comps, entry, frames = parse_hlo(text)
    loops: list = []

    def count(name, depth, mult):
        launches = syncs = 0
        for op, rest in comps.get(name, []):
            if op in NO_LAUNCH:
                continue
            if op == "while":
                body = re.search(r"body=%([\w.\-]+)", rest).group(1)
                cond = re.search(r"condition=%([\w.\-]+)", rest).group(1)
                n = re.search(r'"known_trip_count":\{"n":"(\d+)"', rest)
                trips = int(n.group(1)) if n else None
                t = trips if trips is not None else dynamic_trips
                rec = {"where": _where(rest, frames), "trips": trips, "depth": depth}
                loops.append(rec)
                bl, bs = count(body, depth + 1, mult * t)
                cl, cs = count(cond, depth + 1, 0)
                rec["per_trip"] = bl + cl
                rec["launches"] = t * (bl + cl) + cl
                rec["calls"] = mult  # how many times the enclosing computation runs
                launches += rec["launches"]
                syncs += t * (bs + cs + 1) + cs + 1
            elif op == "conditional":
                names = re.findall(r"%([\w.\-]+)", (re.search(r"branch_computations=\{([^}]*)\}", rest)
                                                   or re.search(r"(true_computation=%[\w.\-]+, false_computation=%[\w.\-]+)", rest)).group(1))
                counts = [count(b, depth + 1, mult) for b in names]
                launches += max(c[0] for c in counts)
                syncs += 1 + max(c[1] for c in counts)
            elif op == "call":
                cl, cs = count(re.search(r"to_apply=%([\w.\-]+)", rest).group(1), depth, mult)
                launches += cl
                syncs += cs
            else:
                launches += 1
        return launches, syncs

    total, syncs = count(entry, 0, 1)
    return {"launches": total, "syncs": syncs, "loops": loops}


def loop_section(label: str, counts: dict, top: int) -> list[str]:
    """Markdown lines: the `top` loops of `launch_counts` output by launches over all their runs."""
    loops = sorted(counts["loops"], key=lambda lp: -lp["launches"] * lp["calls"])[:top]
    return ([f"### {label}", "", "| loop (innermost jaxmotion frames) | depth | trips | launches per trip |"
             " launches, all trips | runs |", "|---|---|---|---|---|---|"]
            + [f"| {lp['where']} | {lp['depth']} | {lp['trips'] if lp['trips'] is not None else 'dynamic'} | "
               f"{lp['per_trip']} | {lp['launches']} | {lp['calls']} |" for lp in loops] + [""])


def write_launches(name: str, fn, call, median_ms, label: str, program: str = "plan (one problem)",
                   what: str = "the plan program", notes: str = "") -> None:
    """`<name>.md`: the kernel launches and host syncs of one run of the jitted `fn` at the arguments
    `call` = (args, kwargs) as compiled here (`launch_counts`), beside the run's median time (ms); with
    $OUT set, the optimised HLO too (`<name>_hlo.txt.gz`). A failure is printed, not raised: the
    run's own result stands without it."""
    import gzip
    import os
    import time

    from bench._common import write_table

    try:
        t0 = time.perf_counter()
        text = fn.lower(*call[0], **call[1]).compile().as_text()
        c = launch_counts(text)
        if os.environ.get("OUT"):  # for a closer look on another machine
            with gzip.open(Path(os.environ["OUT"]) / f"{name}_hlo.txt.gz", "wt") as f:
                f.write(text)
        print(f"launch count: {time.perf_counter() - t0:.1f} s", flush=True)
    except Exception as e:
        print(f"launch count failed: {type(e).__name__}: {e}", flush=True)
        return
    per = f"{median_ms * 1e3 / c['launches']:.3g}" if median_ms else "-"
    write_table(name, f"Launches of {what}, {label}",
                ["program", "median ms", "launches", "host syncs", "us per launch", "loops", "dynamic loops"],
                [[program, median_ms if median_ms else "-", c["launches"], c["syncs"], per,
                  len(c["loops"]), sum(lp["trips"] is None for lp in c["loops"])]],
                "Counted from the compiled program's optimised HLO by bench.plan_launches.launch_counts: loops "
                "of unknown trip count (early-exit loops) at one trip each; us per launch = median time / "
                "launches." + (" " + notes if notes else ""),
                extra_sections="\n".join(loop_section("loops", c, 25)))


def capture(module, names):
    """Wrap the module's jitted functions `names` so their first call's arguments are kept."""
    seen: dict = {}
    originals = {n: getattr(module, n) for n in names}

    class Wrapped:  # forwards everything else (e.g. `_cache_size`, which compile_count reads)
        def __init__(self, n, fn):
            self.n, self.fn = n, fn

        def __call__(self, *a, **kw):
            seen.setdefault(self.n, (a, kw))
            return self.fn(*a, **kw)

        def __getattr__(self, attr):
            return getattr(self.fn, attr)
    for n, fn in originals.items():
        setattr(module, n, Wrapped(n, fn))
    return seen, originals


STAGES = [("_t_prepare", "start validation"), ("_t_ik", "IK"), ("_t_seeds", "seeding (incl. geometric planner)"),
          ("_t_stage", "trajopt stage (each of 3)"), ("_t_finish", "finish (retime, check, interpolate)"),
          ("_t_mesh", "mesh check"), ("_t_make", "result")]
TIMES = {"_t_prepare": ["start_validation"], "_t_ik": ["ik"], "_t_seeds": ["seeding"],
         "_t_stage": ["trajopt_stage1", "trajopt_stage2", "trajopt_stage3"], "_t_finish": ["finish"],
         "_t_mesh": ["mesh_check"], "_t_make": []}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--problems", type=int, default=7, help="problems timed (the first of each scene in turn)")
    p.add_argument("--config", default="default", help="bench.motion_gen's --config")
    p.add_argument("--dynamic-trips", type=int, default=1, help="trips assumed for loops of unknown trip count")
    p.add_argument("--top", type=int, default=12, help="loops listed per stage")
    p.add_argument("--mesh-check", action="store_true", help="also the mesh check stage")
    p.add_argument("--name", default="plan_launches")
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxmotion as jm
    from bench._common import device_name, write_table
    from bench.motion_gen import capacity_for, load_dataset, plan_config, scenes_interleaved
    from jaxmotion.planning import motion_gen as mg

    cfg, cfg_label = plan_config(args.config)
    robot = jm.load_robot("franka_panda")
    problems, allp = load_dataset("mbm", None, cage_fix=True)
    cap = capacity_for(allp)
    order = scenes_interleaved(problems)[:args.problems]
    fk_hand = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[..., 0, :])
    meshes = jm.load_collision_meshes(robot) if args.mesh_check else None
    seen, originals = capture(mg, [n for n, _ in STAGES])
    times: dict = {}
    ok = 0
    try:
        for i, pr in enumerate(order):
            w = jm.World.from_obstacles(pr["obstacles"], cap)
            g = fk_hand(jnp.asarray(pr["goal"], jnp.float32))
            res, t = jm.plan_timed(robot, w, jnp.asarray(pr["start"], jnp.float32), g, cfg, warmup=(i == 0),
                                   meshes=meshes)
            ok += bool(res.success)
            if i == 0:
                print(f"compile and first run {t['compile_and_first_run']:.1f} s", flush=True)
            for k, v in t.items():
                times.setdefault(k, []).append(v)
            print(f"problem {i} ({pr['scene']}): " + ", ".join(f"{k} {1e3 * v:.2f}" for k, v in t.items()
                                                               if isinstance(v, float)), flush=True)
    finally:
        for n, fn in originals.items():
            setattr(mg, n, fn)

    rows, sections = [], []
    for n, label in STAGES:
        if n not in seen:
            continue
        a, kw = seen[n]
        text = originals[n].lower(*a, **kw).compile().as_text()
        c = launch_counts(text, args.dynamic_trips)
        keys = TIMES[n]
        ms = [float(np.median(times[k])) * 1e3 for k in keys if k in times]
        wall = ms[0] if ms else "-"
        rows.append([label, wall, c["launches"], c["syncs"], (wall * 1e3 / c["launches"]) if ms else "-",
                     len(c["loops"]), sum(lp["trips"] is None for lp in c["loops"])])
        sections += loop_section(label, c, args.top)
    attempts = times.get("attempts", [])
    notes = (f"Config: {cfg_label}. {len(order)} MotionBenchMaker pose-goal problems (the first of each scene in "
             f"turn), {ok} solved; attempts per problem {attempts}. Wall: median over the problems of the stage's "
             f"warm wall time in `jm.plan_timed` (each stage its own jitted program, blocked after it; the "
             f"trajopt row is stage 1; stages 2 and 3 are in the log). Launches / syncs: one run of the stage's "
             f"program, counted from `jit(...).lower(...).compile().as_text()` by `launch_counts` (loops XLA "
             f"cannot bound counted at {args.dynamic_trips} trip(s)). us per launch: wall / launches, an upper "
             f"bound of the per-launch cost where the dynamic loops ran more trips. The plan program fuses "
             f"these stages into one; its launches are about their sum. Stage times over all problems: "
             + json.dumps({k: [round(1e3 * x, 2) for x in v] for k, v in times.items() if k != "attempts"}))
    write_table(args.name, "Plan stages on the device: wall time, kernel launches and host syncs",
                ["stage", "wall ms (median)", "launches", "host syncs", "us per launch", "loops", "dynamic loops"],
                rows, notes, extra_sections="\n".join(sections))
    print(device_name())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
