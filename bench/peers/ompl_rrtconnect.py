"""OMPL RRTConnect + path simplification on the CPU, with jaxmotion's own collision check.

The peer for `bench/graph.py`. OMPL 2.0.1 (pip `ompl`, nanobind bindings) plans in a
RealVectorStateSpace bounded by the robot's joint limits. Its state-validity checker is
`jaxmotion.costs.collision.in_collision` (same spheres, same world, same self-collision pairs as
jaxmotion's planner) jitted on the CPU for one state, and its motion validator discretises an edge
exactly as jaxmotion's steering does (n = ceil(|b - a| / resolution) steps, states j = 1..n) and
checks all its states in one jitted CPU call, so the comparison is the planner, not the collision
model. Each call pads the states to a power-of-two bucket to bound recompiles.

The collision check is jaxmotion's JAX code on the CPU (tens of microseconds per call, most of it
dispatch), far slower than a hand-vectorised CPU checker such as VAMP's; the times measure OMPL's
planner with this checker, and the counters (`validity_calls`, `motion_calls`, `states_checked`)
let a reader rescale them.

`OMPLPeer(robot, resolution).plan(world, start, goal, time_limit)` -> dict with success, plan and
simplify times, path (n, dof), c-space length and the counters. Import-guarded: `AVAILABLE` is
False (and `OMPLPeer` raises) where `ompl` is not installed.
"""

from __future__ import annotations

import math
import time

import jax
import numpy as np

try:
    import ompl.base as ob
    import ompl.geometric as og
    import ompl.util as ou

    AVAILABLE = True
    IMPORT_ERROR = ""
except ImportError as e:  # pragma: no cover - depends on the environment
    AVAILABLE = False
    IMPORT_ERROR = str(e)

from jaxmotion.costs.collision import in_collision

_BUCKETS = (1, 8, 32, 128, 512, 2048)


def _bucket(n: int) -> int:
    for b in _BUCKETS:
        if n <= b:
            return b
    return 1 << math.ceil(math.log2(n))


class OMPLPeer:
    """RRTConnect + simplifySolution with jaxmotion's collision check on the CPU."""

    def __init__(self, robot, resolution: float = 0.05, margin: float = 0.0,
                 simplify: bool = True, log_level: str = "warn", seed: int = 1):
        if not AVAILABLE:
            raise RuntimeError(f"OMPL is not installed (pip install ompl==2.0.1): {IMPORT_ERROR}")
        self.cpu = jax.devices("cpu")[0]
        self.robot = jax.device_put(robot, self.cpu)
        self.dof = robot.dof
        self.resolution = float(resolution)
        self.margin = float(margin)
        self.simplify = simplify
        self.lower = np.asarray(robot.lower, np.float64)
        self.upper = np.asarray(robot.upper, np.float64)
        ou.setLogLevel({"warn": ou.LOG_WARN, "error": ou.LOG_ERROR, "none": ou.LOG_NONE,
                        "info": ou.LOG_INFO}[log_level])
        if seed is not None:  # OMPL's seed is process-wide and settable only before first use
            try:
                ou.RNG.setSeed(int(seed))
            except Exception:  # pragma: no cover - already seeded in this process
                pass
        margin_ = self.margin

        @jax.jit
        def free(robot, world, q):  # (M, dof) -> (M,) bool
            # the references: this runs on the CPU device, also on a GPU machine, where "auto" would
            # pick the GPU kernels
            return ~in_collision(robot, world, q, margin_, impl="reference")

        self._free = free
        self.world = None

    # ---- the checker OMPL calls
    def _check(self, q: np.ndarray) -> np.ndarray:
        n = q.shape[0]
        m = _bucket(n)
        if m != n:
            q = np.concatenate([q, np.repeat(q[-1:], m - n, axis=0)])
        with jax.default_device(self.cpu):
            out = np.asarray(self._free(self.robot, self.world, q.astype(np.float32)))
        self.states_checked += n
        return out[:n]

    def _state_valid(self, s) -> bool:
        self.validity_calls += 1
        q = np.array([s[i] for i in range(self.dof)], np.float64)
        if np.any(q < self.lower - 1e-9) or np.any(q > self.upper + 1e-9):
            return False
        return bool(self._check(q[None])[0])

    def _motion_valid(self, s1, s2) -> bool:
        self.motion_calls += 1
        a = np.array([s1[i] for i in range(self.dof)], np.float64)
        b = np.array([s2[i] for i in range(self.dof)], np.float64)
        n = max(int(math.ceil(np.linalg.norm(b - a) / self.resolution)), 1)
        t = (np.arange(1, n + 1, dtype=np.float64) / n)[:, None]
        return bool(np.all(self._check(a + t * (b - a))))

    def warmup(self, world, all_buckets: bool = True) -> None:
        """Compile the checker for this world's capacity (every bucket size, or only size 1)."""
        self.world = jax.device_put(world, self.cpu)
        self.states_checked = 0
        for b in _BUCKETS if all_buckets else _BUCKETS[:1]:
            self._check(np.repeat(((self.lower + self.upper) / 2)[None], b, axis=0))

    def plan(self, world, start, goal, time_limit: float = 10.0) -> dict:
        """Plan start -> goal (joint configurations) in `world`; returns a result dict."""
        self.world = jax.device_put(world, self.cpu)
        self.validity_calls = self.motion_calls = self.states_checked = 0
        space = ob.RealVectorStateSpace(self.dof)
        bounds = ob.RealVectorBounds(self.dof)
        for i in range(self.dof):
            bounds.setLow(i, float(self.lower[i]))
            bounds.setHigh(i, float(self.upper[i]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        ss.setStateValidityChecker(self._state_valid)
        si = ss.getSpaceInformation()
        peer = self

        class _Motion(ob.MotionValidator):
            def checkMotion(self, s1, s2):  # noqa: N802 - OMPL's name
                return peer._motion_valid(s1, s2)

        validator = _Motion(si)
        si.setMotionValidator(validator)
        # MotionBenchMaker endpoints sit on joint limits that float32 rounds inwards by up to ~1e-7:
        # OMPL would skip them as out of bounds, so snap what is within 1e-5 of a bound onto it
        start, goal = (np.where(np.abs(np.clip(x, self.lower, self.upper) - x) <= 1e-5,
                                np.clip(x, self.lower, self.upper), x)
                       for x in (np.asarray(start, np.float64), np.asarray(goal, np.float64)))
        s, g = space.allocState(), space.allocState()
        for i in range(self.dof):
            s[i] = float(start[i])
            g[i] = float(goal[i])
        ss.setStartAndGoalStates(s, g)
        ss.setPlanner(og.RRTConnect(si))
        t0 = time.perf_counter()
        status = ss.solve(float(time_limit))
        t_plan = time.perf_counter() - t0
        exact = bool(ss.haveExactSolutionPath())
        t_simp = 0.0
        if exact and self.simplify:
            t1 = time.perf_counter()
            ss.simplifySolution()
            t_simp = time.perf_counter() - t1
        path = None
        length = float("inf")
        if exact:
            p = ss.getSolutionPath()
            path = np.array([[p.getState(k)[i] for i in range(self.dof)]
                             for k in range(p.getStateCount())])
            length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=-1)))
        return dict(success=exact, status=str(status), plan_time=t_plan, simplify_time=t_simp,
                    time=t_plan + t_simp, path=path, length=length,
                    validity_calls=self.validity_calls, motion_calls=self.motion_calls,
                    states_checked=self.states_checked)


__all__ = ["OMPLPeer", "AVAILABLE", "IMPORT_ERROR"]
