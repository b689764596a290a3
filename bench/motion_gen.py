"""Benchmark: motion generation on the 700 MotionBenchMaker Panda problems, with an independent validator.

Problems: bench/data/mbm/panda_mbm.json (7 scenes x 100; joint-space goals; the cage scene's grasped
cube `Cube1` shrunk 4 cm per edge, the documented adjustment, unless --no-cage-fix), or the 5-problem
robometrics demo set (bench/data/robometrics/demo_set.yaml, --dataset robometrics). Goal modes: pose
goals (`panda_hand` pose = FK of the goal joints; robometrics: its goal_pose) and joint goals
(`jaxmotion.JointGoal`). Every world uses ONE WorldCapacity (the smallest covering the whole data
set), so each (timing mode, goal mode) compiles once.

Per problem: validity under the project's own model (start and goal within limits and collision-free
with the 61-sphere set, `_config_status` of motion generation); success is counted over valid
problems and over all. Successful plans are re-checked by `jaxmotion.validate` (URDF collision
meshes vs exact obstacle shapes with python-fcl at the output dt and at 1 ms, limits, goal
tolerance); a plan that reports success but fails there is a *false success*.

Timing modes:
  * latency: `jaxmotion.plan` one problem per call after warm-up, wall time with block_until_ready;
  * batched: `jaxmotion.plan_batch` over all problems in chunks of --chunk (default: all in one call),
    the last chunk padded to the chunk size (one compile); wall time of all calls (throughput).
Compiles are counted with `jaxmotion.planning.motion_gen.compile_count()`; warm-up excluded, the
timed problems must not recompile.

Peer (same run, same problems, joint goals): OMPL RRTConnect + simplify on the CPU with jaxmotion's
sphere collision model (bench/peers/ompl_rrtconnect.py), --ompl-workers processes, --ompl-time-limit s
per problem. cuRobo's published figures, and the project's own H100 run of cuRobo's benchmark
(../shared/ANCHORS.md, 2026-12-13), are quoted as references (not run here); the mean motion time of
pose-goal plans is compared with that run's.

    python -m bench.motion_gen                                  # GPU: all 700, both modes and goals
    python -m bench.motion_gen --config cpu --limit 2 --name motion_gen_cpu   # CPU subset
    python -m bench.motion_gen --quick                          # CPU smoke run (tiny)

Writes bench/results/<name>.md, <name>_*.png (plan-time CDF, success per scene, motion-time and jerk
distributions) and <name>_problems.csv; with $OUT set also copies the PNGs, the csv and a raw npz there.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

HERE = Path(__file__).resolve().parent
ROBOMETRICS = HERE / "data" / "robometrics" / "demo_set.yaml"

# references, not run here: (label, goal, problems, success (valid), success (all), median ms, p75 ms,
# p98 ms, motion time mean s)
PUBLISHED = [
    ("cuRobo, published (tech report arXiv:2310.17274; on the paper's GPU, not re-checked here)", "pose",
     "800 (MBM incl. flipped box)", "98.53-99.8%", "-", "30", "-", "-", "-"),
    ("cuRobo v2, published (docs; RTX 6000 Ada)", "pose", "-", "-", "-", "31", "-", "81", "-"),
    # ../shared/ANCHORS.md: the project's own run of cuRobo's benchmark, its settings (up to 100 attempts,
    # joint limits widened by 0.2 rad), cage Cube1 shrunk as here; times over its successes
    ("cuRobo v2 (a35a708), measured on an H100 80GB HBM3 on 2026-12-13 with NVIDIA's benchmark settings "
     "(not re-run here)", "pose", "700", "-", "99.6%", "69.4", "72.3", "376", "1.50"),
]
CUROBO_MOTION_TIME = 1.50  # s, mean over its successes: the H100 row above
TARGETS = "success >= 99.5% of valid problems with 0 false successes; plan time median <= 10 ms and " \
          "98th <= 50 ms; all 700 batched <= 1 s (H100); motion time and max jerk no worse than cuRobo's"


# ----------------------------------------------------------------------------- data

def load_robometrics(path: str | Path = ROBOMETRICS) -> list[dict]:
    """robometrics-format problems -> flat list of {scene, index, start, goal (joint), goal_pose, obstacles}.

    The file (per scene a list of `{collision_buffer_ik, goal_ik: [[dof]...], goal_pose: {frame,
    position_xyz, quaternion_wxyz}, obstacles: {cuboid: {name: {dims, pose}}, cylinder: {name: {radius,
    height, pose}}}, start, world_frame}`) is the format cuRobo's benchmark reads. The joint goal is the
    first `goal_ik` entry; the pose goal is `goal_pose` ([x, y, z, qw, qx, qy, qz]).
    """
    import yaml

    data = yaml.safe_load(Path(path).read_text())
    out = []
    for scene, probs in data.items():
        for i, p in enumerate(probs):
            gp = p["goal_pose"]
            out.append(dict(scene=scene.replace("_panda", ""), index=i, start=list(p["start"]),
                            goal=list(p["goal_ik"][0]), goal_pose=list(gp["position_xyz"]) + list(gp["quaternion_wxyz"]),
                            goal_frame=gp.get("frame", "panda_hand"), obstacles=p["obstacles"]))
    return out


def select_problems(spec: str, n_all: int) -> list[int]:
    """Data-set positions (0-based, as the results CSV's `problem` column of an all-problem run) from
    "3,17,40-45", or from a results CSV: the valid problems it records as failed (any goal or mode)."""
    if spec.endswith(".csv"):
        with open(spec, newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows or "problem" not in rows[0]:
            raise SystemExit(f"--problems {spec}: not a motion_gen results CSV (no 'problem' column)")
        col = "position" if "position" in rows[0] else "problem"  # older CSVs: all-problem runs, the same
        out = sorted({int(r[col]) for r in rows if r["valid"] == "True" and r["success"] != "True"})
    else:
        out = []
        for part in filter(None, spec.split(",")):
            a, _, b = part.partition("-")
            try:
                out += list(range(int(a), int(b or a) + 1))
            except ValueError:
                raise SystemExit(f"--problems: {part!r} is not an index or a range a-b") from None
        out = sorted(set(out))
    bad = [i for i in out if not 0 <= i < n_all]
    if bad:
        raise SystemExit(f"--problems: {bad[:5]} outside the data set's 0..{n_all - 1}")
    if not out:
        raise SystemExit(f"--problems {spec}: selects no problem")
    return out


def load_dataset(dataset: str, limit: int | None, cage_fix: bool, only: str | None = None):
    """(problems for this run, all problems of the data set) - the capacity covers all of them.
    `only`: a --problems selection (applied instead of `limit`)."""
    from bench.graph import load_problems

    if dataset == "mbm":
        allp = load_problems(None, cage_fix=cage_fix)
    elif dataset == "robometrics":
        allp = load_robometrics()
    else:
        raise SystemExit(f"unknown dataset {dataset!r} (mbm, robometrics)")
    for k, p in enumerate(allp):
        p["position"] = k
    if only is not None:
        return [allp[i] for i in select_problems(only, len(allp))], allp
    if limit is None:
        return allp, allp
    seen: dict = {}
    sel = []
    for p in allp:
        seen[p["scene"]] = seen.get(p["scene"], 0) + 1
        if seen[p["scene"]] <= limit:
            sel.append(p)
    return sel, allp


def scenes_interleaved(problems) -> list:
    """The problems round-robin over their scenes: the first of each scene, then the second, ..."""
    by_scene: dict = {}
    for p in problems:
        by_scene.setdefault(p["scene"], []).append(p)
    n = max((len(s) for s in by_scene.values()), default=0)
    return [s[i] for i in range(n) for s in by_scene.values() if i < len(s)]


def capacity_for(problems):
    from jaxmotion.world import WorldCapacity
    from jaxmotion.world.world import parse_obstacles

    counts = [{k: len(v) for k, v in parse_obstacles(p["obstacles"]).items()} for p in problems]
    n = {k: max(c[k] for c in counts) for k in ("cuboid", "cylinder", "capsule", "sphere")}
    return WorldCapacity(cuboids=max(n["cuboid"], 1), cylinders=n["cylinder"], capsules=n["capsule"],
                         spheres=n["sphere"])


def plan_config(name: str):
    import jaxmotion as jm

    if name == "default":
        return jm.PlanConfig(), "default PlanConfig() (geometric-planner seeds in every attempt)"
    if name == "nograph":  # the default before geometric-planner seeds were on (commit 612f54b and earlier)
        return jm.PlanConfig(graph_seeds_after=-1), "PlanConfig(graph_seeds_after=-1): no geometric-planner seeds"
    if name == "graph0":
        return jm.PlanConfig(graph_seeds_after=0), "PlanConfig(graph_seeds_after=0): geometric-planner seeds in every attempt"
    if name == "graph1":  # the default before 2026-12-23
        return jm.PlanConfig(graph_seeds_after=1), "PlanConfig(graph_seeds_after=1): geometric-planner seeds from attempt 2"
    if name in ("trialgrad", "valuesfirst"):  # the line searches with every trial's gradient, or values first
        import dataclasses
        on = name == "trialgrad"
        d = jm.PlanConfig()
        tg = lambda c: dataclasses.replace(c, lbfgs=dataclasses.replace(c.lbfgs, trial_gradients=on))  # noqa: E731
        what = ("gradients at every line-search trial, the default on a GPU since 2026-12-23" if on else
                "values at the trials, value and gradient at the chosen one: the default on the CPU, on a GPU too before "
                "2026-12-23")
        return (dataclasses.replace(d, ik=tg(d.ik), trajopt=tg(d.trajopt)),
                f"default PlanConfig with LBFGSConfig(trial_gradients={on}) in IK and trajopt ({what})")
    if name == "cpu":  # tests/test_motion_gen.py's small configuration, but the default trajopt stages
        lb = jm.LBFGSConfig
        cfg = jm.PlanConfig(
            ik=jm.IKConfig(num_seeds=8, lbfgs=lb(max_iterations=60, fixed_iterations=True, history=6, gradient_tol=1e-10,
                                                 cost_delta_tol=0.0, step_clamp=0.3)),
            trajopt=jm.TrajOptConfig(horizon=24, sweep_steps=1, lbfgs=lb(
                max_iterations=30, fixed_iterations=True, history=6, gradient_tol=1e-9, cost_delta_tol=0.0,
                line_search_scales=(0.01, 0.1, 0.3, 0.6, 1.0), step_clamp=0.2)),
            max_attempts=2, num_goal_seeds=2, graph_seeds_after=-1)
        return cfg, (f"CPU-sized PlanConfig (tests/test_motion_gen.py's: 8 IK seeds, {cfg.ik.lm_iterations} LM pose steps "
                     f"(0: particle + L-BFGS) and {cfg.ik.lbfgs.max_iterations - cfg.ik.pose_first_iterations()} L-BFGS "
                     "iterations with the world, "
                     "horizon 24, 30 trajopt iterations, world cost on the default 3 interpolated samples per segment, "
                     f"2 goal seeds, 2 attempts, no geometric-planner seeds; {cfg.trajopt.stages} trajopt dt stages at "
                     f"finetune_dt_scale {cfg.trajopt.finetune_dt_scale}, where the tests keep 2 at 1.0)")
    if name == "wide":  # more trajopt seeds per attempt, geometric-planner seeds from the second attempt
        cfg = jm.PlanConfig(num_goal_seeds=8, num_via_seeds=2, graph_seeds_after=1)
        return cfg, ("wide PlanConfig(num_goal_seeds=8, num_via_seeds=2, graph_seeds_after=1): 10 trajopt seeds, "
                     "plus a geometric-planner seed from attempt 2 on")
    raise SystemExit(f"unknown --config {name!r} (default, trialgrad, valuesfirst, nograph, graph0, graph1, cpu, wide)")


# ----------------------------------------------------------------------------- helpers

class Progress:
    """A one-line stderr progress bar with ETA (no dependencies)."""

    def __init__(self, label: str, total: int):
        self.label, self.total, self.t0, self.last = label, max(total, 1), time.perf_counter(), 0.0

    def __call__(self, done: int, extra: str = ""):
        now = time.perf_counter()
        if now - self.last < 0.5 and done < self.total:
            return
        self.last = now
        el = now - self.t0
        eta = el / done * (self.total - done) if done else float("nan")
        w = 24
        fill = int(w * done / self.total)
        sys.stderr.write(f"\r[{self.label}] |{'#' * fill}{'.' * (w - fill)}| {done}/{self.total} "
                         f"{el:5.0f}s elapsed, ETA {eta:4.0f}s {extra}   ")
        if done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    def close(self):
        sys.stderr.write("\n")
        sys.stderr.flush()


def trajectory_metrics(q, qd, qdd, qddd) -> dict:
    """c-space path length (rad, L2), max |jerk|, max |acceleration|, mean joint speed (mean |qd|)."""
    return dict(path_length=float(np.sum(np.linalg.norm(np.diff(q, axis=0), axis=-1))) if len(q) > 1 else 0.0,
                max_jerk=float(np.max(np.abs(qddd))), max_acc=float(np.max(np.abs(qdd))),
                mean_vel=float(np.mean(np.abs(qd))))


def plan_records(res, idx, problems, goal_mode, mode, times, valid, codes):
    """Host-side records of a (batched) MotionPlan for problems `idx` (res leading axis = len(idx)+pad)."""
    from jaxmotion import status as jm_status

    arr = {k: np.asarray(getattr(res, k)) for k in ("success", "status", "length", "motion_time", "position_error",
                                                     "rotation_error", "joint_error", "attempts", "dt")}
    traj = {k: np.asarray(getattr(res, k)) for k in ("q", "qd", "qdd", "qddd")}
    out = []
    for r, i in enumerate(idx):
        n = max(1, int(arr["length"][r]))
        q, qd, qdd, qddd = (traj[k][r, :n] for k in ("q", "qd", "qdd", "qddd"))
        rec = dict(scene=problems[i]["scene"], index=int(problems[i]["index"]), problem=i,
                   position=int(problems[i].get("position", i)), goal=goal_mode, mode=mode,
                   valid=bool(valid[i]), start_status=jm_status.name(int(codes[i, 0])),
                   goal_status=jm_status.name(int(codes[i, 1])), success=bool(arr["success"][r]),
                   status=jm_status.name(int(arr["status"][r])), plan_time=float(times[r]),
                   attempts=int(arr["attempts"][r]), length=n, dt=float(arr["dt"][r]),
                   motion_time=float(arr["motion_time"][r]), position_error=float(arr["position_error"][r]),
                   rotation_error=float(arr["rotation_error"][r]), joint_error=float(arr["joint_error"][r]))
        rec.update(trajectory_metrics(q, qd, qdd, qddd))
        rec["_traj"] = (q, qd, qdd, qddd)
        out.append(rec)
    return out


def save_plans(path, plans, starts, goal_q, goal_pose, meta: dict):
    """Successful plans [((run label, goal mode), record)] as one compressed npz: their samples
    concatenated (float32, `offsets` (P + 1,)), with what validating them needs (start, goal, dt,
    the problem's data-set position) and `meta` (the run's name, commit, device, dataset, options)."""
    trajs = [r["_traj"] for _, r in plans]
    idx = [r["problem"] for _, r in plans]
    np.savez_compressed(
        path, meta=json.dumps(meta), run=np.array([k[0] for k, _ in plans]), goal=np.array([k[1] for k, _ in plans]),
        position=np.array([r["position"] for _, r in plans]), dt=np.array([r["dt"] for _, r in plans]),
        offsets=np.cumsum([0] + [len(t[0]) for t in trajs]),
        **{k: np.concatenate([t[j] for t in trajs]).astype(np.float32) for j, k in enumerate(("q", "qd", "qdd", "qddd"))},
        start=np.asarray(starts)[idx], goal_q=np.asarray(goal_q)[idx], goal_pose=np.asarray(goal_pose)[idx])
    print(f"{len(plans)} unvalidated successful plans saved to {path} (python -m bench.validate_plans)", flush=True)


# ---- validation workers (CPU only; spawn)

_VALIDATOR = None
_VAL_OPTS: dict = {}


def _val_init(opts: dict, robot_name: str = "franka_panda"):
    os.environ["JAX_PLATFORMS"] = "cpu"  # never touch the accelerator from a worker
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")  # one thread per worker
    import jax

    jax.config.update("jax_platforms", "cpu")  # also when jax was imported before (spawned from the CLI)
    from jaxmotion.robot import load_robot
    from jaxmotion.validate import MeshValidator

    global _VALIDATOR, _VAL_OPTS
    _VALIDATOR = MeshValidator(load_robot(robot_name))
    _VAL_OPTS = opts


def _val_job(job):
    from jaxmotion.planning.motion_gen import JointGoal

    rid, (q, qd, qdd, qddd), dt, world, goal_mode, goal, start = job
    g = JointGoal(np.asarray(goal)) if goal_mode == "joint" else np.asarray(goal)
    r = _VALIDATOR.check(q, qd, qdd, qddd, dt, world, goal=g, start=start, **_VAL_OPTS)
    return rid, r.as_dict()


def _pool_map(fn, jobs, workers: int, initializer, initargs, deadline: float, bar) -> dict:
    """{key: value} of `fn(job) -> (key, value)` on `workers` spawned processes, in completion order,
    until every job is done or the deadline passes (the rest are cancelled)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    out = {}
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=initializer,
                             initargs=initargs)
    futs = [ex.submit(fn, j) for j in jobs]
    timeout = None if math.isinf(deadline) else max(deadline - time.perf_counter(), 1.0)
    try:
        for f in as_completed(futs, timeout=timeout):
            k, v = f.result()
            out[k] = v
            bar(len(out))
    except TimeoutError:
        bar.close()
    finally:
        ex.shutdown(wait=False, cancel_futures=True)
    return out


