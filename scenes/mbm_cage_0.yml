name: mbm_cage_0
description: 'MotionBenchMaker ''cage'' scene, problem index 1 (first of 100) for the Franka Panda, converted from
  the MoveIt scene yaml (KavrakiLab/vamp resources/panda/problems.tar.bz2). Frame: robot base (panda_link0). The
  goal is a joint configuration. Note: the problems were generated with the gripper open 13 cm; with the Franka''s
  fingers at 0.04 the fingers touch the grasped cube Cube1 at the goal in 70 of the 100 cage problems. The documented
  adjustment shrinks each edge of Cube1 by 4 cm (0.07 -> 0.03 m, same centre).'
source: MotionBenchMaker via KavrakiLab/vamp resources/panda/problems.tar.bz2; see scenes/README.md
license: BSD-3-Clause (MotionBenchMaker problems)
robot: franka_panda
obstacles:
  cuboid:
    Cube1:
      dims: [0.07, 0.07, 0.07]
      pose: [0.7444402652852363, -0.1411031622851692, 0.2599367587044526, 0.999201106504633, 0.0, 0.0, -0.03996434360673529]
    base:
      dims: [0.7, 0.7, 0.04]
      pose: [0.7444402652852363, -0.1411031622851692, 0.1799367587044526, 0.999201106504633, 0.0, 0.0, -0.03996434360673529]
    side_back:
      dims: [0.04, 0.7, 0.7]
      pose: [1.093322261153294, -0.1690558537319761, 0.5399367587044527, 0.999201106504633, 0.0, 0.0, -0.03996434360673529]
    side_cap:
      dims: [0.65, 0.65, 0.04]
      pose: [0.7942805504092445, -0.1450964039204273, 0.8899367587044525, 0.999201106504633, 0.0, 0.0, -0.03996434360673529]
    side_frontA:
      dims: [0.04, 0.7, 0.04]
      pose: [0.3955582694171783, -0.1131504708383623, 0.3399367587044526, 0.999201106504633, 0.0, 0.0, -0.03996434360673529]
    side_frontB:
      dims: [0.04, 0.7, 0.04]
      pose: [0.3955582694171783, -0.1131504708383623, 0.6399367587044525, 0.999201106504633, 0.0, 0.0, -0.03996434360673529]
    side_left:
      dims: [0.7, 0.04, 0.7]
      pose: [0.7164875738384294, -0.4899851581532272, 0.5399367587044527, 0.999201106504633, 0.0, 0.0, -0.03996434360673529]
    side_right:
      dims: [0.7, 0.04, 0.7]
      pose: [0.7723929567320432, 0.2077788335828888, 0.5399367587044527, 0.999201106504633, 0.0, 0.0, -0.03996434360673529]
problems:
- name: cage_1
  joint_names: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  start: [0, -0.785, 0, -2.356, 0, 1.571, 0.785]
  goal: [-0.5545218656333819, 0.4202507223196937, 0.3286814744796756, -1.977673518937082, 2.8973, 2.341192360593145,
    -2.31787312121598]
