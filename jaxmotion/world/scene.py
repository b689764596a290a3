"""Scene files (yml, format in scenes/README.md) -> World; `load_scene(path_or_name)`.

A scene file is a mapping with an `obstacles` section in either form `World.from_obstacles`
accepts (name -> spec mappings, as cuRobo / robometrics write them, or MotionBenchMaker lists),
plus optional metadata: `name`, `description`, `source`, `license`, `robot`, `capacity` and
`problems` (start / goal pairs for demos and tests; returned as plain data by `read_scene`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

import jax.numpy as jnp
import yaml

from jaxmotion.world.world import (World, WorldCapacity, _entries, default_capacity, parse_obstacles,
                                   world_from_parsed, world_to_obstacles)

SCENES_DIR = Path(__file__).resolve().parents[2] / "scenes"

_KEYS = {"name", "description", "source", "license", "robot", "capacity", "obstacles", "problems"}
_CAPACITY_KEYS = {f.name for f in dataclasses.fields(WorldCapacity)}
_FIELD_ORDER = ("dims", "radius", "height", "length", "center", "pose")  # order written by dump_scene


@dataclasses.dataclass(frozen=True)
class Scene:
    """A loaded scene file: the World plus its host-side metadata."""

    name: str
    world: World
    path: Path
    description: str = ""
    source: str = ""
    robot: str | None = None
    problems: tuple = ()  # raw mappings from the file (start, goal, goal_pose, ...)

    @property
    def names(self) -> dict[str, tuple[str, ...]]:
        return self.world.names


def available_scenes() -> list[str]:
    """Names of the bundled scenes (files in scenes/)."""
    if not SCENES_DIR.is_dir():
        return []
    return sorted(p.stem for p in SCENES_DIR.glob("*.yml"))


def _resolve(path_or_name: str | Path) -> Path:
    p = Path(path_or_name)
    if p.is_file():
        return p
    for cand in (SCENES_DIR / f"{path_or_name}.yml", SCENES_DIR / f"{path_or_name}.yaml",
                 SCENES_DIR / str(path_or_name)):
        if cand.is_file():
            return cand
    raise FileNotFoundError(f"no scene {str(path_or_name)!r}: not a file and not a bundled scene "
                            f"{available_scenes()} in {SCENES_DIR}")


def _capacity(value, where: str) -> WorldCapacity:
    if not isinstance(value, Mapping):
        raise ValueError(f"{where}capacity must be a mapping like {{cuboids: 64}}, got {value!r}")
    unknown = set(value) - _CAPACITY_KEYS
    if unknown:
        raise ValueError(f"{where}capacity: unknown keys {sorted(unknown)}; allowed: {sorted(_CAPACITY_KEYS)}")
    return WorldCapacity(**{k: value[k] for k in value})


def read_scene(path_or_name: str | Path, capacity: WorldCapacity | None = None, dtype=None) -> Scene:
    """Parse a scene file (or bundled scene name) into a `Scene`.

    Capacity precedence: the `capacity` argument, else the file's `capacity`, else the
    `WorldCapacity()` default (with a voxel slot per voxel / mesh entry). Keep the default for
    scenes you want to swap without recompiling. Relative mesh and `.npy` paths in the file are
    resolved against the file's folder.

    Raises:
        FileNotFoundError: no such file or bundled scene.
        ValueError: malformed yml, unknown keys, malformed obstacle entries, capacity overflow
            (messages start with the file name).
    """
    path = _resolve(path_or_name)
    where = f"{path.name}: "
    try:
        cfg = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ValueError(f"{where}malformed yml ({e})") from e
    if not isinstance(cfg, Mapping):
        raise ValueError(f"{where}a scene file must be a mapping with an 'obstacles' section")
    unknown = set(cfg) - _KEYS
    if unknown:
        raise ValueError(f"{where}unknown keys {sorted(unknown)}; allowed: {sorted(_KEYS)}")
    if "obstacles" not in cfg:
        raise ValueError(f"{where}missing the 'obstacles' section")
    parsed = parse_obstacles(cfg["obstacles"] or {}, where, base_dir=path.parent)
    cap = capacity or (_capacity(cfg["capacity"], where) if "capacity" in cfg else default_capacity(parsed))
    world = world_from_parsed(parsed, cap, jnp.float32 if dtype is None else dtype, where)
    problems = cfg.get("problems") or ()
    if not isinstance(problems, (list, tuple)) or not all(isinstance(p, Mapping) for p in problems):
        raise ValueError(f"{where}problems must be a list of mappings")
    return Scene(name=str(cfg.get("name", path.stem)), world=world, path=path,
                 description=str(cfg.get("description", "") or ""), source=str(cfg.get("source", "") or ""),
                 robot=cfg.get("robot"), problems=tuple(problems))


def load_scene(path_or_name: str | Path, capacity: WorldCapacity | None = None, dtype=None) -> World:
    """Load a scene file, or a bundled scene by name (e.g. "franka_table"), as a World.

    Example:
        >>> world = load_scene("franka_table")
        >>> int(world.n_obstacles) > 0
        True
    """
    return read_scene(path_or_name, capacity=capacity, dtype=dtype).world


def _plain(v):
    """numpy / nested values -> yml-safe python lists and floats."""
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    return v


def dump_scene(path: str | Path, obstacles: Mapping[str, Any] | World, name: str, description: str = "",
               source: str = "", robot: str | None = None, problems=(), license: str = "") -> Path:
    """Write a scene file (name -> spec form) from an obstacle dict or a World; returns the path."""
    if isinstance(obstacles, World):
        obstacles = world_to_obstacles(obstacles)
    parsed = parse_obstacles(obstacles)  # validate before writing
    out_obs = {}
    for kind in ("voxel", "mesh"):  # written as given (arrays as nested lists)
        for name, spec in _entries(kind, obstacles.get(kind), ""):  # the names parse_obstacles gave
            out_obs.setdefault(kind, {})[name] = {k: _plain(v) for k, v in spec.items() if k != "name"}
    for kind, entries in parsed.items():
        if not entries or kind == "voxel":
            continue
        section = {}
        for e in entries:
            spec = {k: (e[k].tolist() if hasattr(e[k], "tolist") else e[k]) for k in _FIELD_ORDER if k in e}
            if kind == "sphere":
                spec = {"radius": spec["radius"], "position": spec["center"]}
            section[e["name"]] = spec
        out_obs[kind] = section
    doc = {"name": name}
    for key, value in (("description", description), ("source", source), ("license", license), ("robot", robot)):
        if value:
            doc[key] = value
    doc["obstacles"] = out_obs
    if problems:
        doc["problems"] = [dict(p) for p in problems]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=110))
    return path
