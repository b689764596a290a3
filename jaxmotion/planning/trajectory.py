"""Trajectory derivatives (5-point stencils), retiming and quintic interpolation to an output dt.

A trajectory is T joint positions at a uniform dt. Derivatives use the 5-point central stencils on
the positions padded with copies of the first and last waypoint, so a trajectory whose ends repeat
starts and ends at rest (the seed's implicit start/end state duplication).

With that padding the stencils give zero velocity and acceleration at the first knot only when
the first HOLD + 1 = 3 waypoints are equal (v0 ~ -q2 + 8 q1 - 7 q0, a0 ~ -q2 + 16 q1 - 15 q0), and
likewise at the end. Trajectory optimisation therefore holds them (`hold_ends`), so the at-rest
boundary the optimiser sees is the one the quintic interpolation imposes, and the interpolant's jerk
near the ends is bounded like the interior instead of spiking where a moving first segment would be
forced to start from rest. The interpolant's knot derivatives are the stencil's except at the held
knots, where they are zero: there the stencil points backward (at knot T-1-HOLD, v = (q[T-5] -
q[T-1]) / (12 dt)), so the interpolant would pass the end point and come back - past a joint limit
when the goal (or start) sits on it.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np

_PAD = 3
HOLD = 2  # waypoints after the start (and before the end) held equal to it: the stencil's rest


SEED_TIMINGS = ("minimum_jerk", "trapezoid", "linear")
TRAPEZOID_RAMP = 0.2  # "trapezoid" timing: share of the motion spent in each of its two speed ramps


def timing_profile(s, timing: str):
    """Progress along a path (0 -> 1) at uniformly spaced times s in [0, 1], for a timing:
    "linear" (s), "minimum_jerk" (the rest-to-rest quintic 10 s^3 - 15 s^4 + 6 s^5: peak speed 1.875x
    the mean) or "trapezoid" (speed ramped up and down by half cosines over TRAPEZOID_RAMP of the
    time each, constant between: peak speed 1 / (1 - ramp) = 1.25x the mean)."""
    if timing not in SEED_TIMINGS:
        raise ValueError(f"timing must be one of {SEED_TIMINGS}, got {timing!r}")
    if timing == "linear":
        return s
    if timing == "minimum_jerk":
        return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
    r = TRAPEZOID_RAMP
    ramp = lambda x: 0.5 * x - (0.5 * r / jnp.pi) * jnp.sin(jnp.pi * x / r)  # noqa: E731  integral of the ramp up
    up = jnp.where(s < r, ramp(jnp.minimum(s, r)), 0.5 * r + (s - r))
    down = (1.0 - r) - ramp(jnp.minimum(1.0 - s, r))
    return jnp.where(s > 1.0 - r, down, up) / (1.0 - r)


def _held_layout(q, u, hold: int):
    """Knots at fractional path indices u (m,) of q (T, dof), ends exact, each end repeated `hold` times."""
    T = q.shape[0]
    i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, T - 2)
    f = (u - i)[:, None]
    mid = q[i] * (1 - f) + q[i + 1] * f
    mid = mid.at[0].set(q[0]).at[-1].set(q[-1])
    return jnp.concatenate([jnp.repeat(q[:1], hold, 0), mid, jnp.repeat(q[-1:], hold, 0)], axis=0)


def hold_ends(q, hold: int = HOLD, timing: str = "linear"):
    """Resample a path (T, dof) onto T - 2 hold knots and repeat its first and last waypoint `hold`
    more times: the same path, starting and ending at rest in stencil terms.

    timing (`timing_profile`): how the knots advance along the path's index. A straight-line seed
    retimed to its limits is then limited by its peak speed, not by the stop into a held end (with
    linear timing that stop is an acceleration spike that stretched MotionBenchMaker plans 3-4x)."""
    T = q.shape[0]
    m = T - 2 * hold
    if m < 2:
        raise ValueError(f"horizon {T} too short to hold {hold} waypoints at each end")
    s = timing_profile(jnp.linspace(0.0, 1.0, m, dtype=q.dtype), timing)
    return _held_layout(q, (T - 1.0) * s, hold)


def respace(q, scale, hold: int = HOLD, timing: str = "trapezoid", norm: float = 2.0):
    """Re-time a held trajectory (T, dof) along its own path: knots placed at the arc lengths that
    `timing` reaches at uniform times, arc length measured in time at the velocity limits
    (sum over knot steps of the `norm` (p >= 1, inf: max) of dq / vmax over the joints, `scale` = 1 /
    vmax (dof,)): with inf, the time of a step with its slowest joint at its limit, so the
    respaced knots keep some joint equally close to its limit everywhere; 2 (the default) spreads
    the speed of combined joint motion evenly instead. The path is the polyline through the knots;
    the held ends stay. An optimised trajectory that crawls through part of its path (the collision
    term's speed-scaled margin rewards slowness near obstacles) and hurries through the rest is
    retimed by its fastest part; respaced, its speed follows the profile everywhere."""
    T = q.shape[0]
    m = T - 2 * hold
    core = q[hold:T - hold]  # the moving knots, ends included
    step = _step_norm(jnp.abs((core[1:] - core[:-1]) * scale), norm)  # (m-1,)
    arc = jnp.concatenate([jnp.zeros((1,), q.dtype), jnp.cumsum(step)])
    target = timing_profile(jnp.linspace(0.0, 1.0, m, dtype=q.dtype), timing) * arc[-1]
    # unrolled binary search: no while loop (5 launches a trip on a GPU)
    j = jnp.clip(jnp.searchsorted(arc, target, side="right", method="scan_unrolled") - 1, 0, m - 2)
    f = jnp.clip((target - arc[j]) / step[j], 0.0, 1.0)
    return _held_layout(core, j + f, hold)


def _step_norm(x, p: float):
    """The p-norm over the last axis of non-negative x, > 0 (inf: max). Scaled by the largest entry
    first, so large p does not underflow in float32."""
    if p == 2.0:  # the default: the arithmetic respace had before the norm was a choice
        return jnp.sqrt(jnp.sum(x * x, -1) + 1e-24)
    top = jnp.max(x, -1) + 1e-12
    if p == float("inf"):
        return top
    return top * jnp.sum((x / top[..., None]) ** p, -1) ** (1.0 / p)


def held(q, start, end, hold: int = HOLD):
    """q (T, dof) with waypoints 0..hold set to `start` and T-1-hold..T-1 set to `end`."""
    T = q.shape[0]
    i = jnp.arange(T)[:, None]
    return jnp.where(i <= hold, start, jnp.where(i >= T - 1 - hold, end, q))


def _padded(q):
    return jnp.concatenate([jnp.repeat(q[:1], _PAD, 0), q, jnp.repeat(q[-1:], _PAD, 0)], axis=0)


def stencil_derivatives(q, dt):
    """q (T, dof), dt scalar -> velocity, acceleration, jerk, each (T, dof)."""
    P = _padded(q)
    T = q.shape[0]
    s = lambda k: P[_PAD + k:_PAD + k + T]  # noqa: E731  P shifted by k
    vel = (-s(2) + 8 * s(1) - 8 * s(-1) + s(-2)) / (12 * dt)
    acc = (-s(2) + 16 * s(1) - 30 * s(0) + 16 * s(-1) - s(-2)) / (12 * dt * dt)
    jerk = (-s(3) + 8 * s(2) - 13 * s(1) + 13 * s(-1) - 8 * s(-2) + s(-3)) / (8 * dt * dt * dt)
    return vel, acc, jerk


def limit_ratio(q, dt, vmax, amax, jmax):
    """How much dt must grow for the stencil derivatives to meet the limits: (T, dof) -> scalar >= 0.

    Scaling time by s scales velocity by 1/s, acceleration by 1/s^2 and jerk by 1/s^3.
    """
    v, a, j = stencil_derivatives(q, dt)
    rv = jnp.max(jnp.abs(v) / vmax)
    ra = jnp.sqrt(jnp.max(jnp.abs(a) / amax))
    rj = jnp.cbrt(jnp.max(jnp.abs(j) / jmax))
    return jnp.maximum(jnp.maximum(rv, ra), rj)


def _quintic_coeffs(p0, v0, a0, p1, v1, a1, h):
    """Quintic Hermite on [0, h] matching position / velocity / acceleration at both ends."""
    c0, c1, c2 = p0, v0, 0.5 * a0
    d = p1 - (c0 + c1 * h + c2 * h * h)
    dv = v1 - (c1 + 2 * c2 * h)
    da = a1 - 2 * c2
    h2, h3 = h * h, h * h * h
    c3 = (10 * d - 4 * dv * h + 0.5 * da * h2) / h3
    c4 = (-15 * d + 7 * dv * h - da * h2) / (h3 * h)
    c5 = (6 * d - 3 * dv * h + 0.5 * da * h2) / (h3 * h2)
    return c0, c1, c2, c3, c4, c5


def _quintic_eval(c, tau):
    """Position, velocity, acceleration and jerk of the quintic with coefficients c (`_quintic_coeffs`)
    at times tau from its segment's start (broadcast against the coefficients)."""
    c0, c1, c2, c3, c4, c5 = c
    pos = c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5))))
    vel = c1 + tau * (2 * c2 + tau * (3 * c3 + tau * (4 * c4 + tau * 5 * c5)))
    acc = 2 * c2 + tau * (6 * c3 + tau * (12 * c4 + tau * 20 * c5))
    jerk = 6 * c3 + tau * (24 * c4 + tau * 60 * c5)
    return pos, vel, acc, jerk


