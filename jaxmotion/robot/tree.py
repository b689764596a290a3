"""Host-side kinematic tree description shared by the URDF and MJCF parsers.

A parser produces a `TreeJoint` per child link (float64 numpy); `build_robot` turns the tree plus
collision spheres, tool frames and locked joints into the `Robot` pytree.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict

import numpy as np

from jaxmotion._pytree import StaticArray
from jaxmotion.robot.model import FIXED, Robot, as_float_array


class RobotLoadError(ValueError):
    """A robot model or config cannot be loaded; the message names the file / joint / link."""


@dataclasses.dataclass
class TreeJoint:
    name: str
    type: int  # FIXED / REVOLUTE / PRISMATIC
    parent: str
    child: str
    origin: np.ndarray  # (4, 4) parent link -> joint frame
    axis: np.ndarray  # (3,)
    lower: float = -np.inf
    upper: float = np.inf
    velocity: float = np.inf
    mimic: tuple | None = None  # (master joint name, multiplier, offset)


def build_robot(
    name: str,
    joints: list[TreeJoint],
    base_link: str,
    tool_frames: list[str],
    spheres: dict[str, list[tuple[list[float], float]]] | None = None,
    lock_joints: dict[str, float] | None = None,
    retract: list[float] | None = None,
    velocity_limit=None,
    acceleration_limit=15.0,
    jerk_limit=500.0,
    self_collision_ignore: dict[str, list[str]] | None = None,
    self_collision_buffer: dict[str, float] | None = None,
    source: str = "<model>",
) -> Robot:
    """Assemble a `Robot` from a parsed tree. Errors name the offending joint / link / file."""
    spheres = spheres or {}
    lock_joints = dict(lock_joints or {})
    by_child: dict[str, TreeJoint] = {}
    children: dict[str, list[TreeJoint]] = defaultdict(list)
    for j in joints:
        if j.child in by_child:
            raise RobotLoadError(
                f"{source}: link {j.child!r} has two parent joints ({by_child[j.child].name!r}, {j.name!r}): "
                "closed kinematic loops are not supported")
        by_child[j.child] = j
        children[j.parent].append(j)
    known_links = {j.child for j in joints} | {j.parent for j in joints} | {base_link}
    if base_link not in known_links:
        raise RobotLoadError(f"{source}: unknown base link {base_link!r}")

    # depth-first pre-order from the base, children in file order: parents come before children and
    # each branch's joints stay contiguous (a dual arm's q is [arm 0, arm 1], not interleaved)
    link_names = [base_link]
    tree_joints: list[TreeJoint | None] = [None]
    stack = list(reversed(children.get(base_link, [])))
    while stack:
        j = stack.pop()
        if j.child in link_names:
            raise RobotLoadError(f"{source}: joint {j.name!r} closes a kinematic loop at {j.child!r}")
        link_names.append(j.child)
        tree_joints.append(j)
        stack.extend(reversed(children.get(j.child, [])))
    index = {n: i for i, n in enumerate(link_names)}
    for where, names in (("tool frame", tool_frames), ("collision spheres", spheres.keys()),
                         ("self_collision_buffer", (self_collision_buffer or {}).keys())):
        for n in names:
            if n not in index:
                raise RobotLoadError(f"{source}: {where} names unknown link {n!r} (links under "
                                     f"{base_link!r}: {link_names})")
    joint_by_name = {j.name: j for j in tree_joints if j is not None}
    for n in lock_joints:
        if n not in joint_by_name or joint_by_name[n].type == FIXED:
            raise RobotLoadError(f"{source}: lock_joints names unknown or fixed joint {n!r}")

    actuated = [j for j in tree_joints if j is not None and j.type != FIXED and j.mimic is None
                and j.name not in lock_joints]
    dof_index = {j.name: k for k, j in enumerate(actuated)}
    n = len(link_names)
    origin_pos = np.zeros((n, 3))
    origin_rot = np.tile(np.eye(3), (n, 1, 1))
    axis = np.zeros((n, 3))
    axis[:, 2] = 1.0
    mult = np.zeros(n)
    offset = np.zeros(n)
    jtype = [FIXED] * n
    source_idx = [-1] * n
    parent = [-1] * n
    for i, j in enumerate(tree_joints):
        if j is None:
            continue
        parent[i] = index[j.parent]
        origin_pos[i] = j.origin[:3, 3]
        origin_rot[i] = j.origin[:3, :3]
        if j.type == FIXED:
            continue
        a = np.asarray(j.axis, dtype=np.float64)
        if np.linalg.norm(a) < 1e-12:
            raise RobotLoadError(f"{source}: joint {j.name!r} has a zero axis")
        axis[i] = a / np.linalg.norm(a)
        jtype[i] = j.type
        if j.name in lock_joints:
            offset[i] = float(lock_joints[j.name])
        elif j.mimic is not None:
            master, m, o = j.mimic
            if master in lock_joints:
                offset[i] = m * float(lock_joints[master]) + o
            elif master not in dof_index:
                raise RobotLoadError(f"{source}: mimic joint {j.name!r} follows unknown/fixed joint {master!r}")
            else:
                source_idx[i] = dof_index[master]
                mult[i], offset[i] = m, o
        else:
            source_idx[i] = dof_index[j.name]
            mult[i] = 1.0

    dof = len(actuated)
    lower = np.array([j.lower for j in actuated], dtype=np.float64)
    upper = np.array([j.upper for j in actuated], dtype=np.float64)
    # continuous joints: a finite range keeps seeding and bound costs well defined
    lower = np.where(np.isfinite(lower), lower, -2 * np.pi)
    upper = np.where(np.isfinite(upper), upper, 2 * np.pi)
    if velocity_limit is None:
        vel = np.array([j.velocity for j in actuated], dtype=np.float64)
        vel = np.where(np.isfinite(vel) & (vel > 0), vel, 2.0)
    else:
        vel = _per_joint(velocity_limit, dof, "velocity_limit", source)
    acc = _per_joint(acceleration_limit, dof, "acceleration_limit", source)
    jerk = _per_joint(jerk_limit, dof, "jerk_limit", source)
    if retract is None:
        ret = np.clip(np.zeros(dof), lower, upper)
    else:
        ret = np.asarray(retract, dtype=np.float64)
        if ret.shape != (dof,):
            raise RobotLoadError(f"{source}: retract has {ret.size} values, robot has {dof} actuated joints "
                                 f"{[j.name for j in actuated]}")
        if np.any(ret < lower - 1e-9) or np.any(ret > upper + 1e-9):
            raise RobotLoadError(f"{source}: retract {ret.tolist()} is outside the joint limits")

    centers, radii, sphere_link = [], [], []
    for link in link_names:  # sphere order follows link order
        for c, r in spheres.get(link, []):
            if r <= 0:  # cuRobo marks disabled spheres with a negative radius
                continue
            centers.append(c)
            radii.append(r)
            sphere_link.append(index[link])
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64)
    sphere_link = np.asarray(sphere_link, dtype=np.int32)
    buffers = self_collision_buffer or {}
    buf = np.array([buffers.get(link_names[k], 0.0) for k in sphere_link], dtype=np.float64)
    pairs = self_collision_pair_table(link_names, sphere_link, self_collision_ignore or {}, source)

    return Robot(
        joint_origin_pos=as_float_array(origin_pos),
        joint_origin_rot=as_float_array(origin_rot),
        joint_axis=as_float_array(axis),
        joint_multiplier=as_float_array(mult),
        joint_offset=as_float_array(offset),
        lower=as_float_array(lower),
        upper=as_float_array(upper),
        velocity_limit=as_float_array(vel),
        acceleration_limit=as_float_array(acc),
        jerk_limit=as_float_array(jerk),
        retract=as_float_array(ret),
        sphere_centers=as_float_array(centers),
        sphere_radii=as_float_array(radii),
        self_collision_buffer=as_float_array(buf),
        name=name,
        link_names=tuple(link_names),
        joint_names=tuple(j.name for j in actuated),
        parent=tuple(parent),
        joint_type=tuple(jtype),
        joint_source=tuple(source_idx),
        sphere_link=StaticArray(sphere_link),
        tool_links=tuple(index[t] for t in tool_frames),
        self_collision_pairs=StaticArray(pairs),
        locked_joints=tuple(sorted((k, float(v)) for k, v in lock_joints.items())),
    )


def self_collision_pair_table(link_names, sphere_link, ignore: dict[str, list[str]], source: str) -> np.ndarray:
    """(P, 2) sphere pairs on different links whose link pair is not ignored."""
    index = {n: i for i, n in enumerate(link_names)}
    skip = set()
    for a, bs in ignore.items():
        for b in bs:
            # ignore lists may name links that this robot does not have (cuRobo's panda_link8): skip them
            if a in index and b in index:
                skip.add((index[a], index[b]))
                skip.add((index[b], index[a]))
    pairs = []
    for i in range(len(sphere_link)):
        for j in range(i + 1, len(sphere_link)):
            li, lj = int(sphere_link[i]), int(sphere_link[j])
            if li != lj and (li, lj) not in skip:
                pairs.append((i, j))
    return np.asarray(pairs, dtype=np.int32).reshape(-1, 2)


def _per_joint(value, dof: int, what: str, source: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(dof, float(a))
    if a.shape != (dof,):
        raise RobotLoadError(f"{source}: {what} must be a scalar or {dof} values, got {a.shape}")
    if np.any(a <= 0):
        raise RobotLoadError(f"{source}: {what} must be positive, got {a.tolist()}")
    return a
