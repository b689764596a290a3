"""A robot's collision meshes (from its URDF) as padded triangle arrays for jitted exact checks.

`load_collision_meshes(robot)` reads every `<collision>` element of the robot's links (meshes with
their scale; boxes, cylinders and spheres triangulated so that the triangles enclose the primitive)
into a `CollisionMeshes` pytree: P parts, each a triangle soup in its link's frame (the collision
origin applied), padded to the largest part with a mask, plus a bounding ball (broad phase) and the
half-spaces of the part's convex hull (an obstacle whose centre lies inside it is inside the part).
`jaxmotion.costs.mesh_collision` checks these against a World. `collision_geometries` is the shared
host-side URDF reader (also used by `jaxmotion.validate`).
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from jaxmotion._pytree import StaticArray, pytree_dataclass, static_field
from jaxmotion.robot.model import Robot, as_float_array

# triangulated URDF primitives: polygon sections, circumscribed so the triangles enclose the shape
_SECTIONS = 32


@pytree_dataclass
class CollisionMeshes:
    """P collision parts of a robot; F = most triangles of a part, H = most convex-hull faces.

    Everything is in the owning link's frame. Padded triangles are masked out; padded hull rows are
    0 . x <= 1 (always inside), so they never decide containment.
    """

    triangles: jax.Array  # (P, F, 3, 3) vertices of each triangle
    triangle_mask: jax.Array  # (P, F) bool
    center: jax.Array  # (P, 3) bounding-ball centre
    radius: jax.Array  # (P,) bounding-ball radius (every vertex within it)
    hull_normals: jax.Array  # (P, H, 3) outward unit normals of the part's convex hull
    hull_offsets: jax.Array  # (P, H) inside the hull: normal . x <= offset for every row
    part_link: StaticArray = static_field()  # (P,) index of the owning link
    part_names: tuple = static_field()  # (P,) owning link names

    @property
    def n_parts(self) -> int:
        return len(self.part_names)


def collision_geometries(robot: Robot, urdf: str | Path | None = None) -> list[dict]:
    """The URDF's collision elements on the robot's links (host side).

    Returns [{"link": index, "name": link name, "origin": (4, 4) in the link frame, and one of
    "mesh": (vertices (V, 3) scaled, faces (F, 3)), "box": (3,) full sizes, "cylinder": (radius,
    length), "sphere": radius}]. Raises ValueError when the robot has no URDF or no collision geometry.
    """
    import trimesh
    import yourdfpy

    from jaxmotion.robot.config import robot_urdf

    path = Path(urdf) if urdf is not None else robot_urdf(robot)
    u = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=False, load_collision_meshes=False)
    index = {n: i for i, n in enumerate(robot.link_names)}
    out, cache = [], {}
    for name, link in u.link_map.items():
        if name not in index:
            continue
        for c in link.collisions:
            g = c.geometry
            d = {"link": index[name], "name": name,
                 "origin": np.eye(4) if c.origin is None else np.asarray(c.origin, np.float64)}
            if g.mesh is not None:
                fn = (path.parent / g.mesh.filename).resolve()
                scale = g.mesh.scale
                key = (str(fn), None if scale is None else tuple(np.ravel(scale)))
                if key not in cache:
                    m = trimesh.load(str(fn), force="mesh")
                    v = np.asarray(m.vertices, np.float64)
                    cache[key] = (v if scale is None else v * np.asarray(scale, np.float64),
                                  np.asarray(m.faces, np.int64))
                d["mesh"] = cache[key]
            elif g.box is not None:
                d["box"] = np.asarray(g.box.size, np.float64)
            elif g.cylinder is not None:
                d["cylinder"] = (float(g.cylinder.radius), float(g.cylinder.length))
            elif g.sphere is not None:
                d["sphere"] = float(g.sphere.radius)
            else:  # pragma: no cover - yourdfpy knows no other geometry
                continue
            out.append(d)
    if not out:
        raise ValueError(f"{path}: no collision geometry on the robot's links")
    return out


def _triangulate(d: dict) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of a collision element, in its link frame; primitives enclosed by their mesh."""
    import trimesh

    if "mesh" in d:
        v, f = d["mesh"]
    elif "box" in d:
        m = trimesh.creation.box(extents=d["box"])
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
    elif "cylinder" in d:
        r, ln = d["cylinder"]
        m = trimesh.creation.cylinder(radius=r / np.cos(np.pi / _SECTIONS), height=ln, sections=_SECTIONS)
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
    else:
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        # scale so that every face plane lies at least r from the centre: the sphere is inside
        n = m.face_normals
        inner = np.min(np.einsum("fi,fi->f", n, m.vertices[m.faces[:, 0]]))
        v, f = np.asarray(m.vertices) * (d["sphere"] / inner), np.asarray(m.faces)
    o = d["origin"]
    return np.asarray(v, np.float64) @ o[:3, :3].T + o[:3, 3], np.asarray(f, np.int64)


def load_collision_meshes(robot: Robot, urdf: str | Path | None = None, dtype=None) -> CollisionMeshes:
    """The robot's URDF collision geometry as a `CollisionMeshes` pytree (host side, once per robot).

    Args:
        robot: the Robot (its link names pick the URDF's links).
        urdf: the URDF to read (default: the bundled robot's, `robots/<name>/<model>.urdf`).
    Raises:
        ValueError: no URDF for the robot (an MJCF robot: pass `urdf`), or no collision geometry.
    """
    import trimesh

    parts = []
    for d in collision_geometries(robot, urdf):
        v, f = _triangulate(d)
        if len(f) == 0:
            continue
        hull = trimesh.convex.convex_hull(v)
        hn = np.asarray(hull.face_normals, np.float64)
        ho = np.einsum("hi,hi->h", hn, np.asarray(hull.vertices)[hull.faces[:, 0]])
        lo, hi = v.min(0), v.max(0)
        c = (lo + hi) / 2
        parts.append((d["link"], d["name"], v[f], c, float(np.max(np.linalg.norm(v - c, axis=1))), hn, ho))
    F = max(len(p[2]) for p in parts)
    H = max(len(p[5]) for p in parts)
    P = len(parts)
    tris = np.zeros((P, F, 3, 3))
    tmask = np.zeros((P, F), bool)
    hn = np.zeros((P, H, 3))
    ho = np.ones((P, H))
    for i, p in enumerate(parts):
        tris[i, :len(p[2])], tmask[i, :len(p[2])] = p[2], True
        tris[i, len(p[2]):] = p[3]  # padding: a point at the centre, masked out anyway
        hn[i, :len(p[5])], ho[i, :len(p[5])] = p[5], p[6]
    return CollisionMeshes(
        triangles=as_float_array(tris, dtype), triangle_mask=jax.numpy.asarray(tmask),
        center=as_float_array(np.stack([p[3] for p in parts]), dtype),
        radius=as_float_array([p[4] for p in parts], dtype),
        hull_normals=as_float_array(hn, dtype), hull_offsets=as_float_array(ho, dtype),
        part_link=StaticArray(np.array([p[0] for p in parts], np.int32)),
        part_names=tuple(p[1] for p in parts))