def _knot_derivatives(q, dt, rest=None):
    """The interpolant's knot velocities and accelerations (T, dof): the stencil's, zero at both ends
    and at held knots (within HOLD of an end and equal to it, per joint). `rest`: that mask given
    (broadcasting to q), e.g. `held_rest(T)` for a trajectory known to be `held`."""
    T = q.shape[0]
    v, a, _ = stencil_derivatives(q, dt)
    if rest is None:
        i = jnp.arange(T)[:, None]
        rest = ((i <= HOLD) & (q == q[0])) | ((i >= T - 1 - HOLD) & (q == q[-1]))
        rest = rest.at[0].set(True).at[-1].set(True)
    return jnp.where(rest, 0.0, v), jnp.where(rest, 0.0, a)


def held_rest(T: int, hold: int = HOLD):
    """(T, 1) bool: the knots at rest in a `held` trajectory (the first and last hold + 1)."""
    i = np.arange(T)[:, None]
    return (i <= hold) | (i >= T - 1 - hold)


def _segment_coeffs(q, dt, rest=None):
    """The interpolant's knot derivatives (`_knot_derivatives`) and the quintic coefficients of its
    T - 1 segments, each (T-1, dof): (kv, ka, coeffs)."""
    kv, ka = _knot_derivatives(q, dt, rest)
    return kv, ka, _quintic_coeffs(q[:-1], kv[:-1], ka[:-1], q[1:], kv[1:], ka[1:], dt)


