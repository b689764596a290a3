"""jaxmotion: JAX-native collision-free minimum-jerk motion generation.

Pure functions over pytrees: `jit`, `vmap` and `grad` them inside your own code.
"""

from jaxmotion._threads import avoid_cpu_library_fusions, grow_default_thread_stack

# before jax starts its CPU backend (see _threads.py)
grow_default_thread_stack()
avoid_cpu_library_fusions()

from jaxmotion import status  # noqa: E402
from jaxmotion.costs import (in_collision, self_collision_cost, sphere_world_distance, swept_world_collision_cost,
                             world_collision_cost)
from jaxmotion.costs.pose import pose_cost, pose_errors
from jaxmotion.geometry.mesh_sdf import mesh_signed_distance, voxel_grid_from_mesh
from jaxmotion.geometry.sphere_fit import SphereFit, fit_spheres, sphere_fit_quality
from jaxmotion.geometry.voxel import voxel_distance, voxel_grid_from_occupancy, voxel_grid_from_points
from jaxmotion.optim import (GradientDescentConfig, LBFGSConfig, OptResult, ParticleConfig,
                             gradient_descent_minimize, lbfgs_init, lbfgs_minimize, lbfgs_step, particle_minimize)
from jaxmotion.planning.graph import GraphPlannerConfig, GraphResult, path_seeds, plan_path, plan_path_batch
from jaxmotion.planning.ik import IKConfig, IKResult, solve_ik
from jaxmotion.planning.motion_gen import GoalSet, JointGoal, MotionPlan, PlanConfig, plan, plan_batch
from jaxmotion.planning.trajopt import TrajOptConfig, TrajOptResult, optimize_trajectory
from jaxmotion.robot import (Kinematics, Robot, RobotLoadError, available_robots, forward_kinematics,
                             load_robot, sphere_positions, tool_poses)
from jaxmotion.robot.meshes import CollisionMeshes, load_collision_meshes
from jaxmotion.costs.mesh_collision import mesh_world_collision, trajectory_mesh_collision
from jaxmotion.world import World, WorldCapacity, load_scene, stack_worlds

__version__ = "0.1.0"

__all__ = [
    "Robot", "Kinematics", "RobotLoadError", "load_robot", "available_robots", "forward_kinematics",
    "sphere_positions", "tool_poses", "CollisionMeshes", "load_collision_meshes",
    "mesh_world_collision", "trajectory_mesh_collision",
    "World", "WorldCapacity", "load_scene", "stack_worlds",
    "world_collision_cost", "swept_world_collision_cost", "self_collision_cost", "sphere_world_distance",
    "in_collision", "pose_cost", "pose_errors",
    "fit_spheres", "sphere_fit_quality", "SphereFit",
    "mesh_signed_distance", "voxel_grid_from_mesh", "voxel_grid_from_occupancy", "voxel_grid_from_points",
    "voxel_distance",
    "LBFGSConfig", "ParticleConfig", "GradientDescentConfig", "OptResult", "lbfgs_init", "lbfgs_step",
    "lbfgs_minimize", "particle_minimize", "gradient_descent_minimize",
    "IKConfig", "IKResult", "solve_ik",
    "GraphPlannerConfig", "GraphResult", "plan_path", "plan_path_batch", "path_seeds",
    "TrajOptConfig", "TrajOptResult", "optimize_trajectory",
    "PlanConfig", "MotionPlan", "JointGoal", "GoalSet", "plan", "plan_batch",
    "status",
]

# multi-device / multi-host batches (jax.sharding)
from jaxmotion.parallel import batch_mesh, initialize_distributed, plan_batch_sharded, solve_ik_sharded  # noqa: E402

__all__ += ["plan_batch_sharded", "solve_ik_sharded", "batch_mesh", "initialize_distributed"]

# independent plan validation with collision meshes (python-fcl, optional dependency); the module
# stays reachable as jaxmotion.validate (validate(plan, robot, world, ...) lives there)
from jaxmotion.validate import MeshValidator, ValidationResult  # noqa: E402
from jaxmotion.validate import validate as validate_plan  # noqa: E402

__all__ += ["validate_plan", "MeshValidator", "ValidationResult"]

# host-side per-stage profiling of plan
from jaxmotion.planning.motion_gen import plan_timed  # noqa: E402
from jaxmotion.planning.mpc import MPCCommand, MPCConfig, MPCRollout, MPCState, mpc_init, mpc_rollout, mpc_step  # noqa: E402,E501

__all__ += ["plan_timed"]
__all__ += ["MPCConfig", "MPCState", "MPCCommand", "MPCRollout", "mpc_init", "mpc_step", "mpc_rollout"]
