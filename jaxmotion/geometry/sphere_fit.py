"""Approximate a mesh by a few spheres that cover its surface (host-side, numpy + trimesh).

The method follows the seed's sphere-fitting appendix (cuRobo's `VOXEL_VOLUME_SAMPLE_SURFACE`):
candidate spheres come from the voxels of a filled voxelisation (radius = distance to the surface)
and from surface samples pushed inwards by a depth (these reach parts too thin for a voxel). Where
cuRobo then keeps the candidates farthest from the centroid, we choose them to cover the surface with
little volume outside the mesh:

1. greedy set cover of dense surface samples, where a candidate covers the samples within its radius
   plus a slack; when every sample is covered the slack is halved, so all `n_spheres` are used. A
   few slacks give a few starts;
2. a fit's radii are the candidates' enlarged just enough that the required fraction of samples lies
   in some sphere, then shrunk back where other spheres already cover; its score is the volume of
   the sphere union outside the mesh (Monte Carlo);
3. the best starts are refined by coordinate descent on the centres (move one sphere to a nearby
   candidate or by a small step while the score drops); the best refined fit wins.

Coverage and over-volume of the result are measured on fresh samples (`sphere_fit_quality`).
Everything is seeded, so a fit is reproducible. Units are those of the mesh (metres for robots).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import ConvexHull, cKDTree

# slack of the greedy cover, as fractions of the largest inscribed radius (tried in turn)
_SLACKS = (0.05, 0.1, 0.2, 0.35, 0.55)
_SEARCH_POINTS = 1500  # Monte Carlo points per sphere when scoring fits during the search
_NEIGHBOURS = 12  # nearby candidate centres tried per sphere and sweep of the local search
_SWEEPS = 4
_MAX_SHELL_SAMPLES = 400_000  # surface samples that decide points in surface voxels (open meshes)


@dataclasses.dataclass(frozen=True)
class SphereFit:
    """Spheres approximating a mesh.

    Attributes:
        centers: (n, 3) sphere centres, in the mesh frame.
        radii: (n,) radii.
        coverage: fraction of dense surface samples (independent of those used to fit) that lie within
            `tolerance` of some sphere.
        over_volume: volume of the union of spheres outside the mesh, divided by the mesh volume.
    """

    centers: np.ndarray
    radii: np.ndarray
    coverage: float
    over_volume: float

    @property
    def spheres(self) -> np.ndarray:
        """(n, 4) rows (x, y, z, r)."""
        return np.concatenate([self.centers, self.radii[:, None]], axis=1)


def fit_spheres(
    mesh: trimesh.Trimesh,
    n_spheres: int,
    *,
    coverage_target: float = 0.999,
    n_surface_samples: int = 4000,
    voxel_resolution: int = 48,
    max_candidates: int = 2000,
    tolerance: float = 1e-3,
    n_quality_samples: int = 20000,
    n_starts: int = 2,
    seed: int = 0,
) -> SphereFit:
    """Fit `n_spheres` spheres to `mesh` so that they cover its surface.

    Args:
        mesh: the geometry; need not be watertight (see `_Solid` for how "inside" is then decided).
        n_spheres: number of spheres (>= 1). Fewer come back only if the candidate pool is smaller.
        coverage_target: fraction of the fit's surface samples that must end up inside a sphere; the
            rest (slivers, logos, stray triangles) is allowed to stick out rather than inflate a sphere.
        n_surface_samples: surface samples the cover is computed on.
        voxel_resolution: voxels along the longest bounding-box side of the voxelisation.
        max_candidates: cap on candidate spheres (half interior, half surface).
        tolerance: distance (mesh units) within which a sample counts as covered in the reported
            coverage; the fit itself covers with zero tolerance.
        n_quality_samples: surface samples for the reported coverage (a fresh, independent draw).
        n_starts: greedy starting points refined by the local search (the best by score); the
            search is the costly part, and the result is the best of the refined starts.
        seed: seeds every random draw.

    Returns:
        SphereFit with centres (n, 3), radii (n,), coverage and over-volume.

    Example:
        >>> fit = fit_spheres(trimesh.creation.box((0.2, 0.1, 0.1)), 4)
        >>> fit.centers.shape, bool(fit.coverage > 0.99)
        ((4, 3), True)
    """
    _check_mesh(mesh)
    if isinstance(n_spheres, bool) or not isinstance(n_spheres, (int, np.integer)) or n_spheres < 1:
        raise ValueError(f"n_spheres must be an integer >= 1, got {n_spheres!r}")
    if not 0.0 < coverage_target <= 1.0:
        raise ValueError(f"coverage_target must be in (0, 1], got {coverage_target}")
    n_spheres = int(n_spheres)
    rng = np.random.default_rng(seed)
    solid = _Solid.from_mesh(mesh, voxel_resolution)
    samples, normals = _sample_surface(mesh, n_surface_samples, rng)
    dense, _ = _sample_surface(mesh, 4 * n_surface_samples, rng)
    tree = cKDTree(np.concatenate([samples, dense]))

    centers, radii = _candidates(solid, samples, normals, tree, max_candidates)
    dist = np.linalg.norm(centers[:, None, :].astype(np.float32) - samples[None].astype(np.float32), axis=-1)
    n_keep = int(np.ceil(coverage_target * len(samples)))
    # the search scores fits by their outside volume on fixed unit-ball points (common random numbers:
    # two fits differ in score only because they differ) and the voxel grid (a fast inside test)
    unit = _ball_points(np.random.default_rng([seed, 7]), _SEARCH_POINTS)

    def score(c, r0, d):
        r = _enlarge(d, r0, n_keep)
        return _outside_volume(c, r, unit, solid.grid_contains), r

    # starts: greedy covers at a few slacks (fractions of the largest inscribed radius); the best
    # `n_starts` of them by score are refined by the local search
    scale = float(radii.max())
    starts = []
    for slack in _SLACKS:
        chosen = _greedy_cover(dist, radii, n_spheres, slack * scale)
        starts.append((score(centers[chosen], radii[chosen], dist[chosen])[0], len(starts), chosen))
    best = None
    for _, _, chosen in sorted(starts)[:max(1, n_starts)]:
        c, r, out = _local_search(centers[chosen], radii[chosen], dist[chosen], score,
                                  (centers, radii, dist), samples, tree, solid)
        if best is None or out < best[0]:
            best = (out, c, r)
    _, c, r = best
    coverage, over_volume = _quality(mesh, solid, c, r, n_quality_samples, 4 * n_quality_samples,
                                     tolerance, np.random.default_rng([seed, 1 << 20]))
    return SphereFit(centers=c, radii=r, coverage=coverage, over_volume=over_volume)


def sphere_fit_quality(
    mesh: trimesh.Trimesh,
    centers,
    radii,
    n_samples: int = 20000,
    *,
    n_volume_samples: int = 50000,
    tolerance: float = 1e-3,
    voxel_resolution: int = 64,
    seed: int = 0,
) -> tuple[float, float]:
    """How well spheres approximate a mesh.

    Args:
        mesh: the geometry the spheres stand for.
        centers: (n, 3) sphere centres in the mesh frame.
        radii: (n,) radii.
        n_samples: surface samples (area-weighted) for the coverage.
        n_volume_samples: Monte Carlo points (spread over the spheres) for the over-volume.
        tolerance: a sample within `radius + tolerance` of a centre counts as covered (mesh units).
        voxel_resolution: voxelisation used for inside tests of a non-watertight mesh.
        seed: seeds the samples.

    Returns:
        (coverage, over_volume): the fraction of surface samples inside some sphere, and the volume of
        the union of spheres outside the mesh divided by the mesh volume (Monte Carlo estimate).
    """
    _check_mesh(mesh)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64).reshape(-1)
    if len(centers) != len(radii) or len(radii) == 0:
        raise ValueError(f"need n >= 1 centres (n, 3) and radii (n,), got {centers.shape}, {radii.shape}")
    solid = _Solid.from_mesh(mesh, voxel_resolution)
    return _quality(mesh, solid, centers, radii, n_samples, n_volume_samples, tolerance,
                    np.random.default_rng(seed))


def mjcf_body_meshes(path: str | Path) -> dict[str, trimesh.Trimesh]:
    """The mesh geoms of an MJCF model, merged per body and expressed in the body frame.

    MuJoCo re-centres and re-orients every mesh at compile time (about its inertial frame) and moves
    the geom pose to compensate, so the compiled `mesh_vert` are mapped through `geom_pos` /
    `geom_quat` (wxyz) rather than read from the asset files. All mesh geoms count, visual ones too
    (primitive collision geoms are ignored).

    Returns:
        {body name: trimesh in that body's frame} for every body with at least one mesh geom.
    """
    import mujoco

    from jaxmotion.geometry.rotation import np_quat_to_matrix

    model = mujoco.MjModel.from_xml_path(str(path))
    parts: dict[str, list[trimesh.Trimesh]] = {}
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        mid = int(model.geom_dataid[g])
        va, nv = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        fa, nf = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        verts = np.asarray(model.mesh_vert[va:va + nv], dtype=np.float64)
        faces = np.asarray(model.mesh_face[fa:fa + nf])
        verts = verts @ np_quat_to_matrix(model.geom_quat[g]).T + model.geom_pos[g]
        body = model.body(int(model.geom_bodyid[g])).name
        parts.setdefault(body, []).append(trimesh.Trimesh(verts, faces, process=True))
    return {b: (ms[0] if len(ms) == 1 else trimesh.util.concatenate(ms)) for b, ms in parts.items()}


# ----------------------------------------------------------------------------------------------------


def _check_mesh(mesh) -> None:
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0 or not np.isfinite(mesh.area) or mesh.area <= 0:
        raise ValueError("cannot fit spheres to an empty mesh (no faces or zero surface area)")


def _sample_surface(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator):
    """n area-weighted surface points and their face normals; own sampler so seeds mean the same
    thing across trimesh versions."""
    areas = mesh.area_faces
    face = rng.choice(len(areas), size=n, p=areas / areas.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    tri = mesh.triangles[face]
    pts = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    return pts, mesh.face_normals[face]


@dataclasses.dataclass
class _Solid:
    """Inside test and volume of a mesh, plus its filled voxel grid (candidate source).

    A watertight mesh is tested exactly (ray parity, `mesh.contains`). A non-watertight one (open
    seams, visual meshes split into parts) has no exact inside: we use its filled voxelisation when
    the surface voxels enclose an interior (gaps narrower than a voxel do), deciding points in the
    surface voxels themselves by the side of the nearest dense surface sample they lie on (its face
    normal), so that volumes do not grow with the voxel size. When the fill does not close (a hole
    wider than a voxel lets it leak out) we fall back to the convex hull.
    """

    mesh: trimesh.Trimesh
    grid: np.ndarray  # (X, Y, Z) bool, filled voxels (surface voxels included)
    shell: np.ndarray  # (X, Y, Z) bool, surface voxels
    origin: np.ndarray  # (3,) centre of voxel (0, 0, 0)
    pitch: float
    kind: str  # "mesh" | "voxel" | "hull"
    volume: float = 0.0
    hull_eq: np.ndarray | None = None  # (F, 4) outward half-spaces a.x + b <= 0 ("hull" kind)
    surface: tuple | None = None  # (cKDTree of surface samples, their normals) ("voxel" kind)
    occ: np.ndarray | None = None  # (X, Y, Z) bool, voxels whose centre is inside (`grid_contains`)

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, resolution: int) -> "_Solid":
        pitch = float(mesh.extents.max()) / resolution
        origin = mesh.bounds[0] - pitch  # one empty voxel layer around the surface
        shape = tuple(np.ceil((mesh.bounds[1] + pitch - origin) / pitch).astype(np.int64) + 1)
        shell = _surface_voxels(mesh, origin, pitch, shape)
        grid = ndimage.binary_fill_holes(shell)
        if mesh.is_watertight:
            solid = cls(mesh, grid, shell, origin, pitch, "mesh", abs(float(mesh.volume)))
        elif grid.sum() > shell.sum():
            rng = np.random.default_rng(0)
            pts, nrm = _sample_surface(mesh, min(_MAX_SHELL_SAMPLES, 16 * int(shell.sum())), rng)
            solid = cls(mesh, grid, shell, origin, pitch, "voxel", surface=(cKDTree(pts), nrm))
            # volume: interior voxels in full, surface voxels by the inside fraction of points in them
            cells = np.argwhere(shell)
            jitter = origin + (cells[:, None, :] + rng.random((len(cells), 8, 3)) - 0.5) * pitch
            frac = solid.contains(jitter.reshape(-1, 3)).mean()
            solid.volume = float((grid & ~shell).sum() + frac * len(cells)) * pitch**3
        else:
            hull = ConvexHull(mesh.vertices)
            occ = _hull_grid(hull.equations, origin, pitch, grid.shape)
            return cls(mesh, grid | occ, shell, origin, pitch, "hull", float(hull.volume),
                       hull_eq=hull.equations, occ=occ)
        # voxels strictly inside the filled surface are inside; surface voxels by their centre
        occ = grid & ~shell
        cells = np.argwhere(shell)
        occ[tuple(cells[solid.contains(origin + cells * pitch)].T)] = True
        solid.occ = occ
        return solid

    def contains(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self.kind == "mesh":
            return np.asarray(self.mesh.contains(points), dtype=bool)
        if self.kind == "hull":
            return np.all(points @ self.hull_eq[:, :3].T + self.hull_eq[:, 3] <= 1e-12, axis=1)
        inside = _lookup(self.grid, points, self.origin, self.pitch)
        on_shell = inside & _lookup(self.shell, points, self.origin, self.pitch)
        if on_shell.any():
            tree, normals = self.surface
            _, near = tree.query(points[on_shell])
            offset = points[on_shell] - tree.data[near]
            inside[on_shell] = np.sum(offset * normals[near], axis=1) <= 0.0
        return inside

    def grid_contains(self, points: np.ndarray) -> np.ndarray:
        """Inside test to the voxel size (the voxel's centre decides): fast, for the search."""
        return _lookup(self.occ, points, self.origin, self.pitch)


def _lookup(grid: np.ndarray, points, origin, pitch: float) -> np.ndarray:
    idx = np.round((np.asarray(points) - origin) / pitch).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.array(grid.shape)), axis=1)
    out = np.zeros(len(idx), dtype=bool)
    out[ok] = grid[tuple(idx[ok].T)]
    return out


