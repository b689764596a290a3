"""Pallas kernels for jaxmotion's collision hot loops, forward kinematics and the Levenberg-Marquardt
IK pose phase, each beside its plain-jnp reference.

Every public function takes `impl="auto" | "kernel" | "reference"` (see `config`): on a GPU the
kernels are compiled with Pallas' Triton backend; elsewhere `"auto"` uses the references and
`"kernel"` runs Pallas interpret mode (tests).
"""

from jaxmotion_kernels.config import DEFAULT_CONFIG, KernelConfig, use_kernels
from jaxmotion_kernels.kinematics import (FKKernelConfig, frames_and_spheres, frames_and_spheres_reference,
                                         poses_and_spheres, poses_and_spheres_reference)
from jaxmotion_kernels.lm_ik import PoseLMConfig, pose_lm, pose_lm_reference
from jaxmotion_kernels.self_collision import (self_collision, self_collision_distance,
                                             self_collision_distance_reference, self_collision_reference)
from jaxmotion_kernels.swept_collision import (swept_world_collision, swept_world_collision_reference,
                                               world_collision, world_collision_reference)
from jaxmotion_kernels.world_distance import world_distance, world_distance_reference

__all__ = ["KernelConfig", "DEFAULT_CONFIG", "use_kernels", "self_collision", "self_collision_reference",
           "self_collision_distance", "self_collision_distance_reference",
           "world_collision", "world_collision_reference", "swept_world_collision",
           "swept_world_collision_reference", "FKKernelConfig", "frames_and_spheres", "frames_and_spheres_reference",
           "poses_and_spheres", "poses_and_spheres_reference", "PoseLMConfig", "pose_lm", "pose_lm_reference",
           "world_distance", "world_distance_reference"]
