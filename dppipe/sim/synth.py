"""Synthetic human demonstrations: a skinned human hand doing the task, filmed by the ego-view stereo camera.

    synthesize(out_dir, task="pick-place", objects=["bottle", "ball"], episodes=10, seed=0,
               diverse=False, resolution=(640, 360), progress=None) -> [episode dirs]

Each episode is a folder `NAME/` that `dppipe extract` ingests:

- `episode.json`: the sidecar (layout `stereo_pair`, calibration of the static ZED-2i-like camera, world
  = left camera frame, the instruction, the objects target first, a first-frame box prompt per object
  drawn from its visible mask with a user's sloppy margin, the table plane);
- `left.mp4`, `right.mp4`: H.264, 30 fps (`layout="mono"`: the left view alone as `video.mp4`, a mono
  sidecar without stereo, as a phone or head camera films);
- `ground_truth.zarr`: `joints` (T,21,3) and `keypoints` (T,6,3) float32 camera frame, `contacts` (T,5)
  uint8 (a MuJoCo contact between each distal phalanx and the target in any of the frame's physics
  steps, so one frame's last step does not decide it alone), `object_poses` (T,K,4,4) float32
  and `object_positions` (T,K,3) float32 camera frame, `masks` (T,K,H,W) uint8 (visible, left view),
  `depth_mm` (T,H,W) uint16 millimetres along the optical axis (left view, 0 = nothing), `timestamps`
  (T,) float64, `shape` (20,) float32 bone lengths; attrs `names`, `target`, `instruction`, `task`,
  `cell`, `success`, `fps`, `videos`.

`videos=False` writes `ground_truth.zarr` alone, the same arrays without the two RGB views (no videos,
no sidecar): for the routes that train on the ground truth, at about half the cost.

The motion is scripted but varied: approach along a bent path, a per-category pre-shape, closing,
lift, carry, place, release, retreat, with random durations, via points, speeds, wrist yaw and grasp
offsets. The fingers close as a person's do (`Closing`): each closes until its distal phalanx touches
the target and then keeps pressing there; a finger that finds nothing within its reach (the index past
the edge of a ball, the pinky under a teddy) takes no part in the grasp and stays curled in, centimetres
clear of the object. So the ground-truth contacts are what a person would mark: the fingertips that
hold the target, from when each meets it until the hand opens, and none that merely hover near it. The hand is kinematic (a mocap wrist, position-controlled fingers) and its contacts are
real MuJoCo contacts, but the grasp is *assisted*: while the closed hand holds the target in an opposed
grasp (the thumb and at least one finger touching it), a weld between palm and target holds it (see
`Demo.grip`); it lets go when the hand opens, or when the thumb has lost the target for `THUMB_GRACE_S`
(the grasp slipped: the object falls and the demonstration fails). Friction alone does not hold objects
in this rigid-capsule hand reliably; the robot's oracle, by contrast, holds by friction alone. A hold
without the thumb would carry the object on fingers alone, which no robot hand can copy: demonstrations
like that are not written. A pick whose grasp fails is tried again from the same scene with a fresh draw
of the script (up to `attempts` times; the episode's `attempt` attr says which draw it is), as a person
would try again; one that fails every time is written with `success` false. `diverse=True` makes a pretraining corpus instead: novel object variants and the tasks
reach, grasp (lift and put back), push and place-at-a-random-spot, each with its caption. The same seed
gives the same bytes.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from dppipe.sim import world as W
from dppipe.sim.human import FINGERS, HumanHand, bone_lengths, closed, preshape

FPS = 30.0
STEPS_PER_FRAME = 16
TIMESTEP = 1.0 / FPS / STEPS_PER_FRAME
GRASP_IN_HAND = np.array([0.065, 0.0, 0.13])  # where the object's grasp point sits in the hand frame
GRASP_POINT = {  # grasp point above the object's centre (m), minimum grasp height above the table
    "ball": (0.0, 0.035), "bottle": (0.02, 0.05), "box": (0.0, 0.035), "towel": (0.0, 0.034), "teddy": (0.025, 0.04),
}
SQUEEZE = {"box": "x", "teddy": "y", "towel": "y"}
HOLD_TIMECONST = 0.02  # the grip weld's stiffness (s); it loosens to 0.5 s while the hand opens
THUMB_GRACE_S = 0.1  # a hold whose thumb has not touched the target for this long has slipped


def _quat(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return q


def _slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(dot)
    return (np.sin((1 - s) * th) * q0 + np.sin(s * th) * q1) / np.sin(th)


def _yaw_R(yaw: float, pitch: float = 0.0) -> np.ndarray:
    """Palm down, fingers pointing at heading `yaw` (0 = +y away from the camera), tipped by `pitch`."""
    from dppipe.sim.control import hand_rotation

    f = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    f = f * np.cos(pitch) + np.array([0, 0, -1.0]) * np.sin(pitch)
    n = np.array([0, 0, -1.0]) - f * (f @ [0, 0, -1.0])
    return hand_rotation(n, f)


def min_jerk(s):
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


@dataclass
class Segment:
    """One phase: wrist from p0 to p1 (bent by `bulge`), rotation R0 -> R1, fingers h0 -> h1."""

    duration: float
    p0: np.ndarray
    p1: np.ndarray
    R0: np.ndarray
    R1: np.ndarray
    h0: dict
    h1: dict
    bulge: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hold: bool = False  # the hand holds the object through this segment (see Demo.run)
    soften: bool = False  # the hold loosens through this segment (letting go gently)
    close: bool = False  # the fingers close on the object through this segment (see `Closing`)

    def __post_init__(self):
        self.p0, self.p1 = np.asarray(self.p0, float), np.asarray(self.p1, float)
        self.q0, self.q1 = _quat(self.R0), _quat(self.R1)
        self.keys = sorted(set(self.h0) | set(self.h1))

    def at(self, t: float):
        """(wrist position, wrist quaternion wxyz, finger targets) at time t into the segment."""
        s = float(min_jerk(t / self.duration)) if self.duration > 0 else 1.0
        p = self.p0 + s * (self.p1 - self.p0) + np.sin(np.pi * s) * self.bulge
        q = _slerp(self.q0, self.q1, s)
        h = {k: self.h0.get(k, 0.0) + s * (self.h1.get(k, 0.0) - self.h0.get(k, 0.0)) for k in self.keys}
        return p, q, h


# ---------------------------------------------------------------------------------------------------
# Scripts
# ---------------------------------------------------------------------------------------------------


def _palm_for(obj_point: np.ndarray, R: np.ndarray, offset=np.zeros(3)) -> np.ndarray:
    return obj_point - R @ (GRASP_IN_HAND + offset)


def _heading(model, data, name: str, category: str, rng) -> float:
    """Finger heading: roughly away from the camera and a bit left, snapped to the object's squeeze axis."""
    base = float(rng.uniform(-0.15, 0.45))
    axis = SQUEEZE.get(category)
    if axis is None:
        return base
    R = data.xmat[model.body(name).id].reshape(3, 3)
    a = R[:2, 0] if axis == "x" else R[:2, 1]
    cands = [np.arctan2(-v[0], v[1]) for v in (a, -a)]
    return float(min(cands, key=lambda c: abs(np.angle(np.exp(1j * (c - 0.15))))))


