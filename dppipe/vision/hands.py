"""Hand landmarks from video (MediaPipe Tasks HandLandmarker, VIDEO mode) and the hand-track pipeline:
detect in every view, move the fingertips to the skin's end (`refine_tips`), pick one hand per frame,
triangulate (stereo) or lift (depth), decide handedness from geometry, estimate the sequence's shape,
and fit the fixed-shape hand model (`handmodel`).

Handedness. MediaPipe's Left/Right label comes from a classifier that is unreliable on rendered and
dorsal views. We decide it from the 3D geometry instead (`handmodel.chirality_score`): fingers flex
only towards the palm, and (index knuckle - pinky knuckle) × (middle knuckle - wrist) points out of the
palm of a right hand but out of the back of a left one, so the sign of the fingers' curl along that
normal tells the two apart. It is evaluated on the best metric 3D joints available (triangulated with
stereo, depth-lifted with a sensor, else the detector's own 3D landmarks) and decided once per
sequence by the median over frames. Only when the hand never curls enough to tell (|median| below a
margin) does the majority MediaPipe label decide, and `handedness_source` says so.

Scale on mono video without depth. Nothing in one image fixes metric size: a small near hand and a
large far one look the same. There the shape's scale is MediaPipe's metric world landmarks, i.e. the
network's learned prior of an adult hand, and the output is flagged `scale_source: "prior"`: depths
(and so the 3D keypoints) are right only as far as the person's hand matches that prior. The shape's
proportions there come from the landmarks' pixels lifted to the network's relative depths (`prior_shape`),
so that the fixed shape can reach the pixels. The fixed shape still removes the frame-to-frame scale
jitter. With stereo the scale is triangulated, with RGB-D
it comes from the depth sensor.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import warnings
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from dppipe.vision import handmodel as hm

Progress = Callable[[float, str], None]


@dataclasses.dataclass
class Candidate:
    uv: np.ndarray  # (21, 2) pixels
    world: np.ndarray  # (21, 3) metres, detector's camera-aligned frame around the hand centre
    score: float
    label: str  # MediaPipe's 'Left' / 'Right'
    uv_detector: np.ndarray | None = None  # (21, 2) the detector's own pixels where `uv` was refined
    finger_skin: np.ndarray | None = None  # (5,) `finger_skin_share`: how much of each finger looks like the hand's skin


@contextlib.contextmanager
def native_logs_held():
    """Hold what native code writes to fd 2 while the block runs; show it only if the block fails.

    LiteRT under mediapipe prints INFO lines and alignment warnings straight to fd 2 when a landmarker is
    made, first runs and is closed (two views per episode: hundreds of lines in a run, over the progress
    bars). `DPPIPE_NATIVE_LOGS=1` lets them through."""
    if os.environ.get("DPPIPE_NATIVE_LOGS") == "1":
        yield
        return
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        failed = False
        try:
            yield
        except BaseException:
            failed = True
            raise
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if failed:
                held.seek(0)
                sys.stderr.write(held.read().decode(errors="replace"))
                sys.stderr.flush()


class HandLandmarker:
    """A thin wrapper over mediapipe's HandLandmarker in VIDEO mode (one per view)."""

    def __init__(self, model_path: str | Path, num_hands: int = 2, min_detection: float = 0.5,
                 min_presence: float = 0.5, min_tracking: float = 0.5):  # fmt: skip
        from dppipe.errors import require_package

        require_package("mediapipe", "the mediapipe hand backend")
        from mediapipe.tasks.python import BaseOptions, vision

        opts = vision.HandLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(model_path)),
            running_mode=vision.RunningMode.VIDEO,
            num_hands=num_hands,
            min_hand_detection_confidence=min_detection,
            min_hand_presence_confidence=min_presence,
            min_tracking_confidence=min_tracking,
        )
        with native_logs_held():
            self._lm = vision.HandLandmarker.create_from_options(opts)
        self._last_ms = -1
        self._first = True  # the first call logs its set-up warnings

    def detect(self, rgb: np.ndarray, t_ms: int, refine: bool = False) -> list[Candidate]:
        """Hands in one RGB frame at time `t_ms`; `refine` moves the fingertips to the end of the finger
        on the skin (`refine_tips`)."""
        import mediapipe as mp

        t_ms = max(int(t_ms), self._last_ms + 1)  # VIDEO mode needs strictly increasing timestamps
        self._last_ms = t_ms
        h, w = rgb.shape[:2]
        img = mp.Image(image_format=mp.ImageFormat.SRGB, data=np.ascontiguousarray(rgb))
        first, self._first = self._first, False
        with native_logs_held() if first else contextlib.nullcontext():
            res = self._lm.detect_for_video(img, t_ms)
        out = []
        for lms, wlms, cats in zip(res.hand_landmarks, res.hand_world_landmarks, res.handedness):
            uv = np.array([[p.x * w, p.y * h] for p in lms], dtype=np.float64)
            raw = None
            if refine:
                raw, uv = uv, refine_tips(rgb, uv)[0]
            world = np.array([[p.x, p.y, p.z] for p in wlms], dtype=np.float64)
            skin = finger_skin_share(rgb, uv if raw is None else raw)
            out.append(Candidate(uv, world, float(cats[0].score), cats[0].category_name, raw, skin))
        return out

    def close(self) -> None:
        if self._lm is not None:
            with native_logs_held():
                self._lm.close()
            self._lm = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def detect_video(
    frames: Iterable[tuple[int, np.ndarray]],
    n_frames: int,
    fps: float,
    model_path: str | Path,
    num_hands: int = 1,
    progress: Progress | None = None,
    what: str = "left",
    refine_tips: bool = False,
) -> list[list[Candidate]]:
    """Candidates per frame index (frames missing from the iterator, e.g. undecodable, get none).

    In VIDEO mode MediaPipe runs its palm detector only while it tracks fewer than `num_hands` hands:
    with one hand in view, `num_hands=2` runs the detector on every frame (twice the cost of
    `num_hands=1`, which tracks the hand from frame to frame with the landmark model alone)."""
    out: list[list[Candidate]] = [[] for _ in range(n_frames)]
    with HandLandmarker(model_path, num_hands=num_hands) as lm:
        for i, rgb in frames:
            if i >= n_frames:
                break
            out[i] = lm.detect(rgb, round(i * 1000.0 / fps), refine=refine_tips)
            if progress and i % 10 == 0:
                progress(i / max(n_frames, 1), f"hand landmarks ({what} view)")
    return out


