"""Contact-force injection: predicted contact logits -> a grip bit per finger -> a closing offset ramped in.

Position IK puts a fingertip *on* the predicted keypoint, which is on the object's surface: a position
servo there applies almost no force. While a finger's grip bit is on, its per-joint closing offset from
the robot manifest is added to the IK targets so the servo presses past the contact and force builds;
the offset is ramped in over `ramp_time_s` and ramped out the same way when the bit goes off, so the
joint targets stay continuous (the paper: "a per-joint closing offset is ramped in smoothly so force
builds gradually").

Per finger f, with a ramp state s_f in [0, 1]:

    bit_f = sigmoid(logit_f) > threshold
    s_f  += (+dt if bit_f else -dt) / ramp_time_s, clipped to [0, 1]
    level_f = 3 s_f² - 2 s_f³                  (smoothstep: zero slope at both ends)
    q_target += sum_f level_f * offset_f       (offset_f: (n_act,), zero off the finger's joints)

A bit that flips mid-ramp reverses from where the ramp is, so the level never jumps: per control step
each joint target moves by at most 1.5 * |offset| * dt / ramp_time_s.

With `latch`, a finger that holds does not open under the plan: while its bit stays on, each of its joints
keeps the most closed target (IK + offset, closed in the offset's direction) it has had since the bit came
on, weighted by the same level, so the latch ramps out with the offset when the bit goes off:

    held_j   = the most closed (q_j + level_f offset_j) while bit_f has been on, kept while level_f > 0
    q_target = (1 - level_f) (q + level_f offset_f) + level_f held_j   where held_j is more closed
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dppipe.errors import ConfigError
from dppipe.robot.manifest import FINGERS, RobotManifest


def closing_offset_matrix(robot: RobotManifest) -> np.ndarray:
    """(5, n_act) closing offsets, rows [thumb, index, middle, ring, pinky], columns the actuated joints."""
    joints = robot.actuated_joints
    O = np.zeros((len(FINGERS), len(joints)))
    seen = set()
    for off in robot.closing_offsets:
        if off.finger in seen:
            raise ConfigError(f"robot '{robot.name}': closing_offsets lists finger '{off.finger}' twice")
        seen.add(off.finger)
        for j, v in off.joints.items():
            O[FINGERS.index(off.finger), joints.index(j)] = v
    return O


def smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


class ForceInjector:
    """Stateful per-finger closing-offset ramp for the control loop.

    `ForceInjector(robot, dt).update(contact_logits (5,), q_targets (n_act,)) -> q_targets (n_act,)`.
    `robot` is a `RobotKinematics` (its joint limits then clip the result), a `RobotManifest`, or a
    manifest path. `dt` is the control period (s); `ramp_time_s` defaults to the manifest's.
    """

    def __init__(
        self,
        robot,
        dt: float,
        threshold: float = 0.5,
        ramp_time_s: float | None = None,
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
        latch: bool = False,
    ):
        from dppipe.robot.kinematics import RobotKinematics

        if isinstance(robot, (str, Path)):
            robot = RobotKinematics.load(robot)
        if isinstance(robot, RobotKinematics):
            lower = robot.lower if lower is None else lower
            upper = robot.upper if upper is None else upper
            robot = robot.robot
        if not isinstance(robot, RobotManifest):
            raise ConfigError(f"ForceInjector: robot must be a RobotManifest, RobotKinematics or path, got {type(robot).__name__}")
        if not dt > 0:
            raise ConfigError(f"ForceInjector: dt must be > 0 seconds, got {dt}")
        if not 0.0 < threshold < 1.0:
            raise ConfigError(f"ForceInjector: threshold is a probability in (0, 1), got {threshold}")
        self.robot = robot
        self.dt = float(dt)
        self.threshold = float(threshold)
        self.ramp_time_s = float(ramp_time_s if ramp_time_s is not None else robot.ramp_time_s)
        if not self.ramp_time_s > 0:
            raise ConfigError(f"ForceInjector: ramp_time_s must be > 0, got {self.ramp_time_s}")
        self.offsets = closing_offset_matrix(robot)  # (5, n_act)
        n = self.offsets.shape[1]
        self.lower = np.full(n, -np.inf) if lower is None else np.asarray(lower, dtype=np.float64)
        self.upper = np.full(n, np.inf) if upper is None else np.asarray(upper, dtype=np.float64)
        self._s = np.zeros(len(FINGERS))
        self._bits = np.zeros(len(FINGERS), dtype=bool)
        self.latch = bool(latch)
        # per joint: the closing direction (sign of its finger's offset) and the finger it belongs to
        self._dir = np.sign(self.offsets.sum(0))
        self._finger = np.where(self.offsets.any(0), np.abs(self.offsets).argmax(0), -1)
        self._held = np.full(n, np.nan)  # per joint: the most closed target while its finger holds

    @property
    def joint_names(self) -> list[str]:
        return self.robot.actuated_joints

    @property
    def grip(self) -> np.ndarray:
        """(5,) bool: the current grip bits."""
        return self._bits.copy()

    @property
    def levels(self) -> np.ndarray:
        """(5,) in [0, 1]: how far each finger's closing offset is ramped in."""
        return smoothstep(self._s)

    def reset(self) -> None:
        self._s[:] = 0.0
        self._bits[:] = False
        self._held[:] = np.nan

    def grip_bits(self, contact_logits: np.ndarray) -> np.ndarray:
        logits = np.asarray(contact_logits, dtype=np.float64)
        if logits.shape != (len(FINGERS),):
            raise ConfigError(f"ForceInjector: contact_logits must have shape (5,), got {logits.shape}")
        return 1.0 / (1.0 + np.exp(-logits)) > self.threshold

    def update(self, contact_logits: np.ndarray, q_targets: np.ndarray) -> np.ndarray:
        """One control step from the policy's 5 contact logits; returns new (offset) joint targets."""
        return self.update_bits(self.grip_bits(contact_logits), q_targets)

    def update_bits(self, grip: np.ndarray, q_targets: np.ndarray) -> np.ndarray:
        """One control step from given grip bits (e.g. ground-truth contacts in an open-loop replay)."""
        grip = np.asarray(grip).astype(bool).reshape(-1)
        if grip.shape != (len(FINGERS),):
            raise ConfigError(f"ForceInjector: grip bits must have shape (5,), got {grip.shape}")
        q = np.asarray(q_targets, dtype=np.float64)
        if q.shape != (self.offsets.shape[1],):
            raise ConfigError(
                f"ForceInjector: q_targets must have shape ({self.offsets.shape[1]},) for joints "
                f"{self.joint_names}, got {q.shape}"
            )
        self._bits = grip.copy()
        self._s = np.clip(self._s + np.where(grip, 1.0, -1.0) * self.dt / self.ramp_time_s, 0.0, 1.0)
        out = q + self.levels @ self.offsets
        if self.latch:
            f, on = self._finger, self._finger >= 0
            holding, level = np.zeros(len(out), bool), np.zeros(len(out))
            holding[on], level[on] = grip[f[on]], self.levels[f[on]]
            closed = self._dir * out
            self._held = np.where(holding, np.fmax(self._held, closed), self._held)  # fmax: nan takes `closed`
            self._held[level <= 0] = np.nan  # a finger whose offset has ramped out forgets its hold
            gap = np.where(np.isnan(self._held), 0.0, np.maximum(0.0, self._held - closed))
            out = out + level * self._dir * gap
        return np.clip(out, self.lower, self.upper)


def inject_sequence(robot, q: np.ndarray, grip: np.ndarray, dt: float, **kwargs) -> np.ndarray:
    """Offline: apply the ramp along a whole joint trajectory q (T, n_act) with grip bits (T, 5)."""
    q = np.asarray(q, dtype=np.float64)
    grip = np.asarray(grip)
    if grip.shape != (len(q), len(FINGERS)):
        raise ConfigError(f"inject_sequence: grip must have shape ({len(q)}, 5), got {grip.shape}")
    inj = ForceInjector(robot, dt, **kwargs)
    return np.stack([inj.update_bits(g, qt) for g, qt in zip(grip, q)]) if len(q) else q.copy()
