"""The World pytree: obstacles as fixed-capacity, masked arrays per primitive type.

Each primitive type has its own padded arrays and a boolean validity mask. Capacities are the
array shapes, so a jitted function of a World compiles once per `WorldCapacity`; moving, resizing,
adding or removing obstacles within the capacity is new data, never a new compile. Padded slots
are harmless twice over: masked out, and parked far away with zero size.

Obstacle order, wherever obstacles are stacked into one axis (`obstacle_sdf`, kernels):
`PRIMITIVE_TYPES` order, i.e. all cuboid slots, then cylinders, capsules, spheres. A new type
(meshes, voxel distance fields) adds its own padded fields and mask, a `WorldCapacity` entry, its
parsing (`_REQUIRED`, `_ALLOWED`, `_parse_entry`), a `local_transforms` entry and a distance
function in `jaxmotion.costs.collision`; the costs iterate over types and need no other change.

Obstacle names are host-side metadata, not part of the pytree: builders attach them as a plain
attribute (`world.names`), `World.replace` keeps them, and a World rebuilt by a JAX transform
(jit outputs, tree_map, vmap) has none. Renaming obstacles therefore never recompiles.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from jaxmotion._pytree import pytree_dataclass
from jaxmotion.geometry.rotation import np_matrix_to_quat, np_quat_to_matrix, quat_normalize, quat_to_matrix

PRIMITIVE_TYPES = ("cuboid", "cylinder", "capsule", "sphere")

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

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise ValueError(f"WorldCapacity.{f.name} must be a non-negative int, got {v!r}")

    def of(self, kind: str) -> int:
        return getattr(self, _CAPACITY_FIELD[kind])

    def fits(self, counts: Mapping[str, int]) -> "WorldCapacity":
        """The smallest-change capacity that holds `counts` (type -> number): max of both, per type."""
        return WorldCapacity(**{_CAPACITY_FIELD[k]: max(self.of(k), int(counts.get(k, 0))) for k in PRIMITIVE_TYPES})


_CAPACITY_FIELD = {"cuboid": "cuboids", "cylinder": "cylinders", "capsule": "capsules", "sphere": "spheres"}
_PLURAL = {"cuboid": "cuboids", "cylinder": "cylinders", "capsule": "capsules", "sphere": "spheres"}


@pytree_dataclass
class World:
    """Obstacles in the robot's base frame; poses [x, y, z, qw, qx, qy, qz].

    Shapes: Nc cuboid, Ny cylinder, Nk capsule and Ns sphere slots (`WorldCapacity`).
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

    # ---- construction ----

    @staticmethod
    def empty(capacity: WorldCapacity | None = None, dtype=jnp.float32) -> "World":
        """A world with every slot padded and masked out."""
        cap = capacity or WorldCapacity()
        return _world_from_numpy(_empty_numpy(cap), dtype, names=_empty_names())

    @staticmethod
    def from_obstacles(obstacles: Mapping[str, Any], capacity: WorldCapacity | None = None,
                       dtype=jnp.float32) -> "World":
        """Build a World from an obstacle dict (host side, before tracing).

        Accepts both forms found in the wild:
          * MotionBenchMaker JSON: `{"cuboid": [{"name", "dims", "pose"}, ...], "cylinder":
            [{"name", "height", "radius", "pose"}], "sphere": [{"name", "radius", "pose"}]}`
          * robometrics / cuRobo WorldConfig yml: `{"cuboid": {name: {"dims", "pose"}},
            "cylinder": {name: {"radius", "height", "pose"}}, ...}`
        plus `capsule` entries (`{radius, length, pose}` or cuRobo's `{radius, base, tip, pose}`)
        and spheres given by `position` instead of `pose`. Cuboid dims and cylinder heights are
        FULL lengths; poses are 7 numbers [x, y, z, qw, qx, qy, qz] or 3 (position only).

        Raises:
            ValueError: unknown obstacle type or key, malformed entry (naming it), duplicate
                names, or more obstacles of a type than `capacity` holds.
        """
        return world_from_parsed(parse_obstacles(obstacles), capacity or WorldCapacity(), dtype)

    # ---- queries ----

    @property
    def capacity(self) -> WorldCapacity:
        return WorldCapacity(cuboids=self.cuboid_mask.shape[-1], cylinders=self.cylinder_mask.shape[-1],
                             capsules=self.capsule_mask.shape[-1], spheres=self.sphere_mask.shape[-1])

    @property
    def n_obstacles(self) -> jax.Array:
        """Number of valid obstacles over all types (int32 array; traceable, batched worlds give (...))."""
        return sum(jnp.sum(self.mask(k), axis=-1, dtype=jnp.int32) for k in PRIMITIVE_TYPES)

    def counts(self) -> dict[str, int]:
        """Valid obstacles per type (host side, needs concrete masks of one world)."""
        return {k: int(np.sum(np.asarray(self.mask(k)))) for k in PRIMITIVE_TYPES}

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
        local `R @ x + t`. Spheres get R = I and t = -centre. Quaternions are normalised here, so
        unnormalised user poses are fine.
        """
        out = {}
        for kind in PRIMITIVE_TYPES:
            if kind == "sphere":
                c = self.sphere_center
                R = jnp.broadcast_to(jnp.eye(3, dtype=c.dtype), c.shape[:-1] + (3, 3))
                out[kind] = (R, -c)
                continue
            pose = getattr(self, f"{kind}_pose")
            R = jnp.swapaxes(quat_to_matrix(quat_normalize(pose[..., 3:7])), -1, -2)
            t = -jnp.einsum("...ij,...j->...i", R, pose[..., :3], precision=jax.lax.Precision.HIGHEST)
            out[kind] = (R, t)
        return out

    # ---- names (host-side metadata) ----

    @property
    def names(self) -> dict[str, tuple[str, ...]]:
        """`{kind: names of the used slots, in slot order}`; empty dict when unknown."""
        return getattr(self, "_names", None) or {}

    def with_names(self, names: Mapping[str, tuple[str, ...]]) -> "World":
        w = dataclasses.replace(self)
        object.__setattr__(w, "_names", {k: tuple(v) for k, v in names.items()})
        return w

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


def _replace_keeping_names(self, **changes):
    w = dataclasses.replace(self, **changes)
    names = getattr(self, "_names", None)
    if names:
        object.__setattr__(w, "_names", names)
    return w


World.replace = _replace_keeping_names  # names survive `world.replace(...)`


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
}
_ALLOWED = {
    "cuboid": {"name", "dims", "pose", "color"},
    "cylinder": {"name", "radius", "height", "pose", "color"},
    "capsule": {"name", "radius", "length", "pose", "base", "tip", "color"},
    "sphere": {"name", "radius", "pose", "position", "color"},
}
_NOT_YET = {"mesh", "meshes", "voxel", "voxels", "blox", "nvblox", "pointcloud"}


def _check_kind(kind: str) -> str:
    if kind not in PRIMITIVE_TYPES:
        raise KeyError(f"unknown obstacle type {kind!r}; types: {list(PRIMITIVE_TYPES)}")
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


def parse_obstacles(obstacles: Mapping[str, Any], where: str = "") -> dict[str, list[dict]]:
    """Validate an obstacle dict -> `{kind: [{name, <field>: numpy value, ...}]}` in World fields.

    `where` prefixes error messages (e.g. a file name).
    """
    if not isinstance(obstacles, Mapping):
        raise ValueError(f"{where}obstacles must be a mapping of type -> obstacles, got {type(obstacles).__name__}")
    for key in obstacles:
        if key in _NOT_YET:
            raise ValueError(f"{where}obstacle type {key!r} is not supported yet (primitives only: "
                             f"{list(PRIMITIVE_TYPES)})")
        if key not in PRIMITIVE_TYPES:
            raise ValueError(f"{where}unknown obstacle type {key!r}; types: {list(PRIMITIVE_TYPES)}")
    parsed = {k: [] for k in PRIMITIVE_TYPES}
    seen = {}
    for kind in PRIMITIVE_TYPES:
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
            parsed[kind].append(_parse_entry(kind, name, spec, what))
    return parsed


def _parse_entry(kind: str, name: str, spec: Mapping, what: str) -> dict:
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


def check_capacity(parsed: Mapping[str, list], capacity: WorldCapacity, where: str = "") -> None:
    """ValueError naming each type whose count exceeds its capacity."""
    over = [(k, len(parsed[k]), capacity.of(k)) for k in PRIMITIVE_TYPES if len(parsed[k]) > capacity.of(k)]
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
    names = {}
    for kind in PRIMITIVE_TYPES:
        entries = parsed[kind]
        names[kind] = tuple(e["name"] for e in entries)
        for i, e in enumerate(entries):
            for field, value in e.items():
                if field != "name":
                    arrays[f"{kind}_{field}"][i] = value
            arrays[f"{kind}_mask"][i] = True
    return _world_from_numpy(arrays, dtype, names=names)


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
    }


def _empty_names() -> dict[str, tuple]:
    return {k: () for k in PRIMITIVE_TYPES}


def _world_from_numpy(arrays: dict[str, np.ndarray], dtype, names) -> World:
    fields = {k: jnp.asarray(v) if v.dtype == bool else jnp.asarray(v, dtype=dtype) for k, v in arrays.items()}
    return World(**fields).with_names(names)


def world_to_obstacles(world: World) -> dict[str, dict[str, dict]]:
    """Host-side inverse of `from_obstacles` (valid slots only, name -> spec form)."""
    a = {f.name: np.asarray(getattr(world, f.name)) for f in dataclasses.fields(world)}
    out = {}
    for kind in PRIMITIVE_TYPES:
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
            else:
                spec = {"radius": float(a["sphere_radius"][i]), "position": a["sphere_center"][i].tolist()}
            entries[name] = spec
        if entries:
            out[kind] = entries
    return out
