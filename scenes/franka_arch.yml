# jaxmotion scene (format: scenes/README.md): a mesh obstacle.
# Frame: robot base (a Franka Panda's panda_link0 at the origin, standing on the table).
name: franka_arch
description: >-
  A Franka Panda on a table top with an arch in front of it: a U-shaped mesh (meshes/arch.obj, 28
  triangles, 0.48 m wide, 0.36 m tall, 0.12 m deep) whose opening faces the robot. The planner
  sees the arch as the voxel grid of its exact signed distance; jaxmotion.validate checks the
  triangles.
robot: franka_panda
obstacles:
  cuboid:
    table: {dims: [1.4, 1.6, 0.05], pose: [0.4, 0.0, -0.035, 1.0, 0.0, 0.0, 0.0]}
  mesh:
    arch: {file_path: meshes/arch.obj, pose: [0.62, 0.0, -0.01, 1.0, 0.0, 0.0, 0.0]}
# Demo problems: goal_pose is what the planner aims at (panda_hand, base frame); goal is a
# collision-free IK solution of it with the 61-sphere model.
problems:
  - name: into_the_arch  # the hand reaches forward into the opening
    start: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    goal: [0.9993, 0.7797, -0.8972, -2.3439, -2.8973, 1.957, 1.2908]
    goal_pose: {frame: panda_hand, position_xyz: [0.52, 0.0, 0.15], quaternion_wxyz: [0.7071068, 0.0, 0.7071068, 0.0]}
  - name: arch_to_left
    start: [0.9993, 0.7797, -0.8972, -2.3439, -2.8973, 1.957, 1.2908]
    goal: [-0.4043, 0.2406, -0.2624, -2.127, 0.0876, 2.3577, 0.0638]
    goal_pose: {frame: panda_hand, position_xyz: [0.45, -0.35, 0.3], quaternion_wxyz: [0.0, 1.0, 0.0, 0.0]}
  - name: left_to_right  # in front of the arch
    start: [-0.4043, 0.2406, -0.2624, -2.127, 0.0876, 2.3577, 0.0638]
    goal: [0.1348, 0.2702, 0.5393, -2.1242, -0.1935, 2.3482, 1.58]
    goal_pose: {frame: panda_hand, position_xyz: [0.45, 0.35, 0.3], quaternion_wxyz: [0.0, 1.0, 0.0, 0.0]}
