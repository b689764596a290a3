"""Mesh -> signed distance: exact point-to-triangle distances with the generalised winding number for
the sign, and the voxel grid (ESDF) of a mesh that World `mesh` obstacles are stored as.

The distance is the minimum over triangles of the exact point-triangle distance (the closest point
is inside the triangle's face, or on one of its edges). The sign comes from the generalised
winding number (Jacobson et al. 2013: the sum of the triangles' solid angles over 4 pi), inside
where it is above one half; for a closed mesh that is the exact inside test whichever way its faces
are wound, and for a mesh with small holes it still degrades gracefully. Everything is jnp and
jitted, the points in chunks, so a 32^3 grid of a few-thousand-triangle mesh takes seconds on a CPU.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion.geometry.voxel import grid_points

DEFAULT_RESOLUTION = 32
DEFAULT_PADDING = 0.15  # m: wider than the largest sphere radius + activation distance a cost uses


def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


def _segment_sq(p, a, b):
    """Squared distance from points p (P, 1, 3) to segments a-b (F, 3)."""
    ab = b - a
    t = jnp.clip(_dot(p - a, ab) / jnp.maximum(_dot(ab, ab), 1e-30), 0.0, 1.0)
    d = p - a - t[..., None] * ab
    return _dot(d, d)


def _chunk_sdf(p, a, b, c):
    """Signed distance (P,) and winding number (P,) of points p (P, 3) to triangles a, b, c (F, 3)."""
    p = p[:, None, :]
    n = jnp.cross(b - a, c - a)
    nn = _dot(n, n)
    # the projection onto the plane is inside the triangle when it is on the inner side of all edges
    inside = ((_dot(jnp.cross(b - a, p - a), n) >= 0) & (_dot(jnp.cross(c - b, p - b), n) >= 0)
              & (_dot(jnp.cross(a - c, p - c), n) >= 0) & (nn > 1e-30))
    plane = _dot(p - a, n) ** 2 / jnp.maximum(nn, 1e-30)
    edges = jnp.minimum(jnp.minimum(_segment_sq(p, a, b), _segment_sq(p, b, c)), _segment_sq(p, c, a))
    dist = jnp.sqrt(jnp.min(jnp.where(inside, plane, edges), axis=-1))
    # solid angle of each triangle seen from p (Van Oosterom & Strackee)
    u, v, w = a - p, b - p, c - p
    lu, lv, lw = jnp.sqrt(_dot(u, u)), jnp.sqrt(_dot(v, v)), jnp.sqrt(_dot(w, w))
    num = _dot(u, jnp.cross(v, w))
    den = lu * lv * lw + _dot(u, v) * lw + _dot(u, w) * lv + _dot(v, w) * lu
    winding = jnp.sum(2.0 * jnp.arctan2(num, den), axis=-1) / (4.0 * jnp.pi)
    return jnp.where(jnp.abs(winding) > 0.5, -dist, dist), winding


@functools.partial(jax.jit, static_argnames=("chunk",))
def _mesh_sdf(points, tri, chunk: int):
    P = points.shape[0]
    pad = (-P) % chunk
    pts = jnp.concatenate([points, jnp.broadcast_to(points[:1], (pad, 3))]) if pad else points
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    d, wn = jax.lax.map(lambda q: _chunk_sdf(q, a, b, c), pts.reshape(-1, chunk, 3))
    return d.reshape(-1)[:P], wn.reshape(-1)[:P]


CHUNK = 512  # query points per step of the exact distance (memory: CHUNK x F)


def _check_mesh(vertices, faces):
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise ValueError(f"mesh vertices must have shape (V >= 3, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("mesh vertices must be finite")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"mesh faces must be a non-empty (F, 3) integer array, got {f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"mesh faces index vertices outside [0, {len(v)}): min {f.min()}, max {f.max()}")
    return v, f.astype(np.int64)


def mesh_signed_distance(vertices, faces, points, chunk: int = CHUNK, return_winding: bool = False):
    """Exact signed distance from points to a triangle mesh (negative inside).

    Args:
        vertices: (V, 3) mesh vertices; faces: (F, 3) vertex indices per triangle.
        points: (..., 3) query points in the mesh's frame.
        chunk: points per step (memory: chunk x F per intermediate).
        return_winding: also return the generalised winding number (~1 inside a closed mesh, ~0
            outside; a value near 1/2 flags a point at a hole).
    Returns:
        (...) distances (float32, or float64 with jax x64), and the winding numbers if asked.
    """
    v, f = _check_mesh(vertices, faces)
    return _signed_distance(v, f, points, chunk, return_winding)


def _signed_distance(v, f, points, chunk, return_winding):
    """`mesh_signed_distance` on a mesh `_check_mesh` has already passed."""
    pts = np.asarray(points, np.float64)
    if pts.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {pts.shape}")
    flat = pts.reshape(-1, 3)
    if flat.shape[0] == 0:
        empty = np.zeros(pts.shape[:-1])
        return (empty, empty) if return_winding else empty
    d, wn = _mesh_sdf(jnp.asarray(flat), jnp.asarray(v[f]), int(chunk))
    d, wn = np.asarray(d).reshape(pts.shape[:-1]), np.asarray(wn).reshape(pts.shape[:-1])
    return (d, wn) if return_winding else d


def voxel_grid_from_mesh(vertices, faces, resolution: int = DEFAULT_RESOLUTION,
                         padding: float = DEFAULT_PADDING) -> dict:
    """The ESDF grid of a mesh, as the fields of a World `voxel` slot, in the mesh's frame.

    The grid box is the mesh's bounding box grown by `padding` on every side, sampled at
    `resolution` points per axis (corners included); each sample is the exact signed distance.

    Returns:
        `{"center": (3,) box centre in the mesh frame, "dims": (3,) full box extents, "sdf":
        (resolution,) * 3 float64 samples}`.
    """
    v, f = _check_mesh(vertices, faces)
    res = int(resolution)
    if res < 2:
        raise ValueError(f"resolution must be >= 2 samples per axis, got {resolution!r}")
    pad = float(padding)
    if not np.isfinite(pad) or pad < 0:
        raise ValueError(f"padding must be a finite number of metres >= 0, got {padding!r}")
    lo, hi = v.min(axis=0) - pad, v.max(axis=0) + pad
    centre, half = 0.5 * (lo + hi), np.maximum(0.5 * (hi - lo), 1e-6)
    sdf = _signed_distance(v, f, grid_points(half, (res,) * 3, centre), CHUNK, False)
    return {"center": centre, "dims": 2.0 * half, "sdf": np.asarray(sdf, np.float64)}


__all__ = ["mesh_signed_distance", "voxel_grid_from_mesh", "DEFAULT_RESOLUTION", "DEFAULT_PADDING"]
