"""Robot model, loaders and forward kinematics."""

from jaxmotion.robot.config import available_robots, from_mjcf, from_urdf, load_robot
from jaxmotion.robot.kinematics import Kinematics, forward_kinematics, sphere_positions, tool_poses
from jaxmotion.robot.model import FIXED, PRISMATIC, REVOLUTE, Robot
from jaxmotion.robot.tree import RobotLoadError

# Robot.from_urdf / Robot.from_mjcf as alternate constructors
Robot.from_urdf = staticmethod(from_urdf)
Robot.from_mjcf = staticmethod(from_mjcf)

__all__ = ["Robot", "Kinematics", "RobotLoadError", "load_robot", "available_robots", "from_urdf",
           "from_mjcf", "forward_kinematics", "sphere_positions", "tool_poses", "FIXED", "REVOLUTE",
           "PRISMATIC"]