def run_validation(jobs, workers: int, opts: dict, deadline: float, robot_name: str = "franka_panda"):
    """-> ({rid: result dict}, skipped count). In-process when workers <= 1."""
    bar = Progress("validate", len(jobs))
    if workers <= 1:
        out = {}
        _val_init(opts, robot_name)
        for k, job in enumerate(jobs):
            if time.perf_counter() > deadline:
                bar.close()
                return out, len(jobs) - k
            rid, r = _val_job(job)
            out[rid] = r
            bar(k + 1)
        return out, 0
    out = _pool_map(_val_job, jobs, workers, _val_init, (opts, robot_name), deadline, bar)
    return out, len(jobs) - len(out)


def run_ompl_peer(problems, idx, cap, workers, time_limit, deadline, quick, robot_name="franka_panda"):
    """OMPL RRTConnect + simplify on worker processes (bench.graph's workers); stops submitting at the deadline."""
    from bench.graph import RESOLUTION, _ompl_init, _ompl_solve

    cache = os.path.join(os.environ.get("TMPDIR", "/tmp"), "jaxmotion_ompl_cache")
    jobs = [(i, problems[i]["obstacles"], cap, problems[i]["start"], problems[i]["goal"], time_limit) for i in idx]
    return _pool_map(_ompl_solve, jobs, workers, _ompl_init, (RESOLUTION, cache, quick, robot_name), deadline,
                     Progress("ompl", len(jobs)))


