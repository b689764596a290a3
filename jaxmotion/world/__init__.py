"""World model: obstacles as padded, masked primitive arrays; scene files."""

from jaxmotion.world.scene import SCENES_DIR, Scene, available_scenes, dump_scene, load_scene, read_scene
from jaxmotion.world.world import (FAR_DISTANCE, PAD_POSITION, PRIMITIVE_TYPES, World, WorldCapacity,
                                   parse_obstacles, stack_worlds, world_to_obstacles)

__all__ = ["World", "WorldCapacity", "PRIMITIVE_TYPES", "FAR_DISTANCE", "PAD_POSITION", "stack_worlds",
           "parse_obstacles", "world_to_obstacles", "Scene", "load_scene", "read_scene", "dump_scene",
           "available_scenes", "SCENES_DIR"]
