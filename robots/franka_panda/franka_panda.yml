# jaxmotion robot config (format: robots/README.md)
# velocity limits come from the URDF; position limits too.
name: franka_panda
description: Franka Emika Panda with hand; spheres, ignore pairs, buffers, retract and limits from curobo_franka.yml
  (NVlabs/curobo, Apache-2.0).
model: franka_panda.urdf
base_link: panda_link0
tool_frames: [panda_hand]
acceleration_limit: 15.0
jerk_limit: 500.0
retract: [0.0, -1.3, 0.0, -2.5, 0.0, 1.5, 0.8]
lock_joints:
  panda_finger_joint1: 0.04
  panda_finger_joint2: 0.04
extra_links:
  attached_object:
    parent: panda_hand
    pose: [0, 0, 0, 1, 0, 0, 0]
collision_spheres:
  panda_link0:
  - {center: [0.0, 0.0, 0.085], radius: 0.03}
  - {center: [-0.1, -0.0, 0.085], radius: 0.03}
  panda_link1:
  - {center: [0.0, -0.08, 0.0], radius: 0.055}
  - {center: [0.0, -0.03, 0.0], radius: 0.06}
  - {center: [0.0, 0.0, -0.12], radius: 0.06}
  - {center: [0.0, 0.0, -0.17], radius: 0.06}
  panda_link2:
  - {center: [0.0, 0.0, 0.03], radius: 0.055}
  - {center: [0.0, 0.0, 0.08], radius: 0.055}
  - {center: [0.0, -0.12, 0.0], radius: 0.055}
  - {center: [0.0, -0.17, 0.0], radius: 0.055}
  panda_link3:
  - {center: [0.0, 0.0, -0.06], radius: 0.05}
  - {center: [0.0, 0.0, -0.1], radius: 0.06}
  - {center: [0.08, 0.06, 0.0], radius: 0.052}
  - {center: [0.08, 0.02, 0.0], radius: 0.052}
  panda_link4:
  - {center: [0.0, 0.0, 0.02], radius: 0.052}
  - {center: [0.0, 0.0, 0.06], radius: 0.052}
  - {center: [-0.08, 0.095, 0.0], radius: 0.055}
  - {center: [-0.08, 0.06, 0.0], radius: 0.052}
  panda_link5:
  - {center: [0.0, 0.03, 0.0], radius: 0.05}
  - {center: [0.0, 0.082, 0.0], radius: 0.05}
  - {center: [0.0, 0.0, -0.22], radius: 0.05}
  - {center: [0.0, 0.052, -0.18], radius: 0.04}
  - {center: [0.01, 0.08, -0.14], radius: 0.022}
  - {center: [0.01, 0.085, -0.11], radius: 0.022}
  - {center: [0.01, 0.09, -0.08], radius: 0.022}
  - {center: [0.01, 0.095, -0.05], radius: 0.022}
  - {center: [-0.01, 0.08, -0.14], radius: 0.022}
  - {center: [-0.01, 0.085, -0.11], radius: 0.022}
  - {center: [-0.01, 0.09, -0.08], radius: 0.022}
  - {center: [-0.01, 0.095, -0.05], radius: 0.022}
  - {center: [0.0, -0.009, 0.0], radius: 0.05}
  panda_link6:
  - {center: [0.085, 0.035, 0.0], radius: 0.045}
  - {center: [0.085, 0.0, 0.0], radius: 0.045}
  - {center: [0.085, -0.015, 0.0], radius: 0.045}
  panda_link7:
  - {center: [0.0, 0.0, 0.07], radius: 0.045}
  - {center: [0.02, 0.04, 0.08], radius: 0.024}
  - {center: [0.04, 0.02, 0.08], radius: 0.024}
  - {center: [0.04, 0.06, 0.085], radius: 0.02}
  - {center: [0.06, 0.04, 0.085], radius: 0.02}
  panda_hand:
  - {center: [0.0, -0.075, 0.01], radius: 0.023}
  - {center: [0.0, -0.045, 0.01], radius: 0.023}
  - {center: [0.0, -0.015, 0.01], radius: 0.023}
  - {center: [0.0, 0.015, 0.01], radius: 0.023}
  - {center: [0.0, 0.045, 0.01], radius: 0.023}
  - {center: [0.0, 0.075, 0.01], radius: 0.023}
  - {center: [0.0, -0.08, 0.03], radius: 0.022}
  - {center: [0.0, -0.045, 0.03], radius: 0.022}
  - {center: [0.0, -0.015, 0.03], radius: 0.022}
  - {center: [0.0, 0.015, 0.03], radius: 0.022}
  - {center: [0.0, 0.045, 0.03], radius: 0.022}
  - {center: [0.0, 0.08, 0.03], radius: 0.022}
  - {center: [0.0, -0.08, 0.045], radius: 0.022}
  - {center: [0.0, -0.045, 0.045], radius: 0.022}
  - {center: [0.0, -0.015, 0.045], radius: 0.022}
  - {center: [0.0, 0.015, 0.045], radius: 0.022}
  - {center: [0.0, 0.045, 0.045], radius: 0.022}
  - {center: [0.0, 0.08, 0.045], radius: 0.022}
  panda_leftfinger:
  - {center: [0.0, 0.01, 0.043], radius: 0.011}
  - {center: [0.0, 0.02, 0.015], radius: 0.011}
  panda_rightfinger:
  - {center: [0.0, -0.01, 0.043], radius: 0.011}
  - {center: [0.0, -0.02, 0.015], radius: 0.011}
self_collision_ignore:
  panda_hand: [panda_leftfinger, panda_rightfinger, attached_object]
  panda_leftfinger: [panda_rightfinger, attached_object]
  panda_link0: [panda_link1, panda_link2]
  panda_link1: [panda_link2, panda_link3, panda_link4]
  panda_link2: [panda_link3, panda_link4]
  panda_link3: [panda_link4, panda_link6]
  panda_link4: [panda_link5, panda_link6, panda_link7, panda_link8]
  panda_link5: [panda_link6, panda_link7, panda_hand, panda_leftfinger, panda_rightfinger]
  panda_link6: [panda_link7, panda_hand, attached_object, panda_leftfinger, panda_rightfinger]
  panda_link7: [panda_hand, attached_object, panda_leftfinger, panda_rightfinger]
  panda_rightfinger: [attached_object]
self_collision_buffer:
  attached_object: 0.0
  panda_hand: 0.02
  panda_leftfinger: 0.01
  panda_link0: 0.1
  panda_link1: 0.05
  panda_link2: 0.0
  panda_link3: 0.0
  panda_link4: 0.0
  panda_link5: 0.0
  panda_link6: 0.0
  panda_link7: 0.0
  panda_rightfinger: 0.01
