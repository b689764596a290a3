"""Benchmark: where one query's device time goes, kernel by kernel, from a profiler trace.

`bench.plan_launches` counts launches from the compiled HLO; this measures them. It runs the
program a few times after warm-up under `jax.profiler.trace` (Perfetto JSON), and from the trace's
device events reports, per call: the wall time, the kernels run, the time the device was busy, and
the busy share of the wall time (a low share: launch- or sync-bound; a high one: the kernels
themselves). Then the ops by total device time, each with the jaxmotion source lines that made it
(from the program's optimised HLO, as `bench.plan_launches`), and the device's idle time summed by
the op that ran before each gap (a loop condition or predicate followed by a host round trip), and
the host events open during the long gaps (what the host did while the device waited).

    python -m bench.kernel_profile --what graph --calls 5     # plan_path, joint goals
    python -m bench.kernel_profile --what plan --calls 5      # jm.plan, pose goals, mesh check
    python -m bench.kernel_profile --what graph_batch --calls 1   # the 700 queries in one batched call
    python -m bench.kernel_profile --what plan_batch --limit 10 --calls 2   # jm.plan_batch of 70 problems
    python -m bench.kernel_profile --what fk --batch 1000 --calls 20  # forward_kinematics

Writes bench/results/kernel_profile_<what>.md (or --name).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

def hlo_sources(text: str) -> dict:
    """{instruction name: (opcode, 'file:line fn < ...')} of an optimised HLO module's text."""
    from bench.plan_launches import _INSTR, _where, parse_hlo

    _, _, frames = parse_hlo(text)
    out = {}
    for line in text.splitlines():
        m = _INSTR.match(line)
        if m:
            out[m.group(1)] = (m.group(3), _where(m.group(4), frames, 2))
    return out


def _instr_key(name: str, table: dict):
    """The HLO instruction name of an op_name (the kernel-name spelling '_N' of '.N' tried too)."""
    key = name[3:] if name.startswith("cb:") else name
    if key in table:
        return key
    m = re.match(r"^(.*?)_(\d+)$", key)
    return f"{m.group(1)}.{m.group(2)}" if m and f"{m.group(1)}.{m.group(2)}" in table else None


def fusion_signatures(text: str, names, width: int = 160) -> list[list]:
    """Rows [op, result shape{layout}, operand shapes{layouts}, fused root] of the fusions among `names`
    (op_names), from an optimised HLO module's text: the layouts say which of them move data between
    layouts (a transpose) rather than compute."""
    from bench.plan_launches import _INSTR

    lines, comps, cur = {}, {}, None
    for line in text.splitlines():
        c = re.match(r"^(?:ENTRY\s+)?%([\w.\-]+) \(", line)
        if c:
            cur = c.group(1)
            continue
        m = _INSTR.match(line)
        if not m:
            continue
        lines[m.group(1)] = (m.group(2), m.group(3), m.group(4))
        if line.lstrip().startswith("ROOT") and cur is not None:
            comps[cur] = (m.group(3), m.group(2))
    rows = []
    for name in names:
        key = _instr_key(name, lines)
        if key is None or lines[key][1] != "fusion":
            continue
        shape, _, rest = lines[key]
        args = rest.split("), ")[0]  # "f32[..]{..} %a, %b" (shapes printed or not, by XLA version)
        operands = [lines[n][0] if n in lines else "?" for n in re.findall(r"%([\w.\-]+)", args)]
        called = re.search(r"calls=%([\w.\-]+)", rest)
        root = comps.get(called.group(1)) if called else None
        rows.append([name, shape[:width], ", ".join(operands)[:width] or "-",
                     f"{root[0]} -> {root[1][:width]}" if root else "?"])
    return rows