# --- fingertips on the skin --------------------------------------------------------------------------

TIPS = (4, 8, 12, 16, 20)


def _bilinear(img: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(H, W, C) image sampled at (N, 2) float pixel positions -> (N, C) float32; positions are clamped."""
    h, w = img.shape[:2]
    x = np.clip(pts[:, 0], 0, w - 1.001)
    y = np.clip(pts[:, 1], 0, h - 1.001)
    x0, y0 = x.astype(int), y.astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    def px(yy, xx):
        return img[yy, xx].astype(np.float32)  # only the sampled pixels, not the whole image

    top = px(y0, x0) * (1 - fx) + px(y0, x0 + 1) * fx
    bot = px(y0 + 1, x0) * (1 - fx) + px(y0 + 1, x0 + 1) * fx
    return top * (1 - fy) + bot * fy


def refine_tips(rgb: np.ndarray, uv: np.ndarray, max_ext: float = 0.6, min_px: float = 4.0,
                delta_e: float = 14.0, step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Move each fingertip landmark to the end of the finger on the skin, in the image.

    The detector's tip landmark sits inside the fingertip (on rendered hands 9-12 mm short of the end of
    the skin), whereas the tip keypoint of MANO (fingertip vertices 744/320/443/554/671) and OpenPose is
    on the skin at the end of the finger. From the tip we march outwards along the distal segment's image
    direction (previous joint -> tip) until the colour leaves the finger's own colour (CIE Lab distance
    above `delta_e` from the median colour sampled along that segment, for two samples in a row): that
    is where the skin ends. A tip is left as it is when the segment is shorter than `min_px` in the image
    (the finger points at the camera, its silhouette end is not its tip), when the tip itself does not
    look like the finger, or when no end is found within `max_ext` times the segment's image length
    (the finger ends in front of skin or something of its colour).

    Returns the refined (21, 2) landmarks and the extension per tip in pixels (5,), 0 where unchanged.
    """
    import cv2

    out = uv.copy()
    nt = len(TIPS)
    ext = np.zeros(nt)
    h, w = rgb.shape[:2]
    tips, bases = uv[list(TIPS)], uv[[t - 1 for t in TIPS]]
    seg = tips - bases  # (5, 2)
    L = np.linalg.norm(seg, axis=-1)
    ok = np.isfinite(L) & (L >= min_px)
    if not ok.any():
        return out, ext
    d = np.where(ok[:, None], seg / np.maximum(L, 1e-9)[:, None], 0.0)
    n_ref, n_out = 6, int(np.ceil(max_ext * float(L[ok].max()) / step)) + 2
    s = np.arange(n_out) * step  # (S,) distance from the tip, px
    ref = np.nan_to_num(bases[:, None] + seg[:, None] * np.linspace(0.35, 0.9, n_ref)[None, :, None])
    march = np.nan_to_num(tips[:, None] + d[:, None] * s[None, :, None])  # (5, S, 2)
    P = np.concatenate([ref, march], axis=1).reshape(-1, 2)
    col = (_bilinear(rgb, P) * (1 / 255)).astype(np.float32)
    lab = cv2.cvtColor(col[None], cv2.COLOR_RGB2Lab)[0].reshape(nt, n_ref + n_out, 3)
    dist = np.linalg.norm(lab[:, n_ref:] - np.median(lab[:, :n_ref], axis=1)[:, None], axis=-1)  # (5, S)
    inside = (march[..., 0] >= 0) & (march[..., 0] <= w - 1) & (march[..., 1] >= 0) & (march[..., 1] <= h - 1)
    off = dist > delta_e
    stop = off[:, :-1] & off[:, 1:] & inside[:, 1:]  # (5, S-1): two samples in a row off the finger's colour
    first = np.where(stop.any(1), stop.argmax(1), n_out)
    e = np.maximum(s[np.minimum(first, n_out - 1)] - 0.5 * step, 0.0)
    good = ok & ~off[:, 0] & (first < n_out) & (e <= max_ext * np.where(ok, L, 0))
    ext[good] = e[good]
    out[[TIPS[k] for k in np.flatnonzero(good)]] = tips[good] + d[good] * e[good, None]
    return out, ext


def _lab(rgb: np.ndarray, pts: np.ndarray) -> np.ndarray:
    import cv2

    col = (_bilinear(rgb, pts) * (1 / 255)).astype(np.float32)
    return cv2.cvtColor(col[None], cv2.COLOR_RGB2Lab)[0]


def finger_skin_share(rgb: np.ndarray, uv: np.ndarray, delta_e: float = 20.0) -> np.ndarray:
    """(5,) per digit [thumb, index, middle, ring, pinky]: the share of points along its distal part
    (PIP -> DIP -> tip landmarks; the thumb's MCP -> IP -> tip) whose colour is within CIE Lab `delta_e` of
    the hand's skin, the median colour sampled over the palm (between the wrist and the knuckles).

    Near 1: the finger is seen (or something skin-coloured lies where the detector put it); low: the
    detector put it over something else, mostly the grasped object in front of it. It cannot tell a finger
    hidden behind the hand itself (a thumb under the palm in an egocentric view lands on the back of the
    hand and scores 1). Landmarks outside the image count as not seen."""
    if not np.isfinite(uv).all():
        return np.zeros(5)
    h, w = rgb.shape[:2]
    f = np.array([0.3, 0.5, 0.7])
    palm = np.concatenate([uv[0] + (uv[k] - uv[0]) * f[:, None] for k in (5, 9, 13, 17)]
                          + [uv[5] + (uv[17] - uv[5]) * f[:, None]])  # fmt: skip
    s = np.linspace(0.0, 1.0, 5, endpoint=False)[None, :, None]
    t = np.array(TIPS)
    a, b, c = uv[t - 2][:, None], uv[t - 1][:, None], uv[t][:, None]  # (5, 1, 2) each
    pts = np.concatenate([a + (b - a) * s, b + (c - b) * s, c], axis=1)  # (5, 11, 2)
    lab = _lab(rgb, np.concatenate([palm, pts.reshape(-1, 2)]))  # one colour conversion for all
    ref = np.median(lab[: len(palm)], axis=0)
    near = np.linalg.norm(lab[len(palm):] - ref, axis=-1).reshape(5, -1) < delta_e
    inside = (pts[..., 0] >= 0) & (pts[..., 0] <= w - 1) & (pts[..., 1] >= 0) & (pts[..., 1] <= h - 1)
    return np.mean(near & inside, axis=1)


# --- choosing one hand per frame ---------------------------------------------------------------------


def select_track(cands: list[list[Candidate]], side: str = "auto") -> list[Candidate | None]:
    """One candidate per frame: the one nearest the previous choice (wrist and centroid in pixels,
    relative to the hand's size); the track starts at the most confident, largest detection.

    `side` 'right' / 'left' admits only detections whose own 3D landmarks do not contradict that
    handedness (per-detection chirality; a flat hand that decides nothing is admitted).
    """
    def admitted(c: Candidate) -> bool:
        if side == "auto":
            return True
        s = float(hm.chirality_score(c.world))
        return abs(s) < 0.05 or (s > 0) == (side == "right")

    def size(c: Candidate) -> float:
        return float(np.linalg.norm(c.uv.max(0) - c.uv.min(0)))

    pool = [[c for c in cs if admitted(c)] for cs in cands]
    chosen: list[Candidate | None] = [None] * len(pool)
    start = None
    best = -1.0
    for i, cs in enumerate(pool):
        for c in cs:
            if c.score * size(c) > best:
                best, start = c.score * size(c), i
        if start is not None and i > start + 5:
            break
    if start is None:
        return chosen
    chosen[start] = max(pool[start], key=lambda c: c.score * size(c))

    def nearest(cs: list[Candidate], ref: Candidate) -> Candidate | None:
        if not cs:
            return None
        scale = max(size(ref), 1.0)
        d = [(np.linalg.norm(c.uv[0] - ref.uv[0]) + np.linalg.norm(c.uv.mean(0) - ref.uv.mean(0))) / scale for c in cs]
        k = int(np.argmin(d))
        return cs[k] if d[k] < 1.5 or len(cs) == 1 else None

    for direction in (1, -1):
        ref = chosen[start]
        i = start + direction
        while 0 <= i < len(pool):
            c = nearest(pool[i], ref)
            chosen[i] = c
            if c is not None:
                ref = c
            i += direction
    return chosen


def stack_track(track: list[Candidate | None]) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str | None]]:
    """uv (T, 21, 2), world (T, 21, 3), score (T,) with NaN / 0 where no hand, labels."""
    T = len(track)
    uv = np.full((T, 21, 2), np.nan)
    world = np.full((T, 21, 3), np.nan)
    score = np.zeros(T)
    labels: list[str | None] = [None] * T
    for i, c in enumerate(track):
        if c is not None:
            uv[i], world[i], score[i], labels[i] = c.uv, c.world, c.score, c.label
    return uv, world, score, labels


