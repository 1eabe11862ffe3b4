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


def test_latch_keeps_a_holding_finger_from_opening_and_ramps_out(robot):
    dt = 0.05
    joints = robot.actuated_joints
    i, r = joints.index("index_prox"), joints.index("ring_prox")
    on, off = np.array([0, 1, 0, 0, 0], bool), np.zeros(5, bool)
    plan = np.full((40, len(joints)), 0.2)
    plan[10:20, i] = np.linspace(0.2, -0.3, 10)  # the plan opens the index while its bit holds
    plan[10:20, r] = np.linspace(0.2, -0.3, 10)  # and the ring, whose bit is off
    bits = [on] * 25 + [off] * 15
    plain, latched = ForceInjector(robot, dt), ForceInjector(robot, dt, latch=True)
    a = np.stack([plain.update_bits(b, q) for b, q in zip(bits, plan)])
    b = np.stack([latched.update_bits(b, q) for b, q in zip(bits, plan)])
    held = b[9, i]
    assert held == pytest.approx(0.2 + 0.25)  # ramped in fully by then
    assert np.all(b[9:25, i] >= held - 1e-12) and a[19, i] < held - 0.4  # latched: never opens; plain: follows
    np.testing.assert_array_equal(a[:, r], b[:, r])  # a finger without its bit is not latched
    np.testing.assert_allclose(a[:10], b[:10])  # closing with the plan: the same targets
    # the bit goes off: the latch ramps out with the offset (no jump), down to the plain plan
    step = np.abs(np.diff(b[24:, i]))
    assert step.max() <= 0.5 * 1.5 * dt / robot.ramp_time_s + 1e-9 and b[-1, i] == pytest.approx(plan[-1, i])
    latched.reset()
    np.testing.assert_allclose(latched.update_bits(on, plan[0]), ForceInjector(robot, dt).update_bits(on, plan[0]))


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
