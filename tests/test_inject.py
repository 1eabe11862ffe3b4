"""Contact-force injection: threshold on the sigmoid, a smooth and continuous ramp in and out, per finger."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dppipe.errors import ConfigError
from dppipe.robot.inject import ForceInjector, closing_offset_matrix, inject_sequence
from dppipe.robot.manifest import load_robot

TEST_ROBOT = Path(__file__).parent / "assets" / "ik_test_robot.yaml"
REAL_ROBOT = Path(__file__).resolve().parents[1] / "manifests" / "robots" / "openarm_inspire.yaml"


@pytest.fixture(scope="module")
def robot():
    return load_robot(TEST_ROBOT)[0]


def test_offset_matrix_follows_manifest(robot):
    O = closing_offset_matrix(robot)
    joints = robot.actuated_joints
    assert O.shape == (5, len(joints))
    assert O[1, joints.index("index_prox")] == 0.25 and O[0, joints.index("thumb_flex")] == 0.15
    assert np.count_nonzero(O) == 5


def test_ramp_is_continuous_and_reaches_the_offset(robot):
    dt = 0.05  # 20 Hz control
    inj = ForceInjector(robot, dt)
    O = closing_offset_matrix(robot)
    q0 = np.full(len(robot.actuated_joints), 0.2)
    logits = np.array([-5.0, 5.0, 5.0, -5.0, -5.0])  # index and middle grip
    pattern = [logits] * 12 + [np.full(5, -5.0)] * 3 + [logits] * 4 + [np.full(5, -5.0)] * 12
    out = np.stack([inj.update(l, q0) for l in pattern])
    offset = out - q0  # (T, n)
    step = np.abs(np.diff(np.vstack([np.zeros_like(q0), offset]), axis=0))
    bound = 1.5 * np.abs(O).max(axis=0) * dt / robot.ramp_time_s + 1e-12  # smoothstep's steepest slope
    assert np.all(step <= bound)
    i, m = robot.actuated_joints.index("index_prox"), robot.actuated_joints.index("middle_prox")
    assert offset[5, i] == pytest.approx(0.25) and offset[11, m] == pytest.approx(0.25)  # fully in after 0.3 s
    assert offset[0, i] > 0 and offset[0, i] < 0.25 * dt / robot.ramp_time_s  # starts gently (zero slope)
    assert np.all(offset[:, robot.actuated_joints.index("ring_prox")] == 0)  # other fingers untouched
    # off for 3 steps, then on again: the ramp turns around where it is, never jumps
    assert 0 < offset[14, i] < 0.25 and offset[15, i] > offset[14, i]
    assert np.all(offset[-1] == 0)  # ramped fully out


def test_threshold_applies_to_the_sigmoid(robot):
    inj = ForceInjector(robot, 0.05, threshold=0.8)
    p = np.array([0.7, 0.85, 0.5, 0.95, 0.1])
    assert inj.grip_bits(np.log(p / (1 - p))).tolist() == [False, True, False, True, False]


def test_result_stays_inside_joint_limits():
    from dppipe.robot.kinematics import RobotKinematics

    kin = RobotKinematics.load(TEST_ROBOT)
    inj = ForceInjector(kin, 0.05)
    q = kin.upper.copy()
    q[~np.isfinite(q)] = 0
    for _ in range(10):
        out = inj.update(np.full(5, 5.0), q)
    assert np.all(out <= kin.upper)


def test_inject_sequence_matches_the_online_loop(robot):
    rng = np.random.default_rng(0)
    q = rng.normal(size=(20, len(robot.actuated_joints)))
    grip = (rng.random((20, 5)) > 0.5).astype(np.uint8)
    inj = ForceInjector(robot, 0.05)
    online = np.stack([inj.update_bits(g, qt) for g, qt in zip(grip, q)])
    np.testing.assert_array_equal(inject_sequence(robot, q, grip, 0.05), online)


def test_bad_inputs_are_refused(robot):
    with pytest.raises(ConfigError, match="dt must be > 0"):
        ForceInjector(robot, 0.0)
    inj = ForceInjector(robot, 0.05)
    with pytest.raises(ConfigError, match=r"contact_logits must have shape \(5,\), got \(4,\)"):
        inj.update(np.zeros(4), np.zeros(13))
    with pytest.raises(ConfigError, match=r"q_targets must have shape \(13,\)"):
        inj.update(np.zeros(5), np.zeros(12))


@pytest.mark.skipif(not REAL_ROBOT.exists(), reason="the openarm_inspire robot manifest is not in this checkout")
def test_real_robot_offsets_close_the_fingers():
    robot = load_robot(REAL_ROBOT)[0]
    inj = ForceInjector(robot, 0.05)
    q0 = np.zeros(len(robot.actuated_joints))
    for _ in range(10):
        out = inj.update(np.full(5, 5.0), q0)
    hand = [robot.actuated_joints.index(j) for j in robot.hand_joints]
    assert np.all(out[hand] >= 0) and np.count_nonzero(out[hand]) == 5
    assert np.all(out[: len(robot.arm_joints)] == 0)
