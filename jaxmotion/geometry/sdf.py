"""Exact signed distances to primitives, with NaN-free analytic gradients.

Every primitive sits at the origin of its local frame: boxes are axis-aligned with half extents
(hx, hy, hz), cylinders and capsules have their axis along local z. Distances are negative inside.

The core functions are written in *component form*: they take the x, y, z coordinates of local
points as separate arrays (any broadcastable shapes) and use only elementwise `jnp` arithmetic
(+ - * /, sqrt, abs, minimum, maximum, where and comparisons): no vmap, lax control flow,
indexing or reductions. The same function bodies therefore run in plain XLA and inside a
Pallas-Triton kernel on loaded (BLOCK,) vectors.

`*_sdf_and_grad` return the distance and the outward unit direction (the gradient of the
distance; away from the closest surface point outside, towards the nearest face inside). The
direction is unit length everywhere, with consistent tie-breaks where the true gradient is not
unique: a negative zero counts as positive (+x rather than -x), ties between faces prefer x over
y over z (box) and the side wall over the caps (cylinder), and on the axis of a cylinder, on the
segment of a capsule or at the centre of a sphere the direction is +x. `jax.grad` of every
`*_sdf` value is finite everywhere too (every sqrt and divide is guarded with `jnp.where`); it
equals the analytic direction wherever the distance is differentiable.
"""

from __future__ import annotations

import jax.numpy as jnp

# ---- guarded elementwise helpers (kernel-safe) ----


def _safe_sqrt(s):
    """sqrt(s) for s >= 0 with value 0 and gradient 0 at s == 0 (never inf * 0)."""
    pos = s > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def _safe_inv(n):
    """1 / n where n > 0, else 0."""
    pos = n > 0.0
    return jnp.where(pos, 1.0 / jnp.where(pos, n, 1.0), 0.0)


def _sign(x):
    """+1 for x >= 0 (incl. -0.0), -1 otherwise: a sign that is never 0."""
    return jnp.where(x >= 0.0, 1.0, -1.0)


# ---- box: half extents (hx, hy, hz) ----


def box_sdf(px, py, pz, hx, hy, hz):
    """Signed distance from local points to an axis-aligned box with half extents (hx, hy, hz)."""
    qx, qy, qz = jnp.abs(px) - hx, jnp.abs(py) - hy, jnp.abs(pz) - hz
    ox, oy, oz = jnp.maximum(qx, 0.0), jnp.maximum(qy, 0.0), jnp.maximum(qz, 0.0)
    outside = _safe_sqrt(ox * ox + oy * oy + oz * oz)
    inside = jnp.minimum(jnp.maximum(qx, jnp.maximum(qy, qz)), 0.0)
    return outside + inside


def box_sdf_and_grad(px, py, pz, hx, hy, hz):
    """Box distance and outward unit direction: returns (d, gx, gy, gz)."""
    qx, qy, qz = jnp.abs(px) - hx, jnp.abs(py) - hy, jnp.abs(pz) - hz
    ox, oy, oz = jnp.maximum(qx, 0.0), jnp.maximum(qy, 0.0), jnp.maximum(qz, 0.0)
    s = ox * ox + oy * oy + oz * oz
    outside = _safe_sqrt(s)
    m = jnp.maximum(qx, jnp.maximum(qy, qz))
    d = outside + jnp.minimum(m, 0.0)
    # outside (s > 0): direction from the closest surface point; inside or on the surface: the
    # normal of the nearest face (ties: x, then y, then z)
    is_out = s > 0.0
    inv = _safe_inv(outside)
    pick_x = (qx >= qy) & (qx >= qz)
    pick_y = (~pick_x) & (qy >= qz)
    pick_z = (~pick_x) & (~pick_y)
    gx = jnp.where(is_out, ox * inv, jnp.where(pick_x, 1.0, 0.0)) * _sign(px)
    gy = jnp.where(is_out, oy * inv, jnp.where(pick_y, 1.0, 0.0)) * _sign(py)
    gz = jnp.where(is_out, oz * inv, jnp.where(pick_z, 1.0, 0.0)) * _sign(pz)
    return d, gx, gy, gz


# ---- cylinder: radius, half height, axis = local z ----


def cylinder_sdf(px, py, pz, radius, half_height):
    """Exact signed distance to a solid cylinder (axis local z, caps at z = +-half_height).

    Exact at the rim: outside both the side wall and a cap, the distance is to the rim circle,
    sqrt((rho - r)^2 + (|z| - h)^2), not a box approximation.
    """
    rho = _safe_sqrt(px * px + py * py)
    qr, qz = rho - radius, jnp.abs(pz) - half_height
    o_r, o_z = jnp.maximum(qr, 0.0), jnp.maximum(qz, 0.0)
    return _safe_sqrt(o_r * o_r + o_z * o_z) + jnp.minimum(jnp.maximum(qr, qz), 0.0)


