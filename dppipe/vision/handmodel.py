"""The fixed-shape hand model and its fit to 2D landmarks.

A per-frame tracker re-estimates the hand's size in every frame, and because image size and depth trade
off, the hand's depth jitters with it (the paper measured over 10% scale change within one video). Here
the hand has ONE shape per sequence and only its pose moves, MANO-style:

- shape (per sequence): 20 bone lengths, the median of per-frame metric estimates (triangulated with
  stereo, lifted with sensor depth, or MediaPipe's metric world landmarks on mono video, whose scale is
  the network's prior hand size), plus the palm layout (directions of the five wrist-to-knuckle bones
  in the palm frame, medians as well);
- pose (per frame): the wrist transform (rotation as an axis-angle vector, translation = the wrist in
  the camera frame) and 22 joint angles (per long finger: knuckle flexion and abduction, two hinge
  flexions; thumb: three at the base, two at the MCP, one hinge).

`fit_sequence` finds all frames' poses at once (Levenberg-Marquardt; the smoothness term couples only
neighbouring frames, so each step is one banded linear solve) minimising: the reprojection error of
the 21 joints in every view that saw the hand (robust Cauchy loss), the depth of the joints against a
metric 3D estimate where one exists (triangulation, sensor depth), the bone directions against the
detector's 3D landmarks, a temporal-smoothness term on joint accelerations within runs of consecutive
detected frames, and soft joint-angle limits. A frame with no detection stays invalid (NaN); frames
are only filled in by interpolation when asked for, and then flagged. Refined fingertip landmarks are
compared with where each view sees the model's rounded fingertip end (`FitWeights.tip_radius_m`), and
the thumb's guessable landmarks can weigh less than the rest (`FitWeights.thumb`). Where the camera sees the
back of the hand, the palm hides a thumb that hangs under it and the detector draws a guess along the palm's
edge: there the thumb's angles can be pulled towards an anatomical relaxed pose (`FitWeights.thumb_rest`,
`THUMB_REST_POSE`, `thumb_hidden`).

Frames: the model works in the reference (left) camera frame, OpenCV axes, metres. The hand-local frame
has x distal (wrist to middle knuckle), y radial (towards the thumb) and z dorsal (out of the back of
the hand) for a right hand; a left hand is the right-hand model composed with a mirror of local y.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import Callable, Literal, Protocol

import numpy as np

# --- the skeleton ------------------------------------------------------------------------------------

PARENTS = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19)
"""Parent of each of the 21 MediaPipe/OpenPose joints (0 wrist, 1-4 thumb, ..., 17-20 pinky)."""
BONES = tuple((PARENTS[j], j) for j in range(1, 21))
"""Bone b runs from joint PARENTS[b+1] to joint b+1."""
KP6 = (0, 4, 8, 12, 16, 20)
"""The six keypoints: wrist and the five fingertips."""
PALM = (1, 5, 9, 13, 17)
"""Joints fixed in the palm frame (thumb base and the four knuckles)."""
THUMB_DISTAL = (2, 3, 4)
"""The thumb's MCP, IP and tip."""
FINGER_BASES = (5, 9, 13, 17)
N_ANGLES = 22
MIRROR = np.diag([1.0, -1.0, 1.0])
"""Local mirror turning the right-hand model into a left hand."""

# A typical adult right hand (metres), used when nothing else is known and to initialise.
DEFAULT_BONE_LENGTHS = np.array(
    [0.035, 0.040, 0.032, 0.028,  # thumb: wrist-CMC, metacarpal, proximal, distal
     0.090, 0.042, 0.025, 0.022,  # index: metacarpal, proximal, middle, distal
     0.088, 0.047, 0.029, 0.024,  # middle
     0.082, 0.044, 0.028, 0.023,  # ring
     0.077, 0.034, 0.020, 0.020],  # pinky
    dtype=np.float64,
)  # fmt: skip


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _palm_dir(deg_radial: float, deg_dorsal: float) -> np.ndarray:
    a, b = math.radians(deg_radial), math.radians(deg_dorsal)
    return np.array([math.cos(a) * math.cos(b), math.sin(a) * math.cos(b), math.sin(b)])


DEFAULT_PALM_DIRS = np.stack(
    [_palm_dir(40, -15), _palm_dir(12, 0), _palm_dir(0, 0), _palm_dir(-11, 0), _palm_dir(-24, -3)]
)
"""Directions (hand-local) of wrist->[thumb CMC, index, middle, ring, pinky knuckle]."""

ANGLE_NAMES = (
    "thumb_cmc_abd", "thumb_cmc_flex", "thumb_cmc_twist", "thumb_mcp_abd", "thumb_mcp_flex", "thumb_ip_flex",
    *(f"{f}_{j}" for f in ("index", "middle", "ring", "pinky") for j in ("mcp_abd", "mcp_flex", "pip_flex", "dip_flex")),
)  # fmt: skip
_LO = np.array([-0.8, -0.8, -1.0, -0.5, -0.5, -0.5] + [-0.5, -0.5, -0.2, -0.3] * 4)
_HI = np.array([0.8, 1.2, 1.0, 0.5, 1.4, 1.6] + [0.5, 1.8, 2.1, 1.6] * 4)

THUMB_REST_POSE = np.array([0.0, math.radians(20), math.radians(-40), 0.0, math.radians(20), math.radians(20)])
"""The thumb's six angles (ANGLE_NAMES[:6]) in a relaxed hand, from anatomy, not fitted to any data set:
- palmar abduction about 40 degrees out of the palm plane, as in the resting / functional position of
  clinical hand splinting (the model's metacarpal rest direction is 20 degrees palmar already: the CMC
  flexes 20 more);
- the plane the thumb flexes in turned towards the fingers (opposition): in the resting hand, which takes
  the shape of palmar prehension, that plane is inclined 45-60 degrees to the palm (Taylor & Schwarz 1955,
  "The anatomy and mechanics of the human hand", Artificial Limbs 2(2)); the model's thumb flexes in a
  plane square to the palm at zero twist, and a twist of -40 degrees about the metacarpal inclines it by
  about 52 degrees (cos 52 = 0.94 sin 40, the metacarpal being 20 degrees out of the palm plane);
- MCP and IP each flexed about 20 degrees (slightly flexed in the resting and functional positions).
The thumb then lies under the palm, its tip palmar of the index finger, as a hand reaching for an object
holds it."""
THUMB_REST_SIGMA = math.radians(15)
"""How far (radians) a relaxed thumb's angles spread about `THUMB_REST_POSE` (one sigma of the prior)."""


KP6_NAMES = ("wrist", "thumb", "index", "middle", "ring", "pinky")

