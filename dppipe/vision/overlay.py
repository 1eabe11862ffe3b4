"""A look at the result: masks, object points and the hand skeleton drawn over the frames, as an mp4.

`dppipe show KEY --video out.mp4` calls `render_artifact_video`: it walks up from the artifact to its
source, picks up whatever of segment (masks), depth_lift (points), hand_track (joints) and
contact_annotate (contacts) lies on the way, and draws them. World-frame points and joints are brought
into the camera with the inverse of `T_world_from_cam` and projected with the intrinsics. Invalid
objects and frames are drawn as such (a label, nothing else), never filled in.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from dppipe.errors import StageError

# 21-joint MediaPipe/OpenPose hand: (parent, child) bones
HAND_BONES = [
    (0, 1), (1, 2), (2, 3), (3, 4),
    (0, 5), (5, 6), (6, 7), (7, 8),
    (0, 9), (9, 10), (10, 11), (11, 12),
    (0, 13), (13, 14), (14, 15), (15, 16),
    (0, 17), (17, 18), (18, 19), (19, 20),
    (5, 9), (9, 13), (13, 17),
]
FINGERTIPS = [4, 8, 12, 16, 20]  # thumb, index, middle, ring, pinky
FINGER_COLOURS = [(255, 80, 80), (255, 200, 0), (80, 220, 80), (60, 160, 255), (200, 90, 255)]
OBJECT_COLOURS = [(0, 200, 255), (255, 0, 180), (120, 255, 0), (255, 140, 0)]


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) pixels; NaN for points behind the camera or NaN points."""
    p = np.asarray(points_cam, np.float64)
    uv = np.full((len(p), 2), np.nan)
    ok = np.isfinite(p).all(axis=1) & (p[:, 2] > 1e-6)
    q = p[ok] @ np.asarray(K, np.float64).T
    uv[ok] = q[:, :2] / q[:, 2:3]
    return uv


def world_to_cam(points_world: np.ndarray, T_world_from_cam: np.ndarray) -> np.ndarray:
    T = np.linalg.inv(np.asarray(T_world_from_cam, np.float64))
    return points_world.astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def _pt(uv) -> tuple[int, int] | None:
    if not np.isfinite(uv).all() or np.abs(uv).max() > 1e5:
        return None
    return int(round(uv[0])), int(round(uv[1]))


