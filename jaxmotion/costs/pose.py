"""Pose and joint-space costs: log-cosh attraction, errors, and bound (limit) penalties."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxmotion.geometry.rotation import quat_conjugate, quat_multiply, quat_normalize


def log_cosh(x):
    """log(cosh(x)) without overflow: |x| + log1p(exp(-2|x|)) - log 2. Quadratic near 0, linear far."""
    a = jnp.abs(x)
    return a + jnp.log1p(jnp.exp(-2.0 * a)) - jnp.log(2.0)


def rotation_error_vector(q, q_goal):
    """Rotation error as 2 * vec(q_goal^-1 q) with the short-way sign; (..., 4) -> (..., 3).

    Equals axis * 2 sin(theta/2): smooth everywhere, ~ axis * theta for small errors.
    """
    d = quat_multiply(quat_conjugate(q_goal), q)
    sign = jnp.where(d[..., :1] < 0, -1.0, 1.0)
    return 2.0 * sign * d[..., 1:]


def pose_errors(pose, goal):
    """Position error (m) and geodesic rotation error (rad): (..., 7), (..., 7) -> (...), (...)."""
    dp = pose[..., :3] - goal[..., :3]
    pos = jnp.sqrt(jnp.sum(dp * dp, axis=-1) + 1e-30)
    d = quat_multiply(quat_conjugate(quat_normalize(goal[..., 3:7])), quat_normalize(pose[..., 3:7]))
    # atan2 of (|v|, |w|) keeps float32 resolution at small angles (arccos of ~1 loses it below ~3e-4 rad)
    rot = 2.0 * jnp.arctan2(jnp.sqrt(jnp.sum(d[..., 1:] ** 2, axis=-1) + 1e-30), jnp.abs(d[..., 0]))
    return pos, rot


def pose_cost(pose, goal, position_weight, rotation_weight, position_scale=100.0, rotation_scale=10.0):
    """The seed's log-cosh pose attraction: sum of log-cosh of scaled position / rotation errors.

    pose, goal: (..., 7). Scales set where the cost turns from quadratic (precise convergence near
    the goal) to linear (bounded gradients far away). Returns (...).
    """
    dp = (pose[..., :3] - goal[..., :3]) * position_scale
    dr = rotation_error_vector(pose[..., 3:7], quat_normalize(goal[..., 3:7])) * rotation_scale
    return (position_weight * jnp.sum(log_cosh(dp), -1) / position_scale ** 2
            + rotation_weight * jnp.sum(log_cosh(dr), -1) / rotation_scale ** 2)


def bound_cost(x, lower, upper, activation=0.0):
    """Squared violation of [lower + a, upper - a] (activation a shrinks the box), summed over the last axis."""
    lo = lower + activation
    hi = upper - activation
    below = jnp.maximum(lo - x, 0.0)
    above = jnp.maximum(x - hi, 0.0)
    return jnp.sum(below * below + above * above, axis=-1)


def cspace_distance(q, q_ref, weight=1.0):
    """Weighted squared joint-space distance, (..., dof) -> (...)."""
    d = (q - q_ref) * weight
    return jnp.sum(d * d, axis=-1)


def pose_cost_rt(R, t, goal_R, goal_t, position_weight, rotation_weight, position_scale=100.0):
    """Pose cost on rotation matrices (no quaternion in the gradient path), (..., 3, 3), (..., 3).

    Position: the seed's log-cosh per component (quadratic within ~1 / position_scale m, linear
    beyond). Rotation: 3 - trace(R_goal^T R) = 2 (1 - cos theta), quadratic near the goal and
    monotone in the angle up to pi (a sin-based error vector would vanish again at pi).
    """
    dp = (t - goal_t) * position_scale
    pos = jnp.sum(log_cosh(dp), -1) / position_scale ** 2
    rot = 3.0 - jnp.sum(R * goal_R, axis=(-2, -1))
    return position_weight * pos + rotation_weight * rot


def relative_rotation(R, goal_R):
    """goal_R^T R (..., 3, 3), at full float32 precision (the small-angle errors live in its last bits)."""
    return jnp.einsum("...ji,...jk->...ik", goal_R, R, precision=jax.lax.Precision.HIGHEST)


def pose_errors_rt(R, t, goal_R, goal_t):
    """Position error (m) and geodesic angle (rad) from rotation matrices, (...)."""
    dp = t - goal_t
    pos = jnp.sqrt(jnp.sum(dp * dp, axis=-1) + 1e-30)
    # angle = atan2(sin, cos) of R_rel = goal_R^T R: exact at small angles in float32, unlike arccos
    Rr = relative_rotation(R, goal_R)
    c = 0.5 * (Rr[..., 0, 0] + Rr[..., 1, 1] + Rr[..., 2, 2] - 1.0)
    s = 0.5 * jnp.sqrt((Rr[..., 2, 1] - Rr[..., 1, 2]) ** 2 + (Rr[..., 0, 2] - Rr[..., 2, 0]) ** 2
                       + (Rr[..., 1, 0] - Rr[..., 0, 1]) ** 2 + 1e-30)
    return pos, jnp.arctan2(s, c)