GRASP_WINDOW = (-10, 15)
"""Frames around a grasp's onset (its first contact frame) where the hand decides what the robot does."""


def grasp_window(contacts: np.ndarray, window: tuple[int, int] = GRASP_WINDOW) -> np.ndarray:
    """(T,) bool: the frames from `window[0]` before to `window[1]` after each grasp onset, an onset being a
    frame with a contact (any finger of `contacts` (T, 5)) after one without."""
    c = np.asarray(contacts).reshape(len(contacts), -1).any(axis=1)
    out = np.zeros(len(c), bool)
    for t in np.nonzero(c & ~np.r_[False, c[:-1]])[0]:
        out[max(0, t + window[0]) : t + window[1] + 1] = True
    return out


def kp6_errors_mm(pred: np.ndarray, truth: np.ndarray, valid: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
    """(N, 6) errors (mm) of six keypoints (T, 6, 3, metres; `KP6_NAMES` order) over the N frames that are
    `valid` and in `frames` (T,) bool (all frames if None). The bench and the tests pool these across
    episodes and take medians."""
    m = np.asarray(valid, bool) & (np.ones(len(valid), bool) if frames is None else np.asarray(frames, bool))
    return 1000.0 * np.linalg.norm(np.asarray(pred, np.float64)[m] - np.asarray(truth, np.float64)[m], axis=-1)


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """(..., 21, 3) -> (..., 20) bone lengths; NaN where a joint is NaN."""
    p = np.array([a for a, _ in BONES])
    c = np.array([b for _, b in BONES])
    return np.linalg.norm(joints[..., c, :] - joints[..., p, :], axis=-1)


def palm_frame(joints: np.ndarray, side: Literal["right", "left"] = "right") -> np.ndarray:
    """(..., 21, 3) -> (..., 3, 3) rotation whose columns are the hand-local axes in the joints' frame.

    x: wrist -> middle knuckle; y: radial (pinky knuckle -> index knuckle, made orthogonal); z = x × y,
    dorsal for a right hand. For a left hand the returned matrix maps mirrored local coordinates, so
    `joints = R @ (MIRROR @ local)` holds with a proper rotation R.
    """
    x = _unit(joints[..., 9, :] - joints[..., 0, :])
    r = joints[..., 5, :] - joints[..., 17, :]
    if side == "left":
        r = -r  # so that x, y, z stays right-handed; the mirror takes care of the rest
    z = _unit(np.cross(x, r))
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def chirality_score(joints: np.ndarray) -> np.ndarray:
    """(..., 21, 3) metric joints -> (...) score, > 0 for a right hand, < 0 for a left one.

    Fingers only flex towards the palm. n = (index knuckle - pinky knuckle) × (middle knuckle - wrist)
    is the palmar normal of a right hand and the dorsal normal of a left one, so the fingers' and the
    thumb tip's displacement from their knuckles along n is positive for a right hand that curls at all.
    The score is that displacement summed over the five digits, divided by the palm length (a flat hand
    scores about 0 and decides nothing).
    """
    n = _unit(np.cross(joints[..., 5, :] - joints[..., 17, :], joints[..., 9, :] - joints[..., 0, :]))
    palm = np.linalg.norm(joints[..., 9, :] - joints[..., 0, :], axis=-1)
    s = 0.0
    for base, tip in ((2, 4), (5, 8), (9, 12), (13, 16), (17, 20)):
        mid = (joints[..., tip, :] + joints[..., tip - 1, :]) / 2
        s = s + np.sum((mid - joints[..., base, :]) * n, axis=-1)
    return s / np.maximum(palm, 1e-9)


def decide_handedness(joints: np.ndarray, min_margin: float = 0.05) -> tuple[str | None, dict]:
    """Sequence handedness from the per-frame chirality scores of metric joints (T, 21, 3).

    Returns ("right" | "left" | None, info). None when the frames' median score is within `min_margin`
    of zero (the hand never curls enough to tell); the caller then falls back to another cue and says so.
    """
    s = chirality_score(joints)
    s = s[np.isfinite(s)]
    info = {"frames": int(s.size)}
    if s.size == 0:
        return None, info
    med = float(np.median(s))
    info.update(median_score=round(med, 4), agree=round(float(np.mean(np.sign(s) == np.sign(med))), 4))
    if abs(med) < min_margin:
        return None, info
    return ("right" if med > 0 else "left"), info


# --- the shape -----------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SkeletonShape:
    """One hand's shape: bone lengths (20,) metres and palm layout (5, 3) unit vectors, hand-local."""

    bone_lengths: np.ndarray
    palm_dirs: np.ndarray = dataclasses.field(default_factory=lambda: DEFAULT_PALM_DIRS.copy())
    scale_source: str = "default"
    """Where the metric scale came from: triangulated | depth | prior | default | given."""


def local_coords(joints: np.ndarray, side: str = "right") -> np.ndarray:
    """(T, 21, 3) joints -> hand-local right-hand coordinates (T, 21, 3), wrist at the origin."""
    R = palm_frame(joints, side)  # (T, 3, 3)
    rel = joints - joints[..., :1, :]
    loc = np.einsum("...ji,...kj->...ki", R, rel)  # R^T @ rel per joint
    if side == "left":
        loc = loc @ MIRROR
    return loc


THUMB_METACARPAL_PER_MIDDLE_PROXIMAL = 0.251 / 0.277
"""Thumb metacarpal over middle proximal phalanx length: 0.251 and 0.277 of hand length (Buchholz,
Armstrong & Goldstein 1992, segment-length coefficients of the adult hand)."""


def estimate_shape(joints: np.ndarray, side: str = "right", scale_source: str = "given",
                   thumb_prior: bool = True) -> SkeletonShape:  # fmt: skip
    """The sequence shape from per-frame metric joint estimates (T, 21, 3); NaN frames are ignored.

    Bone lengths and palm directions are per-frame medians (robust against frames where the detector
    was wrong); the palm directions are taken in each frame's own palm frame.

    `thumb_prior`: the thumb metacarpal (bone 1, CMC -> MCP) is at least the anatomical proportion of the
    middle proximal phalanx (`THUMB_METACARPAL_PER_MIDDLE_PROXIMAL`). MediaPipe's thumb-base landmark
    sits distal of the CMC joint (its metacarpal is 0.65-0.7 of the middle proximal phalanx triangulated
    on synthesized stereo demos, 0.87 in its own 3D on the real hand video, against 0.91 anatomically), and
    the thumb is the digit most often hidden; the middle finger's proximal phalanx is seen well. A longer
    metacarpal is only a lower bound: a measured longer one is kept.
    """
    ok = np.isfinite(joints).all(axis=(-1, -2))
    if not ok.any():
        raise ValueError("no frame with a complete 3D hand to estimate the shape from")
    J = joints[ok]
    lengths = np.median(bone_lengths(J), axis=0)
    if thumb_prior:
        lengths[1] = max(lengths[1], THUMB_METACARPAL_PER_MIDDLE_PROXIMAL * lengths[9])
    loc = local_coords(J, side)
    dirs = _unit(np.median(_unit(loc[:, list(PALM), :]), axis=0))
    return SkeletonShape(lengths.astype(np.float64), dirs, scale_source)


# --- forward kinematics (torch) -------------------------------------------------------------------------


def _rot_axis(angle, axis: int):
    """(T,) angles -> (T, 3, 3) rotation about local axis 0/1/2."""
    import torch

    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = [o, z, z, z, c, -s, z, s, c]
    elif axis == 1:
        rows = [c, z, s, z, o, z, -s, z, c]
    else:
        rows = [c, -s, z, s, c, z, z, z, o]
    return torch.stack(rows, dim=-1).reshape(*angle.shape, 3, 3)


def axis_angle_to_matrix(v):
    """(..., 3) axis-angle -> (..., 3, 3), smooth through zero."""
    import torch

    theta2 = (v * v).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2 + 1e-12)
    k = v / theta
    K = torch.zeros(*v.shape[:-1], 3, 3, dtype=v.dtype)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 0] = -k[..., 2], k[..., 1], k[..., 2]
    K[..., 1, 2], K[..., 2, 0], K[..., 2, 1] = -k[..., 0], -k[..., 1], k[..., 0]
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=v.dtype).expand_as(K)
    return eye + s * K + (1 - c) * (K @ K)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def _finger_rest_frame(d: np.ndarray) -> np.ndarray:
    """Columns: bone direction, radial lateral axis, dorsal axis (hand-local)."""
    z = np.array([0.0, 0.0, 1.0])
    e2 = _unit(np.cross(z, d))
    e3 = np.cross(d, e2)
    return np.stack([d, e2, e3], axis=-1)


