"""Sharded batch IK / planning (jaxmotion.parallel) on 4 forced CPU host devices.

The device count must be set before jax starts, so the checks run in one subprocess (this file run
as a script, `--worker`), which reports raw facts as JSON; the tests assert on them. The worker also
dumps XLA's optimised HLO of the partitioned programs so we can check they hold no collectives
(every device runs its rows alone).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
N_DEV = 4
COLLECTIVES = ("all-gather", "all-reduce", "all-to-all", "collective-permute", "reduce-scatter")


def _worker(out_path: str, dump_dir: str) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxmotion as jm
    from jaxmotion.world import read_scene

    import time

    t0 = time.perf_counter()
    lap = lambda name: print(f"{name}: {time.perf_counter() - t0:.1f}s", file=sys.stderr, flush=True)  # noqa: E731
    facts: dict = {"xla_flags": os.environ.get("XLA_FLAGS", ""), "n_devices": jax.device_count()}
    devices = jax.devices()
    dev_index = {d.id: i for i, d in enumerate(devices)}

    def shards(a):
        """(device index, first row, rows) of every addressable shard along axis 0."""
        return sorted((dev_index[s.device.id], s.index[0].start or 0, int(s.data.shape[0]))
                      for s in a.addressable_shards)

    def max_diff(a, b):
        out = 0.0
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            x, y = np.asarray(x), np.asarray(y)
            if x.shape != y.shape:
                return float("inf")
            if x.size:
                out = max(out, float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))))
        return out

    robot = jm.load_robot("franka_panda")
    tools = jax.jit(lambda r, q: jm.forward_kinematics(r, q).tool_poses[:, 0])
    rng = np.random.default_rng(0)
    q = rng.uniform(np.asarray(robot.lower), np.asarray(robot.upper), (8, 7))
    goals = np.array(tools(robot, jnp.asarray(q, jnp.float32)))
    goals[3] = [3.0, 0.0, 0.5, 1, 0, 0, 0]  # unreachable: a failure status rides along
    goals = jnp.asarray(goals)

    # small IK programs (no particle stage): the test's cost is compiling them, so every check below
    # reuses one of four programs: single-device B = 6, sharded on 4 devices (padded to 8), sharded on
    # 2 devices (3 rows each) and shard_map on 4 devices
    ik_cfg = jm.IKConfig(num_seeds=8, lbfgs=jm.LBFGSConfig(max_iterations=30, fixed_iterations=True, history=4),
                         particle=None)
    key = jax.random.PRNGKey(7)
    g6 = goals[:6]
    ref6 = jm.solve_ik(robot, g6, config=ik_cfg, key=key)
    # ---- B = 6 on all 4 devices: padded to 8 (the last problem repeated), 2 rows per device, cut back to 6
    sh6 = jm.solve_ik_sharded(robot, g6, config=ik_cfg, key=key)
    pad6 = jm.solve_ik_sharded(robot, g6, config=ik_cfg, key=key, devices=N_DEV, return_padded=True)
    facts["ik6"] = {"diff": max_diff(ref6, sh6), "shape": list(sh6.q.shape), "spec": list(pad6.q.sharding.spec),
                    "success": np.asarray(sh6.success).tolist(), "padded_shape": list(pad6.q.shape),
                    "padded_shards": shards(pad6.q),
                    "padded_head_diff": max_diff(ref6, jax.tree_util.tree_map(lambda a: a[:6], pad6)),
                    "pad_rows_repeat_last": max_diff(jax.tree_util.tree_map(lambda a: a[6:], pad6),
                                                     jax.tree_util.tree_map(lambda a: a[5:6].repeat(2, 0), pad6))}
    lap('2 of the 4 devices')
    # ---- 2 of the 4 devices, a batch shape (2, 3) that divides evenly: 3 rows on each of devices 0 and 1
    g23 = g6.reshape(2, 3, 7)
    ref23 = jm.solve_ik(robot, g23, config=ik_cfg, key=key)  # the B = 6 program again
    sh23 = jm.solve_ik_sharded(robot, g23, config=ik_cfg, key=key, devices=2, return_padded=True)
    flat = lambda r: jax.tree_util.tree_map(lambda a: a.reshape((6,) + a.shape[2:]), r)  # noqa: E731
    facts["ik_2dev"] = {"diff": max_diff(flat(ref23), sh23), "diff_to_flat": max_diff(flat(ref23), ref6),
                        "q_shards": shards(sh23.q),
                        "shape_unpadded": list(jm.solve_ik_sharded(robot, g23, config=ik_cfg, key=key,
                                                                   devices=2).q.shape)}
    lap('a mesh argument')
    # ---- a mesh argument, and bad arguments
    mesh = jm.batch_mesh(devices[:2])  # the devices of devices=2: no new compile
    facts["ik_mesh_shards"] = shards(jm.solve_ik_sharded(robot, g6, config=ik_cfg, key=key, mesh=mesh,
                                                         return_padded=True).q)
    # ---- partition="shard_map": every device runs the program on its rows
    smap = jm.solve_ik_sharded(robot, g6, config=ik_cfg, key=key, devices=N_DEV, partition="shard_map",
                               return_padded=True)
    facts["ik_shard_map"] = {"diff": max_diff(ref6, jax.tree_util.tree_map(lambda a: a[:6], smap)),
                             "q_shards": shards(smap.q)}
    errors = {}
    for name, kw in {"too_many": dict(devices=N_DEV + 1), "both": dict(devices=2, mesh=mesh),
                     "partition": dict(partition="pmap")}.items():
        try:
            jm.solve_ik_sharded(robot, g6, config=ik_cfg, key=key, **kw)
            errors[name] = None
        except ValueError as e:
            errors[name] = str(e)
    facts["errors"] = errors

    lap('planning: 6')
    # the planning checks below compare floats within tolerances, so their programs compile at level 0
    # (the suite's level, tests/conftest.py): 44 s where XLA's default level took 69 s (2-core CPU). The
    # IK checks above are bitwise and keep the default level, at which that identity holds
    from jaxmotion.parallel import sharding as _sh
    from jaxmotion.planning import motion_gen as _mg

    _sh._plan_batch_jit = _mg._plan_batch_jit = jax.jit(
        _mg._plan_batch, static_argnames=_mg._PLAN_BATCH_STATIC,
        compiler_options={"xla_backend_optimization_level": 0})
    # ---- planning: 6 problems on 4 devices (padded to 8); joint goals, no world: the smallest planning program
    # (compiles dominate this test on the CPU). The batched world's placement is checked without a solve.
    cap = jm.WorldCapacity(cuboids=8, cylinders=4, capsules=2, spheres=2)
    scene = read_scene("franka_table", capacity=cap)
    lb = jm.LBFGSConfig
    plan_cfg = jm.PlanConfig(
        ik=jm.IKConfig(num_seeds=4, lbfgs=lb(max_iterations=10, fixed_iterations=True, history=4), particle=None),
        trajopt=jm.TrajOptConfig(horizon=16, stages=1, max_output_steps=160, lbfgs=lb(
            max_iterations=15, fixed_iterations=True, history=4, gradient_tol=1e-9, cost_delta_tol=0.0,
            line_search_scales=(0.01, 0.1, 0.3, 0.6, 1.0), step_clamp=0.2)),
        max_attempts=1, num_goal_seeds=1, num_via_seeds=1, graph_seeds_after=-1)
    p = scene.problems
    starts = np.array([p[i % len(p)]["start"] for i in range(6)], np.float32)
    goal_q = np.array([p[(i + 1) % len(p)]["goal"] for i in range(6)], np.float32)
    starts[4] = np.asarray(robot.upper) + 0.5  # outside the limits: a failure status rides along
    pkey = jax.random.PRNGKey(3)
    pref = jm.plan_batch(robot, None, jnp.asarray(starts), jm.JointGoal(jnp.asarray(goal_q)), plan_cfg, pkey)
    psh = jm.plan_batch_sharded(robot, None, jnp.asarray(starts), jm.JointGoal(jnp.asarray(goal_q)), plan_cfg, pkey,
                                devices=N_DEV, return_padded=True)
    fields = {}
    for f in dataclasses.fields(pref):
        a, b = np.asarray(getattr(pref, f.name)), np.asarray(getattr(psh, f.name))
        fields[f.name] = {"dtype": str(a.dtype), "equal": bool(np.array_equal(a, b[:6], equal_nan=True)),
                          "diff": max_diff(a, b[:6]), "scale": float(np.max(np.abs(a))) if a.size else 0.0,
                          "pad_equal": bool(np.array_equal(b[6:], np.repeat(b[5:6], 2, 0), equal_nan=True))}
    facts["plan6"] = {"fields": fields, "status": np.asarray(pref.status).tolist(),
                      "status_sharded": np.asarray(psh.status).tolist(), "q_shards": shards(psh.q),
                      "success_shards": shards(psh.success), "padded_shape": list(psh.q.shape),
                      "unpadded_shape": list(jm.plan_batch_sharded(robot, None, jnp.asarray(starts),
                                                                   jm.JointGoal(jnp.asarray(goal_q)), plan_cfg, pkey,
                                                                   devices=N_DEV).q.shape)}
    # joint goals are planned only here in the suite: the successful rows end at their goals, at rest,
    # within the limits (tests/test_motion_gen.py checks pose goals in full)
    ends = []
    for i in np.flatnonzero(np.asarray(pref.success)):
        n = int(pref.length[i])
        q_i, qd_i, qdd_i, qddd_i = (np.asarray(getattr(pref, k)[i])[:n] for k in ("q", "qd", "qdd", "qddd"))
        ratio = max(float(np.max(np.abs(x) / np.asarray(lim))) for x, lim in (
            (qd_i, robot.velocity_limit), (qdd_i, robot.acceleration_limit), (qddd_i, robot.jerk_limit)))
        ends.append({"start_err": float(np.abs(q_i[0] - starts[i]).max()),
                     "goal_err": float(np.abs(q_i[-1] - goal_q[i]).max()),
                     "end_speed": float(np.abs(qd_i[-1]).max()), "limit_ratio": ratio,
                     "in_limits": bool(np.all(q_i >= np.asarray(robot.lower) - 1e-5)
                                       and np.all(q_i <= np.asarray(robot.upper) + 1e-5))})
    facts["plan6"]["joint_goal_ends"] = ends
    from jaxmotion.parallel.sharding import _Layout

    lay = _Layout(jm.batch_mesh(N_DEV), 6, False)
    placed = lay.shard(jm.stack_worlds([scene.world] * 6))
    facts["world_shards"] = {name: shards(getattr(placed, name)) for name in ("cuboid_pose", "sphere_mask")}
    facts["world_replicated"] = [list(s.data.shape) for s in lay.replicate(scene.world).cuboid_pose.addressable_shards]

    lap('the partitioned')
    # ---- the partitioned programs: no collectives inside
    hlo = {}
    for f in sorted(Path(dump_dir).glob("*after_optimizations.txt")):
        m = re.search(r"jit__(solve_batch|plan_batch|ik_shard_map)", f.name)
        if not m:
            continue
        text = f.read_text()
        n_parts = re.search(r"num_partitions=(\d+)", text)
        # every collective instruction: (op, result type)
        found = re.findall(rf"= (\S+) ({'|'.join(COLLECTIVES)})(?:-start)?\(", text)
        named = re.findall(rf"\b({'|'.join(COLLECTIVES)})(?:-start)?\(", text)
        kinds = {f"{op} {ty}" for ty, op in found} | ({"unparsed collective"} if len(named) != len(found) else set())
        hlo.setdefault(m.group(1), []).append({
            "file": f.name, "num_partitions": int(n_parts.group(1)) if n_parts else 1, "collectives": sorted(kinds)})
    facts["hlo"] = hlo
    Path(out_path).write_text(json.dumps(facts))


@pytest.fixture(scope="module")
def facts(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sharding")
    out, dump = tmp / "facts.json", tmp / "hlo"
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    # conftest's optimisation level 0 is left out: the bitwise identity of sharded and single-device
    # IK results checked here holds for XLA's default code generation (what users run), not at level 0
    # (the planning programs, compared within tolerances, take level 0 in the worker)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if f.startswith("--")
             and not f.startswith(("--xla_force_host_platform_device_count", "--xla_dump",
                                   "--xla_backend_optimization_level"))]
    flags += [f"--xla_force_host_platform_device_count={N_DEV}", f"--xla_dump_to={dump}",
              "--xla_dump_hlo_module_re=.*(solve_batch|plan_batch|ik_shard_map).*"]
    env["XLA_FLAGS"] = " ".join(flags)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    proc = subprocess.run([sys.executable, __file__, "--worker", str(out), str(dump)], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        raise AssertionError(f"worker failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    return json.loads(out.read_text())


def test_flags_survive_import(facts):
    flags = facts["xla_flags"].split()
    assert f"--xla_force_host_platform_device_count={N_DEV}" in flags
    assert any(f.startswith("--xla_cpu_use_xnnpack") for f in flags)  # jaxmotion's own CPU flags appended
    assert all(f.startswith("--") for f in flags)
    assert facts["n_devices"] == N_DEV


def test_ik_sharded_identical_padded_and_cut(facts):
    r = facts["ik6"]  # 6 problems on 4 devices: padded to 8, identical to the single-device solve
    assert r["diff"] == 0.0
    assert r["shape"] == [6, 7] and r["spec"] == ["batch"]
    assert sum(r["success"]) >= 3 and not r["success"][3]  # a mix of solved and unreachable goals
    assert r["padded_shape"] == [8, 7] and r["padded_shards"] == [[d, 2 * d, 2] for d in range(N_DEV)]
    assert r["padded_head_diff"] == 0.0
    assert r["pad_rows_repeat_last"] == 0.0  # padding = the last problem again (same key too)


def test_ik_device_subset_mesh_and_batch_shape(facts):
    r = facts["ik_2dev"]  # a (2, 3) batch on 2 devices: split evenly, no padding
    assert r["diff"] == 0.0 and r["diff_to_flat"] == 0.0
    assert r["q_shards"] == [[0, 0, 3], [1, 3, 3]]
    assert r["shape_unpadded"] == [2, 3, 7]
    assert facts["ik_mesh_shards"] == [[0, 0, 3], [1, 3, 3]]
    assert "local device" in facts["errors"]["too_many"]
    assert "not both" in facts["errors"]["both"]
    assert "partition must be" in facts["errors"]["partition"]


def test_ik_shard_map_identical(facts):
    r = facts["ik_shard_map"]
    assert r["diff"] == 0.0
    assert r["q_shards"] == [[d, 2 * d, 2] for d in range(N_DEV)]
    progs = facts["hlo"].get("ik_shard_map", [])
    assert progs and all(m["collectives"] == [] for m in progs), progs


def test_plan_batch_sharded_matches_single_device(facts):
    r = facts["plan6"]
    assert r["status"] == r["status_sharded"][:6] and r["status"][4] != 0 and r["status"].count(0) >= 4
    f = r["fields"]
    # discrete outputs identical; floats identical up to rounding: each device compiles the program for
    # its own rows (2 here vs 6), and XLA's CPU code for another shape may round differently. The
    # optimiser amplifies that rounding in the waypoints (`coarse`: 1.7e-5 rad seen), the exact retime
    # in dt (3e-4 relative seen: it takes maxima of the interpolant's jerk), and the output samples sit
    # at fixed times along a trajectory of that dt, so they move by it, most in their derivatives
    # (q 1e-4, qd 3e-3, qdd / qddd 3e-2 of their scales seen)
    rtols = {"coarse": 1e-4, "coarse_dt": 1e-3, "motion_time": 1e-3, "q": 1e-3, "qd": 5e-2, "qdd": 5e-2,
             "qddd": 5e-2}
    for name, v in f.items():
        if v["dtype"] in ("bool", "int32"):
            assert v["equal"], (name, v)
        else:
            assert v["diff"] <= rtols.get(name, 1e-4) * max(1.0, v["scale"]), (name, v)
        assert v["pad_equal"], name  # padding rows = the last problem again
    assert f["coarse"]["diff"] <= 1e-4
    assert r["padded_shape"][0] == 8 and r["unpadded_shape"][0] == 6
    assert r["q_shards"] == [[d, 2 * d, 2] for d in range(N_DEV)]
    assert r["success_shards"] == r["q_shards"]
    ends = r["joint_goal_ends"]
    assert len(ends) == r["status"].count(0)
    for e in ends:
        assert e["start_err"] <= 1e-5 and e["goal_err"] <= 1e-3 and e["end_speed"] <= 1e-6, e
        assert e["limit_ratio"] <= 1.0 + 1e-3 and e["in_limits"], e


def test_world_placement(facts):
    even = [[d, 2 * d, 2] for d in range(N_DEV)]  # 6 worlds padded to 8, 2 per device
    assert facts["world_shards"] == {"cuboid_pose": even, "sphere_mask": even}
    assert facts["world_replicated"] == [[8, 7]] * N_DEV  # a shared world: whole on every device


def test_partitioned_programs_have_no_collectives(facts):
    hlo = facts["hlo"]
    for name in ("solve_batch", "plan_batch"):
        parts = [m for m in hlo.get(name, []) if m["num_partitions"] > 1]
        assert parts, f"no partitioned {name} program was dumped: {hlo.get(name)}"
        assert {m["num_partitions"] for m in parts} >= ({N_DEV} if name == "plan_batch" else {N_DEV, 2})
        for m in parts:
            # allowed: the scalar "any row still running" flag of a vmapped while_loop; nothing moves rows
            assert set(m["collectives"]) <= {"all-reduce pred[]"}, f"{m['file']}: {m['collectives']}"
    assert all(m["collectives"] == [] for m in hlo["solve_batch"])  # IK: fixed iterations, no collective


if __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "--worker":
    import jaxmotion  # noqa: F401,E402  (its CPU flags, before jax starts)

    _worker(sys.argv[2], sys.argv[3])
