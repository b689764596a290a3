"""World model: obstacles as padded, masked arrays (primitives and voxel distance fields); scene files."""

from jaxmotion.world.scene import SCENES_DIR, Scene, available_scenes, dump_scene, load_scene, read_scene
from jaxmotion.world.world import (FAR_DISTANCE, OBSTACLE_TYPES, PAD_POSITION, PRIMITIVE_TYPES, World, WorldCapacity,
                                   default_capacity, parse_obstacles, stack_worlds, world_to_obstacles)

__all__ = ["World", "WorldCapacity", "PRIMITIVE_TYPES", "OBSTACLE_TYPES", "default_capacity", "FAR_DISTANCE", "PAD_POSITION", "stack_worlds",
           "parse_obstacles", "world_to_obstacles", "Scene", "load_scene", "read_scene", "dump_scene",
           "available_scenes", "SCENES_DIR"]