# ----------------------------------------------------------------------------- statistics / output

def _pct(mask, sel=None) -> str:
    mask = np.asarray(mask, bool)
    sel = np.ones_like(mask) if sel is None else np.asarray(sel, bool)
    if not sel.any():
        return "-"
    return f"{100.0 * mask[sel].mean():.2f}% ({int(mask[sel].sum())}/{int(sel.sum())})"


def _stat(x, fn, scale=1.0):
    x = np.asarray([v for v in x if v is not None and np.isfinite(v)], np.float64)
    return float(fn(x) * scale) if x.size else "-"


def _p(q):
    return lambda x: np.percentile(x, q)


def summary_row(label, goal_mode, recs, validated: bool, batched_total=None, recompiles="-"):
    ok = np.array([r["success"] for r in recs], bool)
    valid = np.array([r["valid"] for r in recs], bool)
    vok = np.array([r.get("validated") is True for r in recs], bool)
    false = np.array([r.get("false_success") is True for r in recs], bool)
    t = [r["plan_time"] for r in recs]
    s = [r for r in recs if r["success"]]
    if batched_total is not None:
        times = [f"{batched_total / max(len(recs), 1) * 1e3:.3g} (amortised)", "-", "-", "-"]
    else:
        times = [_stat(t, np.mean, 1e3), _stat(t, np.median, 1e3), _stat(t, _p(75), 1e3), _stat(t, _p(98), 1e3)]
    pe = [r.get("val_position_error", r["position_error"]) for r in s] if goal_mode == "pose" else []
    re = [r.get("val_rotation_error", r["rotation_error"]) for r in s] if goal_mode == "pose" else []
    je = [r.get("val_joint_error", r["joint_error"]) for r in s] if goal_mode == "joint" else []
    return [label, goal_mode, len(recs), int(valid.sum()), _pct(ok, valid), _pct(ok),
            _pct(vok, valid) if validated else "not run", int(false.sum()) if validated else "not run", *times,
            f"{batched_total:.3f}" if batched_total is not None else "-",
            _stat([r["motion_time"] for r in s], np.mean), _stat([r["path_length"] for r in s], np.mean),
            _stat([r["max_jerk"] for r in s], np.mean), _stat([r["max_acc"] for r in s], np.mean),
            _stat([r["mean_vel"] for r in s], np.mean),
            _stat(pe, np.mean, 1e3) if pe else "-", _stat(re, np.mean) if re else "-",
            _stat(je, np.max) if je else "-", recompiles]


HEADER = ["run", "goal", "problems", "valid (model)", "success (valid)", "success (all)", "validated success (valid)",
          "false successes", "plan time mean (ms)", "median (ms)", "p75 (ms)", "p98 (ms)", "total wall (s)",
          "motion time mean (s)", "c-space length mean (rad)", "max jerk mean (rad/s^3)", "max acc mean (rad/s^2)",
          "mean joint speed (rad/s)", "position error mean (mm)", "rotation error mean (rad)", "joint error max (rad)",
          "recompiles (timed)"]


def per_scene_lines(runs, validated: bool) -> list[str]:
    lines = ["## Per scene", "",
             "| run | goal | scene | valid | success (valid) | success (all) | validated (valid) | false succ. | "
             "plan time median (ms) | p98 (ms) | motion time mean (s) | c-space length mean (rad) | max jerk mean |",
             "|" + "---|" * 13]
    for (label, goal_mode), recs in runs.items():
        for sc in dict.fromkeys(r["scene"] for r in recs):
            rs = [r for r in recs if r["scene"] == sc]
            ok = np.array([r["success"] for r in rs])
            va = np.array([r["valid"] for r in rs])
            vok = np.array([r.get("validated") is True for r in rs])
            fs = sum(r.get("false_success") is True for r in rs)
            t = [r["plan_time"] for r in rs]
            s = [r for r in rs if r["success"]]
            batched = "batch" in label

            def f(v):
                return f"{v:.4g}" if isinstance(v, float) else str(v)
            lines.append(" | ".join([f"| {label}", goal_mode, sc, f"{int(va.sum())}/{len(rs)}", _pct(ok, va), _pct(ok),
                                     _pct(vok, va) if validated else "-", str(fs) if validated else "-",
                                     "-" if batched else f(_stat(t, np.median, 1e3)),
                                     "-" if batched else f(_stat(t, _p(98), 1e3)),
                                     f(_stat([r["motion_time"] for r in s], np.mean)),
                                     f(_stat([r["path_length"] for r in s], np.mean)),
                                     f(_stat([r["max_jerk"] for r in s], np.mean))]) + " |")
    return lines


