name: mbm_bookshelf_small_0
description: 'MotionBenchMaker ''bookshelf_small'' scene, problem index 1 (first of 100) for the Franka Panda, converted
  from the MoveIt scene yaml (KavrakiLab/vamp resources/panda/problems.tar.bz2). Frame: robot base (panda_link0).
  The goal is a joint configuration.'
source: MotionBenchMaker via KavrakiLab/vamp resources/panda/problems.tar.bz2; see scenes/README.md
license: BSD-3-Clause (MotionBenchMaker problems)
robot: franka_panda
obstacles:
  cuboid:
    shelf_bottom:
      dims: [1.2, 1.0, 0.04]
      pose: [0.5896088862799895, -1.012333107355894, 0.2179866994332423, 0.8521017127688338, 0.0, 0.0, -0.5233762232815127]
    shelf_top:
      dims: [1.2, 1.0, 0.04]
      pose: [0.5896088862799895, -1.012333107355894, 0.5179866994332424, 0.8521017127688338, 0.0, 0.0, -0.5233762232815127]
    side_left:
      dims: [1.2, 0.04, 0.34]
      pose: [0.1436391099993291, -1.238410436259474, 0.3679866994332422, 0.8521017127688338, 0.0, 0.0, -0.5233762232815127]
    side_right:
      dims: [1.2, 0.04, 0.34]
      pose: [1.03557866256065, -0.7862557784523139, 0.3679866994332422, 0.8521017127688338, 0.0, 0.0, -0.5233762232815127]
  cylinder:
    Can1:
      radius: 0.03
      height: 0.14
      pose: [0.2477726773362563, -1.073506349336661, 0.2979866994332424, 0.8521017127688338, 0.0, 0.0, -0.5233762232815127]
    Can2:
      radius: 0.03
      height: 0.14
      pose: [0.7393954056403611, -0.6000555361353568, 0.2979866994332424, 0.8521017127688338, 0.0, 0.0, -0.5233762232815127]
    Can3:
      radius: 0.03
      height: 0.14
      pose: [0.1560952268922272, -0.6715198999901434, 0.2979866994332424, 0.8521017127688338, 0.0, 0.0, -0.5233762232815127]
problems:
- name: bookshelf_small_1
  joint_names: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  start: [0, -0.785, 0, -2.356, 0, 1.571, 0.785]
  goal: [1.48904932702624, -0.1466710603206631, -2.884974659739898, -2.17455683759071, 2.709922823933047, 2.353209641613885,
    1.06196398075046]
