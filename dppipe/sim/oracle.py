"""The oracle: a privileged scripted robot controller that picks and places each object.

It reads the object's true pose and plans a palm-down grasp with a designed pre-shape per category
(`GRASPS`): the finger direction runs along the object's squeeze axis, and the planner tries each sign
of that axis with a few palm tilts (then directions off the axis, then squeezing across it with a
fallback grasp) and takes the first whose grasp and pre-grasp poses the arm's IK reaches. It moves the
hand's grasp centre and orientation along minimum-jerk segments with wrist-pose DLS IK
(`control.ArmIK`) and closes the fingers to targets *beyond* contact (the force-limited servos cap the
squeeze), which is what contact-force injection supplies at deployment. No weld, no hidden force: the
object is held by contact friction alone. It proves the tasks are solvable with this hand in this
physics; it is not a learned policy.

    ok = run_oracle(RobotEnv("pick-place", "ball", cell=0, seed=0))
    o = Oracle(env); o.pick_place(); o.outcome   # 'success' or why not (see Oracle.outcome)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dppipe.sim import world as W
from dppipe.sim.control import ArmIK, hand_rotation

HAND = ["thumb_yaw", "thumb_bend", "index_mcp", "middle_mcp", "ring_mcp", "pinky_mcp"]


@dataclass(frozen=True)
class Grasp:
    """Per-category grasp design (hand joint order: thumb yaw, thumb bend, index, middle, ring, pinky)."""

    preshape: tuple[float, ...]
    closed: tuple[float, ...]  # beyond contact
    height: float  # grasp-centre height above the object's centre (m)
    back: float = 0.0  # grasp centre offset along the finger direction (m, + = fingers further out)
    squeeze_axis: str = "any"  # which object axis the thumb-finger squeeze runs along: x | y | any
    pitch: float = 0.0  # preferred palm pitch (rad, < 0: fingers pointing down), added to every tilt tried
    slack: tuple[float, ...] = ()  # finger directions off the squeeze axis (rad) to try before squeezing across
    release: tuple[float, ...] | None = None  # hand opening to let go (None: the pre-shape)
    max_tilt: float = 2.0  # palm tilts tried are limited to |roll| and |pitch| <= this (rad)
    close_time: float = 0.6
    across: "Grasp | None" = None  # the grasp to use where the arm cannot squeeze along squeeze_axis


GRASPS = {
    "ball": Grasp(preshape=(1.31, 0.0, 0.0, 0.0, 0.0, 0.0), closed=(1.31, 0.6, 1.47, 1.47, 1.47, 1.47), height=0.03),
    "bottle": Grasp(preshape=(1.31, 0.0, 0.0, 0.0, 0.0, 0.0), closed=(1.31, 0.6, 1.47, 1.47, 1.47, 1.47), height=0.030),
    # the box: a pinch across its 36 mm side (thumb pre-bent so its tip clears the table, the palm 12 mm
    # above the centre); where the arm cannot reach that side even with the palm tilted, the fingers run
    # along the 80 mm side with the thumb straight down as a backstop (the earlier box grasp)
    "box": Grasp(preshape=(1.31, 0.2, 0.0, 0.0, 0.0, 0.0), closed=(1.31, 0.6, 1.47, 1.47, 1.47, 1.47), height=0.012, back=0.0,
                 squeeze_axis="x", release=(1.31, 0.0, 0.0, 0.0, 0.0, 0.0), max_tilt=0.6,
                 across=Grasp(preshape=(1.31, 0.0, 0.0, 0.0, 0.0, 0.0), closed=(1.31, 0.6, 1.47, 1.47, 1.47, 1.47),
                              height=0.0, back=0.02, squeeze_axis="x", release=(1.31, 0.0, 0.0, 0.0, 0.0, 0.0))),
    "towel": Grasp(preshape=(1.31, 0.0, 0.0, 0.0, 0.0, 0.0), closed=(1.31, 0.6, 1.47, 1.47, 1.47, 1.47), height=0.025, back=0.015,
                   squeeze_axis="y", pitch=-0.5, slack=(0.35, -0.35, 0.6, -0.6)),
    "teddy": Grasp(preshape=(1.31, 0.0, 0.0, 0.0, 0.0, 0.0), closed=(1.31, 0.6, 1.47, 1.47, 1.47, 1.47), height=0.045,
                   squeeze_axis="y"),
}


def min_jerk(s: np.ndarray) -> np.ndarray:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def _finger_dirs(env, obj: str, axis: str, base_xy: np.ndarray, slack: tuple[float, ...] = ()) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Horizontal finger directions to try, best first, as (along, across): from the shoulder towards the
    object, or snapped to the object's squeeze axis (along: either sign; across: the perpendicular ones
    as a fallback), never pointing the fingers back at the robot."""
    m, d = env.model, env.data
    p = W.object_position(m, d, obj)
    fwd = p[:2] - base_xy
    fwd /= np.linalg.norm(fwd)
    if axis == "any":
        return [np.array([fwd[0], fwd[1], 0.0])], []
    R = d.xmat[m.body(obj).id].reshape(3, 3)
    a = R[:2, 0] / (np.linalg.norm(R[:2, 0]) + 1e-9)
    if axis == "y":  # horizontally across the object's x axis (a rolled towel's axis stays put as it rolls)
        a = np.array([-a[1], a[0]])
    along = sorted([a, -a], key=lambda c: -(c @ fwd))
    for ang in slack:  # directions off the squeeze axis by `slack` (rad), after the exact ones
        c, s_ = np.cos(ang), np.sin(ang)
        along += sorted([np.array([c * v[0] - s_ * v[1], s_ * v[0] + c * v[1]]) for v in (a, -a)], key=lambda v: -(v @ fwd))
    across = sorted([np.array([-a[1], a[0]]), np.array([a[1], -a[0]])], key=lambda c: -(c @ fwd))
    def h(cs, lo):
        return [np.array([c[0], c[1], 0.0]) for c in cs if c @ fwd > lo]

    return h(along, -0.2), h(across, 0.35)


