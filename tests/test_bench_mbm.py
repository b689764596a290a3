"""Smoke test of the MotionBenchMaker benchmark (bench/motion_gen.py) on the CPU: data loaders, metrics,
and one small batched run end to end (plan_batch with the CPU-sized config, validation, table, plots)."""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import motion_gen as mg  # noqa: E402


def test_loaders_and_one_capacity():
    mbm, allp = mg.load_dataset("mbm", 2, cage_fix=True)
    assert len(allp) == 700 and len(mbm) == 14
    assert {p["scene"] for p in mbm} == {"bookshelf_small", "bookshelf_tall", "bookshelf_thin", "box", "cage",
                                        "table_pick", "table_under_pick"}
    cap = mg.capacity_for(allp)
    from jaxmotion.world import World

    for p in allp:  # every MBM world fits the one capacity
        World.from_obstacles(p["obstacles"], cap)
    with pytest.raises(ValueError):  # and it is the smallest: one slot fewer does not fit them all
        smaller = type(cap)(cuboids=cap.cuboids - 1, cylinders=cap.cylinders, capsules=cap.capsules,
                            spheres=cap.spheres)
        for p in allp:
            World.from_obstacles(p["obstacles"], smaller)
    cage = [p for p in allp if p["scene"] == "cage"][0]
    cube = [o for o in cage["obstacles"]["cuboid"] if o["name"] == "Cube1"][0]
    raw = [p for p in mg.load_dataset("mbm", None, cage_fix=False)[0] if p["scene"] == "cage"][0]
    raw_cube = [o for o in raw["obstacles"]["cuboid"] if o["name"] == "Cube1"][0]
    np.testing.assert_allclose(np.asarray(raw_cube["dims"]) - np.asarray(cube["dims"]), 0.04, atol=1e-9)

    rm = mg.load_robometrics()
    assert len(rm) == 5 and all(len(p["start"]) == 7 and len(p["goal"]) == 7 and len(p["goal_pose"]) == 7 for p in rm)
    World.from_obstacles(rm[0]["obstacles"], mg.capacity_for(rm))
    # robometrics' goal_pose is the panda_hand pose of its goal_ik (our FK agrees)
    import jax.numpy as jnp

    import jaxmotion as jm

    robot = jm.load_robot("franka_panda")
    tool = np.asarray(jm.forward_kinematics(robot, jnp.asarray(rm[0]["goal"], jnp.float32)).tool_poses)[0]
    np.testing.assert_allclose(tool[:3], rm[0]["goal_pose"][:3], atol=2e-3)


def test_problem_selection(tmp_path):
    sel, allp = mg.load_dataset("mbm", 2, cage_fix=True, only="3,150-151,3")
    assert [p["position"] for p in sel] == [3, 150, 151] and sel[1] is allp[150]
    assert sel[1]["scene"] == "bookshelf_tall"  # 100 problems per scene, in file order
    csv_path = tmp_path / "r.csv"  # failed valid problems of an earlier run; invalid and successful ones not
    csv_path.write_text("scene,index,problem,position,valid,success\nbox,1,0,300,True,False\nbox,2,1,301,True,True\n"
                        "box,3,2,302,False,False\nbox,1,0,300,True,False\n")
    assert mg.select_problems(str(csv_path), 700) == [300]
    old = tmp_path / "old.csv"  # CSVs from before the position column: all-problem runs, problem = position
    old.write_text("scene,index,problem,valid,success\nbox,5,304,True,False\n")
    assert mg.select_problems(str(old), 700) == [304]
    for bad in ("700", "x", "4-b", ","):
        with pytest.raises(SystemExit):
            mg.select_problems(bad, 700)


def test_trajectory_metrics():
    t = np.linspace(0, 1, 11)[:, None]
    q = np.hstack([t, 2 * t])  # straight line, length sqrt(5)
    m = mg.trajectory_metrics(q, np.ones_like(q), np.full_like(q, -3.0), np.full_like(q, 7.0))
    assert m["path_length"] == pytest.approx(np.sqrt(5.0))
    assert m["max_acc"] == 3.0 and m["max_jerk"] == 7.0 and m["mean_vel"] == 1.0


