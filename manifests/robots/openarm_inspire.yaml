# OpenArm-like 7-DoF right arm with an Inspire-RH56-like right hand (dppipe issue 3).
# The model (and its sources) is dppipe/robot/assets/openarm_inspire.xml; the sim scene
# (dppipe.sim.world) places it at base_pos/base_quat in its z-up MuJoCo world and adds the
# ego-view stereo camera named by `camera`. Joint angles in radians.
name: openarm_inspire
model: pkg:robot/assets/openarm_inspire.xml
keypoint_sites: [wrist, thumb_tip, index_tip, middle_tip, ring_tip, pinky_tip]
arm_joints: [j1, j2, j3, j4, j5, j6, j7]
hand_joints: [thumb_yaw, thumb_bend, index_mcp, middle_mcp, ring_mcp, pinky_mcp]
actuators:
  j1: act_j1
  j2: act_j2
  j3: act_j3
  j4: act_j4
  j5: act_j5
  j6: act_j6
  j7: act_j7
  thumb_yaw: act_thumb_yaw
  thumb_bend: act_thumb_bend
  index_mcp: act_index
  middle_mcp: act_middle
  ring_mcp: act_ring
  pinky_mcp: act_pinky
# The passive joints follow through <equality joint> in the model; the same relation is written here
# so that IK (a kinematic model without the equality solver) can reproduce it.
couplings:
  - {joint: index_pip, source: index_mcp, ratio: 1.06}
  - {joint: middle_pip, source: middle_mcp, ratio: 1.08}
  - {joint: ring_pip, source: ring_mcp, ratio: 1.10}
  - {joint: pinky_pip, source: pinky_mcp, ratio: 1.13}
  - {joint: thumb_intermediate, source: thumb_bend, ratio: 0.60}
  - {joint: thumb_distal, source: thumb_bend, ratio: 0.80}
# Contact-force injection: added to the IK target of each finger while its grip bit is on, so the
# position servo presses past the contact point (force-limited actuators cap the squeeze).
closing_offsets:
  - {finger: thumb, joints: {thumb_bend: 0.25}}
  - {finger: index, joints: {index_mcp: 0.45}}
  - {finger: middle, joints: {middle_mcp: 0.45}}
  - {finger: ring, joints: {ring_mcp: 0.45}}
  - {finger: pinky, joints: {pinky_mcp: 0.45}}
ramp_time_s: 0.3
# Arm pose above the table near its edge, palm down, hand open: the null-space pull target.
rest_posture: {j1: -0.435, j2: 0.244, j3: -0.631, j4: 2.101, j5: -0.072, j6: 0.04, j7: -0.664,
               thumb_yaw: 0.3, thumb_bend: 0.0, index_mcp: 0.0, middle_mcp: 0.0, ring_mcp: 0.0,
               pinky_mcp: 0.0}
base_pos: [0.14, -0.20, 0.40]
base_quat: [0.7071068, 0.0, 0.0, 0.7071068]
camera: ego_left
