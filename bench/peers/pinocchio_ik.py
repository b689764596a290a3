"""Pinocchio damped-least-squares IK with random restarts on the CPU: the IK peer of bench/ik.py.

TRAC-IK's recipe (Newton-type IK from random restarts until a time budget runs out) with pinocchio's
frame Jacobian, one problem at a time, single thread; TRAC-IK itself is `tracik_ik`. Success uses
jaxmotion's tolerances (position <= 5 mm, rotation <= 0.05 rad) and joint limits; collision is not
checked (the peer solves plain IK).

`PinocchioIK(urdf, frame).solve(pose_wxyz (7,), rng) -> (q, success, pos_err, rot_err, seconds)`.
Import-guarded: `AVAILABLE` is False where pinocchio is not installed.
"""

from __future__ import annotations

import time

import numpy as np

try:
    import pinocchio as pin

    AVAILABLE = True
    IMPORT_ERROR = ""
except ImportError as e:  # pragma: no cover - depends on the environment
    AVAILABLE = False
    IMPORT_ERROR = str(e)


class PinocchioIK:
    def __init__(self, urdf: str, frame: str, dof: int, max_iters: int = 100, restarts: int = 20,
                 damping: float = 1e-6, pos_tol: float = 5e-3, rot_tol: float = 0.05):
        if not AVAILABLE:
            raise RuntimeError(f"pinocchio is not installed: {IMPORT_ERROR}")
        self.model = pin.buildModelFromUrdf(urdf)
        self.data = self.model.createData()
        self.frame = self.model.getFrameId(frame)
        self.dof = dof  # the first `dof` joints are solved; the rest (fingers) stay at their lower bounds
        self.lo = self.model.lowerPositionLimit.copy()
        self.hi = self.model.upperPositionLimit.copy()
        self.max_iters, self.restarts, self.damping = max_iters, restarts, damping
        self.pos_tol, self.rot_tol = pos_tol, rot_tol

    def _errors(self, q, target):
        pin.framesForwardKinematics(self.model, self.data, q)
        cur = self.data.oMf[self.frame]
        pos = float(np.linalg.norm(cur.translation - target.translation))
        rot = float(np.linalg.norm(pin.log3(cur.rotation.T @ target.rotation)))
        return pos, rot

    def solve(self, pose, rng):
        x, w = np.asarray(pose[:3], float), np.asarray(pose[3:], float)
        target = pin.SE3(pin.Quaternion(w[0], w[1], w[2], w[3]).normalized().matrix(), x)
        t0 = time.perf_counter()
        best = (np.inf, None, np.inf, np.inf)
        for _ in range(self.restarts):
            q = self.lo + rng.random(self.model.nq) * (self.hi - self.lo)
            q[self.dof:] = self.hi[self.dof:]
            for _ in range(self.max_iters):
                pin.framesForwardKinematics(self.model, self.data, q)
                err = pin.log6(self.data.oMf[self.frame].actInv(target)).vector  # in the frame
                if np.linalg.norm(err[:3]) < 1e-5 and np.linalg.norm(err[3:]) < 1e-4:  # TRAC-IK's eps
                    break
                J = pin.computeFrameJacobian(self.model, self.data, q, self.frame, pin.LOCAL)[:, :self.dof]
                dq = J.T @ np.linalg.solve(J @ J.T + self.damping * np.eye(6), err)
                q[:self.dof] = np.clip(q[:self.dof] + dq, self.lo[:self.dof], self.hi[:self.dof])
            pe, re = self._errors(q, target)
            if pe + re < best[0]:
                best = (pe + re, q.copy(), pe, re)
            if pe <= self.pos_tol and re <= self.rot_tol:
                break
        _, q, pe, re = best
        return q[:self.dof], (pe <= self.pos_tol and re <= self.rot_tol), pe, re, time.perf_counter() - t0
