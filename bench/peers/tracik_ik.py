"""TRAC-IK (pytracik) on the CPU, one problem at a time: the IK peer issue 5 names, beside bench/ik.py.

TRAC-IK runs KDL's Newton IK and an SQP solve concurrently from the seed, restarting from random
configurations until one converges or its timeout runs out (5 ms, TRAC-IK's default). The seed here is
a uniform random configuration within the joint limits. Its own success test is its epsilon (1e-5 on
the twist error); the row reports success with jaxmotion's tolerances (position <= 5 mm, rotation <=
0.05 rad) measured by jaxmotion's FK of the returned joints. No collision model (plain IK).

`TracIKPeer(urdf, base, tip, lower, upper).solve(pose_wxyz (7,), rng) -> (q or None, seconds)`.
The limits are set from the robot's (the URDF's): pytracik 0.0.3 reads zeros for the Franka's lower
limits and zeros for most upper ones, and then fails every problem at its timeout.
Import-guarded: `AVAILABLE` is False where pytracik is not installed.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

try:
    import pytracik

    AVAILABLE = True
    IMPORT_ERROR = ""
except ImportError as e:  # pragma: no cover - depends on the environment
    AVAILABLE = False
    IMPORT_ERROR = str(e)


class TracIKPeer:
    def __init__(self, urdf: str, base: str, tip: str, lower, upper, timeout: float = 0.005, epsilon: float = 1e-5):
        if not AVAILABLE:
            raise RuntimeError(f"pytracik is not installed: {IMPORT_ERROR}")
        self.solver = pytracik.TRAC_IK(base, tip, Path(urdf).read_text(), timeout, epsilon, pytracik.SolveType.Speed)
        n = pytracik.get_num_joints(self.solver)
        if n != len(lower):
            raise ValueError(f"TRAC-IK chain {base} -> {tip} has {n} joints, the robot {len(lower)}")
        pytracik.set_joint_limits(self.solver, [float(v) for v in lower], [float(v) for v in upper])
        self.lo = np.array(pytracik.get_joint_lower_bounds(self.solver))
        self.hi = np.array(pytracik.get_joint_upper_bounds(self.solver))

    def solve(self, pose, rng):
        x, w = np.asarray(pose[:3], float), np.asarray(pose[3:], float)
        seed = self.lo + rng.random(self.lo.shape) * (self.hi - self.lo)
        t0 = time.perf_counter()
        r = pytracik.ik(self.solver, seed, x[0], x[1], x[2], w[1], w[2], w[3], w[0])  # KDL: x, y, z, w
        dt = time.perf_counter() - t0
        return (np.asarray(r[1:]) if r[0] >= 0 else None), dt
