"""Arm control for the simulated robot: wrist-pose damped-least-squares IK on `mj_jacSite`.

`ArmIK.solve(data, pos, R)` returns arm joint targets that put a hand site at `pos` (MuJoCo world) with
the hand body's rotation `R`, pulled towards a rest posture in the null space. It works on its own
scratch `MjData`, so the simulation state is untouched.
"""

from __future__ import annotations

import numpy as np


def rot_err(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Axis-angle-ish rotation error (world frame) taking R to R_target (small-angle exact)."""
    return 0.5 * sum(np.cross(R[:, i], R_target[:, i]) for i in range(3))


def hand_rotation(palm_normal, finger_dir) -> np.ndarray:
    """Hand body rotation from the palm normal (hand x) and the finger direction (hand z)."""
    x = np.asarray(palm_normal, float)
    x = x / np.linalg.norm(x)
    z = np.asarray(finger_dir, float)
    z = z - x * (z @ x)
    z = z / np.linalg.norm(z)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


class ArmIK:
    def __init__(self, model, arm_joints: list[str], site: str = "grasp_center", body: str = "hand",
                 rest: dict[str, float] | None = None):
        import mujoco

        self.mj = mujoco
        self.model = model
        self.scratch = mujoco.MjData(model)
        self.site = model.site(site).id
        self.body = model.body(body).id
        self.qadr = np.array([model.jnt_qposadr[model.joint(j).id] for j in arm_joints])
        self.dadr = np.array([model.jnt_dofadr[model.joint(j).id] for j in arm_joints])
        self.lo = np.array([model.jnt_range[model.joint(j).id][0] for j in arm_joints])
        self.hi = np.array([model.jnt_range[model.joint(j).id][1] for j in arm_joints])
        rest = rest or {}
        self.rest = np.array([rest.get(j, 0.0) for j in arm_joints])

    def fk(self, q: np.ndarray, qpos_full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = self.scratch
        d.qpos[:] = qpos_full
        d.qpos[self.qadr] = q
        self.mj.mj_kinematics(self.model, d)
        return d.site_xpos[self.site].copy(), d.xmat[self.body].reshape(3, 3).copy()

    def solve(self, qpos_full: np.ndarray, pos, R=None, q0: np.ndarray | None = None, iters: int = 40,
              rot_weight: float = 0.4, damping: float = 0.03, null_gain: float = 0.05) -> tuple[np.ndarray, float]:
        """Arm joint targets and the final position error (m)."""
        mj, m, d = self.mj, self.model, self.scratch
        q = (qpos_full[self.qadr] if q0 is None else np.asarray(q0, float)).copy()
        jacp = np.zeros((3, m.nv))
        jacr = np.zeros((3, m.nv))
        pos = np.asarray(pos, float)
        err = np.inf
        for _ in range(iters):
            d.qpos[:] = qpos_full
            d.qpos[self.qadr] = q
            mj.mj_kinematics(m, d)
            mj.mj_comPos(m, d)
            ep = pos - d.site_xpos[self.site]
            err = float(np.linalg.norm(ep))
            mj.mj_jacSite(m, d, jacp, jacr, self.site)
            if R is not None:
                er = rot_err(R, d.xmat[self.body].reshape(3, 3))
                e = np.concatenate([ep, rot_weight * er])
                J = np.vstack([jacp[:, self.dadr], rot_weight * jacr[:, self.dadr]])
            else:
                e, J = ep, jacp[:, self.dadr]
            JJt = J @ J.T + damping**2 * np.eye(len(e))
            dq = J.T @ np.linalg.solve(JJt, e)
            # null-space pull towards the rest posture
            N = np.eye(len(q)) - np.linalg.pinv(J) @ J
            dq += N @ (null_gain * (self.rest - q))
            step = np.abs(dq).max()
            if step > 0.2:
                dq *= 0.2 / step
            q = np.clip(q + dq, self.lo, self.hi)
            if err < 1e-4 and (R is None or np.linalg.norm(er) < 1e-3):
                break
        return q, err


class ServoInterpolator:
    """Turns 20 Hz joint position targets into a smooth servo reference, as a robot's motor controller does.

    The policy (or the oracle) sends one target per control period. Held as a step (zero-order hold), a
    target moving at demonstration speed leaves the arm behind by a lag of `(kv + damping) / kp` seconds
    (about 90 ms for the shoulder servos: 30-40 mm at 0.4 m/s), because the position servo's damping
    acts on the absolute joint velocity. The real OpenArm's motors run an impedance loop with a velocity
    reference (tau = kp (q* - q) + kd (qd* - qd)); this does the same with MuJoCo's position actuator:
    over the period the reference moves linearly from the previous target to the new one (first-order
    hold, so the new target is reached at the end of the period), and the position command is shifted
    by `(kv + damping) / kp * qd*`, which turns `kp (c - q) - kv qd - b qd` into
    `kp (q* - q) + (kv + b) (qd* - qd)`. A target that does not move gives exactly the old behaviour.
    The velocity reference is capped at `max_speed` (rad/s; None: no cap): a target that jumps (an IK
    solution switching branch) is then caught up by the position servo rather than whipped towards.
    """

    def __init__(self, model, actuators: np.ndarray, joints: list[str], max_speed: np.ndarray | None = None):
        self.model = model
        self.act = np.asarray(actuators)
        kp = model.actuator_gainprm[self.act, 0]
        kv = -model.actuator_biasprm[self.act, 2]
        b = np.array([model.dof_damping[model.jnt_dofadr[model.joint(j).id]] for j in joints])
        self.lead = (kv + b) / kp  # seconds of velocity feedforward
        self.lo, self.hi = model.actuator_ctrlrange[self.act].T
        self.max_speed = None if max_speed is None else np.asarray(max_speed, np.float64)
        self.target: np.ndarray | None = None

    def reset(self, target: np.ndarray) -> None:
        self.target = np.clip(np.asarray(target, np.float64), self.lo, self.hi)

    def commands(self, target: np.ndarray, n: int, dt: float):
        """The n per-physics-step position commands that carry the reference to `target` in n steps of dt."""
        new = np.clip(np.asarray(target, np.float64), self.lo, self.hi)
        old = new if self.target is None else self.target
        self.target = new
        vel = (new - old) / (n * dt)
        if self.max_speed is not None:
            vel = np.clip(vel, -self.max_speed, self.max_speed)
        shift = self.lead * vel
        for k in range(1, n + 1):
            yield np.clip(old + (new - old) * (k / n) + shift, self.lo, self.hi)