def draw_overlay(
    rgb: np.ndarray,
    K: np.ndarray,
    masks: np.ndarray | None = None,  # (K, H, W)
    mask_valid: np.ndarray | None = None,  # (K,)
    points_cam: np.ndarray | None = None,  # (K, N, 3)
    points_valid: np.ndarray | None = None,  # (K,)
    joints_cam: np.ndarray | None = None,  # (21, 3)
    hand_valid: bool | None = None,
    contacts: np.ndarray | None = None,  # (5,)
    names: list[str] | None = None,
    interpolated: np.ndarray | None = None,  # (K,)
    label: str = "",
) -> np.ndarray:
    """One annotated frame (a copy; `rgb` is untouched)."""
    import cv2

    out = rgb.copy()
    n_obj = 0
    for arr in (masks, points_cam):
        if arr is not None:
            n_obj = max(n_obj, len(arr))
    names = list(names or [f"object {k}" for k in range(n_obj)])
    if masks is not None:
        for k, m in enumerate(masks):
            if mask_valid is not None and not mask_valid[k]:
                continue
            m = m.astype(bool)
            if not m.any():
                continue
            col = np.array(OBJECT_COLOURS[k % 4], np.float32)
            out[m] = (0.55 * out[m] + 0.45 * col).astype(np.uint8)
            contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(out, contours, -1, OBJECT_COLOURS[k % 4], 1)
    if points_cam is not None:
        for k, pts in enumerate(points_cam):
            if points_valid is not None and not points_valid[k]:
                continue
            for uv in project(pts, K):
                p = _pt(uv)
                if p is not None:
                    cv2.circle(out, p, 1, (255, 255, 255), -1)
                    cv2.circle(out, p, 2, OBJECT_COLOURS[k % 4], 1)
    if joints_cam is not None and (hand_valid is None or hand_valid):
        uv = project(joints_cam, K)
        for a, b in HAND_BONES:
            pa, pb = _pt(uv[a]), _pt(uv[b])
            if pa is not None and pb is not None:
                cv2.line(out, pa, pb, (240, 240, 240), 1, cv2.LINE_AA)
        for j in range(21):
            p = _pt(uv[j])
            if p is None:
                continue
            finger = next((i for i, tip in enumerate(FINGERTIPS) if tip - 3 <= j <= tip), None)
            col = FINGER_COLOURS[finger] if finger is not None else (255, 255, 255)
            r = 3
            if j in FINGERTIPS and contacts is not None and contacts[FINGERTIPS.index(j)]:
                cv2.circle(out, p, 6, (255, 0, 0), 2)  # touching the target
            cv2.circle(out, p, r, col, -1)
    # legend
    y = 12
    if label:
        cv2.putText(out, label, (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        y += 12
    for k in range(n_obj):
        seen = (mask_valid is None or mask_valid[k]) if masks is not None else (points_valid is None or points_valid[k])
        tag = names[k] if k < len(names) else f"object {k}"
        if not seen:
            tag += " (lost)"
        elif interpolated is not None and interpolated[k]:
            tag += " (interpolated)"
        cv2.putText(out, tag, (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35, OBJECT_COLOURS[k % 4], 1, cv2.LINE_AA)
        y += 12
    if joints_cam is not None and hand_valid is not None and not hand_valid:
        cv2.putText(out, "hand: none", (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def render_overlay_video(
    frames: Iterable[tuple[int, np.ndarray]],
    out_path: str | Path,
    fps: float,
    K: np.ndarray,
    n_frames: int | None = None,
    T_world_from_cam: np.ndarray | None = None,  # (T, 4, 4), for world-frame points and joints
    masks: np.ndarray | None = None,  # (T, K, H, W)
    mask_valid: np.ndarray | None = None,  # (T, K)
    interpolated: np.ndarray | None = None,  # (T, K)
    points: np.ndarray | None = None,  # (T, K, N, 3) world
    points_valid: np.ndarray | None = None,  # (T, K)
    joints: np.ndarray | None = None,  # (T, 21, 3) world (or camera frame with joints_in_camera)
    joints_in_camera: bool = False,
    hand_valid: np.ndarray | None = None,  # (T,)
    contacts: np.ndarray | None = None,  # (T, 5)
    names: list[str] | None = None,
) -> Path:
    """Draw over every decodable frame and write an H.264 mp4; frames the decoder skips are shown black
    with a 'corrupt frame' label, so the video keeps the episode's timing."""
    import cv2

    from dppipe.io.write import write_mp4

    out_path = Path(out_path)
    frames = iter(frames)

    def cam(arr_world, t):
        if T_world_from_cam is None:
            return arr_world
        return world_to_cam(arr_world.reshape(-1, 3), T_world_from_cam[t]).reshape(arr_world.shape)

    def annotated():
        last = -1
        shape = None
        for t, rgb in frames:
            if shape is None:
                shape = rgb.shape
            for gap in range(last + 1, t):
                yield _pad_even(_corrupt(shape, gap))
            last = t
            kw = {}
            if masks is not None:
                kw.update(masks=masks[t], mask_valid=None if mask_valid is None else mask_valid[t])
            if interpolated is not None:
                kw["interpolated"] = interpolated[t]
            if points is not None:
                kw.update(points_cam=cam(points[t], t), points_valid=None if points_valid is None else points_valid[t])
            if joints is not None:
                kw.update(joints_cam=joints[t] if joints_in_camera else cam(joints[t], t),
                          hand_valid=None if hand_valid is None else bool(hand_valid[t]))
            if contacts is not None:
                kw["contacts"] = contacts[t]
            yield _pad_even(draw_overlay(rgb, K, names=names, label=f"frame {t}", **kw))
        if shape is not None and n_frames is not None:
            for gap in range(last + 1, n_frames):
                yield _pad_even(_corrupt(shape, gap))

    def _corrupt(shape, t):
        img = np.zeros(shape, np.uint8)
        cv2.putText(img, f"frame {t}: corrupt", (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 80, 80), 1)
        return img

    n = write_mp4(out_path, annotated(), fps)
    if n == 0:
        raise StageError(f"{out_path}: no frame of the episode decodes; nothing to draw")
    return out_path


def _pad_even(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return img
    return np.pad(img, ((0, h % 2), (0, w % 2), (0, 0)))


def _upstream(store, art) -> dict:
    """The first artifact per stage found walking up from `art` (itself included)."""
    found = {art.stage: art}
    todo = [art]
    seen = {art.key}
    while todo:
        a = todo.pop(0)
        for keys in a.input_keys().values():
            for k in keys:
                if k in seen:
                    continue
                seen.add(k)
                try:
                    stage = store.find(k)
                except Exception:  # an input that is gone (gc'd): draw what is left
                    continue
                up = store.open(stage, k)
                found.setdefault(stage, up)
                if stage != "ingest":
                    todo.append(up)
    return found


def render_artifact_video(store, art, out_path: str | Path) -> Path:
    """`dppipe show KEY --video out.mp4`: draw whatever lies between `art` and its source."""
    from dppipe.io.video import open_source

    arts = _upstream(store, art)
    if "ingest" not in arts:
        raise StageError(
            f"{art.stage}/{art.key[:12]} has no source video upstream (stages found: {', '.join(sorted(arts))}); "
            "--video needs an episode artifact"
        )
    src = open_source(arts["ingest"])
    kw: dict = {}
    names = None
    if "segment" in arts:
        seg = arts["segment"]
        kw.update(masks=seg.array("masks"), mask_valid=seg.array("valid"))
        if seg.has("interpolated"):
            kw["interpolated"] = seg.array("interpolated")
        names = seg.attrs.get("names")
    if "depth_lift" in arts:
        dl = arts["depth_lift"]
        kw.update(points=dl.array("points"), points_valid=dl.array("valid"))
        names = names or dl.attrs.get("names")
    if "hand_track" in arts:
        ht = arts["hand_track"]
        if ht.has("joints_cam"):
            kw.update(joints=ht.array("joints_cam"), joints_in_camera=True)
        elif ht.has("joints"):
            kw["joints"] = ht.array("joints")
        if "joints" in kw and ht.has("valid"):
            kw["hand_valid"] = ht.array("valid")
    if "contact_annotate" in arts and arts["contact_annotate"].has("contacts"):
        kw["contacts"] = arts["contact_annotate"].array("contacts")
    return render_overlay_video(
        src.frames("left"), out_path, src.fps, src.K, n_frames=src.n_frames, T_world_from_cam=src.T_world_from_cam,
        names=names, **kw,
    )