def _straight_line_plans(robot, world, start, goal, config, key, meshes=None):
    """Test double for jm.plan_batch: rest-to-rest minimum-jerk straight lines to the joint goals, all
    reported as successes, timed to the robot's limits, at the output dt (MotionPlan layout). Some of these
    lines cut through obstacles, so the validator has false successes to find."""
    import dataclasses

    import jax.numpy as jnp

    import jaxmotion as jm
    from bench.mesh_check import straight_lines

    q1 = np.asarray(goal.q, np.float64)
    B = q1.shape[0]
    dt = config.trajopt.output_dt
    *arrays, n, T = straight_lines(robot, start, q1, dt, config.trajopt.max_output_steps)
    out = dict(zip(("q", "qd", "qdd", "qddd"), arrays))
    given = dict(success=jnp.ones(B, bool), status=jnp.zeros(B, jnp.int32), dt=jnp.full(B, dt, jnp.float32),
                 length=jnp.asarray(n, jnp.int32), motion_time=jnp.asarray(T, jnp.float32),
                 attempts=jnp.ones(B, jnp.int32), goal_q=jnp.asarray(q1, jnp.float32),
                 **{k: jnp.asarray(v, jnp.float32) for k, v in out.items()})
    return jm.MotionPlan(**{f.name: given.get(f.name, jnp.zeros(B, jnp.float32))
                            for f in dataclasses.fields(jm.MotionPlan)})