def _thumb_rest_frame(cmc_dir: np.ndarray) -> np.ndarray:
    """The thumb metacarpal at rest points distal-radial-palmar from its base; columns as above."""
    d = _unit(np.array([0.75, 0.55, -0.35]))
    e3 = _unit(np.array([0.0, 0.0, 1.0]) - d * d[2])  # dorsal, made orthogonal to d
    e2 = np.cross(e3, d)
    return np.stack([d, e2, e3], axis=-1)


def _abduction_flexion(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles (abduction about the dorsal axis, then flexion about the turned lateral axis) that point a
    bone along `d` (N, 3), given in its rest frame: d = (cos f cos a, cos f sin a, -sin f).

    Two angle pairs do that, (a, f) and (a + pi, pi - f); the abduction is taken within +-90 degrees,
    so a finger flexed past 90 degrees at its knuckle (a fist) starts flexed past 90 degrees, not
    abducted by 180 degrees and flexed less than 90 (a start the fit does not recover from)."""
    a = np.arctan2(d[:, 1], d[:, 0])
    a = np.where(np.abs(a) > np.pi / 2, a - np.pi * np.sign(a), a)
    f = np.arctan2(-d[:, 2], d[:, 0] * np.cos(a) + d[:, 1] * np.sin(a))
    return a, f


class SkeletonModel:
    """The fixed-shape kinematic skeleton: pose (T, 22) angles -> hand-local joints (T, 21, 3)."""

    name = "skeleton"
    n_pose = N_ANGLES

    def __init__(self, shape: SkeletonShape):
        self.shape = shape
        self.lengths = np.asarray(shape.bone_lengths, dtype=np.float64)
        self.palm_dirs = _unit(np.asarray(shape.palm_dirs, dtype=np.float64))
        self.rest_frames = [_finger_rest_frame(self.palm_dirs[i]) for i in range(1, 5)]
        self.thumb_frame = _thumb_rest_frame(self.palm_dirs[0])

    def bone_lengths(self) -> np.ndarray:
        return self.lengths.copy()

    def local_joints(self, pose):
        """(T, 22) torch -> (T, 21, 3) torch, hand-local right-hand coordinates."""
        import torch

        T = pose.shape[0]
        dt = pose.dtype
        L = torch.as_tensor(self.lengths, dtype=dt)
        J = [None] * 21
        J[0] = torch.zeros(T, 3, dtype=dt)
        for i, j in enumerate(PALM):
            J[j] = (L[j - 1] * torch.as_tensor(self.palm_dirs[i], dtype=dt)).expand(T, 3)
        # thumb: 1 -> 2 -> 3 -> 4
        F = torch.as_tensor(self.thumb_frame, dtype=dt).expand(T, 3, 3)
        F = F @ _rot_axis(pose[:, 0], 2) @ _rot_axis(pose[:, 1], 1) @ _rot_axis(pose[:, 2], 0)
        J[2] = J[1] + L[1] * F[..., 0]
        F = F @ _rot_axis(pose[:, 3], 2) @ _rot_axis(pose[:, 4], 1)
        J[3] = J[2] + L[2] * F[..., 0]
        F = F @ _rot_axis(pose[:, 5], 1)
        J[4] = J[3] + L[3] * F[..., 0]
        for f, base in enumerate(FINGER_BASES):
            a = 6 + 4 * f
            F = torch.as_tensor(self.rest_frames[f], dtype=dt).expand(T, 3, 3)
            F = F @ _rot_axis(pose[:, a], 2) @ _rot_axis(pose[:, a + 1], 1)
            J[base + 1] = J[base] + L[base] * F[..., 0]
            F = F @ _rot_axis(pose[:, a + 2], 1)
            J[base + 2] = J[base + 1] + L[base + 1] * F[..., 0]
            F = F @ _rot_axis(pose[:, a + 3], 1)
            J[base + 3] = J[base + 2] + L[base + 2] * F[..., 0]
        return torch.stack(J, dim=1)

    def pose_prior(self, pose):
        """Residuals for soft joint limits and a weak pull of abduction/twist towards zero."""
        import torch

        lo = torch.as_tensor(_LO, dtype=pose.dtype)
        hi = torch.as_tensor(_HI, dtype=pose.dtype)
        lim = torch.relu(pose - hi) + torch.relu(lo - pose)
        side = pose[:, [0, 2, 3, 6, 10, 14, 18]] * 0.1
        return torch.cat([lim * 10.0, side], dim=1)

    def init_pose(self, local: np.ndarray) -> np.ndarray:
        """Approximate angles (T, 22) from hand-local joints (T, 21, 3), NaN rows -> zeros."""
        T = local.shape[0]
        pose = np.zeros((T, N_ANGLES))
        for f, base in enumerate(FINGER_BASES):
            F0 = self.rest_frames[f]
            a = 6 + 4 * f
            d1 = _unit(local[:, base + 1] - local[:, base]) @ F0  # in the finger's rest frame
            pose[:, a], pose[:, a + 1] = _abduction_flexion(d1)
            # the hinge axis: the rest lateral axis turned by the abduction
            ab = pose[:, a]
            axis = np.stack([-np.sin(ab), np.cos(ab), np.zeros_like(ab)], -1) @ F0.T
            for k in (2, 3):
                u = _unit(local[:, base + k - 1] - local[:, base + k - 2])
                w = _unit(local[:, base + k] - local[:, base + k - 1])
                pose[:, a + k] = np.arctan2(np.sum(np.cross(u, w) * axis, -1), np.sum(u * w, -1))
        d1 = _unit(local[:, 2] - local[:, 1]) @ self.thumb_frame
        pose[:, 0], pose[:, 1] = _abduction_flexion(d1)
        for k, idx in ((3, 4), (4, 5)):
            u = _unit(local[:, k - 1] - local[:, k - 2])
            w = _unit(local[:, k] - local[:, k - 1])
            pose[:, idx] = np.arccos(np.clip(np.sum(u * w, -1), -1, 1))
        pose = np.clip(np.nan_to_num(pose), _LO, _HI)
        return pose

    def rest_local(self) -> np.ndarray:
        import torch

        return self.local_joints(torch.zeros(1, N_ANGLES, dtype=torch.float64))[0].numpy()


class HandModel(Protocol):
    """What the fit needs from a hand model (the skeleton and MANO both provide it)."""

    name: str
    n_pose: int

    def local_joints(self, pose): ...  # (T, n_pose) torch -> (T, 21, 3) torch
    def pose_prior(self, pose): ...  # (T, n_pose) torch -> (T, k) torch residuals
    def init_pose(self, local: np.ndarray) -> np.ndarray: ...
    def rest_local(self) -> np.ndarray: ...
    def bone_lengths(self) -> np.ndarray: ...


# --- observations and the fit --------------------------------------------------------------------------


@dataclasses.dataclass
class View:
    """One camera: intrinsics and its pose relative to the reference (left) camera."""

    K: np.ndarray
    T_view_from_ref: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))


@dataclasses.dataclass
class HandObservations:
    """What the detector saw, per frame. NaN marks what was not seen."""

    uv: list[np.ndarray]
    """Per view, (T, 21, 2) pixel landmarks (undistorted), NaN where the hand was not found."""
    xyz: np.ndarray | None = None
    """(T, 21, 3) metric joints in the reference camera frame (triangulated or depth-lifted), or None."""
    rel: np.ndarray | None = None
    """(T, 21, 3) detector 3D landmarks (camera-aligned axes, any origin), for bone directions."""
    score: np.ndarray | None = None
    """(T,) detection score in [0, 1]."""

    @property
    def n_frames(self) -> int:
        return self.uv[0].shape[0]

    def detected(self) -> np.ndarray:
        d = np.zeros(self.n_frames, bool)
        for uv in self.uv:
            d |= np.isfinite(uv).all(axis=(1, 2))
        return d


@dataclasses.dataclass(frozen=True)
class FitWeights:
    """Weights and scales of the fit's terms. Each term is a residual divided by its sigma."""

    reproj: float = 1.0
    sigma_px: float = 3.0
    depth: float = 1.0
    sigma_depth_m: float = 0.015
    bone_dir: float = 1.0
    sigma_dir: float = 0.15
    smooth: float = 1.0
    sigma_accel_m: float = 0.0025
    prior: float = 1.0
    iterations: int = 25
    """Levenberg-Marquardt iterations at most (each solves for all frames at once). With stereo 8 give the
    same six-keypoint error as 25 on synthesized demos; on mono video the depth, fixed only by the
    shape's scale, converges more slowly (hand_video wrist-depth jitter 4.5 mm after 8, 3.3 after 25)."""
    max_norm_error: float = 0.35
    """A frame whose RMS reprojection error exceeds this fraction of its palm length in pixels is invalid."""
    thumb: float = 1.0
    """Weight of the thumb's MCP, IP and tip landmarks (reprojection and depth terms). In egocentric views
    the thumb is often hidden under the palm and the detector guesses it; below 1 those guesses shape the
    thumb but move the rest of the hand less."""
    thumb_rest: float = 0.0
    """> 0 (skeleton model only): in frames where the palm hides the thumb, its six angles are pulled
    towards `THUMB_REST_POSE` with this weight (residual angle / `THUMB_REST_SIGMA`) times how surely the
    palm hides the thumb (`thumb_hidden`, h in [0, 1]), and its MCP, IP and tip landmarks weigh
    1 - `thumb_hidden_drop` * h of `thumb`. 0: the landmarks alone shape the thumb."""
    thumb_hidden_drop: float = 0.0
    """With `thumb_rest`: the hidden thumb's landmarks weigh `thumb` * (1 - thumb_hidden_drop * h)."""
    thumb_rest_pose: tuple[float, ...] = tuple(THUMB_REST_POSE.tolist())
    """The six thumb angles (radians) `thumb_rest` pulls towards."""
    thumb_hidden_cos: tuple[float, float] = (0.34, 0.71)
    """The line of sight's cosine with the back of the hand (`thumb_hidden`) where the palm starts to hide
    the thumb (about 70 degrees from the dorsal normal) and where it hides it fully (45 degrees)."""
    tip_radius_m: float = 0.0
    """> 0: the fingertip landmarks are outline ends (`hands.refine_tips`), not the tip keypoint itself:
    each view sees a rounded fingertip of this radius end where its outline ends (`_silhouette_tips`).
    0: the landmarks are compared with the tip keypoint."""


@dataclasses.dataclass
class HandFit:
    """The fitted sequence, reference-camera frame. Invalid frames are NaN."""

    joints: np.ndarray  # (T, 21, 3)
    valid: np.ndarray  # (T,)
    confidence: np.ndarray  # (T,)
    pose: np.ndarray  # (T, n_pose)
    global_orient: np.ndarray  # (T, 3) axis-angle of the hand-local frame
    transl: np.ndarray  # (T, 3) wrist
    shape: np.ndarray  # (20,) bone lengths of the model
    handedness: str
    reproj_px: np.ndarray  # (T,) RMS reprojection error over views that saw the hand
    interpolated: np.ndarray  # (T,) frames filled by interpolation (only when asked for)
    norm_error: np.ndarray | None = None  # (T,) RMS reprojection error / palm length (mean over views); NaN where not fitted
    rejected: np.ndarray | None = None  # (T,) fitted frames made invalid by `FitWeights.max_norm_error`

    @property
    def keypoints(self) -> np.ndarray:
        return self.joints[:, list(KP6), :]


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open runs [a, b) of consecutive True in a 1-D bool array."""
    padded = np.concatenate([[False], np.asarray(mask).astype(bool), [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return [(int(a), int(b)) for a, b in zip(edges[0::2], edges[1::2])]


def kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising |R A + t - B| over paired point sets (N, 3) (a proper rotation: no reflection)."""
    ca, cb = A.mean(0), B.mean(0)
    H = (A - ca).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def _kabsch_batch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Rotations (N, 3, 3) minimising |R A + t - B_n| for one point set A (M, 3) and many B (N, M, 3)."""
    a = A - A.mean(0)
    b = B - B.mean(1, keepdims=True)
    H = np.einsum("mi,nmj->nij", a, b)
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, 1, 2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, 1, 2)))
    V[:, :, 2] *= d[:, None]
    return V @ np.swapaxes(U, 1, 2)


def place_relative(rel: np.ndarray, uv: np.ndarray, K: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Metric joints (21, 3) from relative 3D landmarks and their pixels: solve the translation t so
    that K (scale * rel + t) projects onto uv (linear least squares), as MediaPipe's own solver does."""
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    P = scale * rel
    # (P + t)_x - x (P + t)_z = 0 and the same for y
    A = np.zeros((42, 3))
    b = np.zeros(42)
    A[0::2, 0], A[0::2, 2], b[0::2] = 1.0, -x, x * P[:, 2] - P[:, 0]
    A[1::2, 1], A[1::2, 2], b[1::2] = 1.0, -y, y * P[:, 2] - P[:, 1]
    t = np.linalg.lstsq(A, b, rcond=None)[0]
    return P + t


def lift_along_rays(rel: np.ndarray, uv: np.ndarray, K: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Metric joints (21, 3) that project exactly onto `uv`: each landmark's pixel back-projected to the depth
    `place_relative` gives that joint. The detector's 2D landmarks and its 3D ones do not agree (MediaPipe's
    world landmarks, placed as a rigid hand, reproject 0.06-0.4 palm lengths off its own pixels on labelled
    images); this keeps the pixels and takes only the relative depths from the 3D."""
    z = place_relative(rel, uv, K, scale)[:, 2]
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x * z, y * z, z], axis=-1)


# --- the solver: Levenberg-Marquardt over all frames ---------------------------------------------------
#
# Per frame the unknowns are a rotation increment (3, applied on the right of the current rotation), the
# wrist translation (3) and the model's pose (n). Data terms depend on one frame's unknowns only; the
# smoothness term couples three consecutive frames, so the normal equations are block-banded (a block
# bandwidth of two frames) and one Gauss-Newton step is a banded Cholesky solve. Jacobians are forward
# differences evaluated for all frames and all unknowns in one batched forward pass. Robust (Cauchy)
# terms enter by iteratively re-weighted least squares.


@contextlib.contextmanager
def _single_threaded():
    """The fit's linear algebra is many small problems: BLAS and torch threads only contend (a
    banded solve measured 4.7 s with OpenBLAS threads on a busy 2-core machine, 13 ms with one)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # pragma: no cover - threadpoolctl comes with scipy's usual installs
            yield
        else:
            with threadpool_limits(1):
                yield
    finally:
        torch.set_num_threads(n)