def pick_place_script(model, data, name: str, category: str, scale: float, rng, place_xy=None,
                      lift_only: bool = False) -> tuple[list[Segment], dict]:
    """Approach, pre-shape, close, lift, carry, place, release, retreat."""
    p_obj = W.object_position(model, data, name)
    up, zmin = GRASP_POINT[category]
    grasp_pt = p_obj + np.array([0, 0, up * scale])
    grasp_pt[2] = max(grasp_pt[2], zmin)
    yaw = _heading(model, data, name, category, rng)
    R_grasp = _yaw_R(yaw, pitch=float(rng.uniform(-0.05, 0.08)))
    off = np.array([rng.uniform(-0.004, 0.004), rng.uniform(-0.006, 0.006), rng.uniform(-0.006, 0.006)])
    palm_grasp = _palm_for(grasp_pt, R_grasp, off)
    start = np.array([rng.uniform(0.16, 0.26), rng.uniform(-0.22, -0.14), rng.uniform(0.14, 0.22)])
    R_start = _yaw_R(float(rng.uniform(0.2, 0.6)), pitch=float(rng.uniform(-0.3, -0.1)))
    h_open = {"thumb_cmc_abd": 0.25, "thumb_cmc": 0.0, "thumb_mcp": 0.15, "thumb_ip": 0.15,
              **{f"{f}_{j}": float(rng.uniform(0.1, 0.35)) for f in FINGERS[1:] for j in ("mcp", "pip", "dip")}}
    h_pre, h_close = preshape(category, rng), closed(category, rng)
    above = palm_grasp + np.array([0, 0, rng.uniform(0.07, 0.11)])
    bend = lambda s: np.array([rng.uniform(-s, s), rng.uniform(-s, s), rng.uniform(0, s)])  # noqa: E731
    hang = grasp_pt[2] - (p_obj[2] - W.DEFAULT_OBJECTS[category].half_height * scale / W.DEFAULT_OBJECTS[category].scale)
    carry_dz = W.CONTAINER_WALL_H + 0.06 + hang - grasp_pt[2]
    segs = [
        Segment(float(rng.uniform(0.2, 0.5)), start, start, R_start, R_start, h_open, h_open),
        Segment(float(rng.uniform(1.0, 1.6)), start, above, R_start, R_grasp, h_open, h_pre, bend(0.04)),
        Segment(float(rng.uniform(0.5, 0.8)), above, palm_grasp, R_grasp, R_grasp, h_pre, h_pre),
        Segment(float(rng.uniform(0.5, 0.7)), palm_grasp, palm_grasp, R_grasp, R_grasp, h_pre, h_close, close=True),
        Segment(float(rng.uniform(0.1, 0.3)), palm_grasp, palm_grasp, R_grasp, R_grasp, h_close, h_close, hold=True),
    ]
    lift = palm_grasp + np.array([0, 0, max(carry_dz, 0.08)])
    segs.append(Segment(float(rng.uniform(0.6, 0.9)), palm_grasp, lift, R_grasp, R_grasp, h_close, h_close, hold=True))
    info = {"grasp_point": grasp_pt, "yaw": yaw}
    if lift_only:  # put it back down where it was
        segs.append(Segment(float(rng.uniform(0.4, 0.8)), lift, lift, R_grasp, R_grasp, h_close, h_close, hold=True))
        segs.append(Segment(float(rng.uniform(0.6, 0.9)), lift, palm_grasp + [0, 0, 0.01], R_grasp, R_grasp, h_close,
                            h_close, hold=True))
        drop_palm, R_drop = palm_grasp + np.array([0, 0, 0.01]), R_grasp
    else:
        target_xy = W.CONTAINER_XY if place_xy is None else np.asarray(place_xy)
        R_drop = _yaw_R(float(rng.uniform(0.0, 0.5)))
        place_pt = np.array([*(target_xy + rng.uniform(-0.015, 0.015, 2)), 0.0])
        floor = 0.006 if place_xy is None else 0.0
        place_pt[2] = floor + 0.012 + hang
        drop_palm = _palm_for(place_pt, R_drop, off)
        over = drop_palm + np.array([0, 0, max(lift[2] - drop_palm[2], 0.03)])
        segs.append(Segment(float(rng.uniform(1.0, 1.6)), lift, over, R_grasp, R_drop, h_close, h_close, bend(0.03),
                            hold=True))
        segs.append(Segment(float(rng.uniform(0.4, 0.7)), over, drop_palm, R_drop, R_drop, h_close, h_close, hold=True))
    # release: the thumb stays opposed but swings back (sweeping it sideways would scoop the object up)
    h_release = {"thumb_cmc_abd": h_close["thumb_cmc_abd"], "thumb_cmc": -0.35, "thumb_mcp": -0.1, "thumb_ip": 0.0,
                 **{f"{f}_{j}": -0.1 for f in FINGERS[1:] for j in ("mcp", "pip", "dip")}}
    # the fingers open while the hand still holds the object, so no squeeze is left when it lets go
    segs.append(Segment(float(rng.uniform(0.3, 0.5)), drop_palm, drop_palm, R_drop, R_drop, h_close, h_release,
                        hold=True, soften=True))
    segs.append(Segment(float(rng.uniform(0.2, 0.4)), drop_palm, drop_palm, R_drop, R_drop, h_release, h_release))
    # slide the fingers out backwards before rising, so a soft object draped over them stays put
    fdir = R_drop[:, 2] * np.array([1.0, 1.0, 0.0])
    fdir /= np.linalg.norm(fdir) + 1e-9
    back = drop_palm - fdir * rng.uniform(0.05, 0.07) + np.array([0, 0, 0.015])
    segs.append(Segment(float(rng.uniform(0.4, 0.6)), drop_palm, back, R_drop, R_drop, h_release, h_release))
    drop_palm = back
    up = drop_palm + np.array([0, 0, rng.uniform(0.05, 0.08)])
    segs.append(Segment(float(rng.uniform(0.4, 0.6)), drop_palm, up, R_drop, R_drop, h_release, h_release))
    away = up + np.array([rng.uniform(-0.02, 0.05), rng.uniform(-0.12, -0.05), rng.uniform(0.0, 0.04)])
    segs.append(Segment(float(rng.uniform(0.6, 0.9)), up, away, R_drop, R_start, h_release, h_open, bend(0.02)))
    segs.append(Segment(float(rng.uniform(0.3, 0.6)), away, away, R_start, R_start, h_open, h_open))
    return segs, info


