"""VITRA-1M episode annotations as a hand-track artifact (`vitra-import`).

A VITRA-1M episode (`<dataset>_<video>_ep_<n>.npy`, a pickled dict read with the restricted
unpickler) carries per hand (`left`, `right`) `joints_camspace` / `joints_worldspace` (T, 21, 3) in the
OpenPose order, `kept_frames` (T,) validity and MANO parameters, plus `extrinsics` (T, 4, 4) world ->
camera and `intrinsics` (3, 3) of the 1440x1080 undistorted video. The labels are HaWoR's output, used
here as given: no refit.

One hand per artifact. A left hand is mirrored into a right-hand frame the way VITRA's flip
augmentation does it: x -> -x in the camera frame (the image flipped left-right), so the mirrored hand is
a right hand seen by a mirrored camera. The world frame is mirrored with it (T' = M T M with
M = diag(-1, 1, 1, 1)), so `joints = T'_world_from_cam @ joints_cam` still holds; `mirrored` says so.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from dppipe.errors import ConfigError

KP6 = (0, 4, 8, 12, 16, 20)
MIRROR4 = np.diag([-1.0, 1.0, 1.0, 1.0])


@dataclasses.dataclass
class VitraHand:
    joints: np.ndarray  # (T, 21, 3) float32 world (VITRA's world, mirrored for a left hand), NaN where invalid
    joints_cam: np.ndarray  # (T, 21, 3) float32 camera frame (mirrored for a left hand)
    valid: np.ndarray  # (T,) bool
    confidence: np.ndarray  # (T,) float32: 1 where kept (VITRA gives no per-frame score)
    shape: np.ndarray  # (20,) float32 median bone lengths over valid frames (NaN if none)
    T_world_from_cam: np.ndarray  # (T, 4, 4) (mirrored for a left hand)
    intrinsics: np.ndarray  # (3, 3) of the annotated (1440x1080) video
    frames: np.ndarray  # (T,) video_decode_frame
    hand: str
    mirrored: bool
    beta: np.ndarray  # (10,) MANO betas as given
    captions: list

    @property
    def keypoints(self) -> np.ndarray:
        return self.joints[:, list(KP6)]


def load_annotation(path: str | Path) -> dict:
    from dppipe.io.safe_pickle import safe_load

    path = Path(path)
    d = safe_load(path)
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: a VITRA annotation is a dict, got {type(d).__name__}")
    missing = [k for k in ("extrinsics", "intrinsics", "left", "right") if k not in d]
    if missing:
        raise ConfigError(f"{path}: VITRA annotation lacks {missing}; keys: {sorted(d)}")
    return d


def pick_hand(d: dict, hand: str = "auto") -> str:
    """'auto': the annotation's `anno_type` if it names a hand with kept frames, else the hand with the
    most kept frames."""
    if hand in ("left", "right"):
        return hand
    kept = {h: int(np.sum(np.asarray(d[h].get("kept_frames", []), bool))) for h in ("left", "right")}
    main = d.get("anno_type")
    if main in kept and kept[main] > 0:
        return str(main)
    return max(kept, key=kept.get)


def import_hand(path: str | Path, hand: str = "auto", mirror_left: bool = True) -> VitraHand:
    """One hand of a VITRA episode as hand-track arrays (joints as given; see the module doc)."""
    from dppipe.vision.handmodel import bone_lengths

    path = Path(path)
    d = load_annotation(path)
    side = pick_hand(d, hand)
    h = d[side]
    if not isinstance(h, dict) or "joints_camspace" not in h or "joints_worldspace" not in h:
        raise ConfigError(f"{path}: hand '{side}' has no joints_camspace/joints_worldspace")
    ext = np.asarray(d["extrinsics"], np.float64)
    T = ext.shape[0]
    jc = np.asarray(h["joints_camspace"], np.float64)
    jw = np.asarray(h["joints_worldspace"], np.float64)
    for name, a in (("joints_camspace", jc), ("joints_worldspace", jw)):
        if a.shape != (T, 21, 3):
            raise ConfigError(f"{path}: {side}.{name} has shape {a.shape}, expected ({T}, 21, 3)")
    kept = np.asarray(h.get("kept_frames", np.ones(T)), bool)
    if kept.shape != (T,):
        raise ConfigError(f"{path}: {side}.kept_frames has shape {kept.shape}, expected ({T},)")
    valid = kept & np.isfinite(jc).all(axis=(1, 2)) & np.isfinite(jw).all(axis=(1, 2))
    T_wc = np.linalg.inv(ext)
    mirrored = side == "left" and mirror_left
    if mirrored:
        jc = jc * np.array([-1.0, 1.0, 1.0])
        jw = jw @ np.diag([-1.0, 1.0, 1.0])  # the mirrored world: T' = M T M keeps T' jc' = jw'
        T_wc = MIRROR4 @ T_wc @ MIRROR4
    jc[~valid] = np.nan
    jw[~valid] = np.nan
    shape = np.nanmedian(bone_lengths(jc[valid]), axis=0) if valid.any() else np.full(20, np.nan)
    caps = [(str(s), int(r[0]), int(r[1])) for s, r in d.get("text", {}).get(side, [])]
    return VitraHand(
        joints=jw.astype(np.float32), joints_cam=jc.astype(np.float32), valid=valid,
        confidence=valid.astype(np.float32), shape=np.asarray(shape, np.float32), T_world_from_cam=T_wc,
        intrinsics=np.asarray(d["intrinsics"], np.float64),
        frames=np.asarray(d.get("video_decode_frame", np.arange(T)), np.int64), hand=side, mirrored=mirrored,
        beta=np.asarray(h.get("beta", np.zeros(10)), np.float64), captions=caps,
    )  # fmt: skip


def project(joints_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) pixels."""
    p = joints_cam @ K.T
    return p[..., :2] / p[..., 2:3]


def scaled_intrinsics(K: np.ndarray, scale: float) -> np.ndarray:
    """Intrinsics of the video scaled by `scale` (e.g. 1/3 for the 480x368 example clip, whose extra
    bottom rows are padding and leave K unchanged)."""
    S = np.diag([scale, scale, 1.0])
    return S @ K