def _surface_voxels(mesh: trimesh.Trimesh, origin, pitch: float, shape) -> np.ndarray:
    """Voxels touched by the surface: each triangle is sampled on a barycentric lattice finer than
    half a voxel (what trimesh's subdivide-voxeliser does, without building the subdivided mesh)."""
    tri = mesh.triangles
    edge = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1), axis=1)
    divs = np.maximum(1, np.ceil(edge / (0.5 * pitch)).astype(np.int64))
    grid = np.zeros(shape, dtype=bool)
    for n in np.unique(divs):
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        bary = np.stack([n - i[keep] - j[keep], i[keep], j[keep]], axis=1) / n  # (P, 3)
        t = tri[divs == n]
        for chunk in range(0, len(t), max(1, 200000 // len(bary))):
            pts = np.einsum("pk,tkd->tpd", bary, t[chunk:chunk + max(1, 200000 // len(bary))]).reshape(-1, 3)
            idx = np.clip(np.round((pts - origin) / pitch).astype(np.int64), 0, np.array(shape) - 1)
            grid[tuple(idx.T)] = True
    return grid


def _hull_grid(eq, origin, pitch, shape) -> np.ndarray:
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    pts = origin + ijk * pitch
    return np.all(pts @ eq[:, :3].T + eq[:, 3] <= 0, axis=1).reshape(shape)


def _even_subset(n: int, k: int) -> np.ndarray:
    """k evenly spread indices of range(n) (all of them if n <= k)."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))


def _candidates(solid: _Solid, samples, normals, tree: cKDTree, max_candidates: int):
    """Candidate spheres (centres (C, 3), radii (C,)); radius = distance to the nearest surface sample."""
    # all filled voxels, the surface layer included (as cuRobo's voxel fit): on most iiwa links this
    # pool gave up to 30% less over-volume than strictly interior centres. The grid's border layer is
    # empty, so the EDT sees the outside everywhere
    grid = solid.grid
    edt = ndimage.distance_transform_edt(grid)
    # medial (ridge) voxels hold the biggest inscribed spheres; a strided subset fills in the rest
    ridge = grid & (edt >= ndimage.maximum_filter(edt, size=3))
    half = max_candidates // 2
    ridge_idx = np.argwhere(ridge)
    all_idx = np.argwhere(grid)
    idx = np.concatenate([ridge_idx[_even_subset(len(ridge_idx), half // 2)],
                          all_idx[_even_subset(len(all_idx), half - half // 2)]])
    idx = np.unique(idx, axis=0)
    interior = solid.origin + idx * solid.pitch

    # surface samples pushed inwards along the normal by a few depths; normals of an open or
    # inconsistently wound mesh may point inwards, so the opposite side is tried too
    depths = solid.pitch * np.array([0.5, 1.0, 2.0])
    pick = _even_subset(len(samples), max(1, (max_candidates - len(interior)) // len(depths)))
    p, nrm = samples[pick], normals[pick]
    pushed = []
    for d in depths:
        inward = p - d * nrm
        outward = p + d * nrm
        use_in = solid.contains(inward)
        use_out = ~use_in & solid.contains(outward)
        pushed.append(np.concatenate([inward[use_in], outward[use_out]]))
    centers = np.concatenate([interior] + pushed)
    radii = tree.query(centers)[0]
    keep = radii > 1e-9
    if not keep.any():  # thinner than a voxel everywhere: spheres centred on the surface
        return p, np.full(len(p), 0.5 * solid.pitch)
    return centers[keep], radii[keep]


def _greedy_cover(dist: np.ndarray, radii: np.ndarray, n: int, slack: float) -> np.ndarray:
    """Indices of up to n candidates: each pick covers the most still-uncovered samples within
    radius + slack; once all samples are covered the slack halves (down to zero), so that every pick
    still helps."""
    chosen: list[int] = []
    uncovered = np.ones(dist.shape[1], dtype=bool)
    cover = dist <= (radii + slack)[:, None]
    for _ in range(min(n, len(radii))):
        gains = cover.astype(np.float32) @ uncovered.astype(np.float32)
        gains[chosen] = -1
        halvings = 0
        while gains.max() <= 0 and halvings < 30:
            slack = 0.0 if halvings == 29 else 0.5 * slack
            halvings += 1
            cover = dist <= (radii + slack)[:, None]
            uncovered = ~cover[chosen].any(axis=0)
            gains = cover.astype(np.float32) @ uncovered.astype(np.float32)
            gains[chosen] = -1
        if gains.max() <= 0:
            # every sample lies inside a chosen inscribed sphere: take the farthest-reaching remaining
            gains = np.where(np.isin(np.arange(len(radii)), chosen), -np.inf, radii)
        best = int(np.argmax(gains))
        chosen.append(best)
        uncovered &= ~cover[best]
    return np.asarray(chosen, dtype=np.int64)


def _enlarge(dist: np.ndarray, radii: np.ndarray, n_keep: int) -> np.ndarray:
    """Grow radii (k,) so that the n_keep samples cheapest to reach are covered, then shrink each
    sphere back to what no other sphere covers. dist: (k, S) centre-sample distances."""
    need = dist - radii[:, None]  # growth of sphere i that reaches sample s
    owner = np.argmin(need, axis=0)
    cost = need[owner, np.arange(need.shape[1])]
    keep = np.zeros(need.shape[1], dtype=bool)
    if n_keep >= len(cost):
        keep[:] = True
    else:
        keep[np.argpartition(cost, n_keep - 1)[:n_keep]] = True
    grow = np.zeros(len(radii))
    for i in range(len(radii)):
        mine = keep & (owner == i)
        if mine.any():
            grow[i] = max(0.0, float(cost[mine].max()))
    # shrink pass, biggest growth first: keep only what sphere i alone covers among the kept samples
    r = radii + grow
    cover = dist <= r[:, None]
    count = cover.sum(axis=0)
    for i in np.argsort(-grow, kind="stable"):
        if grow[i] <= 0:
            continue
        alone = keep & (count - cover[i] == 0)
        r[i] = max(radii[i], float(dist[i, alone].max())) if alone.any() else radii[i]
        new = dist[i] <= r[i]
        count += new.astype(count.dtype) - cover[i]
        cover[i] = new
    return r


def _local_search(c, r0, d, score, cands, samples, tree: cKDTree, solid: _Solid):
    """Coordinate descent on the sphere centres: move one sphere at a time to a nearby candidate or by
    a small step along an axis, keeping a move when it lowers the score (outside volume at the
    required coverage). Returns (centres (k, 3), radii (k,), score)."""
    cand_c, cand_r, cand_d = cands
    c, r0, d = c.copy(), r0.copy(), d.copy()
    best, r = score(c, r0, d)
    ctree = cKDTree(cand_c)
    n_near = min(_NEIGHBOURS, len(cand_c))
    steps = solid.pitch * np.array([1.0, 1.0 / 3.0])
    moves = np.concatenate([np.eye(3), -np.eye(3)])
    for _ in range(_SWEEPS):
        improved = False
        for i in range(len(c)):
            _, near = ctree.query(c[i], k=n_near)
            trials = [(cand_c[j], cand_r[j], cand_d[j]) for j in np.atleast_1d(near)]
            p = c[i] + (steps[:, None, None] * moves[None]).reshape(-1, 3)
            p = p[solid.contains(p)]
            if len(p):
                pr = tree.query(p)[0]
                pd = np.linalg.norm(p[:, None, :] - samples[None], axis=-1).astype(np.float32)
                trials += [(p[j], pr[j], pd[j]) for j in range(len(p)) if pr[j] > 1e-9]
            for pc, pr_, pd_ in trials:
                c2, r2, d2 = c.copy(), r0.copy(), d.copy()
                c2[i], r2[i], d2[i] = pc, pr_, pd_
                out, rt = score(c2, r2, d2)
                if out < best * (1 - 1e-9):
                    best, r, improved = out, rt, True
                    c, r0, d = c2, r2, d2
        if not improved:
            break
    return c, r, best


def _outside_volume(centers, radii, unit: np.ndarray, contains) -> float:
    """Volume of the union of spheres (k,) outside the solid, Monte Carlo on the unit-ball points
    `unit` (m, 3) placed in every sphere.

    A point of sphere i counts only if no sphere j < i holds it, so each point of the union is
    counted by exactly one sphere: unbiased, and no bounding box is needed. Point-sphere distances
    are expanded so that only (m, k, k) numbers are formed.
    """
    k = len(radii)
    delta = centers[:, None, :] - centers[None, :, :]  # [i, j] = c_i - c_j
    proj = (unit @ delta.reshape(-1, 3).T).reshape(len(unit), k, k)
    # |c_i + r_i u - c_j|^2 for point u of sphere i against sphere j
    d2 = (np.sum(delta**2, axis=-1)[None] + 2.0 * radii[None, :, None] * proj
          + (radii**2)[None, :, None] * np.sum(unit**2, axis=1)[:, None, None])
    earlier = np.tril(np.ones((k, k), dtype=bool), -1)  # j < i
    first = ~np.any((d2 <= (radii**2)[None, None, :]) & earlier[None], axis=2)  # (m, k)
    pts = centers[None] + radii[None, :, None] * unit[:, None, :]
    outside = ~contains(pts.reshape(-1, 3)).reshape(len(unit), k)
    vol = 4.0 / 3.0 * np.pi * radii**3
    return float(np.sum(vol * (first & outside).mean(axis=0)))


def _ball_points(rng: np.random.Generator, k: int) -> np.ndarray:
    d = rng.normal(size=(k, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * rng.random((k, 1)) ** (1.0 / 3.0)


def _quality(mesh, solid: _Solid, centers, radii, n_samples: int, n_volume: int, tol: float, rng):
    pts, _ = _sample_surface(mesh, n_samples, rng)
    covered = np.zeros(len(pts), dtype=bool)
    for c, r in zip(centers, radii):  # a loop over spheres keeps memory at O(n_samples)
        covered |= np.linalg.norm(pts - c, axis=1) <= r + tol
    unit = _ball_points(rng, max(64, n_volume // len(radii)))
    return float(covered.mean()), _outside_volume(centers, radii, unit, solid.contains) / solid.volume
