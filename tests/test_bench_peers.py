"""The IK peers of bench/ik.py on a few reachable Franka poses, where they are installed (the `bench`
extras: pinocchio, pytracik); jaxmotion's FK judges their answers."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="module")
def robot():
    import jaxmotion as jm

    return jm.load_robot("franka_panda")


def test_tracik_peer_solves_reachable_poses(robot):
    """pytracik reads the Franka URDF's limits as zeros; the peer sets the robot's, without which every
    problem fails at the timeout."""
    pytest.importorskip("pytracik")
    import numpy as np

    from bench.ik import _tracik_rows
    from bench.peers.tracik_ik import TracIKPeer
    from jaxmotion.robot.config import ROBOTS_DIR

    peer = TracIKPeer(str(ROBOTS_DIR / "franka_panda" / "franka_panda.urdf"), "panda_link0", "panda_hand",
                      np.asarray(robot.lower), np.asarray(robot.upper))
    np.testing.assert_allclose(peer.lo, np.asarray(robot.lower), atol=1e-6)
    np.testing.assert_allclose(peer.hi, np.asarray(robot.upper), atol=1e-6)
    rows = []
    _tracik_rows(robot, 20, rows)
    (row,) = rows
    # each solve has a 5 ms wall-clock budget, so a loaded test machine (two pytest workers on two
    # cores) times a few out: 90% seen there, 100% alone; without the limits fix above it is 0%
    assert row[4] >= 80.0, f"TRAC-IK solved {row[4]}% of 20 reachable poses"
    assert row[6] <= 5e-3 * 1e3  # p98 position error (mm) within jaxmotion's 5 mm tolerance
    with pytest.raises(ValueError, match="joints"):  # a chain that is not the robot's
        TracIKPeer(str(ROBOTS_DIR / "franka_panda" / "franka_panda.urdf"), "panda_link0", "panda_link4",
                   np.asarray(robot.lower), np.asarray(robot.upper))


def test_pinocchio_peer_solves_reachable_poses(robot):
    pytest.importorskip("pinocchio")
    from bench.ik import _pinocchio_rows

    rows = []
    _pinocchio_rows(robot, 10, rows)
    (row,) = rows
    assert row[4] >= 90.0, f"pinocchio DLS solved {row[4]}% of 10 reachable poses"


def test_ompl_peer_plans_around_an_obstacle(robot):
    """The OMPL peer of bench/graph.py and bench/motion_gen.py (the `bench` extra's ompl): RRTConnect +
    simplify with jaxmotion's checker finds a path through a blocked straight line, and jaxmotion's own
    steering check (the same resolution) finds every edge of it collision-free."""
    pytest.importorskip("ompl")
    import jax.numpy as jnp
    import numpy as np

    import jaxmotion as jm
    from bench.peers.ompl_rrtconnect import OMPLPeer
    from jaxmotion.costs.collision import in_collision
    from jaxmotion.planning.graph_steer import path_valid

    world = jm.World.from_obstacles({"cuboid": [{"name": "wall", "pose": [0.45, 0.0, 0.45, 1, 0, 0, 0],
                                                 "dims": [0.2, 0.05, 0.9]}]})
    start = np.array([0.9, 0.3, 0.0, -1.8, 0.0, 2.1, 0.8])
    goal = np.array([-0.9, 0.3, 0.0, -1.8, 0.0, 2.1, 0.8])
    free = lambda q: ~in_collision(robot, world, q, 0.0, impl="reference")  # noqa: E731
    line = start + np.linspace(0, 1, 64)[:, None] * (goal - start)
    assert bool(free(jnp.asarray(start[None], jnp.float32))[0]) and bool(free(jnp.asarray(goal[None], jnp.float32))[0])
    assert not bool(jnp.all(free(jnp.asarray(line, jnp.float32)))), "the wall must block the straight line"
    peer = OMPLPeer(robot, resolution=0.05)
    peer.warmup(world, all_buckets=False)
    r = peer.plan(world, start, goal, time_limit=20.0)
    assert r["success"], r["status"]
    path = r["path"]
    np.testing.assert_allclose(path[0], start, atol=1e-5)
    np.testing.assert_allclose(path[-1], goal, atol=1e-5)
    assert r["length"] >= np.linalg.norm(goal - start) - 1e-6
    assert r["states_checked"] > 0 and r["validity_calls"] > 0
    W = 64
    wp = np.concatenate([path, np.repeat(path[-1:], W - len(path), 0)]) if len(path) < W else path
    ok = path_valid(free, jnp.asarray(wp, jnp.float32), jnp.int32(len(path)), 0.05, 16384)
    assert bool(ok)
