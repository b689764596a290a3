"""MJCF -> kinematic tree, through mujoco's compiler (bodies are links)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxmotion.geometry.rotation import np_quat_to_matrix
from jaxmotion.robot.model import FIXED, PRISMATIC, REVOLUTE
from jaxmotion.robot.tree import RobotLoadError, TreeJoint


def parse_mjcf(path: str | Path) -> tuple[list[TreeJoint], str]:
    """Returns (joints, root body). Free / ball joints and multi-joint bodies raise RobotLoadError."""
    import mujoco

    path = Path(path)
    if not path.is_file():
        raise RobotLoadError(f"MJCF file not found: {path}")
    try:
        m = mujoco.MjModel.from_xml_path(str(path))
    except Exception as e:
        raise RobotLoadError(f"{path}: malformed MJCF ({e})") from e
    joints = []
    for b in range(1, m.nbody):
        name = m.body(b).name or f"body{b}"
        parent = m.body(int(m.body_parentid[b])).name or ("world" if m.body_parentid[b] == 0 else
                                                          f"body{int(m.body_parentid[b])}")
        T = np.eye(4)
        T[:3, :3] = np_quat_to_matrix(m.body_quat[b])
        T[:3, 3] = m.body_pos[b]
        nj, adr = int(m.body_jntnum[b]), int(m.body_jntadr[b])
        if nj == 0:
            joints.append(TreeJoint(f"{name}_fixed", FIXED, parent, name, T, np.zeros(3)))
            continue
        if nj > 1:
            raise RobotLoadError(f"{path}: body {name!r} has {nj} joints; one joint per body is supported")
        jname = m.joint(adr).name or f"joint{adr}"
        jt = int(m.jnt_type[adr])
        if jt == mujoco.mjtJoint.mjJNT_FREE or jt == mujoco.mjtJoint.mjJNT_BALL:
            raise RobotLoadError(f"{path}: joint {jname!r} is a {'free' if jt == 0 else 'ball'} joint; "
                                 "floating and ball joints are not supported")
        kind = REVOLUTE if jt == mujoco.mjtJoint.mjJNT_HINGE else PRISMATIC
        lower, upper = -np.inf, np.inf
        if m.jnt_limited[adr]:
            lower, upper = (float(v) for v in m.jnt_range[adr])
        anchor = np.asarray(m.jnt_pos[adr], dtype=np.float64)
        axis = np.asarray(m.jnt_axis[adr], dtype=np.float64)
        if np.linalg.norm(anchor) < 1e-12:
            joints.append(TreeJoint(jname, kind, parent, name, T, axis, lower, upper))
        else:
            # body = parent * T * Trans(anchor) * Joint * Trans(-anchor): a virtual link carries the joint
            Ta = T.copy()
            Ta[:3, 3] = T[:3, 3] + T[:3, :3] @ anchor
            virtual = f"{name}__joint"
            joints.append(TreeJoint(jname, kind, parent, virtual, Ta, axis, lower, upper))
            back = np.eye(4)
            back[:3, 3] = -anchor
            joints.append(TreeJoint(f"{name}_anchor", FIXED, virtual, name, back, np.zeros(3)))
    root = m.body(0).name or "world"
    return joints, root