def reach_script(model, data, name, category, scale, rng):
    segs, info = pick_place_script(model, data, name, category, scale, rng)
    s0, s1, s2 = segs[0], segs[1], segs[2]
    touch = Segment(float(rng.uniform(0.3, 0.6)), s2.p1, s2.p1, s2.R1, s2.R1, s2.h1, s2.h1)
    back = Segment(float(rng.uniform(0.8, 1.2)), s2.p1, s0.p0, s2.R1, s0.R0, s2.h1, s0.h0, np.array([0.0, -0.02, 0.03]))
    return [s0, s1, s2, touch, back], info


def push_script(model, data, name, category, scale, rng):
    """Push the object along the table with the side of the fingers: 6-10 cm in a random direction."""
    p_obj = W.object_position(model, data, name)
    ang = float(rng.uniform(-np.pi, np.pi))
    d = np.array([np.cos(ang), np.sin(ang), 0.0])
    r = W.DEFAULT_OBJECTS[category].radius * scale
    R = _yaw_R(ang - np.pi / 2 + float(rng.uniform(-0.2, 0.2)), pitch=0.9)  # fingers point down, palm faces the push
    contact = p_obj - d * (r + 0.03)
    contact[2] = 0.03
    palm = contact - R @ np.array([0.0, 0.0, 0.09])
    dist = float(rng.uniform(0.06, 0.10))
    start = np.array([rng.uniform(0.16, 0.26), rng.uniform(-0.22, -0.14), rng.uniform(0.14, 0.22)])
    R_start = _yaw_R(float(rng.uniform(0.2, 0.6)), pitch=-0.2)
    h = {f"{f}_{j}": 0.1 for f in FINGERS[1:] for j in ("mcp", "pip", "dip")} | {"thumb_cmc_abd": 0.3}
    above = palm + [0, 0, 0.08]
    segs = [
        Segment(float(rng.uniform(0.2, 0.5)), start, start, R_start, R_start, h, h),
        Segment(float(rng.uniform(1.0, 1.5)), start, above, R_start, R, h, h),
        Segment(float(rng.uniform(0.5, 0.8)), above, palm, R, R, h, h),
        Segment(float(rng.uniform(1.0, 1.6)), palm, palm + d * (dist + 0.03), R, R, h, h),
        Segment(float(rng.uniform(0.8, 1.2)), palm + d * (dist + 0.03), start, R, R_start, h, h, np.array([0, 0, 0.08])),
    ]
    return segs, {"direction": d, "distance": dist}


# ---------------------------------------------------------------------------------------------------
# The recorder
# ---------------------------------------------------------------------------------------------------