# --- stereo -------------------------------------------------------------------------------------------


def _stack_skin(track: list[Candidate | None]) -> np.ndarray:
    """(T, 5) finger skin shares of a track, NaN where no hand or none measured."""
    out = np.full((len(track), 5), np.nan)
    for i, c in enumerate(track):
        if c is not None and c.finger_skin is not None:
            out[i] = c.finger_skin
    return out


def _best_view(per_view: list[np.ndarray]) -> np.ndarray:
    """Per frame and digit the highest share over the views (the digit is seen if any view sees it);
    NaN where no view measured it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy warns of all-NaN frames (no hand)
        return np.nanmax(np.stack(per_view), axis=0)


def undistort_px(uv: np.ndarray, K: np.ndarray, dist: list[float] | None) -> np.ndarray:
    """Undistorted pixel coordinates (same K); identity without distortion coefficients."""
    if not dist or not np.any(dist):
        return uv
    import cv2

    flat = uv.reshape(-1, 1, 2)
    ok = np.isfinite(flat).all(-1).ravel()
    out = np.full_like(flat, np.nan)
    if ok.any():
        out[ok] = cv2.undistortPoints(flat[ok].astype(np.float64), K, np.asarray(dist, np.float64), P=K)
    return out.reshape(uv.shape)


def fundamental(K_l: np.ndarray, K_r: np.ndarray, T_r_from_l: np.ndarray) -> np.ndarray:
    R, t = T_r_from_l[:3, :3], T_r_from_l[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(K_r).T @ tx @ R @ np.linalg.inv(K_l)


def epipolar_px(F: np.ndarray, uv_l: np.ndarray, uv_r: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance per point (..., N) in pixels."""
    hl = np.concatenate([uv_l, np.ones_like(uv_l[..., :1])], -1)
    hr = np.concatenate([uv_r, np.ones_like(uv_r[..., :1])], -1)
    lr = hl @ F.T  # lines in the right image
    ll = hr @ F  # lines in the left image
    num = np.abs(np.sum(hr * lr, -1))
    return 0.5 * (num / np.hypot(lr[..., 0], lr[..., 1]) + num / np.hypot(ll[..., 0], ll[..., 1]))


