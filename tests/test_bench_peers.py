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
