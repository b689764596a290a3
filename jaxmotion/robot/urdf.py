"""URDF -> kinematic tree, through yourdfpy."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxmotion.robot.model import FIXED, PRISMATIC, REVOLUTE
from jaxmotion.robot.tree import RobotLoadError, TreeJoint

_TYPES = {"fixed": FIXED, "revolute": REVOLUTE, "continuous": REVOLUTE, "prismatic": PRISMATIC}


def parse_urdf(path: str | Path) -> tuple[list[TreeJoint], str]:
    """Returns (joints, root link). Floating / planar joints and malformed files raise RobotLoadError."""
    import yourdfpy

    path = Path(path)
    if not path.is_file():
        raise RobotLoadError(f"URDF file not found: {path}")
    try:
        urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    except Exception as e:  # yourdfpy raises assorted lxml / attribute errors
        raise RobotLoadError(f"{path}: malformed URDF ({type(e).__name__}: {e})") from e
    robot = urdf.robot
    if robot is None or not robot.links:
        raise RobotLoadError(f"{path}: malformed URDF (no links)")
    link_names = {l.name for l in robot.links}
    joints = []
    for j in robot.joints:
        if j.type not in _TYPES:
            raise RobotLoadError(f"{path}: joint {j.name!r} has unsupported type {j.type!r} "
                                 "(floating and planar joints are not supported)")
        for end in (j.parent, j.child):
            if end not in link_names:
                raise RobotLoadError(f"{path}: joint {j.name!r} refers to unknown link {end!r}")
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64)
        axis = np.array([1.0, 0.0, 0.0]) if j.axis is None else np.asarray(j.axis, dtype=np.float64)
        lower, upper, vel = -np.inf, np.inf, np.inf
        if j.limit is not None:
            if j.type != "continuous":
                lower = -np.inf if j.limit.lower is None else float(j.limit.lower)
                upper = np.inf if j.limit.upper is None else float(j.limit.upper)
            if j.limit.velocity is not None:
                vel = float(j.limit.velocity)
        elif j.type in ("revolute", "prismatic"):
            raise RobotLoadError(f"{path}: {j.type} joint {j.name!r} has no <limit>")
        if lower > upper:
            raise RobotLoadError(f"{path}: joint {j.name!r} has lower limit {lower} > upper {upper}")
        mimic = None
        if j.mimic is not None:
            mimic = (j.mimic.joint, float(j.mimic.multiplier if j.mimic.multiplier is not None else 1.0),
                     float(j.mimic.offset if j.mimic.offset is not None else 0.0))
        joints.append(TreeJoint(j.name, _TYPES[j.type], j.parent, j.child, origin, axis, lower, upper, vel, mimic))
    children = {j.child for j in joints}
    roots = [l.name for l in robot.links if l.name not in children]
    if len(roots) != 1:
        raise RobotLoadError(f"{path}: expected one root link, found {roots}")
    names = [j.name for j in joints]
    for j in joints:
        if j.mimic is not None and j.mimic[0] not in names:
            raise RobotLoadError(f"{path}: mimic joint {j.name!r} follows unknown joint {j.mimic[0]!r}")
    return joints, roots[0]