def rest_knots(q, hold: int = HOLD):
    """(lead, trail) () int32: how many knots after the first (before the last), up to `hold`, equal it
    in every joint. The interpolant rests on those segments: a held trajectory of T knots moves
    only during its middle T - 1 - lead - trail segments."""
    same = lambda a, ref: jnp.sum(jnp.cumprod(jnp.all(a == ref, axis=-1).astype(jnp.int32)))  # noqa: E731
    return same(q[1:hold + 1], q[0]), same(q[-hold - 1:-1][::-1], q[-1])


def moving_duration(q, dt, hold: int = HOLD):
    """Duration (s) of the interpolant of q (T, dof) at dt without the rests at its ends (`rest_knots`)."""
    lead, trail = rest_knots(q, hold)
    return (q.shape[0] - 1 - lead - trail) * dt


def interpolate(q, dt, out_dt, n_out: int, trim_rest: bool = False):
    """Quintic-Hermite interpolation of a coarse trajectory to `n_out` samples at `out_dt`.

    Knot velocities / accelerations come from the stencils, forced to zero at both ends and at the
    held knots (within HOLD of an end and equal to it, per joint), so the output starts and ends at
    rest (position, velocity and acceleration continuous) and never passes its end points: a
    trajectory whose ends are held (`hold_ends` / `held`, as trajopt's are) rests there and then
    moves off without first stepping back. Samples past the end hold the final state.
    `trim_rest`: the samples start and end where the motion does (`rest_knots`), not with the
    standstill of the held knots (2 of trajopt's 31 segments at each end, an eighth of the motion time).

    Returns q, qd, qdd, qddd (n_out, dof) and the number of valid samples.
    """
    span = rest_knots(q) if trim_rest else (0, 0)
    return _sample_quintic(q, *_knot_derivatives(q, dt), dt, out_dt, n_out, span)