TILTS = ((0.0, 0.0), (0.3, 0.0), (-0.3, 0.0), (0.0, -0.3), (0.3, -0.3), (-0.3, -0.3), (0.6, -0.4), (-0.6, -0.4),
         (0.0, -0.6), (0.3, -0.6), (-0.3, -0.6), (0.6, -0.6), (-0.6, -0.6), (0.9, -0.8), (-0.9, -0.8), (0.9, -1.0),
         (-0.9, -1.0))


def _tilted(fdir: np.ndarray, roll: float, pitch: float) -> np.ndarray:
    """Hand rotation with the palm facing down, rolled about the finger direction and pitched (< 0: the
    fingers point down) by the given angles (rad)."""
    fdir = np.asarray(fdir, float)
    side = np.cross([0, 0, 1.0], fdir)
    n = np.array([0, 0, -1.0]) * np.cos(roll) + side * np.sin(roll)
    n = n * np.cos(pitch) + fdir * np.sin(pitch)
    return hand_rotation(n, fdir)


def _slerp(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    """The rotation a fraction `s` of the way from R0 to R1 (about their relative rotation's axis)."""
    from scipy.spatial.transform import Rotation

    rel = Rotation.from_matrix(R1 @ R0.T).as_rotvec()
    return Rotation.from_rotvec(s * rel).as_matrix() @ R0


class Oracle:
    def __init__(self, env, rng: np.random.Generator | None = None):
        self.env = env
        self.rng = rng or np.random.default_rng(0)
        self.ik = ArmIK(env.model, env.robot.arm_joints, rest=env.robot.rest_posture)
        self.hand_idx = [env.actuated_joints.index(j) for j in HAND]
        self.arm_idx = [env.actuated_joints.index(j) for j in env.robot.arm_joints]
        self.q_arm = env.qpos()[self.arm_idx]
        self.hand = env.qpos()[self.hand_idx]
        self.log: list[dict] = []
        self.outcome = "not run"

    def _send(self, q_arm, hand):
        ctrl = np.zeros(len(self.env.actuated_joints))
        ctrl[self.arm_idx] = q_arm
        ctrl[self.hand_idx] = hand
        self.env.step(ctrl)

    def move(self, pos, R, duration: float, hand=None):
        """Min-jerk from the current grasp-centre pose to (`pos`, `R`), hand joints interpolated too.

        The hand's rotation turns along the same min-jerk profile (about one axis), so a change of wrist
        orientation never reaches the servos as a step."""
        env = self.env
        n = max(1, int(round(duration * 20)))
        p0, R0 = self.ik.fk(self.q_arm, env.data.qpos)
        h0 = np.array(self.hand)
        h1 = h0 if hand is None else np.asarray(hand, float)
        for k in range(1, n + 1):
            s = min_jerk(np.array(k / n))
            target = p0 + s * (np.asarray(pos) - p0)
            Rk = R if R is None else _slerp(R0, R, float(s))
            self.q_arm, _ = self.ik.solve(env.data.qpos, target, Rk, q0=self.q_arm, iters=15)
            self.hand = h0 + s * (h1 - h0)
            self._send(self.q_arm, self.hand)

    def hold(self, duration: float):
        for _ in range(max(1, int(round(duration * 20)))):
            self._send(self.q_arm, self.hand)

    def pick_place(self, grasp: Grasp | None = None) -> bool:
        env, rng = self.env, self.rng
        obj = env.target
        spec = env.placements[0].spec
        g = grasp or GRASPS[spec.category]
        shoulder = np.asarray(W.ROBOT_BASE_POS[:2]) + np.array([0.06, 0.0])
        p = W.object_position(env.model, env.data, obj)
        # the privileged planner checks reach: the first finger direction and palm tilt whose grasp and
        # pre-grasp poses the arm's IK reaches within 1 mm (else the one it reaches best). Squeezing along
        # the designed axis with a tilted palm beats squeezing across it with a level one.
        best = None
        along, across_dirs = _finger_dirs(env, obj, g.squeeze_axis, shoulder, g.slack)
        ok = [t for t in TILTS if max(abs(t[0]), abs(t[1])) <= g.max_tilt + 1e-9]
        tilts = [(r, q + g.pitch) for r, q in ok] + (ok if g.pitch else [])
        plans = [(f, t, False) for f in along for t in tilts] + [(f, (0.0, g.pitch), True) for f in across_dirs]
        for fdir, (roll, pitch), across in plans:
            R = _tilted(fdir, roll, pitch)
            grasp = p + R @ np.array([-g.height * spec.scale, 0.0, g.back])
            above = grasp + np.array([0, 0, 0.10])
            err = max(self.ik.solve(env.data.qpos, x, R, q0=self.q_arm, iters=80)[1] for x in (grasp, above))
            if best is None or err < best[0]:
                best = (err, fdir, R, grasp, above, across, (roll, pitch))
            if err < 1e-3:
                break
        _, fdir, R, grasp, above, across, tilt = best
        if across and g.across is not None:
            g = g.across
            grasp = p + R @ np.array([-g.height * spec.scale, 0.0, g.back])
            above = grasp + np.array([0, 0, 0.10])
        self.log.append({"phase": "planned", "finger_dir": [round(float(v), 3) for v in fdir[:2]],
                         "tilt": [round(float(v), 2) for v in tilt], "across": bool(across),
                         "reach_error_mm": round(1e3 * best[0], 1)})
        self.move(above, R, 1.2 + 0.2 * rng.random(), hand=g.preshape)
        self.move(grasp, R, 0.8)
        self.move(grasp, R, g.close_time, hand=g.closed)
        self.hold(0.2)
        # carry with the object's bottom 3 cm above the rim; place it 1.5 cm above the bowl's floor
        hang = g.height * spec.scale + spec.half_height  # grasp centre above the object's bottom
        carry_z = W.CONTAINER_WALL_H + 0.03 + hang
        lift = np.array([grasp[0], grasp[1], max(carry_z, grasp[2] + 0.08)])
        self.move(lift, R, 1.0)
        self.log.append({"phase": "lifted", "height": float(W.object_position(env.model, env.data, obj)[2] - p[2])})
        drop = np.array([*W.CONTAINER_XY, lift[2]])
        place = np.array([*W.CONTAINER_XY, 0.006 + 0.015 + hang])
        R2 = hand_rotation([0, 0, -1.0], [0.3, 1.0, 0.0])
        self.move(drop, R2, 2.2)
        self.move(place, R2, 0.6)
        q = W.object_position(env.model, env.data, obj)
        self.log.append({"phase": "over_container", "dist": float(np.linalg.norm(q[:2] - W.CONTAINER_XY))})
        self.move(place, R2, 0.5, hand=g.release or g.preshape)
        self.hold(0.3)
        self.move(drop + np.array([0, 0, 0.04]), R2, 0.8)
        self.hold(1.0)
        for _ in range(30):  # success is judged at rest: wait up to 1.5 s more for the object to settle
            if W.object_speed(env.model, env.data, obj) < 0.02:
                break
            self.hold(0.05)
        ok = env.success()
        self.outcome = "success" if ok else self._failure(spec)
        return ok

    def _failure(self, spec) -> str:
        """Why a trial failed, from the phase log and the final state: 'not lifted' (knocked over or
        squeezed out while closing), 'dropped while carrying', 'missed the container', 'not at rest'."""
        env, log = self.env, {e["phase"]: e for e in self.log}
        if log.get("lifted", {}).get("height", 0.0) < 0.02:
            return "not lifted"
        if log.get("over_container", {}).get("dist", 1.0) > W.CONTAINER_INNER_R:
            return "dropped while carrying"
        q = W.object_position(env.model, env.data, env.target)
        if np.linalg.norm(q[:2] - W.CONTAINER_XY) > W.CONTAINER_INNER_R or q[2] > W.CONTAINER_WALL_H + 0.05:
            return "missed the container"
        return "not at rest"


def run_oracle(env, rng: np.random.Generator | None = None) -> bool:
    return Oracle(env, rng).pick_place()
