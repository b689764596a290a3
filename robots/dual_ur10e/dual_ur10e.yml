# jaxmotion robot config (format: robots/README.md)
# position and velocity limits come from the URDF.
name: dual_ur10e
description: Universal Robots UR10e x2 (two arms, 12 joints); spheres, ignore pairs, buffers, retract and limits
  from curobo_dual_ur10e.yml (NVlabs/curobo, Apache-2.0).
model: ../ur10e/dual_ur10e.urdf
base_link: world_base_link
tool_frames: [tool0, tool1]
acceleration_limit: 15.0
jerk_limit: 500.0
retract: [-1.57, -2.2, 1.9, -1.383, -1.57, 0.0, 1.57, -0.63, -1.9, -1.7, 1.57, 0.0]
collision_spheres:
  shoulder_link:
  - {center: [0.0, 0.0, 0.0], radius: 0.05}
  - {center: [0.0, -0.18, 0.0], radius: 0.05}
  upper_arm_link:
  - {center: [-0.102167, 0.0, 0.18], radius: 0.05}
  - {center: [-0.204333, 0.0, 0.18], radius: 0.05}
  - {center: [-0.3065, 0.0, 0.18], radius: 0.05}
  - {center: [-0.408667, 0.0, 0.18], radius: 0.05}
  - {center: [-0.510833, 0.0, 0.18], radius: 0.05}
  - {center: [-0.613, 0.0, 0.18], radius: 0.07}
  forearm_link:
  - {center: [0.0, 0.0, 0.03], radius: 0.05}
  - {center: [-0.0951667, 0.0, 0.03], radius: 0.05}
  - {center: [-0.190333, 0.0, 0.03], radius: 0.05}
  - {center: [-0.2855, 0.0, 0.03], radius: 0.05}
  - {center: [-0.380667, 0.0, 0.03], radius: 0.05}
  - {center: [-0.475833, 0.0, 0.03], radius: 0.05}
  - {center: [-0.571, 0.0, 0.03], radius: 0.05}
  wrist_1_link:
  - {center: [0.0, 0.0, 0.0], radius: 0.05}
  wrist_2_link:
  - {center: [0.0, 0.0, 0.0], radius: 0.05}
  wrist_3_link:
  - {center: [0.0, 0.0, 0.0], radius: 0.05}
  - {center: [0.0, 0.0, 0.06], radius: 0.08}
  tool0:
  - {center: [0.0, 0.0, 0.03], radius: 0.05}
  shoulder_link_1:
  - {center: [0.0, 0.0, 0.0], radius: 0.05}
  - {center: [0.0, -0.18, 0.0], radius: 0.05}
  upper_arm_link_1:
  - {center: [-0.102167, 0.0, 0.18], radius: 0.05}
  - {center: [-0.204333, 0.0, 0.18], radius: 0.05}
  - {center: [-0.3065, 0.0, 0.18], radius: 0.05}
  - {center: [-0.408667, 0.0, 0.18], radius: 0.05}
  - {center: [-0.510833, 0.0, 0.18], radius: 0.05}
  - {center: [-0.613, 0.0, 0.18], radius: 0.07}
  forearm_link_1:
  - {center: [0.0, 0.0, 0.03], radius: 0.05}
  - {center: [-0.0951667, 0.0, 0.03], radius: 0.05}
  - {center: [-0.190333, 0.0, 0.03], radius: 0.05}
  - {center: [-0.2855, 0.0, 0.03], radius: 0.05}
  - {center: [-0.380667, 0.0, 0.03], radius: 0.05}
  - {center: [-0.475833, 0.0, 0.03], radius: 0.05}
  - {center: [-0.571, 0.0, 0.03], radius: 0.05}
  wrist_1_link_1:
  - {center: [0.0, 0.0, 0.0], radius: 0.05}
  wrist_2_link_1:
  - {center: [0.0, 0.0, 0.0], radius: 0.05}
  wrist_3_link_1:
  - {center: [0.0, 0.0, 0.0], radius: 0.05}
  - {center: [0.0, 0.0, 0.06], radius: 0.08}
  tool1:
  - {center: [0.0, 0.0, 0.03], radius: 0.05}
self_collision_ignore:
  upper_arm_link: [shoulder_link, forearm_link]
  wrist_1_link: [wrist_2_link, wrist_3_link]
  wrist_2_link: [wrist_3_link, tool0]
  wrist_3_link: [tool0]
  upper_arm_link_1: [shoulder_link_1, forearm_link_1]
  forarm_link_1: [wrist_1_link_1]
  wrist_1_link_1: [wrist_2_link_1, wrist_3_link_1]
  wrist_2_link_1: [wrist_3_link_1, tool1]
  wrist_3_link_1: [tool1]
  forearm_link: [wrist_1_link]
self_collision_buffer:
  shoulder_link: 0.05
  shoulder_link_1: 0.05
