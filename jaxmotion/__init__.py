"""jaxmotion: JAX-native collision-free minimum-jerk motion generation."""

from jaxmotion.robot import (Kinematics, Robot, RobotLoadError, available_robots, forward_kinematics,
                             load_robot, sphere_positions, tool_poses)

__version__ = "0.1.0"
