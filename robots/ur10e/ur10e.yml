# jaxmotion robot config (format: robots/README.md)
# position and velocity limits come from the URDF.
name: ur10e
description: Universal Robots UR10e; spheres, ignore pairs, buffers, retract and limits from curobo_ur10e.yml (NVlabs/curobo,
  Apache-2.0).
model: ur10e.urdf
base_link: base_link
tool_frames: [tool0]
acceleration_limit: 12.0
jerk_limit: 500.0
retract: [0.0, -2.2, 1.9, -1.383, -1.57, 0.0]
collision_spheres:
  shoulder_link:
  - {center: [0.0, 0.0, 0.0], radius: 0.05}
  upper_arm_link:
  - {center: [0.0, 0.0, 0.18], radius: 0.09}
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
  - {center: [0.0, 0.0, 0.06], radius: 0.07}
  tool0:
  - {center: [0.0, 0.0, 0.12], radius: -0.01}
  camera_mount:
  - {center: [0.0, 0.11, -0.01], radius: 0.06}
self_collision_ignore:
  camera_mount: [tool0, wrist_3_link]
  upper_arm_link: [forearm_link, shoulder_link]
  wrist_1_link: [wrist_2_link, wrist_3_link]
  wrist_2_link: [wrist_3_link, tool0]
  wrist_3_link: [tool0]
  forearm_link: [wrist_1_link]
self_collision_buffer:
  forearm_link: 0
  shoulder_link: 0.07
  tool0: 0.0
  upper_arm_link: 0
  wrist_1_link: 0
  wrist_2_link: 0
  wrist_3_link: 0
