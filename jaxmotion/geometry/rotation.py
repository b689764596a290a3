"""Quaternions (wxyz) and rigid transforms, NaN-safe under autodiff.

Poses are `[x, y, z, qw, qx, qy, qz]`. Rotation matrices act on column vectors (`R @ p`).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def quat_normalize(q):
    """q: (..., 4) wxyz -> unit quaternion; a zero quaternion becomes identity (no NaN).

    The squared norm is written out, not a sum over the last axis: on a GPU, XLA turns a length-4
    reduction over millions of rows into a reduction kernel of its own (see `matrix_to_quat`)."""
    n2 = (q[..., 0] * q[..., 0] + q[..., 1] * q[..., 1] + q[..., 2] * q[..., 2] + q[..., 3] * q[..., 3])[..., None]
    safe = n2 > 1e-20
    inv = jnp.where(safe, 1.0 / jnp.sqrt(jnp.where(safe, n2, 1.0)), 0.0)
    return jnp.where(safe, q * inv, jnp.asarray([1.0, 0.0, 0.0, 0.0], q.dtype))


def quat_to_matrix(q):
    """q: (..., 4) unit wxyz -> (..., 3, 3)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    row0 = jnp.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], axis=-1)
    row1 = jnp.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], axis=-1)
    row2 = jnp.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], axis=-1)
    return jnp.stack([row0, row1, row2], axis=-2)


def matrix_to_quat(R):
    """R: (..., 3, 3) rotation -> (..., 4) unit wxyz with w >= 0.

    Branch-free Shepperd selection: every branch is computed with a guarded sqrt so that neither
    the value nor the gradient of the unselected branches can be NaN. Written entry by entry with
    no reduction (no argmax over the four candidates, no sum for the norm): on a GPU, XLA turns a
    length-4 reduction over millions of rows into reduction kernels of their own with the
    intermediates in memory, while this is one elementwise fusion.
    """
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    t0 = 1 + m00 + m11 + m22
    t1 = 1 + m00 - m11 - m22
    t2 = 1 - m00 + m11 - m22
    t3 = 1 - m00 - m11 + m22

    def safe_half_sqrt(t):
        return 0.5 * jnp.sqrt(jnp.maximum(t, 1e-12))

    s0, s1, s2, s3 = safe_half_sqrt(t0), safe_half_sqrt(t1), safe_half_sqrt(t2), safe_half_sqrt(t3)
    d21, d02, d10 = m21 - m12, m02 - m20, m10 - m01
    a01, a02, a12 = m01 + m10, m02 + m20, m12 + m21
    cand = ((s0, d21 / (4 * s0), d02 / (4 * s0), d10 / (4 * s0)),
            (d21 / (4 * s1), s1, a01 / (4 * s1), a02 / (4 * s1)),
            (d02 / (4 * s2), a01 / (4 * s2), s2, a12 / (4 * s2)),
            (d10 / (4 * s3), a02 / (4 * s3), a12 / (4 * s3), s3))
    # the largest t (the first on ties, as argmax)
    b0 = (t0 >= t1) & (t0 >= t2) & (t0 >= t3)
    b1 = ~b0 & (t1 >= t2) & (t1 >= t3)
    b2 = ~b0 & ~b1 & (t2 >= t3)
    q = [jnp.where(b0, c0, jnp.where(b1, c1, jnp.where(b2, c2, c3))) for c0, c1, c2, c3 in zip(*cand)]
    flip = q[0] < 0
    return quat_normalize(jnp.stack([jnp.where(flip, -c, c) for c in q], axis=-1))


def quat_multiply(a, b):
    """Hamilton product a * b, (..., 4) wxyz."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conjugate(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_rotate(q, v):
    """Rotate v (..., 3) by unit quaternion q (..., 4) wxyz."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_angle_between(a, b):
    """Geodesic angle (rad) between unit quaternions, (..., 4) -> (...), NaN-free gradient."""
    d = jnp.abs(jnp.sum(a * b, axis=-1))
    d = jnp.clip(d, 0.0, 1.0 - 1e-7)
    return 2.0 * jnp.arccos(d)


def pose_to_matrix(pose):
    """pose (..., 7) [xyz, wxyz] -> (..., 4, 4)."""
    R = quat_to_matrix(quat_normalize(pose[..., 3:7]))
    top = jnp.concatenate([R, pose[..., :3, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=pose.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def pose_from_rotation_translation(R, p):
    """(..., 3, 3), (..., 3) -> pose (..., 7)."""
    return jnp.concatenate([p, matrix_to_quat(R)], axis=-1)


def pose_multiply(a, b):
    """Compose poses a * b, (..., 7)."""
    qa = a[..., 3:7]
    return jnp.concatenate([a[..., :3] + quat_rotate(qa, b[..., :3]), quat_multiply(qa, b[..., 3:7])], -1)


def pose_inverse(a):
    qi = quat_conjugate(a[..., 3:7])
    return jnp.concatenate([-quat_rotate(qi, a[..., :3]), qi], -1)


def transform_points(pose, p):
    """Apply pose (..., 7) to points (..., 3)."""
    return pose[..., :3] + quat_rotate(pose[..., 3:7], p)


# ---- numpy helpers for loaders (host side, float64) ----

def np_rpy_to_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def np_quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def np_matrix_to_quat(R) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q