def test_pipeline_table_plots_csv_and_false_successes(tmp_path, monkeypatch):
    """The benchmark's pipeline (validity, timing loop, compile count, validation, false successes, table,
    plots, csv, $OUT) on 2 problems per scene, with plan_batch replaced by straight lines (no compile)."""
    pytest.importorskip("fcl")
    import jaxmotion as jm
    import jaxmotion.planning.motion_gen as mgen
    from jaxmotion.validate import MeshValidator, validate
    from jaxmotion.world import World

    monkeypatch.setattr(jm, "plan_batch", _straight_line_plans)
    monkeypatch.setattr(mgen, "compile_count", lambda: 5)
    monkeypatch.setenv("OUT", str(tmp_path / "out"))
    rc = mg.main(["--limit", "2", "--config", "cpu", "--mode", "batched", "--goal", "joint", "--no-ompl",
                  "--validate-workers", "1", "--results-dir", str(tmp_path), "--name", "mbm_smoke"])
    assert rc == 0
    md = (tmp_path / "mbm_smoke.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| run |"))
    for col in ("success (valid)", "success (all)", "validated success (valid)", "false successes",
                "plan time mean (ms)", "median (ms)", "p75 (ms)", "p98 (ms)", "motion time mean (s)",
                "c-space length mean (rad)", "max jerk mean (rad/s^3)", "max acc mean (rad/s^2)",
                "mean joint speed (rad/s)", "position error mean (mm)", "rotation error mean (rad)",
                "recompiles (timed)"):
        assert col in header, col
    row = next(line for line in md.splitlines() if line.startswith("| jaxmotion plan_batch"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "joint" and cells[2] == "14" and cells[5].startswith("100.00% (14/14)")
    assert cells[-1] == "0"  # compile count unchanged over the timed calls
    # the validator's verdicts, recomputed here, match the table's false-success count
    problems, _ = mg.load_dataset("mbm", 2, cage_fix=True)
    import jax.numpy as jnp

    cfg, _ = mg.plan_config("cpu")
    plans = _straight_line_plans(jm.load_robot("franka_panda"), None, np.array([p["start"] for p in problems]),
                                 jm.JointGoal(jnp.asarray([p["goal"] for p in problems])), cfg, None)
    robot = jm.load_robot("franka_panda")
    V = MeshValidator(robot)
    bad = 0
    for i, p in enumerate(problems):
        one = {k: np.asarray(getattr(plans, k)[i]) for k in ("q", "qd", "qdd", "qddd", "dt", "length")}
        r = validate(one, robot, World.from_obstacles(p["obstacles"]), goal=jm.JointGoal(np.array(p["goal"])),
                                 start=np.array(p["start"]), validator=V, distance_stride=4)
        bad += not r.valid
    assert bad > 0  # straight lines through these scenes do collide somewhere
    assert cells[7] == str(bad)
    assert cells[6].startswith(f"{100 * (14 - bad) / 14:.2f}%")
    assert "## Per scene" in md and "## Targets" in md and "cuRobo" in md and "stage wall times" in md
    assert "false successes" in md.split("## Validation")[1]
    for suffix in ("plan_time_cdf", "success_per_scene", "motion_time", "jerk"):
        assert (tmp_path / f"mbm_smoke_{suffix}.png").stat().st_size > 1000
        assert (tmp_path / "out" / f"mbm_smoke_{suffix}.png").is_file()
    lines = (tmp_path / "mbm_smoke_problems.csv").read_text().splitlines()
    assert len(lines) == 15 and "false_success" in lines[0]
    raw = np.load(tmp_path / "out" / "mbm_smoke_problems.npz")
    ok, val, false = raw["batched_joint_success"], raw["batched_joint_validated"], raw["batched_joint_false_success"]
    assert ok.all() and int(false.sum()) == bad and np.all(false == (ok & ~val))


@pytest.mark.skipif(not __import__("os").environ.get("JAXMOTION_SLOW_TESTS"),
                    reason="real planning on the CPU compiles for minutes; set JAXMOTION_SLOW_TESTS=1")
def test_quick_run_with_real_planning(tmp_path):
    pytest.importorskip("fcl")
    rc = mg.main(["--quick", "--mode", "batched", "--goal", "joint", "--no-ompl", "--results-dir", str(tmp_path),
                  "--name", "mbm_quick"])
    assert rc == 0
    md = (tmp_path / "mbm_quick.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| jaxmotion plan_batch"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == "2" and "not run" not in row and cells[-1] == "0"


def test_unvalidated_plans_saved_and_validated_later(tmp_path, monkeypatch):
    """A run that does not validate (--no-validate here; on the GPU image: no python-fcl, or the budget)
    saves its successful plans; bench.validate_plans checks them later with the same validator and
    finds the same false successes as validating each plan directly."""
    pytest.importorskip("fcl")
    import jax.numpy as jnp

    import jaxmotion as jm
    import jaxmotion.planning.motion_gen as mgen
    from bench import validate_plans as vp
    from jaxmotion.validate import MeshValidator, validate
    from jaxmotion.world import World

    monkeypatch.setattr(jm, "plan_batch", _straight_line_plans)
    monkeypatch.setattr(mgen, "compile_count", lambda: 5)
    monkeypatch.setenv("OUT", str(tmp_path / "out"))
    assert mg.main(["--limit", "1", "--config", "cpu", "--mode", "batched", "--goal", "joint", "--no-ompl",
                    "--no-validate", "--results-dir", str(tmp_path), "--name", "unval"]) == 0
    path = tmp_path / "out" / "unval_plans.npz"
    meta, plans = vp.load_plans(path)
    assert meta["name"] == "unval" and meta["cage_fix"] and len(plans) == 7
    problems, _ = mg.load_dataset("mbm", 1, cage_fix=True)
    assert [p["position"] for p in problems] == [pl["position"] for pl in plans]
    robot = jm.load_robot("franka_panda")
    V = MeshValidator(robot)
    cfg, _ = mg.plan_config("cpu")
    ref = _straight_line_plans(robot, None, np.array([p["start"] for p in problems]),
                               jm.JointGoal(jnp.asarray([p["goal"] for p in problems])), cfg, None)
    bad = []
    for i, (p, pl) in enumerate(zip(problems, plans)):
        n = int(ref.length[i])
        np.testing.assert_allclose(pl["traj"][0], np.asarray(ref.q[i, :n]), atol=1e-6)  # samples round-trip
        one = {k: np.asarray(getattr(ref, k)[i]) for k in ("q", "qd", "qdd", "qddd", "dt", "length")}
        r = validate(one, robot, World.from_obstacles(p["obstacles"]), goal=jm.JointGoal(np.array(p["goal"])),
                     start=np.array(p["start"]), validator=V, distance_stride=4)
        bad.append(not r.valid)
    assert vp.main([str(path), "--workers", "1", "--results-dir", str(tmp_path)]) == 0
    md = (tmp_path / "unval_validation.md").read_text()
    row = next(line for line in md.splitlines() if "| all |" in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[3] == "7" and cells[5] == str(sum(bad)) and cells[4] == str(7 - sum(bad))
    assert sum(bad) > 0 and "## False successes" in md
    with pytest.raises(SystemExit):
        vp.main([str(tmp_path / "missing.npz")])


def test_take_turn_waits_for_all_then_locks(tmp_path, monkeypatch):
    """`take_turn` (JAXMOTION_BENCH_TURNS=<folder>:<n>): nothing without the variable; with it a
    process marks itself ready, waits for the others (up to JAXMOTION_BENCH_TURN_WAIT_S), then holds
    an exclusive lock that a second holder cannot take."""
    import fcntl

    monkeypatch.delenv("JAXMOTION_BENCH_TURNS", raising=False)
    assert mg.take_turn() is None
    folder = tmp_path / "turns"
    monkeypatch.setenv("JAXMOTION_BENCH_TURNS", f"{folder}:2")
    monkeypatch.setenv("JAXMOTION_BENCH_TURN_WAIT_S", "0.5")  # the second process never comes
    f = mg.take_turn()
    assert len(list(folder.glob("ready.*"))) == 1
    with open(folder / "lock", "w") as other, pytest.raises(BlockingIOError):
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    f.close()  # released: another process may take its turn
    with open(folder / "lock", "w") as other:
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