TIP_JOINTS = (4, 8, 12, 16, 20)


def _silhouette_tips(J, T_view_from_ref, radius: float):
    """Joints (B, 21, 3) torch with each fingertip replaced by where one view sees the finger's outline end.

    A fingertip is rounded: a sphere of `radius` around `c = tip - radius * u` (u: the distal segment's
    direction) ends on the skin at the tip keypoint. In an image its outline ends, along the finger, at
    `c + radius * e`, e being u made orthogonal to the view's ray through c: the tip keypoint itself when
    the finger lies across the view, up to `radius` nearer the camera when it points away (a curled
    finger seen from above), which is where `hands.refine_tips` puts the landmark. Where u is nearly
    along the ray (|e| < 0.2) the offset fades to 0."""
    import torch

    Tm = torch.as_tensor(T_view_from_ref, dtype=J.dtype)
    centre = -(Tm[:3, :3].T @ Tm[:3, 3])  # the view's camera centre in the reference frame
    tips, dips = list(TIP_JOINTS), [t - 1 for t in TIP_JOINTS]
    u = J[:, tips] - J[:, dips]
    u = u / u.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    c = J[:, tips] - radius * u
    ray = c - centre
    ray = ray / ray.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    e = u - (u * ray).sum(-1, keepdim=True) * ray  # |e| = sin(angle between finger and ray)
    n = e.norm(dim=-1, keepdim=True)
    e = e / n.clamp(min=0.2) * (n / 0.2).clamp(max=1.0)
    out = J.clone()
    out[:, tips] = c + radius * e
    return out


