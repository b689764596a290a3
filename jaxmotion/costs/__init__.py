"""Cost terms: pure functions over seeds x timesteps x spheres (or joints)."""

from jaxmotion.costs.collision import (DEFAULT_ACTIVATION_DISTANCE, DEFAULT_SWEEP_STEPS, in_collision,
                                       obstacle_sdf, obstacle_sdf_and_grad, point_world_distance,
                                       point_world_distance_and_direction, self_collision_cost,
                                       self_collision_distance, smooth_penetration, sphere_world_distance,
                                       swept_world_collision_cost, world_collision_cost)

__all__ = ["world_collision_cost", "swept_world_collision_cost", "self_collision_cost", "self_collision_distance",
           "sphere_world_distance", "point_world_distance", "point_world_distance_and_direction", "obstacle_sdf",
           "obstacle_sdf_and_grad", "smooth_penetration", "in_collision", "DEFAULT_ACTIVATION_DISTANCE",
           "DEFAULT_SWEEP_STEPS"]