class _StereoRenderer:
    """Offscreen renderer for the synthesizer: RGB per view, and the segmentation and depth of one view from
    a single render pass. (`mujoco.Renderer` draws the scene twice for these, once per buffer; both passes
    use the same segmentation colouring, so one draw and one read of both buffers gives the same images at
    3/4 of the cost.)"""

    def __init__(self, model, width: int, height: int):
        import mujoco

        self.mj, self.model, self.width, self.height = mujoco, model, width, height
        self.gl = mujoco.GLContext(width, height)
        self.gl.make_current()
        self.ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.ctx)
        self.ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.cams = {}
        self.pert = mujoco.MjvPerturb()

    def _update(self, data, camera: str, opt) -> None:
        mj = self.mj
        if camera not in self.cams:
            cam = mj.MjvCamera()
            cam.type = mj.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = self.model.camera(camera).id
            self.cams[camera] = cam
        mj.mjv_updateScene(self.model, data, opt, self.pert, self.cams[camera], mj.mjtCatBit.mjCAT_ALL.value, self.scene)

    def rgb(self, data, camera: str, opt) -> np.ndarray:
        mj = self.mj
        self.gl.make_current()
        self._update(data, camera, opt)
        self.scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = False
        self.scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = False
        mj.mjr_render(self.rect, self.scene, self.ctx)
        out = np.empty((self.height, self.width, 3), np.uint8)
        mj.mjr_readPixels(out, None, self.rect, self.ctx)
        return np.flipud(out).copy()

    def segmentation_and_depth(self, data, camera: str, opt) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
        """((object ids, object types) (H, W) int32 each, -1 = background; depth (H, W) float32 metres)."""
        mj, m = self.mj, self.model
        self.gl.make_current()
        self._update(data, camera, opt)
        self.scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = True
        self.scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = True
        mj.mjr_render(self.rect, self.scene, self.ctx)
        rgb = np.empty((self.height, self.width, 3), np.uint8)
        zbuf = np.empty((self.height, self.width), np.float32)
        mj.mjr_readPixels(rgb, zbuf, self.rect, self.ctx)
        self.scene.flags[mj.mjtRndFlag.mjRND_SEGMENT] = False
        self.scene.flags[mj.mjtRndFlag.mjRND_IDCOLOR] = False
        rgb, zbuf = np.flipud(rgb), np.flipud(zbuf)
        seg = rgb[..., 0].astype(np.int64) + (rgb[..., 1].astype(np.int64) << 8) + (rgb[..., 2].astype(np.int64) << 16)
        n = self.scene.ngeom
        lut = np.full((n + 1, 2), -1, np.int32)
        for g in self.scene.geoms[:n]:
            if g.segid != -1:
                lut[g.segid + 1] = (g.objid, g.objtype)
        seg = lut[np.clip(seg, 0, n)]
        # reversed-Z depth buffer -> metres (as mujoco.Renderer does it, in float64)
        extent = m.stat.extent
        zn, zf = np.float32(m.vis.map.znear * extent), np.float32(m.vis.map.zfar * extent)
        c = np.float32(-0.5) * (-(zf + zn) / (zf - zn)) - np.float32(0.5)
        d = np.float32(-0.5) * (-(np.float32(2) * zf * zn) / (zf - zn))
        z = (d / (zbuf.astype(np.float64) + c)).astype(np.float32)
        return (seg[..., 0], seg[..., 1]), z

    def close(self) -> None:
        if self.gl is not None:
            self.ctx.free()
            self.gl.free()
            self.gl = None


class Closing:
    """Fingers that close on the object until they touch it, as a person's do, and curl clear if they find nothing.

    A person's fingers closing on an object stop where they meet it and press; a position-controlled
    finger whose scripted target happens to stop short hovers millimetres from the surface, and one
    whose proximal phalanx meets the object first never gets its fingertip there. So in the closing
    segment (`Segment.close`) the scripted closing runs only until the finger's distal phalanx touches
    the target: its flexion targets are then set `PRESS` rad past where it touched, so it keeps pressing
    (a finger that loses the contact later closes on again at `RATE`). A finger that has not touched
    when the closing segment ends goes on closing at `RATE` rad/s (all its flexion joints, up to their
    limits) for up to `SEARCH_S`; one that still finds nothing (the index past the edge of a ball, the
    pinky under a teddy's belly) does not take part in the grasp and stays curled in, clear of the
    object (2-4 cm from it) rather than hovering millimetres from it. Which fingers take part is
    therefore decided per grasp by the geometry of the hand and the object. Through the release segment
    (`Segment.soften`) the fingers open from wherever they are to the release posture; after it they
    follow the script.
    """

    PRESS = 0.15
    RATE = 2.0
    SEARCH_S = 0.4
    FLEX = {"thumb": ("thumb_cmc", "thumb_mcp", "thumb_ip"),
            **{f: (f"{f}_mcp", f"{f}_pip", f"{f}_dip") for f in FINGERS[1:]}}

    def __init__(self, model):
        self.adr = {j: int(model.jnt_qposadr[model.joint(f"hh_{j}").id]) for js in self.FLEX.values() for j in js}
        self.hi = {j: float(model.jnt_range[model.joint(f"hh_{j}").id, 1]) for j in self.adr}
        self.state: dict[str, str | None] = {f: None for f in FINGERS}  # None, closing, touch, out
        self.cmd: dict[str, float] = {}
        self.search = {f: 0.0 for f in FINGERS}
        self.last: dict = {}
        self.release_from: dict | None = None

    def targets(self, seg: Segment, t: float, h: dict, touch: np.ndarray, qpos: np.ndarray, dt: float) -> dict:
        """The finger targets to send at time t into `seg`, given the script's `h` and which distal
        phalanges touched the target in the last physics step."""
        h = dict(h)
        if seg.soften and self.release_from is None and any(self.state.values()):
            self.release_from = dict(self.last)
        if self.release_from is not None and not seg.soften:  # opened: the script from here on
            self.last = h
            return h
        if self.release_from is not None:  # opening: from the last command to the script's release posture
            s = float(min_jerk(t / seg.duration)) if seg.duration > 0 else 1.0
            for k, v0 in self.release_from.items():
                if k in h and k in seg.h1:
                    h[k] = v0 + s * (seg.h1[k] - v0)
            self.last = h
            return h
        if not (seg.close or seg.hold):
            self.last = h
            return h
        for i, f in enumerate(FINGERS):
            js = self.FLEX[f]
            st = self.state[f] or "closing"
            if st == "closing":
                if touch[i]:
                    st = "touch"
                    for j in js:
                        self.cmd[j] = min(self.hi[j], float(qpos[self.adr[j]]) + self.PRESS)
                elif not seg.close:  # the scripted closing is over: search on past it
                    self.search[f] += dt
                    for j in js:
                        self.cmd[j] = min(self.hi[j], self.cmd.get(j, h.get(j, 0.0)) + self.RATE * dt)
                    if self.search[f] > self.SEARCH_S:
                        st = "out"
            elif st == "touch" and not touch[i]:
                for j in js:
                    self.cmd[j] = min(self.hi[j], self.cmd[j] + self.RATE * dt)
            self.state[f] = st
            if st != "closing" or not seg.close:
                for j in js:
                    h[j] = self.cmd[j]
        self.last = h
        return h