def sample_segments(q, dt, steps: int, derivatives: bool = False, rest=None):
    """The interpolant of `interpolate` (same knot derivatives, same quintics) at `steps` evenly spaced
    times per segment, t = (k + j / steps) dt, and at the last knot: ((T - 1) * steps + 1, dof).

    A fixed number of samples whatever dt is (output samples per segment are dt / out_dt), so trajopt's
    cost can evaluate, and differentiate through, what the returned trajectory does between waypoints.
    With `derivatives`, returns (positions, velocities, accelerations, jerks) at those samples (zero
    at the last knot, where the interpolant rests). `rest`: as in `_knot_derivatives`."""
    T, dof = q.shape
    c = _segment_coeffs(q, dt, rest)[2]
    tau = (jnp.arange(steps, dtype=q.dtype) * (dt / steps))[None, :, None]  # (1, steps, 1)
    pos, vel, acc, jerk = _quintic_eval([x[:, None, :] for x in c], tau)  # each (T-1, steps, dof)
    flat = lambda x, last: jnp.concatenate([x.reshape((T - 1) * steps, dof), last], axis=0)  # noqa: E731
    pos = flat(pos, q[-1:])
    if not derivatives:
        return pos
    zero = jnp.zeros_like(q[-1:])
    return pos, flat(vel, zero), flat(acc, zero), flat(jerk, zero)


def segment_end_jerks(q, dt, rest=None):
    """Jerk of each segment of the interpolant of `interpolate` at its end, the left limit at knots
    1..T-1: (T-1, dof). The jerk is discontinuous at knots, and `sample_segments`' samples (t = (k + j /
    steps) dt, j < steps) see only the right limits, so a cost on them misses where a moving segment
    brakes into a held knot: that spike set the final retime of most optimised MotionBenchMaker plans."""
    return _quintic_eval(_segment_coeffs(q, dt, rest)[2], dt)[3]


HELD_PRODUCTS = ("auto", "dot", "reduce")


def held_product() -> str:
    """How `held_derivatives` forms its product: "dot" (a matmul) or "reduce" (a broadcast
    multiply-add, R x T x dof = 409 x 32 x 7 per trajectory), from `JAXMOTION_HELD_PRODUCT` ("auto",
    the default: the dot on the CPU, where it is a fast GEMM and the reduce's gradient was several
    times slower in a quick timing here; the reduce elsewhere: in the H100's compiled plan the dot
    under vmap was a cuBLAS call between transposes each way, where the reduce can be one fusion whose
    transpose in the gradient fuses with the cost's derivative; not yet timed on a GPU,
    `JAXMOTION_HELD_PRODUCT=dot` is the A/B). Read at trace time."""
    v = os.environ.get("JAXMOTION_HELD_PRODUCT", "auto")
    if v not in HELD_PRODUCTS:
        raise ValueError(f"JAXMOTION_HELD_PRODUCT must be one of {HELD_PRODUCTS}, got {v!r}")
    if v == "auto":
        return "dot" if jax.default_backend() == "cpu" else "reduce"
    return v