def cylinder_sdf_and_grad(px, py, pz, radius, half_height):
    """Cylinder distance and outward unit direction: returns (d, gx, gy, gz)."""
    rho2 = px * px + py * py
    rho = _safe_sqrt(rho2)
    qr, qz = rho - radius, jnp.abs(pz) - half_height
    o_r, o_z = jnp.maximum(qr, 0.0), jnp.maximum(qz, 0.0)
    s = o_r * o_r + o_z * o_z
    outside = _safe_sqrt(s)
    d = outside + jnp.minimum(jnp.maximum(qr, qz), 0.0)
    # radial unit vector; +x on the axis
    inv_rho = _safe_inv(rho)
    on_axis = rho2 <= 0.0
    ux = jnp.where(on_axis, 1.0, px * inv_rho)
    uy = jnp.where(on_axis, 0.0, py * inv_rho)
    is_out = s > 0.0
    inv = _safe_inv(outside)
    side = qr >= qz  # nearest surface from inside: side wall (ties) or a cap
    wr = jnp.where(is_out, o_r * inv, jnp.where(side, 1.0, 0.0))
    wz = jnp.where(is_out, o_z * inv, jnp.where(side, 0.0, 1.0))
    return d, wr * ux, wr * uy, wz * _sign(pz)


# ---- capsule: radius, half length of the segment along local z ----


def capsule_sdf(px, py, pz, radius, half_length):
    """Signed distance to a capsule: points within `radius` of the segment z in [-L, L], L = half_length."""
    dz = pz - jnp.minimum(jnp.maximum(pz, -half_length), half_length)
    return _safe_sqrt(px * px + py * py + dz * dz) - radius


def capsule_sdf_and_grad(px, py, pz, radius, half_length):
    """Capsule distance and outward unit direction: returns (d, gx, gy, gz)."""
    dz = pz - jnp.minimum(jnp.maximum(pz, -half_length), half_length)
    n2 = px * px + py * py + dz * dz
    n = _safe_sqrt(n2)
    inv = _safe_inv(n)
    on_seg = n2 <= 0.0  # on the segment: any direction normal to z; use +x
    gx = jnp.where(on_seg, 1.0, px * inv)
    gy = jnp.where(on_seg, 0.0, py * inv)
    gz = jnp.where(on_seg, 0.0, dz * inv)
    return n - radius, gx, gy, gz


# ---- sphere: radius, centre at the origin ----


def sphere_sdf(px, py, pz, radius):
    """Signed distance to a sphere of `radius` centred at the origin."""
    return _safe_sqrt(px * px + py * py + pz * pz) - radius


def sphere_sdf_and_grad(px, py, pz, radius):
    """Sphere distance and outward unit direction (+x at the centre): returns (d, gx, gy, gz)."""
    n2 = px * px + py * py + pz * pz
    n = _safe_sqrt(n2)
    inv = _safe_inv(n)
    at_centre = n2 <= 0.0
    gx = jnp.where(at_centre, 1.0, px * inv)
    gy = jnp.where(at_centre, 0.0, py * inv)
    gz = jnp.where(at_centre, 0.0, pz * inv)
    return n - radius, gx, gy, gz


# ---- vector-form conveniences: points (..., 3) in the local frame ----


def _split(points):
    return points[..., 0], points[..., 1], points[..., 2]


def _stack_grad(out):
    d, gx, gy, gz = out
    return d, jnp.stack([gx, gy, gz], axis=-1)


def box_distance(points, half_extents):
    """points (..., 3) local, half_extents (..., 3) -> signed distance (...)."""
    return box_sdf(*_split(points), *_split(half_extents))


def box_distance_and_direction(points, half_extents):
    """-> (distance (...), outward unit direction (..., 3)), both in the box frame."""
    return _stack_grad(box_sdf_and_grad(*_split(points), *_split(half_extents)))


def cylinder_distance(points, radius, height):
    """points (..., 3) local, radius (...), FULL height (...) along local z -> signed distance (...)."""
    return cylinder_sdf(*_split(points), radius, 0.5 * height)


def cylinder_distance_and_direction(points, radius, height):
    return _stack_grad(cylinder_sdf_and_grad(*_split(points), radius, 0.5 * height))


def capsule_distance(points, radius, length):
    """points (..., 3) local, radius (...), segment `length` (...) along local z -> signed distance (...)."""
    return capsule_sdf(*_split(points), radius, 0.5 * length)


def capsule_distance_and_direction(points, radius, length):
    return _stack_grad(capsule_sdf_and_grad(*_split(points), radius, 0.5 * length))


def sphere_distance(points, radius):
    """points (..., 3) relative to the centre, radius (...) -> signed distance (...)."""
    return sphere_sdf(*_split(points), radius)


def sphere_distance_and_direction(points, radius):
    return _stack_grad(sphere_sdf_and_grad(*_split(points), radius))


def safe_norm(v, axis=-1):
    """Euclidean norm with a zero (not NaN) gradient at v == 0."""
    return _safe_sqrt(jnp.sum(v * v, axis=axis))
