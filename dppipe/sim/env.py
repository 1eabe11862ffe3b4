"""The robot in the simulated world, as deploy and the oracle use it.

    env = RobotEnv("pick-place", "ball", cell=0, seed=0, resolution=(640, 360))
    obs = env.reset()                     # dict: qpos (13,), keypoints (6, 3), time
    env.step(ctrl)                        # ctrl: (13,) position targets in `env.actuated_joints` order
                                          #   (arm j1..j7, then the 6 hand joints), held for one
                                          #   control period (1/20 s = 25 physics steps of 2 ms);
                                          #   the servo reference ramps from the previous target to
                                          #   this one over the period with velocity feedforward
                                          #   (control.ServoInterpolator), so moving targets are
                                          #   tracked without the position servo's lag
    env.qpos()                            # (13,) current actuated joint angles, same order
    env.keypoints()                       # (6, 3) wrist + 5 fingertip sites, camera (= world) frame
    left, right = env.render_stereo()     # (H, W, 3) uint8 each
    masks = env.masks()                   # (K, H, W) uint8 {0,1} per object, left view, names order
    env.depth()                           # (H, W) float32 metres along the optical axis, left view
    env.success()                         # target at rest inside the container
    env.sidecar(instruction=None)         # dppipe.io.sidecar.Sidecar of the static stereo camera
    env.object_names                      # target first
    env.object_positions()                # (K, 3) centres, camera frame
    env.T_cam_from_mj                     # 4x4: MuJoCo world -> camera (= pipeline world) frame

All geometry is returned in the left camera's OpenCV frame, which is the pipeline's world frame. The
robot manifest is `manifests/robots/openarm_inspire.yaml` (or any RobotManifest passed in).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dppipe.sim import world as W
from dppipe.sim.tasks import resolve

CONTROL_HZ = 20.0
ROOT = Path(__file__).resolve().parents[2]
DEFAULT_ROBOT = ROOT / "manifests" / "robots" / "openarm_inspire.yaml"


def load_manifest(path=None):
    from dppipe.robot.manifest import RobotManifest, load_robot

    if isinstance(path, RobotManifest):
        return path
    return load_robot(path or DEFAULT_ROBOT)[0]


class RobotEnv:
    def __init__(self, task: str = "pick-place", object: str = "ball", cell: int | None = 0, seed: int = 0,
                 resolution: tuple[int, int] = (640, 360), robot=None, randomize_appearance: bool = True):
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        self.mj = mujoco
        self.robot = load_manifest(robot)
        self.task = resolve(task, object)
        self.rng = np.random.default_rng(seed)
        self.placements = self.task.sample(self.rng, cell)
        self.cell = self.placements[0].cell
        appearance = W.Appearance.random(self.rng) if randomize_appearance else W.Appearance()
        self.camera = W.Camera(width=resolution[0], height=resolution[1])
        self.scene = W.Scene(tuple(self.placements), agent="robot", appearance=appearance, camera=self.camera)
        self.model = mujoco.MjModel.from_xml_string(W.build_xml(self.scene))
        self.data = mujoco.MjData(self.model)
        self.T_cam_from_mj = self.camera.T_cam_from_mj()
        self.object_names = self.scene.names
        self.target = self.object_names[0]
        self.instruction = self.task.instruction(self.target)
        self.actuated_joints = self.robot.actuated_joints
        m = self.model
        self._qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in self.actuated_joints])
        self._act = np.array([m.actuator(self.robot.actuators[j]).id for j in self.actuated_joints])
        self._sites = np.array([m.site(s).id for s in self.robot.keypoint_sites])
        self.n_substeps = int(round(1.0 / CONTROL_HZ / m.opt.timestep))
        from dppipe.sim.control import ServoInterpolator

        arm = set(self.robot.arm_joints)  # arm velocity references capped at 3 rad/s; the hand's are not
        self.servo = ServoInterpolator(m, self._act, self.actuated_joints,
                                       max_speed=np.array([3.0 if j in arm else np.inf for j in self.actuated_joints]))
        self._renderer = None
        self._geoms = W.object_geoms(m, self.object_names)
        self._target_geoms = set(self._geoms[0].tolist())
        self._part = self._hand_parts()
        self.reset()

    def _hand_parts(self) -> np.ndarray:
        """Per body: 0-4 the finger (thumb..pinky) whose chain holds it (the bodies between the palm and that
        fingertip's keypoint site), 5 the palm and any other link under the wrist site's body, -1 elsewhere."""
        m = self.model
        part = np.full(m.nbody, -1, np.int64)
        palm = int(m.site_bodyid[self._sites[0]])

        def chain(b):
            out = []
            while b > 0:
                out.append(b)
                b = int(m.body_parentid[b])
            return out

        above_palm = set(chain(palm)) - {palm}
        for b in range(1, m.nbody):
            if palm in chain(b):
                part[b] = 5
        for f, s in enumerate(self._sites[1:]):
            for b in chain(int(m.site_bodyid[s])):
                if b == palm or b in above_palm:
                    break
                part[b] = f
            # links below the fingertip's body (a distal pad) belong to the finger too
            tip = int(m.site_bodyid[s])
            for b in range(1, m.nbody):
                if tip in chain(b):
                    part[b] = f
        return part

    def touching(self) -> np.ndarray:
        """(6,) bool: which parts of the hand touch the target now, [thumb, index, middle, ring, pinky, palm]."""
        out = np.zeros(6, bool)
        for other in W.touching_geoms(self.data, self._target_geoms):
            k = self._part[self.model.geom_bodyid[other]]
            if k >= 0:
                out[k] = True
        return out

    # -- state ---------------------------------------------------------------------------------------
    def reset(self) -> dict:
        mj, m, d = self.mj, self.model, self.data
        mj.mj_resetData(m, d)
        rest = self.rest_ctrl()
        d.qpos[self._qadr] = rest
        for c in self.robot.couplings:
            d.qpos[m.jnt_qposadr[m.joint(c.joint).id]] = c.ratio * rest[self.actuated_joints.index(c.source)] + c.offset
        d.ctrl[self._act] = rest
        self.servo.reset(rest)
        mj.mj_forward(m, d)
        for _ in range(100):  # let objects settle on the table
            mj.mj_step(m, d)
        return self.obs()

    def rest_ctrl(self) -> np.ndarray:
        return np.array([self.robot.rest_posture.get(j, 0.0) for j in self.actuated_joints])

    def obs(self) -> dict:
        return {"qpos": self.qpos(), "keypoints": self.keypoints(), "time": float(self.data.time)}

    def step(self, ctrl, n_substeps: int | None = None) -> dict:
        ctrl = np.asarray(ctrl, dtype=np.float64)
        if ctrl.shape != (len(self._act),):
            from dppipe.errors import ConfigError

            raise ConfigError(f"ctrl must have shape ({len(self._act)},) in order {self.actuated_joints}, got {ctrl.shape}")
        n = self.n_substeps if n_substeps is None else n_substeps
        m, d = self.model, self.data
        for c in self.servo.commands(ctrl, n, m.opt.timestep):
            d.ctrl[self._act] = c
            self.mj.mj_step(m, d)
        return self.obs()

    def qpos(self) -> np.ndarray:
        return self.data.qpos[self._qadr].copy()

    def keypoints(self) -> np.ndarray:
        return W.to_cam(self.T_cam_from_mj, self.data.site_xpos[self._sites])

    def object_positions(self) -> np.ndarray:
        P = np.stack([W.object_position(self.model, self.data, n) for n in self.object_names])
        return W.to_cam(self.T_cam_from_mj, P)

    def success(self) -> bool:
        return self.task.success(self.model, self.data, self.target)

    # -- images --------------------------------------------------------------------------------------
    def _r(self):
        if self._renderer is None:
            self._renderer = self.mj.Renderer(self.model, self.camera.height, self.camera.width)
            self._opt = self.mj.MjvOption()
            self._opt.sitegroup[:] = 0
        return self._renderer

    def render_stereo(self) -> tuple[np.ndarray, np.ndarray]:
        r = self._r()
        out = []
        for cam in ("ego_left", "ego_right"):
            r.update_scene(self.data, camera=cam, scene_option=self._opt)
            out.append(r.render().copy())
        return out[0], out[1]

    def masks(self) -> np.ndarray:
        r = self._r()
        return segment_objects(r, self.data, self._geoms, scene_option=self._opt)

    def depth(self) -> np.ndarray:
        r = self._r()
        r.enable_depth_rendering()
        r.update_scene(self.data, camera="ego_left", scene_option=self._opt)
        z = r.render().astype(np.float32)
        r.disable_depth_rendering()
        return z

    def sidecar(self, instruction: str | None = None):
        from dppipe.io.sidecar import Sidecar

        return Sidecar(layout="stereo_pair", files={"left": "left.mp4", "right": "right.mp4"},
                       instruction=instruction or self.instruction, objects=list(self.object_names),
                       **self.camera.sidecar_fields())

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def segment_objects(renderer, data, geoms: list[np.ndarray], camera: str = "ego_left", scene_option=None) -> np.ndarray:
    """(K, H, W) uint8 masks, one per object's geom set, from MuJoCo's segmentation rendering."""
    import mujoco

    renderer.enable_segmentation_rendering()
    if scene_option is None:
        renderer.update_scene(data, camera=camera)
    else:
        renderer.update_scene(data, camera=camera, scene_option=scene_option)
    seg = renderer.render()
    renderer.disable_segmentation_rendering()
    ids, types = seg[..., 0], seg[..., 1]
    is_geom = types == int(mujoco.mjtObj.mjOBJ_GEOM)
    return np.stack([(is_geom & np.isin(ids, g)).astype(np.uint8) for g in geoms])