class Demo:
    """A human-hand scene plus everything needed to run a script and record frames and ground truth."""

    def __init__(self, scene: W.Scene, render: bool = True):
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        self.mj = mujoco
        self.scene = scene
        xml = W.build_xml(scene).replace('timestep="0.002"', f'timestep="{TIMESTEP:.9f}"')
        hold = (f'<weld name="hold" body1="hh_palm" body2="{scene.names[0]}" active="false" '
                f'solref="{HOLD_TIMECONST} 1" solimp="0.9 0.95 0.001 0.5 2"/></equality>')
        xml = xml.replace("</equality>", hold, 1)
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.names = scene.names
        self.target = self.names[0]
        self.bound = HumanHand.bind(m)
        self.act = {m.actuator(i).name[len("act_hh_"):]: i for i in range(m.nu)}
        self.free_adr = m.jnt_qposadr[m.joint("hh_free").id]
        self.geoms = W.object_geoms(m, self.names)
        self.target_geoms = set(self.geoms[0].tolist())
        self.finger_geoms = [set(np.nonzero(m.geom_bodyid == m.body(f"hh_{f}3").id)[0].tolist()) for f in FINGERS]
        self.T = scene.camera.T_cam_from_mj()
        self.hold_eq = m.equality("hold").id
        self._thumb_off_s = 0.0
        self.slipped = False  # the grasp's weld let go because the thumb lost the target
        self.renderer = _StereoRenderer(m, scene.camera.width, scene.camera.height) if render else None
        self.opt = mujoco.MjvOption()
        self.opt.geomgroup[3] = 0  # hide the collision capsules under the skin
        self.opt.sitegroup[:] = 0
        self.seg_opt = self.opt  # the skin itself occludes in the segmentation pass

    def set_hand(self, p, q, h, teleport: bool = False):
        d = self.data
        d.mocap_pos[0] = p
        d.mocap_quat[0] = q
        if teleport:
            d.qpos[self.free_adr:self.free_adr + 3] = p
            d.qpos[self.free_adr + 3:self.free_adr + 7] = q
            d.qvel[:] = 0
        for k, v in h.items():
            if k in self.act:
                d.ctrl[self.act[k]] = v

    def grip(self, on: bool, dt: float = 0.0, opening: bool = False) -> bool:
        """Hold the target in the hand. Skin friction and compliance, which rigid capsules lack, are stood
        in for by a weld between palm and target, switched on only while the closed hand holds the target
        in an opposed grasp (the thumb and at least one finger touch it), and off when the hand opens. A
        weld whose thumb has not touched the target for `THUMB_GRACE_S` (`dt` seconds pass per call)
        lets go: a grasp that slipped drops the object, as it would from a person's hand. While the hand
        is `opening` (letting go) the weld loosens instead (see `Demo.run`)."""
        m, d = self.model, self.data
        eq = self.hold_eq
        if not on:
            d.eq_active[eq] = 0
            self._thumb_off_s = 0.0
            return False
        c = self.contacts()
        if d.eq_active[eq]:
            self._thumb_off_s = 0.0 if c[0] or opening else self._thumb_off_s + dt
            if self._thumb_off_s <= THUMB_GRACE_S:
                return True
            d.eq_active[eq] = 0
            self.slipped = True
            return False
        if self.slipped or not (c[0] and c[1:].any()):
            return False
        self._thumb_off_s = 0.0
        b1, b2 = m.body("hh_palm").id, m.body(self.target).id
        R1 = d.xmat[b1].reshape(3, 3)
        rel = R1.T @ (d.xpos[b2] - d.xpos[b1])
        q1inv = np.zeros(4)
        self.mj.mju_negQuat(q1inv, d.xquat[b1])
        qrel = np.zeros(4)
        self.mj.mju_mulQuat(qrel, q1inv, d.xquat[b2])
        m.eq_data[eq, 3:6] = rel
        m.eq_data[eq, 6:10] = qrel
        d.eq_active[eq] = 1
        return True

    def contacts(self) -> np.ndarray:
        out = np.zeros(5, np.uint8)
        for other in W.touching_geoms(self.data, self.target_geoms):
            for f, gs in enumerate(self.finger_geoms):
                if other in gs:
                    out[f] = 1
        return out

    def object_poses(self) -> tuple[np.ndarray, np.ndarray]:
        m, d = self.model, self.data
        poses, cents = [], []
        for n in self.names:
            b = m.body(n).id
            T = np.eye(4)
            T[:3, :3] = d.xmat[b].reshape(3, 3)
            T[:3, 3] = d.xpos[b]
            poses.append(self.T @ T)
            cents.append(W.object_position(m, d, n))
        return np.stack(poses), W.to_cam(self.T, np.stack(cents))

    def render(self, videos: bool = True):
        """Left and right RGB (None without `videos`), the left view's per-object masks and depth (uint16 mm,
        0 = nothing)."""
        r = self.renderer
        left = r.rgb(self.data, "ego_left", self.opt) if videos else None
        right = r.rgb(self.data, "ego_right", self.opt) if videos else None
        (ids, types), z = r.segmentation_and_depth(self.data, "ego_left", self.seg_opt)
        is_geom = types == int(self.mj.mjtObj.mjOBJ_GEOM)
        masks = np.stack([(is_geom & np.isin(ids, g)).astype(np.uint8) for g in self.geoms])
        far = z >= 0.99 * self.model.vis.map.zfar * self.model.stat.extent
        depth = np.where(far, 0, np.clip(np.round(z * 1000.0), 0, 65535)).astype(np.uint16)
        return left, right, masks, depth

    def run(self, segs: list[Segment], record: bool = True, on_frame: Callable | None = None,
            videos: bool = True) -> dict:
        mj, m, d = self.mj, self.model, self.data
        p, q, h = segs[0].at(0.0)
        self.set_hand(p, q, h, teleport=True)
        mj.mj_forward(m, d)
        for _ in range(60):  # settle the objects and the fingers
            mj.mj_step(m, d)
        rec = {k: [] for k in ("joints", "contacts", "poses", "cents", "left", "right", "masks", "depth", "t")}
        t_total = sum(s.duration for s in segs)
        n_frames = int(np.ceil(t_total * FPS))
        bounds = np.cumsum([0.0] + [s.duration for s in segs])
        closing = Closing(m)
        now = np.zeros(5, np.uint8)
        for f in range(n_frames):
            touched = np.zeros(5, np.uint8)  # a finger touches in this frame if it does in any of its physics steps
            for k in range(STEPS_PER_FRAME):
                t = (f * STEPS_PER_FRAME + k + 1) * TIMESTEP
                i = min(int(np.searchsorted(bounds, t, side="right")) - 1, len(segs) - 1)
                p, q, h = segs[i].at(t - bounds[i])
                h = closing.targets(segs[i], t - bounds[i], h, now, d.qpos, TIMESTEP)
                self.set_hand(p, q, h)
                if k == 0:
                    self.grip(segs[i].hold, STEPS_PER_FRAME * TIMESTEP, opening=segs[i].soften)
                    s_rel = (t - bounds[i]) / max(segs[i].duration, 1e-9) if segs[i].soften else 0.0
                    m.eq_solref[self.hold_eq, 0] = HOLD_TIMECONST + s_rel * (0.5 - HOLD_TIMECONST)
                mj.mj_step(m, d)
                now = self.contacts()
                touched |= now
            rec["t"].append(f / FPS)
            rec["joints"].append(W.to_cam(self.T, HumanHand.keypoints21(m, d, self.bound)))
            rec["contacts"].append(touched)
            P, C = self.object_poses()
            rec["poses"].append(P)
            rec["cents"].append(C)
            if record and self.renderer is not None:
                left, right, masks, depth = self.render(videos)
                if videos:
                    rec["left"].append(left)
                    rec["right"].append(right)
                rec["masks"].append(masks)
                rec["depth"].append(depth)
            if on_frame:
                on_frame(f, n_frames)
        return rec

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