# blocks of `held_derivatives`, in row order of its operator
HELD_BLOCKS = ("velocity", "acceleration", "jerk", "positions", "sample_accelerations", "sample_jerks", "end_jerks")
_BLOCK_POWERS = (1, 2, 3, 0, 2, 3, 3)  # each block scales with dt ** -power


@functools.lru_cache(maxsize=None)
def held_operator(T: int, steps: int):
    """The linear map behind `held_derivatives` for T knots and `steps` samples per segment: (M (R, T)
    float32, powers (R,) int, {block: slice of the R rows}). Every block is linear in the knots of a
    `held` trajectory (whose rest knots are fixed) and homogeneous in dt, so M is their value at dt = 1
    on the identity (each column one knot) and a row scales with dt ** -power. With steps = 0 the
    sample blocks are empty and "positions" is the knots themselves."""
    with jax.ensure_compile_time_eval():
        eye = jnp.eye(T, dtype=jnp.float32)
        rest = held_rest(T)
        vel, acc, jerk = stencil_derivatives(eye, 1.0)
        if steps > 0:
            pos, _, s_acc, s_jerk = sample_segments(eye, 1.0, steps, derivatives=True, rest=rest)
            end = segment_end_jerks(eye, 1.0, rest=rest)
        else:
            pos, s_acc, s_jerk, end = eye, eye[:0], eye[:0], eye[:0]
        blocks = [np.asarray(b, np.float32) for b in (vel, acc, jerk, pos, s_acc, s_jerk, end)]
    rows, start = {}, 0
    for name, b in zip(HELD_BLOCKS, blocks):
        rows[name] = slice(start, start + b.shape[0])
        start += b.shape[0]
    powers = np.concatenate([np.full(b.shape[0], p, np.int32) for b, p in zip(blocks, _BLOCK_POWERS)])
    M = np.concatenate(blocks)
    M.setflags(write=False)
    return M, powers, rows


def held_derivatives(q, dt, steps: int):
    """Derivatives and interpolant samples of a `held` trajectory q (T, dof) at dt (its first and last
    HOLD + 1 knots equal, so its rest knots are those of `held_rest`), as one matrix product: (R, dof)
    rows in the blocks of `HELD_BLOCKS` (`held_operator`'s slices): the stencil velocity,
    acceleration and jerk (T each); `sample_segments`' positions, accelerations and jerks ((T-1) steps
    + 1 each; with steps = 0 the knots and two empty blocks); `segment_end_jerks` (T-1; empty with
    steps = 0). Trajopt's cost needs all of them at every evaluation: one product (and its transpose in
    the gradient) in place of the stencils' and quintics' chains of shifted slices, which on an H100
    (as a dot) took a plan's trajopt iteration from 86 to 66 launches
    (bench/results/motion_gen_latency_pose_graph0_launches_pose.md).

    Returns (y (R, dof), rows {block: slice})."""
    M, powers, rows = held_operator(q.shape[0], steps)
    M = jnp.asarray(M, q.dtype)
    if held_product() == "dot":
        y = jnp.matmul(M, q, precision=jax.lax.Precision.HIGHEST)  # full float32, not TF32
    else:
        y = jnp.sum(M[:, :, None] * q[None, :, :], axis=1)
    inv = 1.0 / jnp.asarray(dt, q.dtype)
    scale = jnp.where(powers == 0, 1.0, jnp.where(powers == 1, inv, jnp.where(powers == 2, inv * inv, inv * inv * inv)))
    return y * scale[:, None].astype(q.dtype), rows


