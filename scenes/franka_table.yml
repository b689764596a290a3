# jaxmotion scene (format: scenes/README.md). The bundled default scene.
# Frame: robot base (a Franka Panda's panda_link0 at the origin, standing on the table).
name: franka_table
description: >-
  A Franka Panda on a table top (1 cm below its base), with a thin divider in front of it that
  separates a left and a right work area, a block and a ball on the left, a can on the right and
  an overhead rail further out. Free, reachable space above both work areas and in front.
robot: franka_panda
obstacles:
  cuboid:
    table:    {dims: [1.4, 1.6, 0.05], pose: [0.4, 0.0, -0.035, 1.0, 0.0, 0.0, 0.0]}
    divider:  {dims: [0.3, 0.02, 0.3], pose: [0.55, 0.0, 0.14, 1.0, 0.0, 0.0, 0.0]}
    block:    {dims: [0.12, 0.12, 0.2], pose: [0.5, -0.45, 0.09, 0.9659258, 0.0, 0.0, 0.258819]}  # yaw 30 deg
  cylinder:
    can:      {radius: 0.04, height: 0.22, pose: [0.5, 0.42, 0.1, 1.0, 0.0, 0.0, 0.0]}
  capsule:
    rail:     {radius: 0.025, length: 0.9, pose: [0.8, 0.0, 0.6, 0.7071068, -0.7071068, 0.0, 0.0]}  # along y
  sphere:
    ball:     {radius: 0.05, position: [0.25, -0.5, 0.04]}
# Demo problems. Goals are collision free with the 61-sphere Franka model (>= 6 cm clearance,
# no self collision); goal_pose is forward kinematics of the goal joints (panda_hand, base frame).
problems:
  - name: reach_left
    start: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    goal: [-0.2583, 0.0559, -0.1961, -2.3753, 0.0167, 2.4301, 0.3187]
    goal_pose: {frame: panda_hand, position_xyz: [0.45, -0.22, 0.3], quaternion_wxyz: [0.0, 1.0, 0.0, 0.0]}
  - name: left_to_right  # over the divider
    start: [-0.2583, 0.0559, -0.1961, -2.3753, 0.0167, 2.4301, 0.3187]
    goal: [0.2352, 0.0562, 0.2191, -2.3753, -0.0187, 2.4301, 1.2536]
    goal_pose: {frame: panda_hand, position_xyz: [0.45, 0.22, 0.3], quaternion_wxyz: [0.0, 1.0, 0.0, 0.0]}
  - name: right_to_block
    start: [0.2352, 0.0562, 0.2191, -2.3753, -0.0187, 2.4301, 1.2536]
    goal: [-0.448, 0.4441, -0.3393, -1.6153, 0.1603, 2.0319, -0.0429]
    goal_pose: {frame: panda_hand, position_xyz: [0.5, -0.45, 0.38], quaternion_wxyz: [0.0, 1.0, 0.0, 0.0]}
  - name: retract_to_front
    start: [0.0, -1.3, 0.0, -2.5, 0.0, 1.5, 0.8]
    goal: [-0.1292, 0.1448, 0.1367, -1.8361, -0.0214, 1.9794, 0.8]
    goal_pose: {frame: panda_hand, position_xyz: [0.6, 0.0, 0.45], quaternion_wxyz: [0.0, 1.0, 0.0, 0.0]}