# ---------------------------------------------------------------------------------------------------
# Episodes
# ---------------------------------------------------------------------------------------------------


def _sloppy_box(mask: np.ndarray, rng) -> tuple[float, float, float, float] | None:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    h, w = mask.shape
    m = rng.uniform(2, 8, 4)
    return (float(max(0, xs.min() - m[0])), float(max(0, ys.min() - m[1])),
            float(min(w - 1, xs.max() + m[2])), float(min(h - 1, ys.max() + m[3])))


@dataclass
class EpisodePlan:
    name: str
    kind: str  # pick-place | reach | grasp | push | place
    placements: tuple
    appearance: W.Appearance
    instruction: str
    cell: int | None
    place_xy: tuple | None = None


def plan_episode(i: int, task: str, objects: list[str], seed: int, diverse: bool) -> EpisodePlan:
    from dppipe.sim.tasks import resolve

    rng = np.random.default_rng([seed, i])
    if not diverse:
        category = objects[i % len(objects)]
        spec = resolve(task, category)
        cell = (i // len(objects)) % len(W.CELLS)
        placements = spec.sample(rng, cell)
        name = f"{spec.name.replace('/', '_')}_{i:04d}"
        return EpisodePlan(name, "pick-place", tuple(placements), W.Appearance.random(rng),
                           spec.instruction(placements[0].spec.name), cell)
    kind = str(rng.choice(["reach", "grasp", "push", "place", "pick-place"]))
    category = str(rng.choice(objects))
    target = W.novel_variant(category, rng)
    colour = _colour_word(target.rgba)
    cell = int(rng.integers(0, len(W.CELLS)))
    placements = [W.place_in_cell(target, cell, rng)]
    n_more = int(rng.integers(0, 3))
    others = [c for c in range(len(W.CELLS)) if c != cell]
    rng.shuffle(others)
    for k in range(n_more):
        cat = str(rng.choice([c for c in W.CATEGORIES if c != category]))
        placements.append(W.place_in_cell(W.novel_variant(cat, rng, name=f"{cat}{k + 1}"), others[k], rng, jitter=0.01))
    label = f"the {colour} {category}"
    place_xy = None
    if kind == "reach":
        text = f"reach for {label}"
    elif kind == "grasp":
        text = f"pick up {label} and put it back down"
    elif kind == "push":
        text = f"push {label} across the table"
    elif kind == "place":
        place_xy = (float(rng.uniform(-0.08, 0.12)), float(rng.uniform(0.18, 0.24)))
        text = f"move {label} to the back of the table"
    else:
        text = f"put {label} in the {W.CONTAINER_NAME}"
    return EpisodePlan(f"diverse_{kind}_{category}_{i:05d}", kind, tuple(placements), W.Appearance.random(rng), text,
                       cell, place_xy)


def _colour_word(rgba) -> str:
    names = {"red": (0.85, 0.2, 0.2), "green": (0.2, 0.7, 0.3), "blue": (0.2, 0.35, 0.85), "yellow": (0.9, 0.85, 0.2),
             "orange": (0.9, 0.55, 0.2), "purple": (0.6, 0.3, 0.75), "white": (0.92, 0.92, 0.92), "grey": (0.5, 0.5, 0.5),
             "brown": (0.5, 0.33, 0.2), "pink": (0.95, 0.6, 0.7), "black": (0.15, 0.15, 0.15), "cyan": (0.3, 0.8, 0.85)}
    c = np.asarray(rgba[:3])
    return min(names, key=lambda k: np.linalg.norm(np.asarray(names[k]) - c))


def run_plan(plan: EpisodePlan, resolution=(640, 360), render: bool = True, seed: int = 0,
             on_frame: Callable | None = None, attempt: int = 0, videos: bool = True):
    """Run one planned episode; returns (demo, recording, success). `attempt` > 0 draws the script afresh
    (the same scene: objects, placements, appearance). `videos` False renders only the ground truth's masks
    and depth, not the two RGB views (a third of the rendering)."""
    camera = W.Camera(width=resolution[0], height=resolution[1])
    scene = W.Scene(plan.placements, agent="human", appearance=plan.appearance, camera=camera, human=HumanHand())
    demo = Demo(scene, render=render)
    import zlib

    rng = np.random.default_rng([seed, zlib.crc32(plan.name.encode())] + ([attempt] if attempt else []))
    m, d = demo.model, demo.data
    import mujoco

    mujoco.mj_forward(m, d)
    spec = plan.placements[0].spec
    cat, scale = spec.category, spec.scale
    if plan.kind == "reach":
        segs, _ = reach_script(m, d, demo.target, cat, scale, rng)
    elif plan.kind == "push":
        segs, _ = push_script(m, d, demo.target, cat, scale, rng)
    elif plan.kind == "grasp":
        segs, _ = pick_place_script(m, d, demo.target, cat, scale, rng, lift_only=True)
    else:
        segs, _ = pick_place_script(m, d, demo.target, cat, scale, rng, place_xy=plan.place_xy)
    start = W.object_position(m, d, demo.target)
    rec = demo.run(segs, record=render, on_frame=on_frame, videos=videos)
    for _ in range(int(1.5 / TIMESTEP)):  # success is judged at rest: let it settle (not recorded)
        if W.object_speed(m, d, demo.target) < 0.02:
            break
        mujoco.mj_step(m, d)
    end = W.object_position(m, d, demo.target)
    if plan.kind in ("pick-place",):
        ok = W.in_container(m, d, demo.target)
    elif plan.kind == "place":
        ok = bool(np.linalg.norm(end[:2] - np.asarray(plan.place_xy)) < 0.05 and W.object_speed(m, d, demo.target) < 0.05)
    elif plan.kind == "push":
        ok = bool(np.linalg.norm(end[:2] - start[:2]) > 0.03)
    elif plan.kind == "grasp":
        ok = bool(np.linalg.norm(end[:2] - start[:2]) < 0.05)
    else:
        ok = True
    return demo, rec, bool(ok)


def write_episode(out_dir: Path, plan: EpisodePlan, demo: Demo, rec: dict, success: bool, seed: int,
                  attempt: int = 0, layout: str = "stereo_pair", videos: bool = True) -> Path:
    """The episode's folder: its videos and sidecar (with `videos`) and `ground_truth.zarr` (always)."""
    ep = Path(out_dir) / plan.name
    if ep.exists():
        shutil.rmtree(ep)
    ep.mkdir(parents=True)
    if videos:
        _write_videos(ep, plan, demo, rec, success, seed, attempt, layout)
    _write_ground_truth(ep, plan, demo, rec, success, attempt, videos)
    return ep


def _write_videos(ep: Path, plan: EpisodePlan, demo: Demo, rec: dict, success: bool, seed: int, attempt: int,
                  layout: str) -> None:
    from dppipe.io.sidecar import Prompt, Sidecar
    from dppipe.io.write import write_mp4, write_sidecar

    if layout == "mono":
        write_mp4(ep / "video.mp4", rec["left"], FPS)
    else:
        write_mp4(ep / "left.mp4", rec["left"], FPS)
        write_mp4(ep / "right.mp4", rec["right"], FPS)
    rng = np.random.default_rng([seed, 104729])
    prompts = []
    for k, n in enumerate(demo.names):
        box = _sloppy_box(rec["masks"][0][k], rng)
        if box is not None and box[2] > box[0] and box[3] > box[1]:
            prompts.append(Prompt(name=n, box=box, frame=0))
    cam = demo.scene.camera
    fields = cam.sidecar_fields()
    if layout == "mono":
        fields.pop("stereo")
    files = {"video": "video.mp4"} if layout == "mono" else {"left": "left.mp4", "right": "right.mp4"}
    sc = Sidecar(layout=layout, files=files, instruction=plan.instruction,
                 objects=[*demo.names, W.CONTAINER_NAME] if plan.kind == "pick-place" else list(demo.names),
                 prompts=prompts, meta={"source": "dppipe.sim.synth", "task": plan.kind, "seed": seed,
                                        "success": success, "attempt": attempt}, **fields)
    write_sidecar(ep / "episode.json", sc)


def _write_ground_truth(ep: Path, plan: EpisodePlan, demo: Demo, rec: dict, success: bool, attempt: int,
                        videos: bool) -> None:
    import zarr

    cam = demo.scene.camera
    joints = np.asarray(rec["joints"], np.float32)
    g = zarr.open_group(str(ep / "ground_truth.zarr"), mode="w")
    comp = zarr.codecs.ZstdCodec(level=3)
    T = len(joints)
    H, Wd = cam.height, cam.width
    arrays = {
        "joints": joints,
        "keypoints": joints[:, [0, 4, 8, 12, 16, 20]],
        "contacts": np.asarray(rec["contacts"], np.uint8),
        "object_poses": np.asarray(rec["poses"], np.float32),
        "object_positions": np.asarray(rec["cents"], np.float32),
        "masks": np.asarray(rec["masks"], np.uint8),
        "depth_mm": np.asarray(rec["depth"], np.uint16),
        "timestamps": np.asarray(rec["t"], np.float64),
        "shape": bone_lengths(joints[0]),
    }
    for k, a in arrays.items():
        chunks = (min(T, 30),) + a.shape[1:] if a.ndim > 1 and k in ("masks", "depth_mm") else a.shape
        g.create_array(k, data=a, chunks=chunks, compressors=comp)
    g.attrs.update({"names": demo.names, "target": demo.target, "instruction": plan.instruction, "task": plan.kind,
                    "cell": plan.cell, "success": success, "attempt": attempt, "fps": FPS, "image_size": [Wd, H],
                    "frame": "left camera (OpenCV), = world", "depth_scale_m": 0.001, "videos": videos})


def synthesize(out_dir, task: str = "pick-place", objects=("bottle", "box", "ball", "towel", "teddy"), episodes: int = 1,
               seed: int = 0, diverse: bool = False, resolution: tuple[int, int] = (640, 360),
               progress: Callable[[int, int, str], None] | None = None, attempts: int = 4,
               layout: str = "stereo_pair", videos: bool = True, workers: int = 1) -> list[Path]:
    """Write `episodes` demonstrations into `out_dir`; returns their folders. See the module docstring.
    A pick (pick-place, grasp, place) that fails is run again with a fresh draw of its script, up to
    `attempts` runs in all; the last one is written whatever its outcome. `videos` False writes the ground
    truth alone (`ground_truth.zarr`, no videos and no sidecar: nothing for extraction to read), for the
    routes that train on it; its arrays are those of the same episode filmed, in about half the time.
    `workers` > 1 synthesizes that many episodes at once in separate processes; an episode depends only on
    the seed and its index, so the folders are the same as one process writes."""
    from dppipe.errors import ConfigError

    objects = list(objects)
    bad = [o for o in objects if o not in W.CATEGORIES]
    if bad:
        raise ConfigError(f"unknown objects {bad}; known: {', '.join(W.CATEGORIES)}")
    if not objects:
        raise ConfigError("synthesize needs at least one object")
    if attempts < 1:
        raise ConfigError(f"synthesize: attempts must be >= 1, got {attempts}")
    if workers < 1:
        raise ConfigError(f"synthesize: workers must be >= 1, got {workers}")
    if layout not in ("stereo_pair", "mono"):
        raise ConfigError(f"synthesize: layout must be 'stereo_pair' or 'mono', got '{layout}'")
    w, h = resolution
    if w % 2 or h % 2 or w < 16 or h < 16:
        raise ConfigError(f"resolution must be even and at least 16x16, got {w}x{h}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    job = dict(out_dir=out_dir, task=task, objects=objects, seed=seed, diverse=diverse, resolution=tuple(resolution),
               attempts=attempts, layout=layout, videos=videos)
    done: list[Path | None] = [None] * episodes
    if workers == 1 or episodes == 1:
        for i in range(episodes):
            done[i] = _synthesize_one(i, **job)
            if progress:
                progress(i + 1, episodes, done[i].name)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn, not fork: each worker makes its own MuJoCo model and GL context
        with ProcessPoolExecutor(max_workers=min(workers, episodes),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            futs = {pool.submit(_synthesize_one, i, **job): i for i in range(episodes)}
            for k, f in enumerate(as_completed(futs)):
                done[futs[f]] = f.result()
                if progress:
                    progress(k + 1, episodes, done[futs[f]].name)
    (out_dir / "synth.json").write_text(json.dumps({"task": task, "objects": objects, "episodes": episodes,
                                                    "seed": seed, "diverse": diverse,
                                                    "resolution": list(resolution), "videos": videos},
                                                   indent=1) + "\n")
    return done


def _synthesize_one(i: int, out_dir: Path, task: str, objects: list[str], seed: int, diverse: bool, resolution,
                    attempts: int, layout: str, videos: bool) -> Path:
    """Episode `i` of a synthesis run, its picks drawn again up to `attempts` times; its folder."""
    plan = plan_episode(i, task, objects, seed, diverse)
    tries = attempts if plan.kind in ("pick-place", "grasp", "place") else 1
    for attempt in range(tries):
        demo, rec, ok = run_plan(plan, resolution, render=True, seed=seed, attempt=attempt, videos=videos)
        if ok or attempt == tries - 1:
            break
        demo.close()
    try:
        return write_episode(out_dir, plan, demo, rec, ok, seed, attempt, layout, videos)
    finally:
        demo.close()
