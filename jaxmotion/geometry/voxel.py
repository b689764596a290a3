"""Voxel signed-distance fields (ESDF grids): trilinear lookup with its analytic gradient, and grids
built from occupancy (scipy's exact Euclidean distance transform).

A grid of shape (nx, ny, nz) samples a signed distance (m, negative inside) on the lattice that
spans a box of half extents (hx, hy, hz) centred on the local origin, corners included: sample
(i, j, k) sits at (-hx + i 2hx / (nx - 1), ...). Inside the box the field is the trilinear
interpolant of the samples; outside it is the interpolant at the closest point of the box plus
the distance to the box. That is continuous, keeps the sign, and is exact far from the box only
as an upper bound, so grids are built with a padding around their obstacle that is wider than
the largest distance a cost looks at (sphere radius + activation distance).

The lookup is in the component form of `jaxmotion.geometry.sdf` (x, y, z as separate arrays of
shape (..., N), one column per grid) plus gathers from the (N, nx, ny, nz) sample array, so a
world's grids are looked up together, for any batch of points, without a vmap.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxmotion.geometry.sdf import _safe_inv, _safe_sqrt


def _axis(p, h, n: int):
    """Cell index (int32), fraction in the cell, d(grid coordinate)/dp, inside-the-box flag and the
    offset from the box along one axis. p (..., N), h (N,); n samples along the axis."""
    hs = jnp.where(h > 0, h, 1.0)  # padded slots have h = 0: no division by zero
    scale = (n - 1) / (2.0 * hs)
    u = (p + h) * scale
    uc = jnp.clip(u, 0.0, n - 1.0)
    i0 = jnp.clip(jnp.floor(uc), 0, n - 2)
    return i0.astype(jnp.int32), uc - i0, scale, (u >= 0) & (u <= n - 1.0), p - jnp.clip(p, -h, h)


def voxel_sdf_and_grad(px, py, pz, hx, hy, hz, grid):
    """Signed distance and its gradient from local points to voxel grids.

    Args:
        px, py, pz: (..., N) local coordinates, column n in grid n's frame (centred on its box).
        hx, hy, hz: (N,) half extents of each grid's box.
        grid: (N, nx, ny, nz) signed-distance samples, each of nx, ny, nz >= 2.
    Returns:
        (d, gx, gy, gz), each (..., N): distance and its gradient (the interpolant's, plus the unit
        offset from the box outside it; about unit length for a true distance field).
    """
    N, nx, ny, nz = grid.shape
    flat = grid.reshape(N, nx * ny * nz)
    ix, fx, sx, inx, ox = _axis(px, hx, nx)
    iy, fy, sy, iny, oy = _axis(py, hy, ny)
    iz, fz, sz, inz, oz = _axis(pz, hz, nz)
    slot = jnp.arange(N, dtype=jnp.int32)
    base = (ix * ny + iy) * nz + iz

    def c(a, b, e):
        return flat[slot, base + (a * ny + b) * nz + e]

    c000, c001, c010, c011 = c(0, 0, 0), c(0, 0, 1), c(0, 1, 0), c(0, 1, 1)
    c100, c101, c110, c111 = c(1, 0, 0), c(1, 0, 1), c(1, 1, 0), c(1, 1, 1)
    # interpolate along x, then y, then z
    c00, c01 = c000 + fx * (c100 - c000), c001 + fx * (c101 - c001)
    c10, c11 = c010 + fx * (c110 - c010), c011 + fx * (c111 - c011)
    c0, c1 = c00 + fy * (c10 - c00), c01 + fy * (c11 - c01)
    value = c0 + fz * (c1 - c0)
    dfz = c1 - c0
    dfy = (c10 - c00) * (1.0 - fz) + (c11 - c01) * fz
    dfx = (((c100 - c000) * (1.0 - fy) + (c110 - c010) * fy) * (1.0 - fz)
           + ((c101 - c001) * (1.0 - fy) + (c111 - c011) * fy) * fz)
    out = _safe_sqrt(ox * ox + oy * oy + oz * oz)
    inv = _safe_inv(out)
    # a clamped axis contributes through the box offset only
    gx = jnp.where(inx, dfx * sx, 0.0) + ox * inv
    gy = jnp.where(iny, dfy * sy, 0.0) + oy * inv
    gz = jnp.where(inz, dfz * sz, 0.0) + oz * inv
    return value + out, gx, gy, gz


def voxel_sdf(px, py, pz, hx, hy, hz, grid):
    """The distance of `voxel_sdf_and_grad` alone ((..., N)); differentiable by autodiff too."""
    return voxel_sdf_and_grad(px, py, pz, hx, hy, hz, grid)[0]


def voxel_distance(points, half_extents, grid):
    """points (..., 3) in the local frame of one grid -> (...) signed distance.

    half_extents (3,), grid (nx, ny, nz): the single-grid convenience form of `voxel_sdf`."""
    points = jnp.asarray(points)
    h = jnp.asarray(half_extents, points.dtype)
    d = voxel_sdf(points[..., 0:1], points[..., 1:2], points[..., 2:3], h[0:1], h[1:2], h[2:3],
                  jnp.asarray(grid, points.dtype)[None])
    return d[..., 0]


def grid_points(half_extents, shape, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The lattice of a grid: (nx, ny, nz, 3) sample positions (numpy, float64)."""
    h = np.asarray(half_extents, np.float64)
    axes = [np.linspace(-h[a], h[a], int(shape[a])) + float(center[a]) for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def voxel_grid_from_occupancy(occupancy, voxel_size: float, origin=(0.0, 0.0, 0.0)) -> dict:
    """An ESDF from an occupancy grid, as a World `voxel` entry.

    Each voxel is a cube of side `voxel_size`; voxel (i, j, k) is centred at origin + (i, j, k) *
    voxel_size. The distance at a voxel centre is the exact Euclidean distance (scipy's
    `distance_transform_edt`) to the nearest centre of the other kind, less half a voxel, so the
    zero level sits halfway between occupied and free centres; negative in occupied voxels.

    Args:
        occupancy: (nx, ny, nz) bool (True = occupied), each side >= 2.
        voxel_size: side of a voxel (m), > 0.
        origin: centre of voxel (0, 0, 0) in the frame the entry's pose places (m).
    Returns:
        `{"pose", "dims", "sdf"}` for `World.from_obstacles({"voxel": {name: entry}})`.
    """
    from scipy.ndimage import distance_transform_edt

    occ = np.asarray(occupancy, dtype=bool)
    if occ.ndim != 3 or min(occ.shape) < 2:
        raise ValueError(f"occupancy must be a 3-D bool array with every side >= 2, got shape {occ.shape}")
    size = float(voxel_size)
    if not np.isfinite(size) or size <= 0:
        raise ValueError(f"voxel_size must be a positive number of metres, got {voxel_size!r}")
    origin = np.asarray(origin, np.float64).reshape(3)
    big = float(np.linalg.norm(occ.shape)) * size  # no occupied (or no free) voxel at all
    d_out = distance_transform_edt(~occ) * size if occ.any() else np.full(occ.shape, big)
    d_in = distance_transform_edt(occ) * size if (~occ).any() else np.full(occ.shape, big)
    sdf = np.where(occ, -(d_in - 0.5 * size), d_out - 0.5 * size)
    dims = (np.asarray(occ.shape) - 1) * size
    centre = origin + 0.5 * dims
    return {"pose": [*centre.tolist(), 1.0, 0.0, 0.0, 0.0], "dims": dims.tolist(), "sdf": sdf}


def voxel_grid_from_points(points, voxel_size: float, padding: float = 0.15, max_voxels: int = 256 ** 3) -> dict:
    """An ESDF from a point cloud (a depth camera's, in the frame the entry's pose places), as a World
    `voxel` entry: the voxels that hold a point are occupied, the grid spans the points' bounding
    box grown by `padding`, and `voxel_grid_from_occupancy` gives the distances.

    A cloud samples surfaces, so the occupied set is a shell about one voxel thick: distances are
    to that shell (positive on both sides of a wall the camera sees from one side), which is what a
    collision cost needs; pick `voxel_size` below the thinnest gap the robot must pass through.

    Args:
        points: (P, 3) finite points (m), P >= 1.
        voxel_size: side of a voxel (m), > 0.
        padding: free margin around the points (m), >= 0: wider than the largest sphere radius plus
            activation distance a cost uses (outside the grid the distance is extrapolated).
        max_voxels: refuse grids larger than this (a too-small voxel_size would exhaust memory).
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points must have shape (P >= 1, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points must be finite (drop a depth image's invalid pixels first)")
    size, pad = float(voxel_size), float(padding)
    if not np.isfinite(size) or size <= 0:
        raise ValueError(f"voxel_size must be a positive number of metres, got {voxel_size!r}")
    if not np.isfinite(pad) or pad < 0:
        raise ValueError(f"padding must be a finite number of metres >= 0, got {padding!r}")
    lo = pts.min(axis=0) - pad
    shape = np.maximum(np.ceil((pts.max(axis=0) + pad - lo) / size).astype(np.int64) + 1, 2)
    if int(np.prod(shape)) > max_voxels:
        raise ValueError(f"a {tuple(shape.tolist())} grid at voxel_size {size} m exceeds max_voxels={max_voxels}; "
                         f"use larger voxels or crop the cloud")
    occ = np.zeros(tuple(shape.tolist()), bool)
    idx = np.clip(np.rint((pts - lo) / size).astype(np.int64), 0, shape - 1)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return voxel_grid_from_occupancy(occ, size, origin=lo)


__all__ = ["voxel_sdf", "voxel_sdf_and_grad", "voxel_distance", "grid_points", "voxel_grid_from_occupancy",
           "voxel_grid_from_points"]