def triangulate(uv_l: np.ndarray, uv_r: np.ndarray, K_l: np.ndarray, K_r: np.ndarray, T_r_from_l: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of matched pixels (..., 2) -> points (..., 3) in the left camera frame."""
    P1 = K_l @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = K_r @ T_r_from_l[:3, :]
    shp = uv_l.shape[:-1]
    a = uv_l.reshape(-1, 2)
    b = uv_r.reshape(-1, 2)
    A = np.stack([
        a[:, 0:1] * P1[2] - P1[0], a[:, 1:2] * P1[2] - P1[1],
        b[:, 0:1] * P2[2] - P2[0], b[:, 1:2] * P2[2] - P2[1],
    ], axis=1)  # (N, 4, 4)  # fmt: skip
    out = np.full((a.shape[0], 3), np.nan)
    ok = np.isfinite(A).all(axis=(1, 2))
    if ok.any():
        _, _, Vt = np.linalg.svd(A[ok])
        X = Vt[:, -1]
        out[ok] = X[:, :3] / X[:, 3:4]
    return out.reshape(*shp, 3)


def match_right(left: list[Candidate | None], right: list[list[Candidate]], F: np.ndarray,
                max_epi_frac: float = 0.08) -> list[Candidate | None]:  # fmt: skip
    """For each chosen left-view hand, the right-view detection on its epipolar lines (mean symmetric
    epipolar distance under `max_epi_frac` of the hand's size in pixels), or None."""
    out: list[Candidate | None] = []
    for lc, rcs in zip(left, right):
        if lc is None or not rcs:
            out.append(None)
            continue
        size = max(float(np.linalg.norm(lc.uv.max(0) - lc.uv.min(0))), 1.0)
        d = [float(np.mean(epipolar_px(F, lc.uv, rc.uv))) for rc in rcs]
        k = int(np.argmin(d))
        out.append(rcs[k] if d[k] < max_epi_frac * size else None)
    return out


def lift_depth(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, win: int = 2) -> np.ndarray:
    """(21, 2) pixels + (H, W) depth in metres -> (21, 3) points; NaN where depth is missing (0/NaN)."""
    H, W = depth.shape
    out = np.full((uv.shape[0], 3), np.nan)
    for j, (u, v) in enumerate(uv):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        x, y = int(round(u)), int(round(v))
        patch = depth[max(0, y - win): y + win + 1, max(0, x - win): x + win + 1]
        vals = patch[np.isfinite(patch) & (patch > 0)]
        if vals.size == 0:
            continue
        z = float(np.median(vals))
        out[j] = [(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z]
    return out


# --- the whole hand track --------------------------------------------------------------------------


def prior_shape(world: np.ndarray, uv: np.ndarray, K: np.ndarray, side: str) -> hm.SkeletonShape:
    """The sequence's shape where nothing metric is measured (mono video without depth): its proportions from
    the detector's landmarks lifted along their viewing rays (`handmodel.lift_along_rays`: the pixels kept,
    the depths from the detector's 3D), its size from the detector's own 3D landmarks (the learned hand-size
    prior: the lift of each frame, and then the shape's total bone length, scaled to theirs).

    Taken from the 3D landmarks alone, the shape disagrees with the detector's pixels, and a fit
    with a fixed shape cannot reach them: on single labelled images the fitted hand's 2D error was 1.2-1.5
    times MediaPipe's, with a short focal length beyond the norm check (`FitWeights.max_norm_error`)."""
    T = len(world)
    lifted = np.full((T, 21, 3), np.nan)
    for t in np.flatnonzero(np.isfinite(world).all(axis=(1, 2)) & np.isfinite(uv).all(axis=(1, 2))):
        lifted[t] = hm.lift_along_rays(world[t], uv[t], K)
    with np.errstate(invalid="ignore", divide="ignore"):
        size = hm.bone_lengths(world).sum(-1) / hm.bone_lengths(lifted).sum(-1)
    ok = np.isfinite(size) & (size > 0)
    if not ok.any():
        return hm.estimate_shape(world, side, "prior")
    lifted = lifted[ok] * size[ok, None, None]
    shape = hm.estimate_shape(lifted, side, "prior")
    ref = hm.estimate_shape(world, side, "prior").bone_lengths.sum()
    return dataclasses.replace(shape, bone_lengths=shape.bone_lengths * (ref / shape.bone_lengths.sum()))


@dataclasses.dataclass
class TrackResult:
    fit: hm.HandFit
    shape: hm.SkeletonShape
    handedness_source: str  # geometry | mediapipe-label | given | none (no detection)
    handedness_info: dict
    raw_world: np.ndarray  # (T, 21, 3) detector 3D landmarks, left view (NaN where none)
    raw_placed: np.ndarray  # (T, 21, 3) those landmarks placed in the camera frame (per-frame scale)
    xyz: np.ndarray | None  # (T, 21, 3) triangulated / depth-lifted joints, or None
    detected: np.ndarray  # (T,) hand found in the left view
    detected_right: np.ndarray | None
    labels: list[str | None]
    mirrored: np.ndarray | None = None  # (T,) detections rejected as the other hand's geometry (`mirror_margin`)
    finger_skin: np.ndarray | None = None  # (T, 5) `finger_skin_share`, the best view per digit; NaN where no hand
    uv_left: np.ndarray | None = None  # (T, 21, 2) the left view's landmarks of every detection (mirrored and one-view ones too)


def track_from_candidates(
    left: list[list[Candidate]],
    K: np.ndarray,
    right: list[list[Candidate]] | None = None,
    K_right: np.ndarray | None = None,
    T_right_from_left: np.ndarray | None = None,
    depth_xyz: np.ndarray | None = None,
    side: str = "auto",
    model: str = "skeleton",
    mano_path: str | Path | None = None,
    weights: hm.FitWeights = hm.FitWeights(),
    both_views: bool = True,
    mirror_margin: float | None = None,
    progress: Progress | None = None,
) -> TrackResult:
    """From per-frame detector candidates to the fitted fixed-shape hand (left camera frame).

    `depth_xyz` (T, 21, 3): optional depth-lifted joints (see `lift_depth`) for RGB-D sources; it is
    used only where it is finite. With stereo and `both_views`, a frame whose hand the right view did
    not confirm (no detection on the epipolar lines) is not fitted: one view alone cannot fix its depth
    (on synthesized demonstrations such frames came out 10-45 cm too deep while the hand was occluded
    by the grasped object), so it stays invalid instead of being guessed.
    """
    track = select_track(left, side)
    uv_l, world, score, labels = stack_track(track)
    skin_views = [_stack_skin(track)]
    uv_seen = uv_l  # the left view's landmarks, whatever the stereo check decides
    T = len(track)
    views = [hm.View(K)]
    uv_views = [uv_l]
    xyz = None
    scale_source = "prior"
    det_r = None
    if right is not None:
        if K_right is None or T_right_from_left is None:
            raise ValueError("stereo needs the right intrinsics and T_right_from_left")
        F = fundamental(K, K_right, T_right_from_left)
        rtrack = match_right(track, right, F)
        uv_r, _, score_r, _ = stack_track(rtrack)
        skin_views.append(_stack_skin(rtrack))
        det_r = np.isfinite(uv_r).all(axis=(1, 2))
        views.append(hm.View(K_right, T_right_from_left))
        uv_views.append(uv_r)
        if both_views:
            uv_l = np.where(det_r[:, None, None], uv_l, np.nan)
            uv_views[0] = uv_l
        xyz = triangulate(uv_l, uv_r, K, K_right, T_right_from_left)
        bad = ~(xyz[..., 2] > 0.05).all(-1) | ~(xyz[..., 2] < 5.0).all(-1)
        xyz[bad] = np.nan
        scale_source = "triangulated"
    elif depth_xyz is not None:
        xyz = np.asarray(depth_xyz, dtype=np.float64)
        scale_source = "depth"
    detected = np.array([c is not None for c in track], bool)  # the left view found the hand

    # the shape: bone lengths (and palm layout) from the best metric 3D per frame, medians
    if scale_source == "depth":
        # sensor depth sees the skin, not the joint centres, and fingers occlude each other: take only
        # the palm's size from it and the proportions from the detector
        pal = [5, 9, 13, 17]
        d_lift = np.linalg.norm(xyz[:, pal] - xyz[:, :1], axis=-1)
        d_rel = np.linalg.norm(world[:, pal] - world[:, :1], axis=-1)
        ratio = np.nanmedian(d_lift / d_rel, axis=1)
        s = float(np.nanmedian(ratio)) if np.isfinite(ratio).any() else 1.0
        if not np.isfinite(ratio).any():
            scale_source = "prior"
        metric = world * s
    elif scale_source == "triangulated" and np.isfinite(xyz).all(axis=(1, 2)).sum() >= 3:
        metric = xyz
    else:
        scale_source = "prior"  # mono, or stereo that never triangulated: the detector's hand-size prior
        metric = world

    # handedness from geometry on the best 3D available
    geo = xyz if (xyz is not None and np.isfinite(xyz).all(axis=(1, 2)).sum() >= 3 and scale_source == "triangulated") else world
    if side in ("left", "right"):
        handedness, source, info = side, "given", {}
    else:
        handedness, info = hm.decide_handedness(geo)
        source = "geometry"
        if handedness is None:
            votes = [lab for lab in labels if lab]
            handedness = "left" if votes and votes.count("Left") > votes.count("Right") else "right"
            source = "mediapipe-label" if votes else "none"  # no detection: nothing says which hand

    # a detection whose own geometry is that of the other hand is a mirrored one (MediaPipe took the back
    # of a curled hand for the palm of the other hand: thumb and pinky change sides): it is not fitted and
    # stays invalid, and it counts for neither the shape nor the start of its neighbours
    raw_world, uv_seen_raw = world, uv_seen
    mirrored = np.zeros(T, bool)
    if mirror_margin is not None:
        sgn = 1.0 if handedness == "right" else -1.0
        with np.errstate(invalid="ignore"):
            mirrored = np.asarray(sgn * hm.chirality_score(geo) < -mirror_margin)
        if mirrored.any():
            drop = mirrored[:, None, None]
            uv_views = [np.where(drop, np.nan, u) for u in uv_views]
            uv_seen = np.where(drop, np.nan, uv_seen)
            world = np.where(drop, np.nan, world)
            metric = np.where(drop, np.nan, metric)
            if xyz is not None:
                xyz = np.where(drop, np.nan, xyz)

    if not detected.any():
        shape = hm.SkeletonShape(hm.DEFAULT_BONE_LENGTHS.copy(), scale_source="default")
        fit = hm.fit_sequence(hm.HandObservations(uv_views, None, None, score), views,
                              hm.SkeletonModel(shape), handedness, weights)  # fmt: skip
        return TrackResult(fit, shape, source, info, world, world.copy(), xyz, detected, det_r, labels, mirrored,
                           _best_view(skin_views), uv_seen_raw)  # fmt: skip

    if scale_source == "prior":
        shape = prior_shape(world, uv_seen, K, handedness)
    else:
        shape = hm.estimate_shape(metric, handedness, scale_source)
    if model == "mano":
        from dppipe.vision.mano import ManoHand, load_mano

        hand_model = ManoHand(load_mano(mano_path), target_lengths=shape.bone_lengths)
    else:
        hand_model = hm.SkeletonModel(shape)

    # per-frame starting points: triangulated where possible, else the detector's 3D landmarks
    # rescaled to the sequence's shape and placed along the viewing rays
    raw_placed = np.full((T, 21, 3), np.nan)
    ratio = np.nanmedian(hm.bone_lengths(world), axis=0)
    s_fit = float(np.median(hand_model.bone_lengths() / ratio)) if np.isfinite(ratio).all() else 1.0
    init = np.full((T, 21, 3), np.nan)
    for t in np.flatnonzero(detected):
        raw_placed[t] = hm.place_relative(raw_world[t], uv_seen_raw[t], K, 1.0)
        if not mirrored[t]:
            init[t] = hm.place_relative(world[t], uv_seen[t], K, s_fit)
    if xyz is not None and scale_source == "triangulated":
        tri_ok = np.isfinite(xyz).all(axis=(1, 2))
        init[tri_ok] = xyz[tri_ok]
    obs = hm.HandObservations(uv_views, xyz, world, score)
    fit = hm.fit_sequence(obs, views, hand_model, handedness, weights, init_xyz=init, progress=progress)
    return TrackResult(fit, shape, source, info, raw_world, raw_placed, xyz, detected, det_r, labels, mirrored,
                       _best_view(skin_views), uv_seen_raw)  # fmt: skip
