"""The World pytree: obstacles as fixed-capacity, masked arrays per primitive type.

Each primitive type has its own padded arrays and a boolean validity mask. Capacities are the
array shapes, so a jitted function of a World compiles once per `WorldCapacity`; moving, resizing,
adding or removing obstacles within the capacity is new data, never a new compile. Padded slots
are harmless twice over: masked out, and parked far away with zero size.

Obstacle order, wherever obstacles are stacked into one axis (`obstacle_sdf`): `OBSTACLE_TYPES`
order, i.e. all cuboid slots, then cylinders, capsules, spheres (the analytic `PRIMITIVE_TYPES`
the Pallas kernels evaluate), then voxel grids. A new type adds its own padded fields and mask, a
`WorldCapacity` entry, its parsing (`_REQUIRED`, `_ALLOWED`, `_parse_entry`), a `local_transforms`
entry and a distance function in `jaxmotion.costs.collision`; the costs iterate over types.

Voxel grids are signed-distance samples (`jaxmotion.geometry.voxel`) on a box of their own pose:
ESDFs given as arrays or `.npy` files (`voxel` entries), and triangle meshes (`mesh` entries: a
file trimesh reads, or vertices and faces), which are converted to the grid of their exact signed
distance when the World is built (`jaxmotion.geometry.mesh_sdf`). All grids of a World have
`WorldCapacity.voxel_resolution` samples per axis; the default capacity has no voxel slots, so
primitive-only worlds carry no grid arrays.

Obstacle names are host-side metadata, not part of the pytree: builders attach them as a plain
attribute (`world.names`), `World.replace` keeps them, and a World rebuilt by a JAX transform
(jit outputs, tree_map, vmap) has none. Renaming obstacles therefore never recompiles.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import math
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion._pytree import pytree_dataclass
from jaxmotion.geometry.rotation import np_matrix_to_quat, np_quat_to_matrix, quat_normalize, quat_to_matrix

PRIMITIVE_TYPES = ("cuboid", "cylinder", "capsule", "sphere")  # analytic shapes (the kernels' types)
OBSTACLE_TYPES = PRIMITIVE_TYPES + ("voxel",)  # every slot type, in stacking order

# where padded slots are parked (metres from the origin along each axis), zero size
PAD_POSITION = 1.0e3
# distance reported where there is no valid obstacle (empty world, masked slot): large, finite
FAR_DISTANCE = 1.0e4

_PAD_POSE = (PAD_POSITION, PAD_POSITION, PAD_POSITION, 1.0, 0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class WorldCapacity:
    """How many slots a World has per primitive type (static: changing it changes shapes)."""

    cuboids: int = 64
    cylinders: int = 16
    capsules: int = 16
    spheres: int = 16
    voxels: int = 0  # voxel-grid slots (ESDFs and meshes)
    voxel_resolution: int = 32  # samples per axis of every voxel grid

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise ValueError(f"WorldCapacity.{f.name} must be a non-negative int, got {v!r}")
        if self.voxel_resolution < 2:
            raise ValueError(f"WorldCapacity.voxel_resolution must be >= 2, got {self.voxel_resolution}")

    def of(self, kind: str) -> int:
        return getattr(self, _CAPACITY_FIELD[kind])

    def fits(self, counts: Mapping[str, int]) -> "WorldCapacity":
        """The smallest-change capacity that holds `counts` (type -> number): max of both, per type."""
        return WorldCapacity(**{_CAPACITY_FIELD[k]: max(self.of(k), int(counts.get(k, 0))) for k in OBSTACLE_TYPES},
                             voxel_resolution=self.voxel_resolution)


_CAPACITY_FIELD = {"cuboid": "cuboids", "cylinder": "cylinders", "capsule": "capsules", "sphere": "spheres",
                   "voxel": "voxels"}
_PLURAL = {"cuboid": "cuboids", "cylinder": "cylinders", "capsule": "capsules", "sphere": "spheres",
           "voxel": "voxel grids (voxel and mesh entries)"}


@pytree_dataclass
class World:
    """Obstacles in the robot's base frame; poses [x, y, z, qw, qx, qy, qz].

    Shapes: Nc cuboid, Ny cylinder, Nk capsule, Ns sphere and Nv voxel-grid slots, R samples per
    grid axis (`WorldCapacity`).
    All fields are leaves: vmap over stacked worlds, differentiate w.r.t. poses and sizes (the
    masks are bool, so `jax.grad` w.r.t. a whole World needs `allow_int=True`, or differentiate
    w.r.t. the arrays you need and `world.replace(...)` them in).
    """

    cuboid_pose: jax.Array  # (Nc, 7)
    cuboid_dims: jax.Array  # (Nc, 3) FULL side lengths
    cuboid_mask: jax.Array  # (Nc,) bool
    cylinder_pose: jax.Array  # (Ny, 7) axis = local z
    cylinder_radius: jax.Array  # (Ny,)
    cylinder_height: jax.Array  # (Ny,) FULL length along local z, centred on the pose
    cylinder_mask: jax.Array  # (Ny,) bool
    capsule_pose: jax.Array  # (Nk, 7) segment along local z, centred on the pose
    capsule_radius: jax.Array  # (Nk,)
    capsule_length: jax.Array  # (Nk,) segment length (end-cap centre to end-cap centre)
    capsule_mask: jax.Array  # (Nk,) bool
    sphere_center: jax.Array  # (Ns, 3)
    sphere_radius: jax.Array  # (Ns,)
    sphere_mask: jax.Array  # (Ns,) bool
    voxel_pose: jax.Array  # (Nv, 7) the grid's obstacle frame (a mesh's own frame)
    voxel_center: jax.Array  # (Nv, 3) centre of the grid box in that frame
    voxel_dims: jax.Array  # (Nv, 3) FULL extents of the grid box
    voxel_sdf: jax.Array  # (Nv, R, R, R) signed distances (m) at the box's lattice, corners included
    voxel_mask: jax.Array  # (Nv,) bool

    # ---- construction ----

    @staticmethod
    def empty(capacity: WorldCapacity | None = None, dtype=jnp.float32) -> "World":
        """A world with every slot padded and masked out."""
        cap = capacity or WorldCapacity()
        return _world_from_numpy(_empty_numpy(cap), dtype, names=_empty_names())

    @staticmethod
    def from_obstacles(obstacles: Mapping[str, Any], capacity: WorldCapacity | None = None,
                       dtype=jnp.float32, base_dir=None) -> "World":
        """Build a World from an obstacle dict (host side, before tracing).

        Accepts both forms found in the wild:
          * MotionBenchMaker JSON: `{"cuboid": [{"name", "dims", "pose"}, ...], "cylinder":
            [{"name", "height", "radius", "pose"}], "sphere": [{"name", "radius", "pose"}]}`
          * robometrics / cuRobo WorldConfig yml: `{"cuboid": {name: {"dims", "pose"}},
            "cylinder": {name: {"radius", "height", "pose"}}, ...}`
        plus `capsule` entries (`{radius, length, pose}` or cuRobo's `{radius, base, tip, pose}`)
        and spheres given by `position` instead of `pose`. Cuboid dims and cylinder heights are
        FULL lengths; poses are 7 numbers [x, y, z, qw, qx, qy, qz] or 3 (position only).

        Voxel grids: `voxel: {name: {pose, dims, sdf[, center]}}` (an ESDF: `sdf` an (nx, ny, nz)
        array or `.npy` path sampled corner to corner over a box of full extents `dims` centred at
        `center` in the `pose` frame; resampled to `capacity.voxel_resolution`), and cuRobo's
        `mesh: {name: {pose, file_path[, scale, padding]}}` or `{pose, vertices, faces}` (stored as
        the grid of the mesh's exact signed distance over its bounding box grown by `padding`,
        default 0.15 m). Relative paths are resolved against `base_dir`. With `capacity=None` the
        default capacity gets as many voxel slots as there are voxel and mesh entries.

        Raises:
            ValueError: unknown obstacle type or key, malformed entry (naming it), duplicate
                names, or more obstacles of a type than `capacity` holds.
        """
        parsed = parse_obstacles(obstacles, base_dir=base_dir)
        return world_from_parsed(parsed, capacity or default_capacity(parsed), dtype)

    # ---- queries ----

    @property
    def capacity(self) -> WorldCapacity:
        return WorldCapacity(cuboids=self.cuboid_mask.shape[-1], cylinders=self.cylinder_mask.shape[-1],
                             capsules=self.capsule_mask.shape[-1], spheres=self.sphere_mask.shape[-1],
                             voxels=self.voxel_mask.shape[-1], voxel_resolution=self.voxel_sdf.shape[-1])

    @property
    def n_obstacles(self) -> jax.Array:
        """Number of valid obstacles over all types (int32 array; traceable, batched worlds give (...))."""
        return sum(jnp.sum(self.mask(k), axis=-1, dtype=jnp.int32) for k in OBSTACLE_TYPES)

    def counts(self) -> dict[str, int]:
        """Valid obstacles per type (host side, needs concrete masks of one world)."""
        return {k: int(np.sum(np.asarray(self.mask(k)))) for k in OBSTACLE_TYPES}

    def mask(self, kind: str) -> jax.Array:
        return getattr(self, f"{_check_kind(kind)}_mask")

    def pose(self, kind: str) -> jax.Array:
        """(N, 7) poses of a type; spheres get identity rotations."""
        if _check_kind(kind) == "sphere":
            c = self.sphere_center
            ident = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], c.dtype), c.shape[:-1] + (4,))
            return jnp.concatenate([c, ident], axis=-1)
        return getattr(self, f"{kind}_pose")

    def local_transforms(self) -> dict[str, tuple[jax.Array, jax.Array]]:
        """World -> obstacle-local transforms per type, precomputed for kernels.

        Returns `{kind: (R, t)}` with R (N, 3, 3) and t (N, 3) such that a world point x maps to
        local `R @ x + t`. Spheres get R = I and t = -centre; voxel grids map to their box's centred
        frame. Quaternions are normalised here, so unnormalised user poses are fine.
        """
        out = {}
        for kind in OBSTACLE_TYPES:
            if kind == "sphere":
                c = self.sphere_center
                R = jnp.broadcast_to(jnp.eye(3, dtype=c.dtype), c.shape[:-1] + (3, 3))
                out[kind] = (R, -c)
                continue
            pose = getattr(self, f"{kind}_pose")
            R = jnp.swapaxes(quat_to_matrix(quat_normalize(pose[..., 3:7])), -1, -2)
            t = -jnp.einsum("...ij,...j->...i", R, pose[..., :3], precision=jax.lax.Precision.HIGHEST)
            if kind == "voxel":
                t = t - self.voxel_center
            out[kind] = (R, t)
        return out

    def only(self, kinds) -> "World":
        """This world with the slots of the other types dropped (their arrays sliced to length 0;
        static, so usable inside jit). `world.only(PRIMITIVE_TYPES)` is what the kernels see."""
        kinds = tuple(_check_kind(k) for k in kinds)
        slots = (slice(None),) * (self.cuboid_mask.ndim - 1) + (slice(0, 0),)  # after any batch axes
        drop = {f.name: getattr(self, f.name)[slots] for f in dataclasses.fields(self)
                if f.name.split("_", 1)[0] not in kinds}
        return self.replace(**drop) if drop else self

    # ---- names (host-side metadata) ----

    @property
    def names(self) -> dict[str, tuple[str, ...]]:
        """`{kind: names of the used slots, in slot order}`; empty dict when unknown."""
        return getattr(self, "_names", None) or {}

    def with_names(self, names: Mapping[str, tuple[str, ...]]) -> "World":
        w = _copy_meta(self, dataclasses.replace(self))
        object.__setattr__(w, "_names", {k: tuple(v) for k, v in names.items()})
        return w

    @property
    def meshes(self) -> dict[int, dict]:
        """`{voxel slot: {"vertices" (V, 3), "faces" (F, 3), ...}}` for the voxel slots built from
        meshes, vertices in the obstacle frame (host-side metadata, like `names`): what
        `jaxmotion.validate` checks exactly and `world_to_obstacles` writes back."""
        return getattr(self, "_meshes", None) or {}

    def find(self, name: str) -> tuple[str, int]:
        """(kind, slot) of the obstacle called `name`."""
        for kind, ns in self.names.items():
            if name in ns:
                return kind, ns.index(name)
        known = [n for ns in self.names.values() for n in ns]
        raise KeyError(f"no obstacle named {name!r} in this world; names: {known}")

    def set_pose(self, name: str, pose) -> "World":
        """A copy with obstacle `name` moved to `pose` (3 or 7 numbers; spheres use the position).

        Host side (names are not traced); inside jit, `replace` the pose arrays instead, e.g.
        `world.replace(cuboid_pose=world.cuboid_pose.at[i].set(p))`.
        """
        kind, i = self.find(name)
        pose = jnp.asarray(_pose(np.asarray(pose, dtype=np.float64), f"pose of {name!r}"), dtype=self.cuboid_pose.dtype)
        if kind == "sphere":
            return self.replace(sphere_center=self.sphere_center.at[i].set(pose[:3]))
        field = f"{kind}_pose"
        return self.replace(**{field: getattr(self, field).at[i].set(pose)})

    def set_enabled(self, name: str, enabled: bool) -> "World":
        """A copy with obstacle `name` switched on or off (its slot and name are kept)."""
        kind, i = self.find(name)
        field = f"{kind}_mask"
        return self.replace(**{field: getattr(self, field).at[i].set(bool(enabled))})


_META = ("_names", "_meshes")  # host-side attributes a copy keeps


def _copy_meta(src, dst):
    for attr in _META:
        value = getattr(src, attr, None)
        if value:
            object.__setattr__(dst, attr, value)
    return dst


def _replace_keeping_names(self, **changes):
    return _copy_meta(self, dataclasses.replace(self, **changes))


World.replace = _replace_keeping_names  # names (and mesh sources) survive `world.replace(...)`


def stack_worlds(worlds) -> World:
    """Stack worlds of one capacity into a batched World (leading axis) for `jax.vmap`."""
    worlds = list(worlds)
    if not worlds:
        raise ValueError("stack_worlds needs at least one world")
    caps = {w.capacity for w in worlds}
    if len(caps) != 1:
        raise ValueError(f"stack_worlds needs one capacity, got {sorted(map(str, caps))}")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *worlds)


# ---- parsing (host side) ----

_REQUIRED = {
    "cuboid": ("dims", "pose"),
    "cylinder": ("radius", "height", "pose"),
    "capsule": ("radius",),  # plus (length, pose) or (base, tip[, pose])
    "sphere": ("radius",),  # plus pose or position
    "voxel": ("pose", "dims", "sdf"),
    "mesh": ("pose",),  # plus file_path (or file) or vertices + faces
}
_ALLOWED = {
    "cuboid": {"name", "dims", "pose", "color"},
    "cylinder": {"name", "radius", "height", "pose", "color"},
    "capsule": {"name", "radius", "length", "pose", "base", "tip", "color"},
    "sphere": {"name", "radius", "pose", "position", "color"},
    "voxel": {"name", "pose", "dims", "sdf", "center", "color"},
    "mesh": {"name", "pose", "file_path", "file", "vertices", "faces", "scale", "padding", "color"},
}
_SECTIONS = PRIMITIVE_TYPES + ("voxel", "mesh")  # obstacle sections a scene may have
_NOT_YET = {"meshes", "voxels", "blox", "nvblox", "pointcloud"}


def _check_kind(kind: str) -> str:
    if kind not in OBSTACLE_TYPES:
        raise KeyError(f"unknown obstacle type {kind!r}; types: {list(OBSTACLE_TYPES)}")
    return kind


def _numbers(value, n, what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {n} numbers, got {value!r}") from None
    if a.shape != (n,):
        raise ValueError(f"{what} must be {n} numbers, got {value!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return a


def _scalar(value, what: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{what} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{what} must be a finite number >= 0, got {value!r}")
    return v


def _pose(value, what: str) -> np.ndarray:
    """3 (position) or 7 ([xyz, wxyz]) numbers -> normalised 7-vector with qw >= 0."""
    n = len(value) if isinstance(value, (list, tuple, np.ndarray)) else -1
    if n == 3:
        return np.concatenate([_numbers(value, 3, what), [1.0, 0.0, 0.0, 0.0]])
    p = _numbers(value, 7, what + " ([x, y, z, qw, qx, qy, qz])")
    qn = np.linalg.norm(p[3:])
    if qn < 1e-9:
        raise ValueError(f"{what} has a zero quaternion: {value!r}")
    q = p[3:] / qn
    return np.concatenate([p[:3], q if q[0] >= 0 else -q])


def _capsule_from_base_tip(base, tip, pose, what: str):
    """cuRobo capsule (base, tip in the local frame of `pose`) -> centred pose + length."""
    b, t = _numbers(base, 3, f"{what}.base"), _numbers(tip, 3, f"{what}.tip")
    axis = t - b
    length = float(np.linalg.norm(axis))
    R_seg = np.eye(3)
    if length > 1e-12:
        z = axis / length
        # rotation taking +z to z (Rodrigues; antiparallel handled by a half turn about x)
        v = np.cross([0.0, 0.0, 1.0], z)
        c = float(z[2])
        if c < -1.0 + 1e-12:
            R_seg = np.diag([1.0, -1.0, -1.0])
        else:
            V = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
            R_seg = np.eye(3) + V + V @ V / (1.0 + c)
    R0 = np_quat_to_matrix(pose[3:])
    centre = pose[:3] + R0 @ (0.5 * (b + t))
    q = np_matrix_to_quat(R0 @ R_seg)
    return np.concatenate([centre, q]), length


def _entries(kind: str, value, where: str):
    """Both list-of-dicts (MBM) and name->dict (robometrics) forms -> [(name, spec)]."""
    if value is None:
        return []
    if isinstance(value, Mapping):
        items = list(value.items())
    elif isinstance(value, (list, tuple)):
        items = []
        for i, spec in enumerate(value):
            if not isinstance(spec, Mapping):
                raise ValueError(f"{where}{kind}[{i}] must be a mapping, got {spec!r}")
            items.append((spec.get("name", f"{kind}{i}"), spec))
    else:
        raise ValueError(f"{where}{kind} must be a list of obstacles or a name -> obstacle mapping, "
                         f"got {type(value).__name__}")
    out = []
    for name, spec in items:
        if not isinstance(spec, Mapping):
            raise ValueError(f"{where}{kind} {name!r} must be a mapping, got {spec!r}")
        out.append((str(name), spec))
    return out


def parse_obstacles(obstacles: Mapping[str, Any], where: str = "", base_dir=None) -> dict[str, list[dict]]:
    """Validate an obstacle dict -> `{kind: [{name, <field>: numpy value, ...}]}` in World fields.

    `mesh` entries are read here (vertices in the obstacle frame, scaled) and land among the
    `voxel` entries; their grids are computed by `world_from_parsed`, which knows the resolution.
    `where` prefixes error messages (e.g. a file name); relative mesh and `.npy` paths are resolved
    against `base_dir` (default: the working directory).
    """
    if not isinstance(obstacles, Mapping):
        raise ValueError(f"{where}obstacles must be a mapping of type -> obstacles, got {type(obstacles).__name__}")
    for key in obstacles:
        if key in _NOT_YET:
            raise ValueError(f"{where}obstacle type {key!r} is not supported (types: {list(_SECTIONS)}; "
                             f"a point cloud becomes a `voxel` entry via jaxmotion.voxel_grid_from_points, an "
                             f"occupancy map via jaxmotion.voxel_grid_from_occupancy)")
        if key not in _SECTIONS:
            raise ValueError(f"{where}unknown obstacle type {key!r}; types: {list(_SECTIONS)}")
    parsed = {k: [] for k in OBSTACLE_TYPES}
    seen = {}
    for kind in _SECTIONS:
        for name, spec in _entries(kind, obstacles.get(kind), where):
            what = f"{where}{kind} {name!r}"
            unknown = set(spec) - _ALLOWED[kind]
            if unknown:
                raise ValueError(f"{what}: unknown keys {sorted(unknown)}; allowed: {sorted(_ALLOWED[kind])}")
            missing = [k for k in _REQUIRED[kind] if k not in spec]
            if missing:
                raise ValueError(f"{what}: missing {missing}")
            if name in seen:
                raise ValueError(f"{what}: duplicate obstacle name (also a {seen[name]})")
            seen[name] = kind
            parsed["voxel" if kind == "mesh" else kind].append(_parse_entry(kind, name, spec, what, base_dir))
    return parsed


def _path(value, base_dir, what: str) -> Path:
    if not isinstance(value, (str, Path)):
        raise ValueError(f"{what} must be a file path, got {value!r}")
    p = Path(value).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = Path(base_dir) / p
    if not p.is_file():
        raise ValueError(f"{what}: no such file {str(p)!r}")
    return p


def _parse_voxel(name: str, spec: Mapping, what: str, base_dir) -> dict:
    dims = _numbers(spec["dims"], 3, f"{what}.dims")
    if np.any(dims <= 0):
        raise ValueError(f"{what}.dims must be > 0 (full extents of the grid box), got {spec['dims']!r}")
    sdf = spec["sdf"]
    if isinstance(sdf, (str, Path)):
        try:
            sdf = np.load(_path(sdf, base_dir, f"{what}.sdf"))
        except (OSError, ValueError) as e:
            raise ValueError(f"{what}.sdf: cannot read {sdf!r} as a .npy array ({e})") from None
    try:
        sdf = np.asarray(sdf, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what}.sdf must be a 3-D array of distances or a .npy path") from None
    if sdf.ndim != 3 or min(sdf.shape) < 2:
        raise ValueError(f"{what}.sdf must be a 3-D array with every side >= 2, got shape {sdf.shape}")
    if not np.all(np.isfinite(sdf)):
        raise ValueError(f"{what}.sdf must be finite")
    centre = _numbers(spec.get("center", [0.0, 0.0, 0.0]), 3, f"{what}.center")
    return {"name": name, "pose": _pose(spec["pose"], f"{what}.pose"), "center": centre, "dims": dims, "sdf": sdf}


def _parse_mesh(name: str, spec: Mapping, what: str, base_dir) -> dict:
    from jaxmotion.geometry.mesh_sdf import DEFAULT_PADDING, _check_mesh

    files = [k for k in ("file_path", "file") if k in spec]
    inline = "vertices" in spec or "faces" in spec
    if len(files) + inline != 1 or (inline and not ("vertices" in spec and "faces" in spec)):
        raise ValueError(f"{what}: give exactly one of file_path (or file) and vertices + faces")
    source = {}
    if files:
        import trimesh

        path = _path(spec[files[0]], base_dir, f"{what}.{files[0]}")
        try:
            mesh = trimesh.load(str(path), force="mesh")
        except Exception as e:  # trimesh raises many types for unreadable files
            raise ValueError(f"{what}: cannot read mesh file {str(path)!r} ({e})") from None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"{what}: mesh file {str(path)!r} has no triangles")
        vertices, faces = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces)
        source["file_path"] = str(path.resolve())
    else:
        try:
            vertices, faces = np.asarray(spec["vertices"], np.float64), np.asarray(spec["faces"])
        except (TypeError, ValueError):
            raise ValueError(f"{what}: vertices must be (V, 3) numbers and faces (F, 3) indices") from None
    try:
        vertices, faces = _check_mesh(vertices, faces)
    except ValueError as e:
        raise ValueError(f"{what}: {e}") from None
    scale = spec.get("scale", 1.0)
    scale = np.full(3, _scalar(scale, f"{what}.scale")) if np.ndim(scale) == 0 else _numbers(scale, 3, f"{what}.scale")
    if np.any(scale <= 0):
        raise ValueError(f"{what}.scale must be > 0, got {spec['scale']!r}")
    if "scale" in spec:
        source["scale"] = scale.tolist()
    padding = _scalar(spec.get("padding", DEFAULT_PADDING), f"{what}.padding")
    return {"name": name, "pose": _pose(spec["pose"], f"{what}.pose"),
            "mesh": {"vertices": vertices * scale, "faces": faces, "padding": padding, **source}}


def _parse_entry(kind: str, name: str, spec: Mapping, what: str, base_dir=None) -> dict:
    if kind == "voxel":
        return _parse_voxel(name, spec, what, base_dir)
    if kind == "mesh":
        return _parse_mesh(name, spec, what, base_dir)
    if kind == "cuboid":
        dims = _numbers(spec["dims"], 3, f"{what}.dims")
        if np.any(dims < 0):
            raise ValueError(f"{what}.dims must be >= 0 (full side lengths), got {spec['dims']!r}")
        return {"name": name, "pose": _pose(spec["pose"], f"{what}.pose"), "dims": dims}
    if kind == "cylinder":
        return {"name": name, "pose": _pose(spec["pose"], f"{what}.pose"),
                "radius": _scalar(spec["radius"], f"{what}.radius"),
                "height": _scalar(spec["height"], f"{what}.height")}
    if kind == "capsule":
        radius = _scalar(spec["radius"], f"{what}.radius")
        if "base" in spec or "tip" in spec:
            if "length" in spec or "base" not in spec or "tip" not in spec:
                raise ValueError(f"{what}: give either (length, pose) or (base, tip[, pose])")
            pose0 = _pose(spec.get("pose", [0.0, 0.0, 0.0]), f"{what}.pose")
            pose, length = _capsule_from_base_tip(spec["base"], spec["tip"], pose0, what)
        else:
            if "length" not in spec or "pose" not in spec:
                raise ValueError(f"{what}: missing {[k for k in ('length', 'pose') if k not in spec]} "
                                 f"(or give base and tip)")
            pose, length = _pose(spec["pose"], f"{what}.pose"), _scalar(spec["length"], f"{what}.length")
        return {"name": name, "pose": pose, "radius": radius, "length": length}
    # sphere
    if ("pose" in spec) == ("position" in spec):
        raise ValueError(f"{what}: give exactly one of pose or position")
    centre = (_numbers(spec["position"], 3, f"{what}.position") if "position" in spec
              else _pose(spec["pose"], f"{what}.pose")[:3])
    return {"name": name, "center": centre, "radius": _scalar(spec["radius"], f"{what}.radius")}


def default_capacity(parsed: Mapping[str, list]) -> WorldCapacity:
    """`WorldCapacity()` with one voxel slot per voxel / mesh entry (the default has none)."""
    return WorldCapacity(voxels=len(parsed.get("voxel", ())))


def check_capacity(parsed: Mapping[str, list], capacity: WorldCapacity, where: str = "") -> None:
    """ValueError naming each type whose count exceeds its capacity."""
    over = [(k, len(parsed[k]), capacity.of(k)) for k in OBSTACLE_TYPES if len(parsed[k]) > capacity.of(k)]
    if over:
        parts = [f"{n} {_PLURAL[k]} but capacity {c} (WorldCapacity.{_CAPACITY_FIELD[k]})" for k, n, c in over]
        need = ", ".join(f"{_CAPACITY_FIELD[k]}={n}" for k, n, _ in over)
        raise ValueError(f"{where}scene exceeds the world capacity: " + "; ".join(parts)
                         + f". Pass a larger capacity, e.g. WorldCapacity({need}).")


# ---- numpy <-> World ----

def world_from_parsed(parsed: Mapping[str, list], capacity: WorldCapacity, dtype=jnp.float32,
                      where: str = "") -> World:
    """World from `parse_obstacles` output; slots filled in order, the rest padded and masked."""
    check_capacity(parsed, capacity, where)
    arrays = _empty_numpy(capacity)
    names, meshes = {}, {}
    for kind in OBSTACLE_TYPES:
        entries = parsed[kind]
        names[kind] = tuple(e["name"] for e in entries)
        for i, e in enumerate(entries):
            if kind == "voxel":
                e = _voxel_fields(e, capacity.voxel_resolution, where)
                if "mesh" in e:
                    meshes[i] = e.pop("mesh")
            for field, value in e.items():
                if field != "name":
                    arrays[f"{kind}_{field}"][i] = value
            arrays[f"{kind}_mask"][i] = True
    world = _world_from_numpy(arrays, dtype, names=names)
    if meshes:
        object.__setattr__(world, "_meshes", meshes)
    return world


# mesh grids by (mesh bytes, padding, resolution), least recently used first: scenes reload without
# recomputing, and a long session that loads many meshes keeps at most _GRID_CACHE_SIZE grids
_GRID_CACHE: collections.OrderedDict = collections.OrderedDict()
_GRID_CACHE_SIZE = 64


COARSE_SPACING = 0.04  # m: grids coarser than this get a warning (worst error about a third of it)


def _voxel_fields(entry: dict, resolution: int, where: str = "") -> dict:
    """A parsed voxel or mesh entry -> the voxel slot's fields, its grid at `resolution`^3."""
    if "mesh" not in entry:
        out = {**entry, "sdf": _resample(entry["sdf"], resolution)}
    else:
        from jaxmotion.geometry.mesh_sdf import voxel_grid_from_mesh

        m = entry["mesh"]
        key = (hashlib.sha1(m["vertices"].tobytes() + m["faces"].tobytes()).hexdigest(), m["padding"], resolution)
        if key in _GRID_CACHE:
            _GRID_CACHE.move_to_end(key)
        else:
            _GRID_CACHE[key] = voxel_grid_from_mesh(m["vertices"], m["faces"], resolution, m["padding"])
            while len(_GRID_CACHE) > _GRID_CACHE_SIZE:
                _GRID_CACHE.popitem(last=False)
        out = {**entry, **_GRID_CACHE[key]}
    spacing = float(np.max(out["dims"])) / (resolution - 1)
    if spacing > COARSE_SPACING:
        import warnings

        kind = "mesh" if "mesh" in entry else "voxel"
        warnings.warn(f"{where}{kind} {entry['name']!r}: a {resolution}^3 grid over {np.round(out['dims'], 3).tolist()} m "
                      f"has {100 * spacing:.1f} cm spacing; distances near its edges can be off by about a third of "
                      f"that. Raise WorldCapacity.voxel_resolution or split the obstacle", stacklevel=4)
    return out


def _resample(sdf: np.ndarray, resolution: int) -> np.ndarray:
    """Trilinear resampling of a corner-aligned grid to `resolution` samples per axis."""
    if sdf.shape == (resolution,) * 3:
        return sdf
    from scipy.ndimage import map_coordinates

    axes = [np.linspace(0.0, n - 1.0, resolution) for n in sdf.shape]
    coords = np.stack(np.meshgrid(*axes, indexing="ij"))
    return map_coordinates(sdf, coords, order=1, mode="nearest")


def _empty_numpy(cap: WorldCapacity) -> dict[str, np.ndarray]:
    def poses(n):
        return np.tile(np.asarray(_PAD_POSE), (n, 1))

    return {
        "cuboid_pose": poses(cap.cuboids), "cuboid_dims": np.zeros((cap.cuboids, 3)),
        "cuboid_mask": np.zeros(cap.cuboids, bool),
        "cylinder_pose": poses(cap.cylinders), "cylinder_radius": np.zeros(cap.cylinders),
        "cylinder_height": np.zeros(cap.cylinders), "cylinder_mask": np.zeros(cap.cylinders, bool),
        "capsule_pose": poses(cap.capsules), "capsule_radius": np.zeros(cap.capsules),
        "capsule_length": np.zeros(cap.capsules), "capsule_mask": np.zeros(cap.capsules, bool),
        "sphere_center": np.full((cap.spheres, 3), PAD_POSITION), "sphere_radius": np.zeros(cap.spheres),
        "sphere_mask": np.zeros(cap.spheres, bool),
        "voxel_pose": poses(cap.voxels), "voxel_center": np.zeros((cap.voxels, 3)),
        "voxel_dims": np.zeros((cap.voxels, 3)), "voxel_sdf": np.zeros((cap.voxels,) + (cap.voxel_resolution,) * 3),
        "voxel_mask": np.zeros(cap.voxels, bool),
    }


def _empty_names() -> dict[str, tuple]:
    return {k: () for k in OBSTACLE_TYPES}


def _world_from_numpy(arrays: dict[str, np.ndarray], dtype, names) -> World:
    fields = {k: jnp.asarray(v) if v.dtype == bool else jnp.asarray(v, dtype=dtype) for k, v in arrays.items()}
    return World(**fields).with_names(names)


def world_to_obstacles(world: World) -> dict[str, dict[str, dict]]:
    """Host-side inverse of `from_obstacles` (valid slots only, name -> spec form).

    Voxel slots built from a mesh come back as `mesh` entries (the file path and scale, or the
    vertices and faces), the others as `voxel` entries with their samples."""
    a = {f.name: np.asarray(getattr(world, f.name)) for f in dataclasses.fields(world)}
    out = {}
    for kind in OBSTACLE_TYPES:
        kind_names = list(world.names.get(kind, ()))
        entries = {}
        for i in np.flatnonzero(a[f"{kind}_mask"]):
            name = kind_names[i] if i < len(kind_names) else f"{kind}{i}"
            if kind == "cuboid":
                spec = {"dims": a["cuboid_dims"][i].tolist(), "pose": a["cuboid_pose"][i].tolist()}
            elif kind == "cylinder":
                spec = {"radius": float(a["cylinder_radius"][i]), "height": float(a["cylinder_height"][i]),
                        "pose": a["cylinder_pose"][i].tolist()}
            elif kind == "capsule":
                spec = {"radius": float(a["capsule_radius"][i]), "length": float(a["capsule_length"][i]),
                        "pose": a["capsule_pose"][i].tolist()}
            elif kind == "sphere":
                spec = {"radius": float(a["sphere_radius"][i]), "position": a["sphere_center"][i].tolist()}
            elif i in world.meshes:
                m = world.meshes[i]
                spec = {"pose": a["voxel_pose"][i].tolist(), "padding": m["padding"]}
                if "file_path" in m:
                    spec.update({"file_path": m["file_path"], **({"scale": m["scale"]} if "scale" in m else {})})
                else:
                    spec.update({"vertices": m["vertices"].tolist(), "faces": m["faces"].tolist()})
                out.setdefault("mesh", {})[name] = spec
                continue
            else:
                spec = {"pose": a["voxel_pose"][i].tolist(), "center": a["voxel_center"][i].tolist(),
                        "dims": a["voxel_dims"][i].tolist(), "sdf": a["voxel_sdf"][i].tolist()}
            entries[name] = spec
        if entries:
            out[kind] = entries
    return out