def device_events(trace: dict) -> list[dict]:
    """Complete ('X') events on the trace's GPU device lanes (process names with '/device:GPU')."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    gpu_pids = {e["pid"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"
                and "/device:GPU" in str(e.get("args", {}).get("name", ""))}
    return [e for e in events if e.get("ph") == "X" and e.get("pid") in gpu_pids and "dur" in e]


def op_name(e: dict) -> str:
    """The HLO instruction of a device event; inside a command buffer (a CUDA graph: XLA:GPU groups
    a computation's fusions into one) the event's hlo_op is the buffer's, and the kernel's own name
    (its fusion's name, '.' spelled '_') says which instruction ran."""
    a = e.get("args", {})
    op = str(a.get("hlo_op") or a.get("long_name") or e.get("name", "?"))
    if op.startswith("command_buffer"):
        return "cb:" + str(e.get("name", "?"))
    return op


def _source(name: str, sources: dict):
    """(opcode, source) of an op_name, trying the kernel-name spelling of instruction names."""
    key = _instr_key(name, sources)
    return sources[key] if key is not None else ("?", "?")


def _module_events(events: list[dict], module: str) -> list[dict]:
    """The events of the program's module (events without a module name are kept)."""
    return [e for e in events if module in str(e.get("args", {}).get("hlo_module", module))]


def _per_call(kern: list[dict], calls, t0_us: float):
    """(call index, (start, end) s, its events by start time) for each call's window."""
    for k, (a, b) in enumerate(calls):
        lo, hi = t0_us + a * 1e6, t0_us + b * 1e6
        yield k, (a, b), sorted((e for e in kern if lo <= e["ts"] <= hi), key=lambda e: e["ts"])


def summarise(events: list[dict], calls: list[tuple[float, float]], t0_us: float, sources: dict, module: str,
              top: int):
    """Per-call rows and the top ops. calls: (start, end) host perf_counter seconds of each call;
    t0_us: the trace's timestamp (us) of perf_counter 0, from the first event's alignment."""
    kern = _module_events(events, module)
    rows = []
    for k, (a, b), ev in _per_call(kern, calls, t0_us):
        busy = _union([(e["ts"], e["ts"] + e["dur"]) for e in ev])
        span = (max(e["ts"] + e["dur"] for e in ev) - min(e["ts"] for e in ev)) if ev else 0.0
        rows.append([k, round((b - a) * 1e3, 3), len(ev), round(span / 1e3, 3), round(busy / 1e3, 3),
                     f"{100 * busy / max((b - a) * 1e6, 1e-9):.0f}%"])
    by = collections.defaultdict(lambda: [0.0, 0])
    for e in kern:
        by[op_name(e)][0] += e["dur"]
        by[op_name(e)][1] += 1
    n = max(len(calls), 1)
    total = sum(v[0] for v in by.values()) or 1.0
    ops = []
    for name, (dur, cnt) in sorted(by.items(), key=lambda kv: -kv[1][0])[:top]:
        opc, where = _source(name, sources)
        ops.append([name, opc, where, round(dur / n, 1), round(cnt / n, 1), f"{100 * dur / total:.1f}%"])
    return rows, ops


def idle_gaps(events: list[dict], calls, t0_us: float, sources: dict, module: str, top: int):
    """Where the device waits: the gaps between consecutive kernels of each call (the device idle
    from one kernel's end to the next's start), summed by the op that ran before the gap (a while
    loop's condition or a conditional's predicate, then the host round trip, typically). Rows: op
    before, its source, idle us per call, gaps per call, largest gap (us)."""
    by = collections.defaultdict(lambda: [0.0, 0, 0.0])
    for _, _, ev in _per_call(_module_events(events, module), calls, t0_us):
        end, prev = None, None
        for e in ev:
            if end is not None and e["ts"] > end:
                g = e["ts"] - end
                rec = by[op_name(prev)]
                rec[0] += g
                rec[1] += 1
                rec[2] = max(rec[2], g)
            if end is None or e["ts"] + e["dur"] >= end:
                end, prev = e["ts"] + e["dur"], e
    n = max(len(calls), 1)
    rows = []
    for name, (g, cnt, mx) in sorted(by.items(), key=lambda kv: -kv[1][0])[:top]:
        rows.append([name, _source(name, sources)[1], round(g / n, 1), round(cnt / n, 1), round(mx, 1)])
    return rows


def host_in_gaps(events: list[dict], lanes: list[dict], calls, t0_us: float, module: str,
                 min_gap_us: float = 200.0, top: int = 20):
    """What the host does while the device waits: for each gap of at least `min_gap_us` between
    consecutive kernels of a call (as `idle_gaps`), the host events (complete events off the device
    lanes) that overlap it, summed by name. Nested host spans each count (a parent and its child
    both cover the gap), so the rows say which spans were open, not a partition of the time.
    Rows: host event, overlap us per call, events per call, gaps it overlaps per call."""
    gaps = []
    for _, _, ev in _per_call(_module_events(lanes, module), calls, t0_us):
        end = None
        for e in ev:
            if end is not None and e["ts"] - end >= min_gap_us:
                gaps.append((end, e["ts"]))
            end = e["ts"] + e["dur"] if end is None else max(end, e["ts"] + e["dur"])
    return _host_overlap(events, lanes, gaps, len(calls), top)


def host_outside_span(events: list[dict], lanes: list[dict], calls, t0_us: float, module: str,
                      top: int = 20):
    """What the host does in a call's window before its first kernel starts and after its last
    kernel ends (wall time that is not device time: dispatch, allocation, argument handling,
    waiting for completion). Rows as `host_in_gaps`, 'gaps' being these two intervals per call."""
    spans = []
    for _, (a, b), ev in _per_call(_module_events(lanes, module), calls, t0_us):
        lo, hi = t0_us + a * 1e6, t0_us + b * 1e6
        if not ev:
            spans.append((lo, hi))
            continue
        spans += [(lo, ev[0]["ts"]), (max(e["ts"] + e["dur"] for e in ev), hi)]
    return _host_overlap(events, lanes, [(a, b) for a, b in spans if b > a], len(calls), top)


def _host_events(events: list[dict], lanes: list[dict]) -> list[dict]:
    """The complete events off the device lanes (the host's spans), in start order."""
    lane_ids = {id(e) for e in lanes}
    return sorted((e for e in events if e.get("ph") == "X" and "dur" in e and id(e) not in lane_ids),
                  key=lambda e: e["ts"])


def _host_overlap(events, lanes, intervals, n_calls: int, top: int):
    """Host events (`_host_events`) overlapping the intervals, by name: overlap us per call, events
    per call, intervals overlapped per call."""
    host = _host_events(events, lanes)
    by = collections.defaultdict(lambda: [0.0, 0, set()])
    for g, (a, b) in enumerate(intervals):
        for e in host:
            if e["ts"] >= b:
                break
            o = min(b, e["ts"] + e["dur"]) - max(a, e["ts"])
            if o > 0:
                rec = by[str(e.get("name", "?"))]
                rec[0] += o
                rec[1] += 1
                rec[2].add(g)
    n = max(n_calls, 1)
    return [[name, round(o / n, 1), round(c / n, 1), round(len(gs) / n, 1)]
            for name, (o, c, gs) in sorted(by.items(), key=lambda kv: -kv[1][0])[:top]]


def graph_launches(events: list[dict], lanes: list[dict], calls, t0_us: float, module: str,
                   top: int = 20):
    """Command buffers (CUDA graphs) by size and host launch time. Device side: a call's kernels
    grouped by (hlo_op, cuda_graph_id); one launch is one correlation id. Host side: the
    `cuGraphLaunch` spans by name (while traced, about 2-3 us per kernel node on an H200 machine:
    kernel_profile_graph_s39b.md). Rows: 'device' or 'host', name, launches per
    call, kernels per launch (device) or mean us per launch (host), us per call (device busy or
    host launch time)."""
    dev = collections.defaultdict(lambda: [set(), 0, 0.0])
    for k, _, ev in _per_call(_module_events(lanes, module), calls, t0_us):
        for e in ev:
            a = e.get("args", {})
            if "cuda_graph_id" not in a:
                continue
            rec = dev[f"{a.get('hlo_op', '?')} (graph {a['cuda_graph_id']})"]
            rec[0].add((k, a.get("correlation_id")))
            rec[1] += 1
            rec[2] += e["dur"]
    lo_hi = [(t0_us + a * 1e6, t0_us + b * 1e6) for a, b in calls]
    host = collections.defaultdict(lambda: [0, 0.0])
    for e in _host_events(events, lanes):
        if not str(e.get("name", "")).startswith("cuGraphLaunch"):
            continue
        if any(lo <= e["ts"] <= hi for lo, hi in lo_hi):
            host[str(e["name"])][0] += 1
            host[str(e["name"])][1] += e["dur"]
    n = max(len(calls), 1)
    rows = [["device", name, round(len(l) / n, 1), round(c / max(len(l), 1), 1), round(d / n, 1)]
            for name, (l, c, d) in sorted(dev.items(), key=lambda kv: -kv[1][2])[:top]]
    rows += [["host", name, round(c / n, 1), round(d / max(c, 1), 1), round(d / n, 1)]
             for name, (c, d) in sorted(host.items(), key=lambda kv: -kv[1][1])[:top]]
    return rows


def _section(title: str, header: list[str], rows: list[list], note: str = "") -> list[str]:
    """Lines of one '###' section of the report: title, optional note, a table of the rows as given
    (`str` of each cell, the helpers above having rounded them)."""
    return ([f"### {title}", ""] + ([note, ""] if note else []) + ["| " + " | ".join(header) + " |",
            "|" + "---|" * len(header)] + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows] + [""])


def _union(iv: list[tuple[float, float]]) -> float:
    total, end = 0.0, -1e300
    for a, b in sorted(iv):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return total


def trace_calls(run, indices):
    """Run `run(i)` (blocked) for each i under `jax.profiler.trace` (Perfetto JSON). Returns (all
    events, device events, [(start, end)] of each call in host seconds, t0_us): a call's device events
    are those with t0_us + start * 1e6 <= ts <= t0_us + end * 1e6 (`_per_call`), t0_us being the
    trace time of a mark annotated just before the first call."""
    import jax

    d = tempfile.mkdtemp()
    calls = []
    with jax.profiler.trace(d, create_perfetto_trace=True):
        mark = time.perf_counter()
        with jax.profiler.TraceAnnotation("kernel_profile_mark"):
            pass
        for i in indices:
            a = time.perf_counter()
            jax.block_until_ready(run(i))
            calls.append((a - mark, time.perf_counter() - mark))
    path = glob.glob(d + "/**/perfetto_trace.json.gz", recursive=True)[0]
    trace = json.load(gzip.open(path))
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    marks = [e for e in events if e.get("name") == "kernel_profile_mark" and e.get("ph") == "X"]
    t0_us = marks[0]["ts"] if marks else min(e["ts"] for e in events if "ts" in e)
    return events, device_events(trace), calls, t0_us


def device_time(fn, args, n_calls: int = 20) -> dict:
    """Device time of one call of the jitted `fn(*args)` from a profiler trace of `n_calls` calls
    (after a warm-up call): medians over the calls of the kernel span (first kernel start to last
    kernel end), the device busy time (union of the kernels) and the kernel count; None on a
    machine whose trace has no GPU lanes. Unlike `bench._common.loop_time` it pays no loop trip per
    call, and unlike a wall time no dispatch."""
    import jax
    import numpy as np

    fn = fn if hasattr(fn, "lower") else jax.jit(fn)
    jax.block_until_ready(fn(*args))
    module = re.search(r"HloModule ([\w.\-]+)", fn.lower(*args).compile().as_text()).group(1).split(".")[0]
    _, dev, calls, t0_us = trace_calls(lambda _: fn(*args), range(n_calls))
    if not dev:
        return None
    spans, busy, count = [], [], []
    for _, _, ev in _per_call(_module_events(dev, module), calls, t0_us):
        if ev:
            spans.append(max(e["ts"] + e["dur"] for e in ev) - min(e["ts"] for e in ev))
            busy.append(_union([(e["ts"], e["ts"] + e["dur"]) for e in ev]))
            count.append(len(ev))
    if not spans:
        return None
    return {"span_us": float(np.median(spans)), "busy_us": float(np.median(busy)), "kernels": float(np.median(count))}


def device_columns(fn, args) -> list:
    """`device_time` of one call as table cells [kernel span us, device busy us, kernels per call];
    '-' each off the GPU (the trace has no device lanes)."""
    from jaxmotion_kernels.config import on_gpu

    d = device_time(fn, args) if on_gpu() else None
    return ["-", "-", "-"] if d is None else [d["span_us"], d["busy_us"], d["kernels"]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--what", choices=["graph", "graph_batch", "plan", "plan_batch", "fk"], default="graph")
    ap.add_argument("--batch", type=int, default=1000, help="fk: configurations per call")
    ap.add_argument("--fk-max-groups", type=int, default=None, help="fk: the FK kernel's FKKernelConfig.max_groups")
    ap.add_argument("--calls", type=int, default=5, help="traced calls (problems: the first of each scene in turn)")
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--limit", type=int, default=None,
                    help="graph_batch, plan_batch: problems per scene (default all 100)")
    ap.add_argument("--lanes", type=int, default=128, help="graph_batch: plan_path_batch's lanes (0: plain vmap)")
    ap.add_argument("--name", default=None)
    ap.add_argument("--save-hlo", action="store_true",
                    help="also write the program's optimised HLO text, gzipped, as <name>_hlo.txt.gz (to $OUT on "
                         "a device run, else bench/results): its layouts and fusions, to read off the GPU")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import jaxmotion as jm
    from bench._common import write_table
    from bench.motion_gen import capacity_for, load_dataset, scenes_interleaved

    robot = jm.load_robot("franka_panda")
    # made before any call: a key built inside the timed call would add its own work and copy
    keys = [jax.random.PRNGKey(i) for i in range(2 + args.calls)]
    captured = None  # (module, name) of the jitted program a mode's public call runs
    if args.what not in ("graph_batch", "plan_batch", "fk"):  # one problem per call: the first of each scene in turn
        problems, allp = load_dataset("mbm", None, cage_fix=True)
        cap = capacity_for(allp)
        order = scenes_interleaved(problems)[:args.calls + 2]
        worlds = [jm.World.from_obstacles(p["obstacles"], cap) for p in order]
        starts = [jnp.asarray(p["start"], jnp.float32) for p in order]
    if args.what == "graph_batch":  # all problems in one plan_path_batch call, as bench.graph's batched row
        from bench.graph import RESOLUTION, load_problems, world_capacity
        from jaxmotion.planning import graph as gmod
        from jaxmotion.planning.graph_core import GraphPlannerConfig
        from jaxmotion.world import stack_worlds

        gp = load_problems(args.limit)
        gcap = world_capacity(gp)
        bw = stack_worlds([jm.World.from_obstacles(p["obstacles"], gcap) for p in gp])
        bs = jnp.asarray([p["start"] for p in gp], jnp.float32)
        bg = jnp.asarray([p["goal"] for p in gp], jnp.float32)
        cfg = GraphPlannerConfig(resolution=RESOLUTION)
        lanes = args.lanes or None
        run = lambda i: gmod.plan_path_batch(robot, bw, bs, bg, cfg, keys[i], lanes=lanes)  # noqa: E731
        captured = (gmod, "_plan_path_batch")
        label = f"plan_path_batch, {len(gp)} joint-goal problems in one call, lanes={lanes}"
    elif args.what == "plan_batch":  # jm.plan_batch of the first --limit problems per scene, pose goals
        from jaxmotion.planning import motion_gen as mg
        from jaxmotion.world import stack_worlds

        problems, allp = load_dataset("mbm", args.limit, cage_fix=True)
        cap = capacity_for(allp)
        bw = stack_worlds([jm.World.from_obstacles(p["obstacles"], cap) for p in problems])
        bs = jnp.asarray([p["start"] for p in problems], jnp.float32)
        fk = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[..., 0, :])
        bg = fk(jnp.asarray([p["goal"] for p in problems], jnp.float32))
        meshes = jm.load_collision_meshes(robot)
        cfg = jm.PlanConfig()
        run = lambda i: jm.plan_batch(robot, bw, bs, bg, cfg, keys[i], meshes)  # noqa: E731
        captured = (mg, "_plan_batch_jit")
        label = (f"jm.plan_batch, {len(problems)} pose-goal problems in one call (and its retry calls), "
                 "default PlanConfig, mesh check on")
    elif args.what == "fk":  # jm.forward_kinematics (link poses, tool poses, spheres), as bench.kinematics
        qs = [jax.random.uniform(jax.random.PRNGKey(i), (args.batch, robot.dof), minval=robot.lower,
                                 maxval=robot.upper) for i in range(2)]
        fn = jax.jit(lambda q: jm.forward_kinematics(robot, q))
        run = lambda i: fn(qs[i % 2])  # noqa: E731
        lower = lambda: fn.lower(qs[0])  # noqa: E731
        from bench.kinematics import set_fk_max_groups

        label = f"jm.forward_kinematics, Franka, batch {args.batch} (FK layout for that batch)"
        label += set_fk_max_groups(args.fk_max_groups).replace("\n", " ")
    elif args.what == "graph":
        from bench.graph import RESOLUTION
        from jaxmotion.planning import graph as gmod
        from jaxmotion.planning.graph_core import GraphPlannerConfig

        cfg = GraphPlannerConfig(resolution=RESOLUTION)
        goals = [jnp.asarray(p["goal"], jnp.float32) for p in order]
        run = lambda i: gmod.plan_path(robot, worlds[i], starts[i], goals[i], cfg, keys[i])  # noqa: E731
        captured = (gmod, "_plan_path")
        label = f"plan_path, joint goals, {cfg.rounds} rounds max"
    else:
        from jaxmotion.planning import motion_gen as mg

        fk = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[..., 0, :])
        goals = [fk(jnp.asarray(p["goal"], jnp.float32)) for p in order]
        meshes = jm.load_collision_meshes(robot)
        cfg = jm.PlanConfig()
        run = lambda i: jm.plan(robot, worlds[i], starts[i], goals[i], cfg, keys[i], meshes)  # noqa: E731
        captured = (mg, "_plan_single_jit")
        label = "jm.plan, pose goals, default PlanConfig, mesh check on"
    if captured is not None:  # the public entry point runs; its jitted program's arguments are kept
        from bench.plan_launches import capture

        mod, name = captured
        seen, originals = capture(mod, [name])
    for i in range(2):  # compile, then warm on other data
        jax.block_until_ready(run(i))
    if captured is not None:  # the traced calls run without the capturing wrapper
        setattr(mod, name, originals[name])
        lower = lambda: originals[name].lower(*seen[name][0], **seen[name][1])  # noqa: E731
    text = lower().compile().as_text()
    module = re.search(r"HloModule ([\w.\-]+)", text).group(1)
    if args.save_hlo:
        from bench._common import RESULTS

        hlo_path = Path(os.environ.get("OUT") or RESULTS) / f"{args.name or f'kernel_profile_{args.what}'}_hlo.txt.gz"
        hlo_path.parent.mkdir(parents=True, exist_ok=True)
        with gzip.open(hlo_path, "wt") as f:
            f.write(text)
        print(f"optimised HLO ({len(text) / 1e6:.1f} MB) written to {hlo_path}", flush=True)
    sources = hlo_sources(text)

    events, dev, calls, t0_us = trace_calls(run, range(2, 2 + args.calls))
    print(f"{len(events)} trace events, {len(dev)} on GPU lanes, module {module}", flush=True)
    for e in dev[:12]:
        print("sample device event:", json.dumps(e)[:300], flush=True)
    lanes = dev or [e for e in events if e.get("ph") == "X" and "hlo_op" in e.get("args", {})]  # CPU: host lanes
    mod = module.split(".")[0]
    rows, ops = summarise(lanes, calls, t0_us, sources, mod, args.top)
    gaps = idle_gaps(lanes, calls, t0_us, sources, mod, 20)
    host_rows = host_in_gaps(events, lanes, calls, t0_us, mod) if dev else []
    graph_rows = graph_launches(events, lanes, calls, t0_us, mod) if dev else []
    outside_rows = host_outside_span(events, lanes, calls, t0_us, mod) if dev else []
    ops_lines = (
        _section("ops by device time (per call)",
                 ["op", "opcode", "source (innermost jaxmotion frames)", "us per call", "runs per call", "share"], ops)
        + _section("layouts of the top fusions (optimised HLO)",
                   ["op", "result shape{layout}", "operands", "fused root"],
                   fusion_signatures(text, [o[0] for o in ops]),
                   "A fused root `copy` or `transpose`, or operands whose layout differs from the result's, "
                   "is a layout change rather than arithmetic.")
        + _section("device idle, by the op before the gap (per call)",
                   ["op before the gap", "source", "idle us per call", "gaps per call", "largest gap (us)"], gaps)
        + _section("host events during device gaps of 200 us or more (per call)",
                   ["host event", "overlap us per call", "events per call", "gaps per call"], host_rows,
                   "Nested host spans each count: the rows say which spans were open during the gaps.")
        + _section("host events outside the device span (before the first kernel, after the last; per call)",
                   ["host event", "overlap us per call", "events per call", "intervals per call"], outside_rows)
        + _section("command buffers (CUDA graphs): kernels per launch, host launch time (per call)",
                   ["side", "command buffer / host event", "launches per call",
                    "kernels per launch / host us per launch", "us per call"], graph_rows))
    write_table(args.name or f"kernel_profile_{args.what}", f"Device time by kernel: {label}",
                ["call", "wall ms", "kernels", "kernel span ms", "device busy ms", "busy / wall"], rows,
                f"{label}; " + ("uniform random configurations (two sets, alternating)" if args.what == "fk" else
                                "problems: the first of each MotionBenchMaker scene in turn") + ", after two warm-up calls. "
                "From a `jax.profiler.trace` (Perfetto JSON) of the calls: wall = host time of the call (blocked); "
                "kernels, span and busy = the device events of the program's module within it (busy: their union). "
                "Ops: device time summed over the calls / calls, source lines from the optimised HLO.",
                extra_sections="\n".join(ops_lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
