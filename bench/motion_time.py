"""Where a plan's motion time goes: lower bounds and limit use of an optimised trajectory.

For a plan's coarse waypoints (T, dof) at its final dt (`MotionPlan.coarse`, `coarse_dt`), on the
quintic interpolant `jaxmotion.planning.trajectory.interpolate` samples:
- `endpoint_bound`: the least time any motion between the same two configurations takes, rest to
  rest, under the robot's velocity / acceleration / jerk limits: each joint must cover at least its
  own displacement, so the largest per-joint time-optimal jerk-limited (S-curve) time;
- `path_bound`: the plan's own path traversed with some joint always at its velocity limit (sum over
  knot steps of max_j |dq_j| / vmax_j) and the S-curve's two speed ramps, those of the joint the path
  spends most time on: the time its path allows (exact for a straight line, the endpoint bound there);
- `velocity_use`: the mean over the motion of max_j |qd_j| / vmax_j (1: some joint at its velocity
  limit throughout);
- `binding`: which limit ("v", "a", "j") the final retime is tight on, from the exact per-segment
  maxima.

    python -m bench.trajopt_timing ... reports these per variant.
"""

from __future__ import annotations

import numpy as np


def s_curve_time(distance: float, vmax: float, amax: float, jmax: float) -> float:
    """Time-optimal rest-to-rest duration (s) of a 1-D move of `distance` under |v| <= vmax, |a| <=
    amax, |j| <= jmax (the symmetric jerk-limited "S-curve" profile: jerk phases, an acceleration
    plateau if amax is reached, a cruise if vmax is reached)."""
    d = abs(float(distance))
    if d == 0.0:
        return 0.0

    def ramp(v):  # (duration, distance) of the fastest ramp from rest to speed v
        t = v / amax + amax / jmax if v >= amax * amax / jmax else 2.0 * np.sqrt(v / jmax)
        return t, 0.5 * v * t

    t, dist = ramp(vmax)
    if d >= 2.0 * dist:
        return 2.0 * t + (d - 2.0 * dist) / vmax
    lo, hi = 0.0, vmax  # peak speed below vmax: the two ramps cover d (their distance grows with v)
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if 2.0 * ramp(mid)[1] > d else (mid, hi)
    return 2.0 * ramp(0.5 * (lo + hi))[0]


def _limits(robot):
    dof = robot.dof
    return tuple(np.broadcast_to(np.asarray(x, np.float64), (dof,)) for x in
                 (robot.velocity_limit, robot.acceleration_limit, robot.jerk_limit))


def endpoint_bound(q0, q1, robot) -> float:
    """Least rest-to-rest motion time (s) from q0 to q1 (dof,) under the robot's limits, any path."""
    v, a, j = _limits(robot)
    return max(s_curve_time(d, v[k], a[k], j[k]) for k, d in enumerate(np.asarray(q1, np.float64) - q0))


def anatomy(coarse, dt: float, robot) -> dict:
    """`endpoint_bound`, `path_bound`, `velocity_use`, `binding` (module docstring) of waypoints
    coarse (T, dof) at dt, and `motion_time` (the interpolant's, the held ends' rest trimmed)."""
    import jax.numpy as jnp

    from jaxmotion.planning import trajectory as tr

    v, a, j = _limits(robot)
    q = jnp.asarray(coarse, jnp.float32)
    lead, trail = (int(x) for x in tr.rest_knots(q))
    T = q.shape[0]
    # exact per-segment maxima on a dense grid of each quintic (41 points: the retime's own maxima are
    # analytic; this is for the report)
    _, _, coeffs = tr._segment_coeffs(q, dt)
    ts = jnp.linspace(0.0, dt, 41)[None, :, None]
    _, vel, acc, jerk = (np.asarray(x, np.float64) for x in tr._quintic_eval([c[:, None, :] for c in coeffs], ts))
    moving = slice(lead, T - 1 - trail)
    ratios = np.array([np.max(np.abs(vel[moving]) / v), np.sqrt(np.max(np.abs(acc[moving]) / a)),
                       np.cbrt(np.max(np.abs(jerk[moving]) / j))])
    use = np.max(np.abs(vel[moving]) / v, axis=-1)  # (segments, 41): max over joints
    qn = np.asarray(coarse, np.float64)
    steps = np.abs(np.diff(qn, axis=0)) / v  # (T-1, dof) s at the velocity limits
    k = int(np.argmax(steps.sum(0)))  # the joint whose limit the path spends most time on: its S-curve
    path_bound = s_curve_time(float(np.sum(np.max(steps, -1))) * v[k], v[k], a[k], j[k])
    return {"motion_time": (T - 1 - lead - trail) * dt,
            "endpoint_bound": float(endpoint_bound(qn[0], qn[-1], robot)),
            "path_bound": path_bound,
            "velocity_use": float(np.mean(use)),
            "binding": "vaj"[int(np.argmax(ratios))]}


def summary(items: list[dict]) -> dict:
    """Means over plans of `anatomy`'s numbers, and how often each limit binds ("v3 a0 j1")."""
    if not items:
        return {"endpoint_bound": float("nan"), "path_bound": float("nan"), "velocity_use": float("nan"),
                "over_path": float("nan"), "binding": "-"}
    mean = lambda k: float(np.mean([x[k] for x in items]))  # noqa: E731
    return {"endpoint_bound": mean("endpoint_bound"), "path_bound": mean("path_bound"),
            "velocity_use": mean("velocity_use"),
            "over_path": float(np.mean([x["motion_time"] / x["path_bound"] for x in items])),
            "binding": " ".join(f"{c}{sum(x['binding'] == c for x in items)}" for c in "vaj")}