def _rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(v, dtype=np.float64).reshape(-1, 3)).as_matrix()


def thumb_hidden(joints: np.ndarray, side: str = "right", cos_range: tuple[float, float] = (0.34, 0.71),
                 centre: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """(N, 21, 3) joints (camera frame) -> (N,) in [0, 1]: how surely the palm hides the thumb's distal part.

    Seen from the back of the hand the palm lies between the camera and a thumb that hangs under it (as it
    does reaching for an object), and the detector draws a guess, along the palm's thumb-side edge. The
    cosine between the line of sight to the middle knuckle and the back of the hand's normal ramps from 0
    at `cos_range[0]` to 1 at `cos_range[1]`. NaN frames give 0 (nothing known: trust the landmarks)."""
    R = palm_frame(joints, side)
    dors = R[..., :, 2]
    c0 = np.zeros(3) if centre is None else np.asarray(centre, float)
    view = _unit(joints[..., 9, :] - c0)
    c = -np.sum(dors * view, axis=-1)
    lo, hi = cos_range
    h = np.clip((c - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    return np.nan_to_num(h, nan=0.0)


@dataclasses.dataclass
class _FitState:
    Rm: np.ndarray  # (N, 3, 3)
    tr: np.ndarray  # (N, 3)
    pose: np.ndarray  # (N, n)


@dataclasses.dataclass
class _FitData:
    uv: list  # per view: (N, 21, 2) torch, zeros where unseen
    uv_ok: list  # per view: (N, 21) torch 0/1
    uv_w: object  # (21,) torch weights of the landmarks' robust costs, or None
    Ks: list
    Tv: list
    z: object  # (N, 21) torch or None
    z_ok: object
    dirs: object  # (N, 20, 3) torch or None
    dirs_ok: object
    rest_w: object = None  # (N,) torch: weight of the thumb's rest-pose prior per frame, or None

    @classmethod
    def build(cls, obs: "HandObservations", views: list["View"], idx: np.ndarray, w: "FitWeights",
              hidden: np.ndarray | None = None) -> "_FitData":  # fmt: skip
        """`hidden` (N,): `thumb_hidden` of the fitted frames, with `w.thumb_rest` > 0."""
        import torch

        dt = torch.float64
        uv = [torch.as_tensor(np.nan_to_num(u[idx]), dtype=dt) for u in obs.uv]
        ok = [torch.as_tensor(np.isfinite(u[idx]).all(-1), dtype=dt) for u in obs.uv]
        uv_w = rest_w = None
        if w.thumb != 1.0 or hidden is not None:  # a weight scales the landmark's robust cost (not its residual)
            lw = np.ones((idx.size, 21))
            lw[:, list(THUMB_DISTAL)] = w.thumb
            if hidden is not None:
                lw[:, list(THUMB_DISTAL)] *= (1.0 - w.thumb_hidden_drop * hidden)[:, None]
                rest_w = torch.as_tensor(w.thumb_rest * hidden, dtype=dt)
            uv_w = torch.as_tensor(lw, dtype=dt)
        Ks = [torch.as_tensor(v.K, dtype=dt) for v in views]
        Tv = [torch.as_tensor(v.T_view_from_ref, dtype=dt) for v in views]
        z = z_ok = dirs = dirs_ok = None
        if obs.xyz is not None and w.depth > 0:
            zz = obs.xyz[idx][..., 2]
            z, z_ok = torch.as_tensor(np.nan_to_num(zz), dtype=dt), torch.as_tensor(np.isfinite(zz), dtype=dt)
        if obs.rel is not None and w.bone_dir > 0:
            child = [b for _, b in BONES]
            parent = [a for a, _ in BONES]
            d = _unit(obs.rel[idx][:, child] - obs.rel[idx][:, parent])
            dirs = torch.as_tensor(np.nan_to_num(d), dtype=dt)
            dirs_ok = torch.as_tensor(np.isfinite(d).all(-1), dtype=dt)
        return cls(uv, ok, uv_w, Ks, Tv, z, z_ok, dirs, dirs_ok, rest_w)


class _LM:
    def __init__(self, model, S: np.ndarray, data: _FitData, trip: np.ndarray, w: "FitWeights", P: int):
        import torch

        self.model, self.data, self.trip, self.w, self.P = model, data, trip, w, P
        self.chunk = 256
        self.S = torch.as_tensor(S, dtype=torch.float64)
        self.child = [b for _, b in BONES]
        self.parent = [a for a, _ in BONES]

    # joints and per-frame residual groups for a batch of parameter sets; `rows` index the frames' data
    def _forward(self, Rm, tr, pose, rows):
        import torch

        loc = self.model.local_joints(pose) @ self.S.T  # (B, 21, 3)
        J = loc @ Rm.transpose(1, 2) + tr[:, None, :]
        w, d = self.w, self.data
        robust, quad = [], []
        gw = None if d.uv_w is None else d.uv_w[rows]  # (B, 21) landmark weights of these frames
        J_seen = J  # what the depth term compares: with tip_radius_m, the reference view's outline tips
        for v, (uv, ok, K, Tm) in enumerate(zip(d.uv, d.uv_ok, d.Ks, d.Tv)):
            Jv = _silhouette_tips(J, Tm, w.tip_radius_m) if w.tip_radius_m > 0 else J
            if v == 0:
                J_seen = Jv
            Jc = Jv @ Tm[:3, :3].T + Tm[:3, 3]
            zc = Jc[..., 2].clamp(min=1e-3)
            proj = torch.stack([K[0, 0] * Jc[..., 0] / zc + K[0, 2], K[1, 1] * Jc[..., 1] / zc + K[1, 2]], -1)
            robust.append((w.reproj, (proj - uv[rows]) / w.sigma_px * ok[rows][..., None], gw))
        if d.z is not None:
            r = (J_seen[..., 2] - d.z[rows]) / w.sigma_depth_m * d.z_ok[rows]
            robust.append((w.depth, r[..., None], gw))
        if d.dirs is not None:
            b = J[:, self.child] - J[:, self.parent]
            b = b / b.norm(dim=-1, keepdim=True).clamp(min=1e-9)
            robust.append((w.bone_dir, (b - d.dirs[rows]) / w.sigma_dir * d.dirs_ok[rows][..., None], None))
        if w.prior > 0:
            quad.append((w.prior, self.model.pose_prior(pose)))
        if d.rest_w is not None:
            rest = torch.as_tensor(w.thumb_rest_pose, dtype=pose.dtype)
            quad.append((1.0, (pose[:, :6] - rest) / THUMB_REST_SIGMA * d.rest_w[rows].sqrt()[:, None]))
        return J, robust, quad

    @staticmethod
    def _flatten(robust, quad, irls: bool):
        """Residual vector (B, M) scaled so that its squared norm is the GN model of the cost, and the
        true robust cost per row (B,)."""
        import torch

        parts, cost = [], 0.0
        for tw, r, gw in robust:
            s = (r**2).sum(-1, keepdim=True)  # (B, G, 1)
            g = 1.0 if gw is None else gw[..., None]  # (B, G, 1) weight of each group's robust cost
            cost = cost + tw * (g * torch.log1p(s)).sum((-1, -2))
            scale = torch.sqrt(tw * g / (1 + s)) if irls else torch.sqrt(tw * g * torch.ones_like(s))
            parts.append((r * scale).flatten(1))
        for tw, r in quad:
            cost = cost + tw * (r**2).sum(-1)
            parts.append(r * tw**0.5)
        return torch.cat(parts, 1), cost

    def _smooth(self, J):
        """Acceleration residuals (K, 63) of the consecutive triples and their cost."""
        t = self.trip
        acc = (J[t] - 2 * J[t + 1] + J[t + 2]).reshape(len(t), -1) / self.w.sigma_accel_m
        return acc * self.w.smooth**0.5

    def cost(self, st: _FitState) -> float:
        import torch

        with torch.no_grad():
            rows = torch.arange(st.tr.shape[0])
            J, rob, quad = self._forward(torch.as_tensor(st.Rm), torch.as_tensor(st.tr), torch.as_tensor(st.pose), rows)
            _, c = self._flatten(rob, quad, irls=False)
            total = float(c.sum())
            if self.trip.size and self.w.smooth > 0:
                total += float((self._smooth(J.numpy()) ** 2).sum())
        return total

    def joints(self, st: _FitState) -> np.ndarray:
        import torch

        with torch.no_grad():
            rows = torch.arange(st.tr.shape[0])
            J, _, _ = self._forward(torch.as_tensor(st.Rm), torch.as_tensor(st.tr), torch.as_tensor(st.pose), rows)
        return J.numpy()

    def _linearise(self, st: _FitState, eps: float = 1e-6):
        """Gradient g (N, P), diagonal blocks D (N, P, P) and the off-diagonal blocks of the normal
        equations, from forward differences over every unknown of every frame at once."""
        import torch

        N, P = st.tr.shape[0], self.P
        E = np.zeros((P + 1, P))
        E[1:] = np.eye(P) * eps
        dR = _rotvec_to_matrix(E[:, :3])  # (P+1, 3, 3)
        g = np.zeros((N, P))
        D = np.zeros((N, P, P))
        G = np.zeros((N, P, 63))  # joint Jacobians, for the smoothness blocks
        J0 = np.zeros((N, 63))
        for a in range(0, N, self.chunk):  # frames in chunks: memory stays bounded on long videos
            b = min(N, a + self.chunk)
            n = b - a
            Rm = (st.Rm[a:b, None] @ dR[None]).reshape(-1, 3, 3)
            tr = (st.tr[a:b, None, :] + E[None, :, 3:6]).reshape(-1, 3)
            pose = (st.pose[a:b, None, :] + E[None, :, 6:]).reshape(-1, P - 6)
            rows = torch.arange(a, b).repeat_interleave(P + 1)
            with torch.no_grad():
                J, rob, quad = self._forward(torch.as_tensor(Rm), torch.as_tensor(tr), torch.as_tensor(pose), rows)
                # IRLS weights from the unperturbed residuals, shared by the perturbed ones
                rob_w = []
                for tw, r, gw in rob:
                    r = r.reshape(n, P + 1, *r.shape[1:])
                    s2 = (r[:, :1] ** 2).sum(-1, keepdim=True)
                    gwt = 1.0 if gw is None else gw.reshape(n, P + 1, -1, 1)[:, :1]
                    rob_w.append((r * torch.sqrt(tw * gwt / (1 + s2))).reshape(n, P + 1, -1))
                quad_w = [(r * tw**0.5).reshape(n, P + 1, -1) for tw, r in quad]
                R = torch.cat(rob_w + quad_w, -1).numpy()  # (n, P+1, M)
            J = J.numpy().reshape(n, P + 1, 63)
            Jr = (R[:, 1:] - R[:, :1]) / eps  # (n, P, M)
            g[a:b] = (Jr @ R[:, 0, :, None])[..., 0]
            D[a:b] = Jr @ Jr.transpose(0, 2, 1)
            G[a:b] = (J[:, 1:] - J[:, :1]) / eps
            J0[a:b] = J[:, 0]
        O1 = np.zeros((max(N - 1, 0), P, P))
        O2 = np.zeros((max(N - 2, 0), P, P))
        if self.trip.size and self.w.smooth > 0:
            t = self.trip
            c = self.w.smooth**0.5 / self.w.sigma_accel_m
            rs = (J0[t] - 2 * J0[t + 1] + J0[t + 2]) * c  # (K, 63)
            A = [G[t] * c, G[t + 1] * (-2 * c), G[t + 2] * c]  # (K, P, 63) each
            # the triples' first frames `t` are distinct, so indexed += adds each block once
            for i in range(3):
                g[t + i] += (A[i] @ rs[:, :, None])[..., 0]
                for j in range(i, 3):
                    B = A[i] @ A[j].transpose(0, 2, 1)
                    if i == j:
                        D[t + i] += B
                    elif j - i == 1:
                        O1[t + i] += B
                    else:
                        O2[t] += B
        return g, D, O1, O2

    def _solve(self, g, D, O1, O2, lam: float) -> np.ndarray | None:
        from scipy.linalg import LinAlgError, solveh_banded

        N, P = g.shape
        n = N * P
        u = 3 * P - 1
        ab = np.zeros((u + 1, n))
        Dl = D + lam * np.einsum("nii->ni", D)[:, :, None] * np.eye(P) + 1e-9 * np.eye(P)
        # upper banded storage: ab[u + r - c, c] = H[r, c] for r <= c
        ii, jj = np.triu_indices(P)
        base = np.arange(N)[:, None] * P
        ab[np.broadcast_to(u + ii - jj, (N, ii.size)), base + jj] = Dl[:, ii, jj]
        ri, cj = (a.ravel() for a in np.meshgrid(np.arange(P), np.arange(P), indexing="ij"))
        for off, Ob in ((1, O1), (2, O2)):
            if Ob.shape[0]:
                M = Ob.shape[0]
                cols = (np.arange(M)[:, None] + off) * P + cj
                ab[np.broadcast_to(u + ri - cj - off * P, (M, ri.size)), cols] = Ob[:, ri, cj]
        try:
            return solveh_banded(ab, -g.ravel(), lower=False, check_finite=False).reshape(N, P)
        except (LinAlgError, ValueError):
            return None

    @staticmethod
    def _step(st: _FitState, dx: np.ndarray) -> _FitState:
        Rm = st.Rm @ _rotvec_to_matrix(dx[:, :3])
        return _FitState(Rm=Rm, tr=st.tr + dx[:, 3:6], pose=st.pose + dx[:, 6:])

    def solve(self, st: _FitState, progress=None) -> _FitState:
        lam = 1e-2
        cost = self.cost(st)
        for it in range(self.w.iterations):
            g, D, O1, O2 = self._linearise(st)
            for _ in range(8):
                dx = self._solve(g, D, O1, O2, lam)
                if dx is not None:
                    cand = self._step(st, dx)
                    c = self.cost(cand)
                    if c < cost:
                        break
                lam *= 5.0
            else:
                break  # no step lowers the cost: converged as far as this model goes
            rel = (cost - c) / max(cost, 1e-12)
            st.Rm, st.tr, st.pose = cand.Rm, cand.tr, cand.pose
            cost = c
            lam = max(lam / 3.0, 1e-6)
            if progress:
                progress(min(1.0, (it + 1) / self.w.iterations), "fitting the hand model")
            if rel < 1e-5:
                break
        return st


def fit_sequence(
    obs: HandObservations,
    views: list[View],
    model: HandModel,
    handedness: str = "right",
    weights: FitWeights = FitWeights(),
    init_xyz: np.ndarray | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> HandFit:
    """Fit the model's pose and wrist transform to every detected frame at once.

    `init_xyz` (T, 21, 3), metric joints in the reference frame used to initialise each frame (e.g.
    `obs.xyz`, or the detector's landmarks placed with `place_relative`); frames with NaN there and a
    detection are initialised from the nearest initialised frame.
    """

    T = obs.n_frames
    if len(obs.uv) != len(views):
        raise ValueError(f"{len(obs.uv)} landmark views for {len(views)} cameras")
    det = obs.detected()
    idx = np.flatnonzero(det)
    nan = np.full((T, 21, 3), np.nan)
    out = HandFit(
        joints=nan.copy(), valid=np.zeros(T, bool), confidence=np.zeros(T, np.float32),
        pose=np.full((T, model.n_pose), np.nan), global_orient=np.full((T, 3), np.nan),
        transl=np.full((T, 3), np.nan), shape=np.asarray(model.bone_lengths(), np.float64),
        handedness=handedness, reproj_px=np.full(T, np.nan), interpolated=np.zeros(T, bool),
        norm_error=np.full(T, np.nan), rejected=np.zeros(T, bool),
    )  # fmt: skip
    if idx.size == 0:
        return out
    S = MIRROR if handedness == "left" else np.eye(3)
    rest = model.rest_local() @ S.T  # (21, 3) the model's hand as it appears, local frame
    init = init_xyz if init_xyz is not None else obs.xyz
    if init is None:
        raise ValueError("fit_sequence needs metric joints to start from (init_xyz or obs.xyz)")
    ok_init = np.isfinite(init).all(axis=(1, 2)) & det
    if not ok_init.any():
        raise ValueError("no detected frame has a 3D estimate to start the fit from")
    src_frames = np.flatnonzero(ok_init)
    palm = list((0,) + PALM)
    # each detected frame starts from its own 3D estimate, or the nearest frame's; all frames at once
    near = src_frames[np.abs(src_frames[None, :] - idx[:, None]).argmin(1)]
    src = init[np.where(ok_init[idx], idx, near)]  # (N, 21, 3)
    R0 = _kabsch_batch(rest[palm], src[:, palm])
    tr0 = src[:, 0].copy()
    local = np.einsum("nji,nkj->nki", R0, src - src[:, :1]) @ S  # back into right-hand local coords
    pose0 = model.init_pose(local)

    P = 6 + model.n_pose
    N = idx.size
    hidden = None
    if weights.thumb_rest > 0 and model.name == "skeleton":  # the prior is in the skeleton's thumb angles
        hidden = thumb_hidden(src, handedness, weights.thumb_hidden_cos)
        # a hidden thumb starts from the rest pose: the guessed landmarks' angles are no start to trust
        rest = np.asarray(weights.thumb_rest_pose, dtype=np.float64)
        pose0[:, :6] = hidden[:, None] * rest + (1 - hidden[:, None]) * pose0[:, :6]
    data = _FitData.build(obs, views, idx, weights, hidden)
    trip = np.array([], int)
    if N >= 3:
        consec = np.diff(idx) == 1
        trip = np.flatnonzero(consec[:-1] & consec[1:])  # (a, a+1, a+2) consecutive detected frames
    state = _FitState(Rm=R0, tr=tr0, pose=np.array(pose0, dtype=np.float64))
    solver = _LM(model, S, data, trip, weights, P)
    with _single_threaded():
        solver.solve(state, progress)
        J = solver.joints(state)
    tr = state.tr
    rot = matrix_to_axis_angle(state.Rm)
    pose_out = state.pose
    # per-frame reprojection error over the views that saw the hand
    err2 = np.zeros(idx.size)
    cnt = np.zeros(idx.size)
    nerr = np.zeros(idx.size)
    for u, v in zip(obs.uv, views):
        ppx = np.nan_to_num(np.linalg.norm(u[idx, 9] - u[idx, 0], axis=-1), nan=1.0)  # palm length, px
        Jv = J
        if weights.tip_radius_m > 0:  # the landmarks are outline ends: compare them with those
            import torch

            Jv = _silhouette_tips(torch.as_tensor(J), v.T_view_from_ref, weights.tip_radius_m).numpy()
        Jc = Jv @ v.T_view_from_ref[:3, :3].T + v.T_view_from_ref[:3, 3]
        proj = (Jc @ v.K.T)[..., :2] / Jc[..., 2:3]
        e = np.linalg.norm(proj - u[idx], axis=-1)  # (N, 21), NaN where not seen
        seen = np.isfinite(e).all(-1)
        rms = np.sqrt(np.nanmean(e**2, axis=-1))
        err2[seen] += rms[seen] ** 2
        cnt[seen] += 1
        nerr[seen] += rms[seen] / np.maximum(ppx[seen], 1.0)
    rms_px = np.sqrt(err2 / np.maximum(cnt, 1))
    norm_err = np.where(cnt > 0, nerr / np.maximum(cnt, 1), np.inf)  # RMS error / palm length, mean over views
    score = obs.score[idx] if obs.score is not None else np.ones(idx.size)
    conf = score * np.exp(-((norm_err / 0.15) ** 2))
    good = norm_err <= weights.max_norm_error
    keep = idx[good]
    out.joints[keep] = J[good]
    out.valid[keep] = True
    out.confidence[keep] = conf[good].astype(np.float32)
    out.pose[keep] = pose_out[good]
    out.global_orient[keep] = rot[good]
    out.transl[keep] = tr[good]
    out.reproj_px[idx] = rms_px
    out.norm_error[idx] = norm_err
    out.rejected[idx[~good]] = True
    return out


def interpolate_gaps(fit: HandFit, max_gap: int) -> HandFit:
    """Fill runs of at most `max_gap` invalid frames between two valid ones by linear interpolation of
    the joints. Filled frames get valid=True, confidence 0 and interpolated=True. Returns a new fit."""
    joints, valid = fill_gaps(fit.joints, fit.valid, max_gap)
    filled = valid & ~fit.valid
    conf = np.where(filled, 0.0, fit.confidence).astype(fit.confidence.dtype)
    interp = fit.interpolated | filled
    return dataclasses.replace(fit, joints=joints.astype(fit.joints.dtype), valid=valid, confidence=conf,
                               interpolated=interp)


def fill_gaps(x: np.ndarray, valid: np.ndarray, max_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """x (T, ...) with each run of at most `max_gap` invalid rows between two valid ones filled by linear
    interpolation; (filled copy, its validity)."""
    x = np.array(x, copy=True)
    valid = np.asarray(valid, bool).copy()
    for a, b in runs(~valid):
        if a == 0 or b == len(valid) or b - a > max_gap:
            continue
        w = ((np.arange(a, b) - (a - 1)) / (b - (a - 1))).reshape((-1,) + (1,) * (x.ndim - 1))
        x[a:b] = (1 - w) * x[a - 1] + w * x[b]
        valid[a:b] = True
    return x, valid
