"""Status codes carried in result pytrees (int32). Failure is a value, never a NaN or an exception."""

from __future__ import annotations

SUCCESS = 0
POSE_NOT_REACHED = 1  # IK / trajopt terminal error above tolerance
IN_COLLISION = 2  # solution collides (world or self) at margin 0
JOINT_LIMITS = 3  # solution outside position limits
INVALID_GOAL = 4  # NaN / inf / non-normalisable goal
INVALID_START_COLLISION = 5
INVALID_START_LIMITS = 6
INVALID_START = 7  # NaN / inf in the start state
IK_FAIL = 8  # no collision-free IK solution for the goal
TRAJOPT_FAIL = 9  # no feasible trajectory seed
DYNAMICS_LIMITS = 10  # velocity / acceleration / jerk limits violated after retiming
GRAPH_FAIL = 11  # geometric planner found no path
NOT_RUN = 12  # stage skipped because an earlier stage failed
MESH_COLLISION = 13  # free under the spheres, but the collision meshes touch the world (plan's mesh check)

NAMES = {v: k for k, v in dict(globals()).items() if k.isupper() and isinstance(v, int)}


def name(code) -> str:
    """Human-readable name of a status code (host side)."""
    return NAMES.get(int(code), f"UNKNOWN({int(code)})")
