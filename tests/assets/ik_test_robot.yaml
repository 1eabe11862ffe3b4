# The IK tests' robot manifest (tests/assets/ik_test_robot.xml): a coupled hand on a 7-DoF arm.
name: ik_test_robot
model: ik_test_robot.xml
keypoint_sites: [wrist, thumb_tip, index_tip, middle_tip, ring_tip, pinky_tip]
arm_joints: [arm1, arm2, arm3, arm4, arm5, arm6, arm7]
hand_joints: [thumb_rot, thumb_flex, index_prox, middle_prox, ring_prox, pinky_prox]
actuators:
  arm1: a_arm1
  arm2: a_arm2
  arm3: a_arm3
  arm4: a_arm4
  arm5: a_arm5
  arm6: a_arm6
  arm7: a_arm7
  thumb_rot: a_thumb_rot
  thumb_flex: a_thumb_flex
  index_prox: a_index
  middle_prox: a_middle
  ring_prox: a_ring
  pinky_prox: a_pinky
couplings:
  - {joint: thumb_dist, source: thumb_flex, ratio: 1.6}
  - {joint: index_dist, source: index_prox, ratio: 1.1, offset: 0.05}
  - {joint: middle_dist, source: middle_prox, ratio: 1.1}
  - {joint: ring_dist, source: ring_prox, ratio: 1.1}
  - {joint: pinky_dist, source: pinky_prox, ratio: 1.1}
closing_offsets:
  - {finger: thumb, joints: {thumb_flex: 0.15}}
  - {finger: index, joints: {index_prox: 0.25}}
  - {finger: middle, joints: {middle_prox: 0.25}}
  - {finger: ring, joints: {ring_prox: 0.25}}
  - {finger: pinky, joints: {pinky_prox: 0.25}}
ramp_time_s: 0.3
rest_posture: {arm2: 0.3, arm4: 1.2, arm6: 0.5, thumb_rot: 0.6}
camera: ego