def make_plots(name, results_dir: Path, runs, ompl_times, scenes) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    # plan-time CDF (latency runs + OMPL)
    fig, ax = plt.subplots(figsize=(6, 4))
    for (label, goal_mode), recs in runs.items():
        if "batch" in label:
            continue
        t = np.sort([r["plan_time"] * 1e3 for r in recs if r["success"]])
        if t.size:
            ax.step(t, np.arange(1, t.size + 1) / len(recs), where="post", label=f"jaxmotion plan, {goal_mode} goals")
    if ompl_times:
        t = np.sort([v * 1e3 for v, ok in ompl_times if ok])
        if t.size:
            ax.step(t, np.arange(1, t.size + 1) / len(ompl_times), where="post", label="OMPL RRTConnect (CPU), joint")
    ax.set_xscale("log")
    ax.set_xlabel("plan time (ms), successful problems")
    ax.set_ylabel("fraction of problems solved")
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no latency run", transform=ax.transAxes, ha="center")
    fig.tight_layout()
    paths.append(results_dir / f"{name}_plan_time_cdf.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    # success per scene (over valid problems)
    fig, ax = plt.subplots(figsize=(8, 4))
    keys = list(runs)
    w = 0.8 / max(len(keys), 1)
    for k, key in enumerate(keys):
        vals = []
        for sc in scenes:
            rs = [r for r in runs[key] if r["scene"] == sc and r["valid"]]
            good = [r.get("validated", r["success"]) is True and r["success"] for r in rs]
            vals.append(100 * np.mean(good) if rs else 0.0)
        ax.bar(np.arange(len(scenes)) + k * w, vals, w, label=f"{key[0]}, {key[1]}")
    ax.set_xticks(np.arange(len(scenes)) + 0.4 - w / 2)
    ax.set_xticklabels(scenes, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("success over valid problems (%)\n(validated where validation ran)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    paths.append(results_dir / f"{name}_success_per_scene.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    # motion-time and jerk distributions
    for metric, xlabel, fname in (("motion_time", "motion time (s)", "motion_time"),
                                  ("max_jerk", "max |jerk| per plan (rad/s^3)", "jerk")):
        fig, ax = plt.subplots(figsize=(6, 4))
        for key, recs in runs.items():
            v = [r[metric] for r in recs if r["success"]]
            if v:
                ax.hist(v, bins=30, histtype="step", label=f"{key[0]}, {key[1]}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("plans")
        ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(results_dir / f"{name}_{fname}.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths


CSV_FIELDS = ["scene", "index", "problem", "position", "goal", "mode", "valid", "start_status", "goal_status", "valid_mesh",
              "success", "status", "plan_time", "attempts", "length", "dt", "motion_time", "path_length", "max_jerk",
              "max_acc", "mean_vel", "position_error", "rotation_error", "joint_error", "validated", "false_success",
              "val_world_collision_free", "val_self_collision_free", "val_within_limits", "val_goal_reached",
              "val_first_failure_time", "val_min_distance", "val_position_error", "val_rotation_error",
              "val_joint_error", "val_reasons"]


# ----------------------------------------------------------------------------- main

def take_turn():
    """JAXMOTION_BENCH_TURNS=<folder>:<n>: n benchmark processes started side by side compile
    together, then time one at a time. Each marks itself ready here (after its warm-up), waits until
    all n are (at most JAXMOTION_BENCH_TURN_WAIT_S, default 900 s: a process that died before then is
    not waited for), then takes an exclusive lock on <folder>/lock, held until it exits (its
    report and plots included), so no timed loop shares the host with another's work. Returns the
    lock's file (None when unset)."""
    spec = os.environ.get("JAXMOTION_BENCH_TURNS", "").strip()
    if not spec:
        return None
    import fcntl

    folder, _, n = spec.rpartition(":")
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    (d / f"ready.{os.getpid()}").touch()
    t_end = time.time() + float(os.environ.get("JAXMOTION_BENCH_TURN_WAIT_S", "900"))
    while len(list(d.glob("ready.*"))) < int(n) and time.time() < t_end:
        time.sleep(0.2)
    f = open(d / "lock", "w")
    t0 = time.time()
    fcntl.flock(f, fcntl.LOCK_EX)
    print(f"turn taken after {time.time() - t0:.1f} s", flush=True)
    return f


def build_parser():
    ap = argparse.ArgumentParser(prog="python -m bench.motion_gen", description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", default="mbm", choices=["mbm", "robometrics"])
    ap.add_argument("--robot", default="franka_panda",
                    help="Panda robot config (a bundled name or a yml): its spheres plan; the validator checks its meshes")
    ap.add_argument("--limit", type=int, default=None, help="problems per scene (default: all)")
    ap.add_argument("--problems", default=None,
                    help="only these data-set positions (\"3,17,40-45\"), or the valid problems a results CSV "
                         "records as failed (a path ending .csv); replaces --limit")
    ap.add_argument("--mode", default="both", choices=["latency", "batched", "both"])
    ap.add_argument("--goal", default="both", choices=["pose", "joint", "both"])
    ap.add_argument("--chunk", type=int, default=0,
                    help="batched: problems per plan_batch call (0: all in one; halved on out-of-memory)")
    ap.add_argument("--batch-repeats", type=int, default=3, help="batched: timed passes (median reported)")
    ap.add_argument("--devices", type=int, default=1,
                    help="batched: split each plan_batch call over this many local devices "
                         "(jaxmotion.plan_batch_sharded; 1: plain plan_batch)")
    ap.add_argument("--config", default=None, choices=["default", "trialgrad", "valuesfirst", "nograph", "graph0", "graph1", "cpu", "wide"],
                    help="PlanConfig: default (GPU), trialgrad (default with every line-search trial's gradient), "
                         "the small CPU one (default with --quick) or wide (more seeds)")
    ap.add_argument("--max-attempts", type=int, default=None, help="override the config's PlanConfig.max_attempts")
    ap.add_argument("--fk-layout", default=None, choices=["auto", "dense", "linkwise", "kernel"],
                    help="override PlanConfig.fk_layout (the FK layout inside plan)")
    ap.add_argument("--retry-clearance", type=float, default=None,
                    help="override PlanConfig.retry_clearance (m of extra IK and trajectory world clearance for the "
                         "links whose meshes touched in an earlier attempt; 0: off)")
    ap.add_argument("--trajopt-iterations", type=int, default=None,
                    help="override the L-BFGS iterations of each trajopt stage (TrajOptConfig.lbfgs.max_iterations)")
    ap.add_argument("--trajopt-stages", type=int, default=None, help="override TrajOptConfig.stages")
    ap.add_argument("--trajopt-scales", default=None, metavar="A,B,...",
                    help="override the trajopt L-BFGS line-search scales (LBFGSConfig.line_search_scales)")
    ap.add_argument("--finetune-dt-scale", type=float, default=None,
                    help="override TrajOptConfig.finetune_dt_scale (the retimed dt's scale before the next stage)")
    ap.add_argument("--trajopt-unroll", type=int, default=None, metavar="K",
                    help="override the trajopt L-BFGS loop's unroll (LBFGSConfig.unroll: K steps per loop trip)")
    ap.add_argument("--ik-unroll", type=int, default=None, metavar="K",
                    help="override IK's L-BFGS loop unroll (IKConfig.lbfgs.unroll: K steps per loop trip)")
    ap.add_argument("--no-freeze", action="store_true",
                    help="trajopt's L-BFGS with freeze_finished=False (no per-iteration selects of finished seeds)")
    ap.add_argument("--lm-impl", default=None, choices=["reference", "auto", "kernel"],
                    help="override the config's IKConfig.lm_impl (the LM steps: jnp, or the kernel on a GPU)")
    ap.add_argument("--ik-collision-skip", type=int, default=None, metavar="K",
                    help="override PlanConfig.ik.collision_skip_at (skip IK's collision phase when K seeds "
                         "already succeed after its pose phase; 0: never)")
    ap.add_argument("--ik-collision-seeds", type=int, default=None, metavar="K",
                    help="override the config's IKConfig.collision_seeds (the IK collision phase on K of its seeds; "
                         "0: all)")
    ap.add_argument("--ik-collision-iterations", type=int, default=None, metavar="N",
                    help="the IK collision phase's L-BFGS iterations (IKConfig.pose_first_fraction set to "
                         "1 - N / lbfgs.max_iterations)")
    ap.add_argument("--graph-set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a field of PlanConfig.graph (GraphPlannerConfig); repeatable")
    ap.add_argument("--plan-set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a scalar field of PlanConfig (e.g. graph_seeds_after=1, mesh_chunk=4096); repeatable")
    ap.add_argument("--trajopt-set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a scalar field of PlanConfig.trajopt (TrajOptConfig, e.g. refine_iterations=25); "
                         "repeatable")
    ap.add_argument("--no-mesh-check", action="store_true",
                    help="plan without the planner's mesh check (plan(..., meshes=)): spheres only")
    ap.add_argument("--no-ompl", action="store_true")
    ap.add_argument("--ompl-workers", type=int, default=None, help="default: cores - 2")
    ap.add_argument("--ompl-time-limit", type=float, default=5.0, help="s per problem")
    ap.add_argument("--ompl-limit", type=int, default=None, help="OMPL: problems per scene (default: all run)")
    ap.add_argument("--no-validate", action="store_true")
    ap.add_argument("--launches", action="store_true",
                    help="latency: after the run, count the plan program's kernel launches (<name>_launches_<goal>.md)")
    ap.add_argument("--validate-workers", type=int, default=None, help="default: cores - 2 (1: in-process)")
    ap.add_argument("--validate-fine-dt", type=float, default=1e-3, help="re-interpolation step (s); 0: off")
    ap.add_argument("--distance-stride", type=int, default=4,
                    help="validator: minimum distance at every n-th output sample (collision is checked at all)")
    ap.add_argument("--no-cage-fix", action="store_true")
    ap.add_argument("--name", default=None, help="result name (default motion_gen; motion_gen_cpu on a CPU)")
    ap.add_argument("--results-dir", default=None, help="default bench/results")
    ap.add_argument("--budget-s", type=float, default=None, help="skip remaining stages past this wall time")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compile-cache", default=None, help="jax persistent compilation cache directory")
    ap.add_argument("--plan-entry", default="plan", choices=["plan", "batch"],
                    help="latency: time jm.plan (one program per query: default) or, as plan was before "
                         "session 41, plan_batch of one plus the slice of its result (three dispatches)")
    ap.add_argument("--quick", action="store_true",
                    help="CPU smoke run: 2 problems, CPU config, one OMPL problem, in-process validation")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    T0 = time.perf_counter()
    budget = args.budget_s if args.budget_s is not None else float("inf")
    deadline = T0 + budget
    stage_times: dict = {}
    skipped: list = []

    import jaxmotion as jm  # sets the XLA CPU flags before jax starts a backend
    import jax
    import jax.numpy as jnp

    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", args.compile_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    import bench._common as common
    from bench._common import block, device_name, field_overrides, write_table
    from jaxmotion.planning.motion_gen import _config_status, compile_count
    from jaxmotion.world import World, stack_worlds

    on_cpu = jax.default_backend() == "cpu"
    name = args.name or ("motion_gen_cpu" if on_cpu else "motion_gen")
    results_dir = Path(args.results_dir) if args.results_dir else common.RESULTS
    results_dir.mkdir(parents=True, exist_ok=True)
    common.RESULTS = results_dir  # write_table writes here
    if os.environ.get("OUT"):  # write_table copies the table there too
        Path(os.environ["OUT"]).mkdir(parents=True, exist_ok=True)
    cfg, cfg_label = plan_config(args.config or ("cpu" if args.quick else "default"))
    if args.max_attempts is not None:
        if args.max_attempts < 1:
            raise SystemExit(f"--max-attempts must be >= 1, got {args.max_attempts}")
        cfg = dataclasses.replace(cfg, max_attempts=args.max_attempts)
        cfg_label += f"; max_attempts={args.max_attempts}"
    if args.fk_layout is not None:
        cfg = dataclasses.replace(cfg, fk_layout=args.fk_layout)
    if args.retry_clearance is not None:
        cfg = dataclasses.replace(cfg, retry_clearance=args.retry_clearance)
        cfg_label += f"; retry_clearance={args.retry_clearance:g} m"
    tc = cfg.trajopt
    if args.trajopt_iterations is not None:
        if args.trajopt_iterations < 1:
            raise SystemExit(f"--trajopt-iterations must be >= 1, got {args.trajopt_iterations}")
        tc = dataclasses.replace(tc, lbfgs=dataclasses.replace(tc.lbfgs, max_iterations=args.trajopt_iterations))
        cfg_label += f"; trajopt {args.trajopt_iterations} L-BFGS iterations per stage"
    if args.trajopt_stages is not None:
        if args.trajopt_stages < 1:
            raise SystemExit(f"--trajopt-stages must be >= 1, got {args.trajopt_stages}")
        tc = dataclasses.replace(tc, stages=args.trajopt_stages)
        cfg_label += f"; {args.trajopt_stages} trajopt stages"
    if args.trajopt_scales is not None:
        scales = tuple(float(v) for v in args.trajopt_scales.split(","))
        tc = dataclasses.replace(tc, lbfgs=dataclasses.replace(tc.lbfgs, line_search_scales=scales))
        cfg_label += f"; trajopt line-search scales {scales}"
    if args.finetune_dt_scale is not None:
        tc = dataclasses.replace(tc, finetune_dt_scale=args.finetune_dt_scale)
        cfg_label += f"; finetune_dt_scale={args.finetune_dt_scale:g}"
    if args.trajopt_unroll is not None:
        tc = dataclasses.replace(tc, lbfgs=dataclasses.replace(tc.lbfgs, unroll=args.trajopt_unroll))
        cfg_label += f"; trajopt L-BFGS unroll={args.trajopt_unroll}"
    if args.ik_unroll is not None:
        cfg = dataclasses.replace(cfg, ik=dataclasses.replace(
            cfg.ik, lbfgs=dataclasses.replace(cfg.ik.lbfgs, unroll=args.ik_unroll)))
        cfg_label += f"; IK L-BFGS unroll={args.ik_unroll}"
    if args.no_freeze:
        tc = dataclasses.replace(tc, lbfgs=dataclasses.replace(tc.lbfgs, freeze_finished=False))
        cfg_label += "; trajopt L-BFGS freeze_finished=False"
    if args.trajopt_set:
        tc = dataclasses.replace(tc, **field_overrides(tc, args.trajopt_set, "--trajopt-set"))
        cfg_label += f"; trajopt {', '.join(args.trajopt_set)}"
    cfg = dataclasses.replace(cfg, trajopt=tc)
    if args.lm_impl is not None:
        cfg = dataclasses.replace(cfg, ik=dataclasses.replace(cfg.ik, lm_impl=args.lm_impl))
        cfg_label += f"; IK lm_impl={args.lm_impl!r}"
    if args.ik_collision_skip is not None:
        cfg = dataclasses.replace(cfg, ik=dataclasses.replace(cfg.ik, collision_skip_at=args.ik_collision_skip))
        cfg_label += f"; IK collision_skip_at={args.ik_collision_skip}"
    if args.ik_collision_seeds is not None:
        cfg = dataclasses.replace(cfg, ik=dataclasses.replace(cfg.ik, collision_seeds=args.ik_collision_seeds))
        cfg_label += f"; IK collision_seeds={args.ik_collision_seeds}"
    if args.ik_collision_iterations is not None:
        total = cfg.ik.lbfgs.max_iterations
        if not 1 <= args.ik_collision_iterations <= total:
            raise SystemExit(f"--ik-collision-iterations must be in [1, {total}], got {args.ik_collision_iterations}")
        cfg = dataclasses.replace(cfg, ik=dataclasses.replace(
            cfg.ik, pose_first_fraction=1.0 - args.ik_collision_iterations / total))
        assert total - cfg.ik.pose_first_iterations() == args.ik_collision_iterations
        cfg_label += f"; IK collision phase {args.ik_collision_iterations} L-BFGS iterations"
    if args.graph_set:
        kw = field_overrides(cfg.graph, args.graph_set, "--graph-set")
        cfg = dataclasses.replace(cfg, graph=dataclasses.replace(cfg.graph, **kw))
        cfg_label += f"; graph planner {', '.join(args.graph_set)}"
    if args.plan_set:
        cfg = dataclasses.replace(cfg, **field_overrides(cfg, args.plan_set, "--plan-set"))
        cfg_label += f"; PlanConfig {', '.join(args.plan_set)}"
    if os.environ.get("JAXMOTION_FK_MAX_GROUPS"):
        cfg_label += f"; FK kernel column groups {os.environ['JAXMOTION_FK_MAX_GROUPS']} (JAXMOTION_FK_MAX_GROUPS)"
    from jaxmotion.costs.collision import self_collision_layout
    from jaxmotion.robot.kinematics import layout_for_batch
    cfg_label += f"; self-collision layout {self_collision_layout()!r}"
    env_layout = os.environ.get("JAXMOTION_FK_LAYOUT")
    cfg_label += (f"; FK layout {env_layout!r} (JAXMOTION_FK_LAYOUT)" if env_layout else
                  f"; FK layout (fk_layout={cfg.fk_layout!r}) {layout_for_batch(cfg.fk_layout, 1)!r} one problem per "
                  f"call, {layout_for_batch(cfg.fk_layout, 700)!r} batched")
    limit = 1 if args.quick and args.limit is None else args.limit
    if args.problems is not None:
        limit = None
    selection = (f"--problems {args.problems}" if args.problems is not None
                 else "all" if limit is None else f"first {limit} per scene")
    problems, allp = load_dataset(args.dataset, limit, cage_fix=not args.no_cage_fix, only=args.problems)
    if args.quick:
        problems = problems[:2]
    n = len(problems)
    goal_modes = ["pose", "joint"] if args.goal == "both" else [args.goal]
    timing_modes = ["batched", "latency"] if args.mode == "both" else [args.mode]
    robot = jm.load_robot(args.robot)
    meshes = None
    if not args.no_mesh_check:
        from jaxmotion.robot.meshes import load_collision_meshes

        meshes = load_collision_meshes(robot)
        cfg_label += (f"; mesh check on (collision meshes vs the world every {cfg.mesh_fine_dt * 1e3:g} ms, "
                      f"margin {cfg.mesh_margin * 1e3:g} mm; a hit retries, IK solutions that touch are rejected; "
                      f"retry_clearance {cfg.retry_clearance * 1e3:g} mm for the links that touched)")
    else:
        cfg_label += "; mesh check off (spheres only)"
    if args.plan_entry == "batch":
        cfg_label += "; latency through plan_batch of one and a slice of its result (plan up to session 40)"
    cap = capacity_for(allp)
    cpu_count = os.cpu_count() or 2

    def stage(label):
        stage_times[label] = time.perf_counter()

    def end(label):
        stage_times[label] = time.perf_counter() - stage_times[label]
        print(f"== stage {label}: {stage_times[label]:.1f} s (total {time.perf_counter() - T0:.1f} s)", flush=True)

    def over(label) -> bool:
        if time.perf_counter() > deadline:
            skipped.append(label)
            print(f"== budget: skipping {label}", flush=True)
            return True
        return False

    # ---- setup: worlds, goals, validity
    stage("setup")
    worlds = [World.from_obstacles(p["obstacles"], cap) for p in problems]
    starts = np.asarray([p["start"] for p in problems], np.float32)
    goal_q = np.asarray([p["goal"] for p in problems], np.float32)
    tool_pose = jax.jit(lambda q: jm.forward_kinematics(robot, q).tool_poses[..., 0, :])
    if args.dataset == "robometrics":
        goal_pose = np.asarray([p["goal_pose"] for p in problems], np.float32)
    else:
        goal_pose = np.asarray(tool_pose(jnp.asarray(goal_q)), np.float32)  # FK of the goal joints, panda_hand
    batch_world = stack_worlds(worlds)
    status_fn = jax.jit(jax.vmap(lambda w, s, g: jnp.stack([_config_status(robot, w, s, cfg.start_limit_tolerance),
                                                             _config_status(robot, w, g, 1e-6)])))
    codes = np.asarray(status_fn(batch_world, jnp.asarray(starts), jnp.asarray(goal_q)))
    valid = (codes == 0).all(axis=1)
    scenes = list(dict.fromkeys(p["scene"] for p in problems))
    print(f"{n} problems ({args.dataset}), {int(valid.sum())} valid under the sphere model; capacity {cap}; "
          f"config: {cfg_label}", flush=True)
    validator = None
    valid_mesh = [None] * n
    if not args.no_validate:
        from jaxmotion.validate import FCL_AVAILABLE, FCL_IMPORT_ERROR, MeshValidator, world_arrays

        if FCL_AVAILABLE:
            validator = MeshValidator(robot)
            for i in range(n):
                valid_mesh[i] = not bool(validator.in_collision(worlds[i], np.stack([starts[i], goal_q[i]])).any())
        else:
            skipped.append(f"validation (python-fcl missing: {FCL_IMPORT_ERROR})")
    end("setup")

    runs: dict = {}
    run_info: dict = {}
    key0 = jax.random.PRNGKey(args.seed)

    def goal_arg(goal_mode, sl):
        return jm.JointGoal(jnp.asarray(goal_q[sl])) if goal_mode == "joint" else jnp.asarray(goal_pose[sl])

    # ---- batched
    def make_chunks(chunk):
        chunks = []
        for c in range(math.ceil(n / chunk)):
            idx = list(range(c * chunk, min((c + 1) * chunk, n)))
            pad = idx + [idx[-1]] * (chunk - len(idx))  # pad the last chunk: one shape, one compile
            chunks.append((idx, pad, stack_worlds([worlds[i] for i in pad]), jnp.asarray(starts[pad])))
        return chunks

    def batch_call(w, s, g, key):
        if args.devices > 1:  # the batch axis split over a 1-D device mesh, same program and keys
            return jm.plan_batch_sharded(robot, w, s, g, cfg, key, devices=args.devices, meshes=meshes)
        return jm.plan_batch(robot, w, s, g, cfg, key, meshes=meshes)

    if "batched" in timing_modes:
        chunk = n if args.chunk <= 0 else min(args.chunk, n)
        chunks = make_chunks(chunk)
        for goal_mode in goal_modes:
            label = f"batched {goal_mode}"
            if over(label):
                continue
            stage(label)
            while True:  # warm-up (compile); halve the chunk while the device runs out of memory
                goals = [goal_arg(goal_mode, pad) for _, pad, _, _ in chunks]
                t0 = time.perf_counter()
                try:
                    block(batch_call(chunks[0][2], chunks[0][3], goals[0], key0))
                    break
                except Exception as e:  # XlaRuntimeError RESOURCE_EXHAUSTED
                    if "RESOURCE_EXHAUSTED" not in str(e) and "out of memory" not in str(e).lower() or chunk == 1:
                        raise
                    chunk = max(1, chunk // 2)
                    print(f"{label}: out of memory, chunk -> {chunk}", flush=True)
                    chunks = make_chunks(chunk)
            compile_s = time.perf_counter() - t0
            print(f"{label}: warm-up (compile) {compile_s:.1f} s", flush=True)
            c0 = compile_count()
            totals, first = [], None
            for rep in range(max(1, args.batch_repeats)):
                t0 = time.perf_counter()
                outs = [batch_call(w, s, g, jax.random.fold_in(key0, 1000 + c))
                        for c, ((_, _, w, s), g) in enumerate(zip(chunks, goals))]
                block(outs)
                totals.append(time.perf_counter() - t0)
                first = outs if first is None else first
            total = float(np.median(totals))
            recompiles = compile_count() - c0
            recs = []
            for (idx, _, _, _), res in zip(chunks, first):
                recs += plan_records(res, idx, problems, goal_mode, "batched", [total / n] * len(idx), valid, codes)
            key = (f"jaxmotion plan_batch (chunk {chunk}" + (f", {args.devices} devices)" if args.devices > 1 else ")"),
                   goal_mode)
            runs[key] = recs
            run_info[key] = dict(compile_s=compile_s, total=total, totals=totals, recompiles=recompiles,
                                 chunks=len(chunks))
            print(f"{label}: {n} problems in {len(chunks)} call(s), median {total:.3f} s over {len(totals)} "
                  f"repeats, success {sum(r['success'] for r in recs)}/{n}, recompiles {recompiles}", flush=True)
            end(label)

    # ---- latency
    if "latency" in timing_modes:
        plan_one = jm.plan if args.plan_entry == "plan" else common.plan_via_batch
        # one key per data-set position: a --problems rerun plans each problem with the full run's key
        keys = [jax.random.fold_in(jax.random.fold_in(key0, 7), p.get("position", i)) for i, p in enumerate(problems)]
        dev_starts = [jnp.asarray(s) for s in starts]
        for goal_mode in goal_modes:
            label = f"latency {goal_mode}"
            if over(label):
                continue
            stage(label)
            goals = [jm.JointGoal(jnp.asarray(g)) for g in goal_q] if goal_mode == "joint" else \
                [jnp.asarray(g) for g in goal_pose]
            if args.launches:  # keep the plan program's arguments to count its launches after the run
                from bench.plan_launches import capture
                from jaxmotion.planning import motion_gen as mg_mod
                program = "_plan_single_jit" if args.plan_entry == "plan" else "_plan_batch_jit"
                seen, originals = capture(mg_mod, [program])
            t0 = time.perf_counter()
            block(plan_one(robot, worlds[0], dev_starts[0], goals[0], cfg, keys[0], meshes))
            compile_s = time.perf_counter() - t0
            for i in range(1, min(3, n)):  # warm-up on other data
                block(plan_one(robot, worlds[i], dev_starts[i], goals[i], cfg, keys[i], meshes))
            print(f"{label}: warm-up (compile) {compile_s:.1f} s", flush=True)
            _turn = take_turn()  # the lock (if any) is held until the process exits
            c0 = compile_count()
            bar = Progress(label, n)
            recs, stopped = [], None
            for i in range(n):
                if time.perf_counter() > deadline:
                    stopped = i
                    bar.close()
                    break
                t1 = time.perf_counter()
                res = block(plan_one(robot, worlds[i], dev_starts[i], goals[i], cfg, keys[i], meshes))
                dt = time.perf_counter() - t1
                one = jax.tree_util.tree_map(lambda a: np.asarray(a)[None], res)
                recs += plan_records(one, [i], problems, goal_mode, "latency", [dt], valid, codes)
                bar(i + 1, f"median {np.median([r['plan_time'] for r in recs]) * 1e3:.1f} ms")
            recompiles = compile_count() - c0
            runs[("jaxmotion plan (one per call)", goal_mode)] = recs
            run_info[("jaxmotion plan (one per call)", goal_mode)] = dict(compile_s=compile_s, recompiles=recompiles,
                                                                         stopped=stopped)
            if stopped is not None:
                skipped.append(f"{label}: stopped after {stopped}/{n} problems (budget)")
            if args.launches:
                setattr(mg_mod, program, originals[program])
                from bench.plan_launches import write_launches
                write_launches(f"{name}_launches_{goal_mode}", originals[program], seen[program],
                               float(np.median([r["plan_time"] for r in recs])) * 1e3 if recs else None, label,
                               notes="The attempt loop counts as one attempt: a first-attempt success.")
            end(label)

    # ---- validation of every plan that reports success
    validated = False
    if validator is not None and not over("validation"):
        stage("validation")
        workers = args.validate_workers if args.validate_workers is not None else max(1, cpu_count - 2)
        if args.quick and args.validate_workers is None:
            workers = 1
        jobs, refs = [], {}
        warr = [world_arrays(w) for w in worlds]
        for key, recs in runs.items():
            for k, r in enumerate(recs):
                if not r["success"]:
                    continue
                rid = len(refs)
                refs[rid] = r
                i = r["problem"]
                jobs.append((rid, r["_traj"], r["dt"], warr[i], r["goal"],
                             goal_q[i] if r["goal"] == "joint" else goal_pose[i], starts[i]))
        opts = dict(fine_dt=args.validate_fine_dt, distance_stride=args.distance_stride)
        res, n_skip = run_validation(jobs, workers, opts, deadline, args.robot)
        for rid, v in res.items():
            r = refs[rid]
            r["validated"] = bool(v["valid"])
            r["false_success"] = not v["valid"]
            for k in ("world_collision_free", "self_collision_free", "goal_reached", "first_failure_time",
                      "min_distance", "position_error", "rotation_error", "joint_error", "reasons"):
                r[f"val_{k}"] = v[k]
            r["val_within_limits"] = bool(v["within_limits"])
        for recs in runs.values():
            for r in recs:
                if not r["success"]:
                    r["validated"], r["false_success"] = False, False
        validated = n_skip == 0
        if n_skip:
            skipped.append(f"validation: {n_skip}/{len(jobs)} plans not validated (budget); "
                           f"validated columns show 'not run'")
        run_info["validation"] = dict(workers=workers, plans=len(jobs), done=len(res))
        end("validation")

    # ---- OMPL peer
    ompl = {}
    ompl_note = ""
    if not args.no_ompl and not over("OMPL peer"):
        from bench.peers.ompl_rrtconnect import AVAILABLE, IMPORT_ERROR

        if AVAILABLE:
            stage("OMPL peer")
            olimit = 1 if args.quick else args.ompl_limit
            cnt: dict = {}
            idx = []
            for i, p in enumerate(problems):
                cnt[p["scene"]] = cnt.get(p["scene"], 0) + 1
                if olimit is None or cnt[p["scene"]] <= olimit:
                    idx.append(i)
            if args.quick:
                idx = idx[:1]
            workers = args.ompl_workers or max(1, min(len(idx), cpu_count - 2))
            t0 = time.perf_counter()
            ompl = run_ompl_peer(problems, idx, cap, workers, args.ompl_time_limit, deadline, args.quick,
                                 args.robot)
            ompl_note = (f"OMPL: {len(ompl)}/{len(idx)} problems done on {workers} worker processes (one thread each), "
                         f"{time.perf_counter() - t0:.0f} s wall incl. start-up; time limit {args.ompl_time_limit:g} s "
                         f"per problem; jaxmotion's sphere model as its collision checker (JAX on the CPU, tens of us "
                         f"per call: its times are dominated by that checker).")
            if len(ompl) < len(idx):
                skipped.append(f"OMPL: stopped after {len(ompl)}/{len(idx)} problems (budget)")
            end("OMPL peer")
        else:
            ompl_note = f"OMPL not available here ({IMPORT_ERROR}); peer row left out."

    # ---- tables
    stage("report")
    rows = []
    for key, recs in runs.items():
        info = run_info[key]
        rows.append(summary_row(key[0], key[1], recs, validated,
                                batched_total=info.get("total"), recompiles=info["recompiles"]))
    if ompl:
        o_idx = sorted(ompl)
        o_ok = np.array([ompl[i]["success"] for i in o_idx], bool)
        o_t = [ompl[i]["time"] for i in o_idx]
        ov = valid[o_idx]
        o_len = [ompl[i]["length"] for i in o_idx if ompl[i]["success"]]
        rows.append(["OMPL RRTConnect + simplify (CPU, 1 core/problem, sphere model)", "joint", len(o_idx),
                     int(ov.sum()), _pct(o_ok, ov), _pct(o_ok), "-", "-", _stat(o_t, np.mean, 1e3),
                     _stat(o_t, np.median, 1e3), _stat(o_t, _p(75), 1e3), _stat(o_t, _p(98), 1e3), "-", "- (path only)",
                     _stat(o_len, np.mean), "-", "-", "-", "-", "-", "-", "-"])
    for label, goal_mode, probs, succ, succ_all, med, p75, p98, motion in PUBLISHED:
        rows.append([label, goal_mode, probs, "-", succ, succ_all, "-", "-", "-", med, p75, p98, "-", motion]
                    + ["-"] * (len(HEADER) - 14))
    sec = per_scene_lines(runs, validated)
    # targets
    sec += ["", "## Targets", "", f"Targets (for the H100 run): {TARGETS}.", ""]
    for key, recs in runs.items():
        ok = np.array([r["success"] for r in recs])
        va = np.array([r["valid"] for r in recs])
        vok = np.array([r.get("validated") is True for r in recs])
        fs = sum(r.get("false_success") is True for r in recs)
        good = vok if validated else ok
        succ = 100 * good[va].mean() if va.any() else float("nan")
        line = f"- {key[0]}, {key[1]} goals: success {succ:.2f}% of valid ({'validated' if validated else 'unvalidated'})" \
               f" {'>=' if succ >= 99.5 else '<'} 99.5%; false successes {fs if validated else 'not validated'}"
        if "batch" in key[0]:
            tot = run_info[key]["total"]
            line += f"; all {len(recs)} in {tot:.3f} s {'<=' if tot <= 1.0 else '>'} 1 s"
            if len(recs) != 700:
                line += f" (only {len(recs)} problems, not 700)"
        else:
            t = np.array([r["plan_time"] for r in recs])
            if t.size:
                med, p98 = np.median(t) * 1e3, np.percentile(t, 98) * 1e3
                line += (f"; median {med:.2f} ms {'<=' if med <= 10 else '>'} 10 ms, "
                         f"98th {p98:.2f} ms {'<=' if p98 <= 50 else '>'} 50 ms")
        mt = [r["motion_time"] for r in recs if r["success"]]
        if mt and key[1] == "pose":
            line += (f"; motion time mean {np.mean(mt):.3f} s {'<=' if np.mean(mt) <= CUROBO_MOTION_TIME else '>'} "
                     f"cuRobo's {CUROBO_MOTION_TIME:.2f} s (its H100 run; no cuRobo jerk figure at hand)")
        sec.append(line)
    # validation breakdown
    if validated or any("val_reasons" in r for recs in runs.values() for r in recs):
        sec += ["", "## Validation (jaxmotion.validate: URDF collision meshes vs exact shapes, python-fcl)", ""]
        nm = [v for v in valid_mesh if v is not None]
        if nm:
            sec.append(f"- problems with start and goal free under the MESH model: {sum(nm)}/{len(nm)} "
                       f"(sphere model: {int(valid.sum())}/{n})")
        for key, recs in runs.items():
            bad = [r for r in recs if r.get("false_success")]
            if not bad:
                continue
            kinds = {"world collision": sum(not r["val_world_collision_free"] for r in bad),
                     "self collision": sum(not r["val_self_collision_free"] for r in bad),
                     "limits": sum(not r["val_within_limits"] for r in bad),
                     "goal": sum(r["val_goal_reached"] is False for r in bad)}
            sec.append(f"- {key[0]}, {key[1]}: {len(bad)} false successes: {kinds}; e.g. "
                       + "; ".join(f"{r['scene']}#{r['index']}: {r['val_reasons'][:160]}" for r in bad[:3]))
        md = [r["val_min_distance"] for recs in runs.values() for r in recs if r.get("validated")]
        if md:
            sec.append(f"- minimum mesh-to-obstacle distance over validated plans: median {1e3 * np.median(md):.1f} mm, "
                       f"min {1e3 * np.min(md):.2f} mm")
    # statuses / internals
    sec += ["", "## Run details", ""]
    from collections import Counter

    for key, recs in runs.items():
        info = run_info[key]
        sts = dict(Counter(r["status"] for r in recs))
        att = np.array([r["attempts"] for r in recs])
        extra = (f"; {info['chunks']} call(s) per pass, pass times "
                 + ", ".join(f"{t:.3f}" for t in info["totals"]) + " s") if "totals" in info else ""
        sec.append(f"- {key[0]}, {key[1]}: warm-up / compile {info['compile_s']:.1f} s, recompiles during the timed "
                   f"problems: {info['recompiles']}; statuses {sts}; attempts mean {att.mean():.2f}{extra}")
    not_run = [m for m in ("batched", "latency") if m not in timing_modes] + \
        [f"{g} goals" for g in ("pose", "joint") if g not in goal_modes]
    sec.append(f"- timing modes run: {', '.join(timing_modes)}; goal modes run: {', '.join(goal_modes)}"
               + (f"; not run (by option): {', '.join(not_run)}" if not_run else ""))
    sec.append(f"- persistent compile cache: {jax.config.jax_compilation_cache_dir or 'off'} (a hit loads the "
               f"program: its warm-up time is then no compile time)")
    sec.append("- stage wall times: " + ", ".join(f"{k} {v:.1f} s" for k, v in stage_times.items() if k != "report"))
    if skipped:
        sec.append("- SKIPPED / CUT SHORT (budget or missing dependency): " + "; ".join(skipped))
    sec.append(f"- budget: {'none' if args.budget_s is None else f'{args.budget_s:g} s'}; "
               f"command: python -m bench.motion_gen {' '.join(argv if argv is not None else sys.argv[1:])}")

    where = "this CPU machine" if on_cpu else device_name()
    notes = (f"Measured on {where}. Franka Panda, robot config {args.robot!r} ({robot.n_spheres} spheres + "
             f"self-collision for planning), {n} "
             f"{'MotionBenchMaker' if args.dataset == 'mbm' else 'robometrics demo'} problems "
             f"({selection}{', --quick' if args.quick else ''}); "
             f"{int(valid.sum())} valid under the sphere model (start and goal in limits and collision-free). "
             f"{'Cage Cube1 shrunk 4 cm per edge. ' if args.dataset == 'mbm' and not args.no_cage_fix else ''}"
             f"One WorldCapacity for all worlds: {cap}. Config: {cfg_label}. Pose goals: panda_hand pose "
             f"({'FK of the goal joints' if args.dataset == 'mbm' else 'goal_pose of the file'}); joint goals: "
             f"JointGoal(goal joints). Success: the planner's own flag; validated: success and "
             f"jaxmotion.validate passes (meshes at the output dt and at {args.validate_fine_dt * 1e3:g} ms, limits with "
             f"0.1% tolerance, goal 5 mm / 0.05 rad or 1e-3 rad); false success: success but not validated. Plan time: "
             f"wall time of one `plan` call (latency rows) or of all plan_batch calls / problems (batched rows). "
             f"Motion time, c-space length (sum of L2 joint steps), max |jerk| and |acceleration| (per plan, over "
             f"joints), mean joint speed (mean |qd|) and goal errors (validator's where it ran) are means over "
             f"successful plans. {ompl_note}"
             + (" CPU numbers: a small subset with the CPU-sized configuration, not comparable to the GPU targets."
                if on_cpu else ""))
    title = "Motion generation on MotionBenchMaker (Franka Panda)" if args.dataset == "mbm" else \
        "Motion generation on the robometrics demo set (Franka Panda)"
    write_table(name, title + (" - CPU" if on_cpu else ""), HEADER, rows, notes=notes, extra_sections="\n".join(sec))

    # ---- plots and raw data
    out_dir = os.environ.get("OUT")
    files = []
    try:
        files += make_plots(name, results_dir, runs,
                            [(ompl[i]["time"], ompl[i]["success"]) for i in sorted(ompl)], scenes)
    except Exception as e:  # plotting must not lose the table
        print(f"plots failed: {e!r}", file=sys.stderr)
    csv_path = results_dir / f"{name}_problems.csv"
    with open(csv_path, "w", newline="") as fh:
        wr = csv.DictWriter(fh, fieldnames=CSV_FIELDS + ["ompl_success", "ompl_time", "ompl_length"],
                            extrasaction="ignore")
        wr.writeheader()
        for recs in runs.values():
            for r in recs:
                row = dict(r, valid_mesh=valid_mesh[r["problem"]])
                o = ompl.get(r["problem"])
                if o is not None:
                    row.update(ompl_success=o["success"], ompl_time=o["time"], ompl_length=o["length"])
                wr.writerow(row)
    files.append(csv_path)
    if out_dir:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        for f in files:
            shutil.copy(f, Path(out_dir) / f.name)
        raw = {}
        for (label, goal_mode), recs in runs.items():
            tag = ("batched" if "batch" in label else "latency") + "_" + goal_mode
            for k in ("problem", "success", "plan_time", "motion_time", "path_length", "max_jerk", "max_acc",
                      "mean_vel", "position_error", "rotation_error", "joint_error", "attempts"):
                raw[f"{tag}_{k}"] = np.array([r[k] for r in recs])
            raw[f"{tag}_validated"] = np.array([r.get("validated") is True for r in recs])
            raw[f"{tag}_false_success"] = np.array([r.get("false_success") is True for r in recs])
        raw["valid"] = valid
        raw["scene"] = np.array([p["scene"] for p in problems])
        raw["ompl_problem"] = np.array(sorted(ompl), int)
        raw["ompl_success"] = np.array([ompl[i]["success"] for i in sorted(ompl)], bool)
        raw["ompl_time"] = np.array([ompl[i]["time"] for i in sorted(ompl)])
        np.savez(Path(out_dir) / f"{name}_problems.npz", **raw)
        plans = [(key, r) for key, recs in runs.items() for r in recs if r["success"] and r.get("validated") is None]
        if plans:  # successes this run did not validate (budget, no python-fcl): for bench.validate_plans
            meta = dict(name=name, commit=common.commit(), device=device_name(), date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                        dataset=args.dataset, cage_fix=not args.no_cage_fix, robot=args.robot,
                        validate_fine_dt=args.validate_fine_dt, distance_stride=args.distance_stride,
                        command="python -m bench.motion_gen " + " ".join(argv if argv is not None else sys.argv[1:]))
            save_plans(Path(out_dir) / f"{name}_plans.npz", plans, starts, goal_q, goal_pose, meta)
        (Path(out_dir) / f"{name}_stage_times.json").write_text(json.dumps(stage_times, indent=1))
    print("stage times: " + ", ".join(f"{k} {v:.1f} s" for k, v in stage_times.items() if not isinstance(v, str)
                                      and k != "report") + f"; total {time.perf_counter() - T0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
