"""Robot config yml (format: robots/README.md) -> Robot; `load_robot(name_or_path)`."""

from __future__ import annotations

from pathlib import Path

import yaml

from jaxmotion.robot.model import Robot
from jaxmotion.robot.mjcf import parse_mjcf
from jaxmotion.robot.tree import RobotLoadError, TreeJoint, build_robot
from jaxmotion.robot.urdf import parse_urdf
from jaxmotion.robot.model import FIXED
from jaxmotion.geometry.rotation import np_quat_to_matrix

import numpy as np

ROBOTS_DIR = Path(__file__).resolve().parents[2] / "robots"

_KEYS = {"name", "model", "base_link", "tool_frames", "velocity_limit", "acceleration_limit", "jerk_limit",
         "retract", "lock_joints", "collision_spheres", "self_collision_ignore", "self_collision_buffer",
         "extra_links", "description"}


def available_robots() -> list[str]:
    return sorted(p.name for p in ROBOTS_DIR.iterdir() if p.is_dir() and (p / f"{p.name}.yml").is_file())


def robot_urdf(robot: Robot) -> Path:
    """The URDF of a bundled robot (`robots/<name>/<name>.yml`'s model). Raises ValueError when the
    robot is not bundled or is an MJCF robot (callers that read collision geometry take `urdf=`)."""
    cfg_path = ROBOTS_DIR / robot.name / f"{robot.name}.yml"
    if not cfg_path.is_file():
        raise ValueError(f"no bundled robot config for {robot.name!r} ({cfg_path}); pass urdf=...")
    model = yaml.safe_load(cfg_path.read_text())["model"]
    path = (cfg_path.parent / model).resolve()
    if path.suffix != ".urdf":
        raise ValueError(f"{robot.name!r} is not a URDF robot ({path.name}); pass urdf=...")
    return path


def load_robot(name_or_path: str | Path) -> Robot:
    """Load a robot by bundled name (a folder under robots/) or by the path of a robot config yml.

    Example:
        >>> robot = load_robot("franka_panda")
        >>> robot.dof
        7
    """
    p = Path(name_or_path)
    if p.suffix in (".yml", ".yaml"):
        path = p
    elif (ROBOTS_DIR / str(name_or_path) / f"{name_or_path}.yml").is_file():
        path = ROBOTS_DIR / str(name_or_path) / f"{name_or_path}.yml"
    elif p.is_dir() and (p / f"{p.name}.yml").is_file():
        path = p / f"{p.name}.yml"
    else:
        raise RobotLoadError(f"unknown robot {str(name_or_path)!r}: not a config yml and not one of "
                             f"{available_robots()}")
    if not path.is_file():
        raise RobotLoadError(f"robot config not found: {path}")
    try:
        cfg = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise RobotLoadError(f"{path}: malformed yml ({e})") from e
    if not isinstance(cfg, dict):
        raise RobotLoadError(f"{path}: a robot config must be a mapping")
    unknown = set(cfg) - _KEYS
    if unknown:
        raise RobotLoadError(f"{path}: unknown keys {sorted(unknown)}; allowed: {sorted(_KEYS)}")
    for key in ("model", "base_link", "tool_frames"):
        if key not in cfg:
            raise RobotLoadError(f"{path}: missing required key {key!r}")
    model = (path.parent / cfg["model"]).resolve()
    spheres = {link: [(list(map(float, s["center"])), float(s["radius"])) for s in items]
               for link, items in (cfg.get("collision_spheres") or {}).items()}
    kwargs = dict(
        tool_frames=list(cfg["tool_frames"]),
        spheres=spheres,
        lock_joints=cfg.get("lock_joints") or {},
        retract=cfg.get("retract"),
        velocity_limit=cfg.get("velocity_limit"),
        acceleration_limit=cfg.get("acceleration_limit", 15.0),
        jerk_limit=cfg.get("jerk_limit", 500.0),
        self_collision_ignore=cfg.get("self_collision_ignore") or {},
        self_collision_buffer=cfg.get("self_collision_buffer") or {},
        extra_links=cfg.get("extra_links") or {},
        name=cfg.get("name", path.stem),
    )
    if model.suffix == ".urdf":
        return from_urdf(model, cfg["base_link"], source=str(path), **kwargs)
    if model.suffix == ".xml":
        return from_mjcf(model, cfg["base_link"], source=str(path), **kwargs)
    raise RobotLoadError(f"{path}: model {model.name!r} must be a .urdf or an MJCF .xml")


def from_urdf(path, base_link: str | None = None, tool_frames=None, extra_links=None, name=None,
              source=None, **kwargs) -> Robot:
    """A Robot from a URDF (yourdfpy). Unknown links / joints and floating joints raise RobotLoadError."""
    joints, root = parse_urdf(path)
    return _assemble(joints, root, path, base_link, tool_frames, extra_links, name, source, **kwargs)


def from_mjcf(path, base_link: str | None = None, tool_frames=None, extra_links=None, name=None,
              source=None, **kwargs) -> Robot:
    """A Robot from an MJCF file (mujoco compiler); bodies are links."""
    joints, root = parse_mjcf(path)
    return _assemble(joints, root, path, base_link, tool_frames, extra_links, name, source, **kwargs)


def _assemble(joints, root, path, base_link, tool_frames, extra_links, name, source, **kwargs) -> Robot:
    source = source or str(path)
    joints = list(joints) + _extra_link_joints(extra_links or {}, source)
    base = base_link or root
    if tool_frames is None:  # the deepest link of the chain
        tool_frames = [joints[-1].child] if joints else [base]
    return build_robot(name or Path(path).stem, joints, base, list(tool_frames), source=source, **kwargs)


def _extra_link_joints(extra: dict, source: str) -> list[TreeJoint]:
    out = []
    for link, spec in extra.items():
        if "parent" not in spec:
            raise RobotLoadError(f"{source}: extra link {link!r} needs a 'parent'")
        pose = np.asarray(spec.get("pose", [0, 0, 0, 1, 0, 0, 0]), dtype=np.float64)
        if pose.shape != (7,):
            raise RobotLoadError(f"{source}: extra link {link!r} pose must be [x, y, z, qw, qx, qy, qz]")
        T = np.eye(4)
        T[:3, :3] = np_quat_to_matrix(pose[3:])
        T[:3, 3] = pose[:3]
        out.append(TreeJoint(f"{link}_joint", FIXED, spec["parent"], link, T, np.zeros(3)))
    return out