def _sample_quintic(q, v, a, dt, out_dt, n_out: int, span=(0, 0)):
    """The quintic Hermite through knots (q, v, a) at `dt`, sampled at `out_dt` from knot span[0] to
    knot T - 1 - span[1] (see `interpolate`)."""
    T = q.shape[0]
    t0, t1 = span[0] * dt, (T - 1 - span[1]) * dt
    t = jnp.minimum(t0 + jnp.arange(n_out, dtype=q.dtype) * out_dt, t1)
    seg = jnp.clip(jnp.floor(t / dt).astype(jnp.int32), 0, T - 2)
    tau = (t - seg * dt)[:, None]
    pos, vel, acc, jerk = _quintic_eval(
        _quintic_coeffs(q[seg], v[seg], a[seg], q[seg + 1], v[seg + 1], a[seg + 1], dt), tau)
    n_valid = jnp.minimum(jnp.ceil((t1 - t0) / out_dt - 1e-6).astype(jnp.int32) + 1, n_out)
    done = (jnp.arange(n_out) >= n_valid - 1)[:, None]
    vel, acc, jerk = (jnp.where(done, 0.0, x) for x in (vel, acc, jerk))
    return pos, vel, acc, jerk, n_valid


def interpolated_limit_ratio(q, dt, out_dt, n_out, vmax, amax, jmax):
    """Like `limit_ratio` but on the interpolated trajectory: velocity at the output samples and the
    knots, acceleration and jerk at their exact maxima on every segment (jerk is quadratic per segment:
    its ends and vertex; acceleration is cubic: its ends and the jerk's roots), so that a trajectory
    retimed by this ratio meets the acceleration and jerk limits between samples too."""
    kv, ka, coeffs = _segment_coeffs(q, dt)
    v = _sample_quintic(q, kv, ka, dt, out_dt, n_out)[1]
    _, _, c2, c3, c4, c5 = coeffs
    # jerk 6 c3 + 24 c4 t + 60 c5 t^2 on [0, dt]: ends and vertex
    safe = lambda x: jnp.where(jnp.abs(x) > 1e-30, x, 1e-30)  # noqa: E731
    tv = jnp.clip(-c4 / (5 * safe(c5)), 0.0, dt)
    jerk = lambda t: _quintic_eval(coeffs, t)[3]  # noqa: E731
    jm = jnp.maximum(jnp.maximum(jnp.abs(jerk(0.0)), jnp.abs(jerk(dt))), jnp.abs(jerk(tv)))
    # acceleration 2 c2 + 6 c3 t + 12 c4 t^2 + 20 c5 t^3: ends and the real roots of the jerk in [0, dt]
    acc = lambda t: _quintic_eval(coeffs, t)[2]  # noqa: E731
    A, Bq, C = 60 * c5, 24 * c4, 6 * c3
    disc = jnp.maximum(Bq * Bq - 4 * A * C, 0.0)
    sq = jnp.sqrt(disc)
    lin = jnp.abs(A) <= 1e-12 * (jnp.abs(Bq) + jnp.abs(C) + 1e-30)
    r1 = jnp.where(lin, -C / safe(Bq), (-Bq + sq) / (2 * safe(A)))
    r2 = jnp.where(lin, -C / safe(Bq), (-Bq - sq) / (2 * safe(A)))
    am = jnp.maximum(jnp.abs(acc(0.0)), jnp.abs(acc(dt)))
    for r in (r1, r2):
        am = jnp.maximum(am, jnp.abs(acc(jnp.clip(r, 0.0, dt))))
    rv = jnp.maximum(jnp.max(jnp.abs(v) / vmax), jnp.max(jnp.abs(kv) / vmax))
    ra = jnp.sqrt(jnp.max(am / amax))
    rj = jnp.cbrt(jnp.max(jm / jmax))
    return jnp.maximum(jnp.maximum(rv, ra), rj)
