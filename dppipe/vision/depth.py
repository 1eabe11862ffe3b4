"""Depth where it is needed, and object masks lifted to 128 points each in the world frame.

Depth sources:

- `stereo`: OpenCV semi-global block matching (SGBM, 3-way) on the rectified pair, computed only inside
  regions of interest (the boxes of the masks, and of the hand if given), with the disparity search
  range set from the calibration and the expected working distance: d = fx * baseline / z, so
  [z_min, z_max] gives [fx b / z_max, fx b / z_min]. A pair that is not already rectified (a rotation or
  vertical offset between the views, or lens distortion) is rectified with cv2.stereoRectify first, and
  points are rotated back into the original left camera frame. A left-right consistency check
  (`SGBMConfig.lr_check_px`, on by default; it costs a second, wider SGBM pass, about twice the stereo
  time) drops the pixels the right camera cannot see: beside a nearer surface (the hand reaching for
  the object) they have no true match, and SGBM gives them the nearer surface's disparity, most of all
  on plain, textureless objects. Pixels within half a block of the nearer surface's edge can pass the
  check (their block straddles the edge in both views); the outlier removal at lifting drops most.
- `depth-anything`: transformers' Depth Anything with a *metric* checkpoint (metres per pixel).
- `sensor`: depth frames recorded with the video (RGB-D).

Lifting (`lift_mask`): the mask (eroded by a pixel or two, so that boundary pixels that see the
background do not leak in) gives candidate pixels; those with finite depth inside the working range are
lifted with the intrinsics, outliers are removed (open3d's statistical outlier removal), and 128 points
are sampled uniformly (or by farthest-point sampling) and transformed by T_world_from_cam. Fewer than
`min_points` valid points make the object invalid in that frame: its points are NaN, never guessed.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from pydantic import Field

from dppipe.errors import ConfigError, StageError
from dppipe.manifest import Frozen
from dppipe.vision.vitra import project

N_POINTS = 128
"""Points per object per frame (paper: 128 points sampled uniformly from each mask)."""

Box = tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive), pixels


# --- stereo ------------------------------------------------------------------------------------------


def disparity_range(fx: float, baseline_m: float, z_min_m: float, z_max_m: float) -> tuple[int, int]:
    """(min_disparity, num_disparities) in pixels covering depths [z_min, z_max]; num is a multiple of 16."""
    if baseline_m is None or not baseline_m > 0:
        raise StageError(f"stereo depth needs a positive baseline; the calibration gives {baseline_m!r}")
    if not 0 < z_min_m < z_max_m:
        raise ConfigError(f"working distance must satisfy 0 < z_min < z_max; got {z_min_m}, {z_max_m}")
    d_lo = fx * baseline_m / z_max_m
    d_hi = fx * baseline_m / z_min_m
    lo = max(0, int(math.floor(d_lo)) - 1)
    num = int(math.ceil((d_hi - lo + 2) / 16.0)) * 16
    return lo, max(16, num)


def _crop(img: np.ndarray, x0: int, x1: int, y0: int, y1: int) -> np.ndarray:
    """img[y0:y1, x0:x1] with zero padding where the window leaves the image."""
    h, w = img.shape[:2]
    out = np.zeros((y1 - y0, x1 - x0) + img.shape[2:], img.dtype)
    sx0, sx1, sy0, sy1 = max(0, x0), min(w, x1), max(0, y0), min(h, y1)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = img[sy0:sy1, sx0:sx1]
    return out


@dataclasses.dataclass(frozen=True)
class SGBMConfig:
    block_size: int = 5
    uniqueness: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    lr_check_px: float | None = 1.0
    """Left-right consistency: also match the right view against the left and drop left pixels whose
    disparity the right view does not confirm within this many pixels (None: SGBM's own check only)."""


def _sgbm(num_disp: int, cfg: SGBMConfig):
    import cv2

    bs = cfg.block_size
    return cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=num_disp,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=cfg.disp12_max_diff,
        uniquenessRatio=cfg.uniqueness,
        speckleWindowSize=cfg.speckle_window,
        speckleRange=cfg.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def _as_disparity(raw: np.ndarray) -> np.ndarray:
    d = raw.astype(np.float32) / 16.0
    d[(raw < 0) | (d <= 0)] = np.nan
    return d


def disparity_in_box(
    left_gray: np.ndarray,
    right_gray: np.ndarray,
    box: Box,
    min_disp: int,
    num_disp: int,
    cfg: SGBMConfig = SGBMConfig(),
) -> np.ndarray:
    """Disparity (pixels, float32, NaN where SGBM found none) of the left pixels inside `box`.

    The left crop starts `num_disp` columns before the box, so that every pixel in the box has its whole
    search range; the right crop is the same window shifted left by `min_disp`, so SGBM searches
    [0, num_disp) and the true disparity is that plus `min_disp`.

    With `cfg.lr_check_px`, the right view is matched too (SGBM on the mirrored pair, for the right
    pixels that the box's pixels land on, over the same disparity range: a range narrowed to the
    disparities found in the box lets wrong matches confirm each other), and a left pixel x keeps its
    disparity d only if the right pixel x - d has a disparity within `lr_check_px` of d. This is the
    standard occlusion test: a background pixel beside a nearer object (here, typically the hand) that
    the right camera cannot see has no true match, and SGM's smoothing or the block's overlap with the
    nearer object gives it the nearer disparity (foreground fattening); the right view, which sees
    background there, does not confirm it."""
    x0, y0, x1, y1 = box
    m = cfg.block_size // 2 + 2
    a = x0 - num_disp
    b = x1 + 2 * m  # a few columns past the box: SGBM's border and left-right check need them
    L = _crop(left_gray, a, b, y0 - m, y1 + m)
    R = _crop(right_gray, a - min_disp, b - min_disp, y0 - m, y1 + m)
    sgbm = _sgbm(num_disp, cfg)
    rows = slice(m, m + (y1 - y0))
    d = _as_disparity(sgbm.compute(L, R)[rows, num_disp : num_disp + (x1 - x0)])  # crop disparity, box pixels
    if cfg.lr_check_px is not None and np.isfinite(d).any():
        D = d + min_disp  # image disparity of the box pixels
        xr = x0 + np.arange(x1 - x0)[None, :] - D  # the right pixels they land on
        rx0 = int(np.floor(np.nanmin(xr))) - m
        rx1 = int(np.ceil(np.nanmax(xr))) + 1 + m
        # the right window, and the left one shifted by min_disp, num_disp columns wider so that every right
        # pixel has its whole search range; mirrored, the right view is the reference and its matches lie
        # to its (mirrored) left
        R2 = _crop(right_gray, rx0, rx1 + num_disp, y0 - m, y1 + m)
        L2 = _crop(left_gray, rx0 + min_disp, rx1 + num_disp + min_disp, y0 - m, y1 + m)
        raw = sgbm.compute(np.ascontiguousarray(R2[:, ::-1]), np.ascontiguousarray(L2[:, ::-1]))[rows, ::-1]
        dr = np.where(raw >= 0, raw.astype(np.float32) / 16.0 + min_disp, np.nan)
        h, w = d.shape
        q = np.round(np.where(np.isfinite(xr), xr, rx0)).astype(np.int64) - rx0
        back = dr[np.arange(h)[:, None], np.clip(q, 0, dr.shape[1] - 1)]
        with np.errstate(invalid="ignore"):
            d[~(np.abs(back - D) <= cfg.lr_check_px)] = np.nan
    return d + min_disp


def merge_boxes(boxes: Sequence[Box], slack: float = 1.3) -> list[Box]:
    """Merge boxes whose union box costs less than `slack` times their separate areas."""
    out = [tuple(b) for b in boxes if b[2] > b[0] and b[3] > b[1]]
    changed = True
    while changed and len(out) > 1:
        changed = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                u = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                area = lambda r: (r[2] - r[0]) * (r[3] - r[1])  # noqa: E731
                if area(u) <= slack * (area(a) + area(b)):
                    out[i] = u
                    del out[j]
                    changed = True
                    break
            if changed:
                break
    return out


class StereoDepth:
    """Depth of selected left-view pixels from a stereo pair, computed in regions of interest.

    `K_left`: 3x3 intrinsics of the left view; `T_right_from_left`: 4x4; distortion (OpenCV coefficients)
    of each view or None. With no rotation, no vertical offset, no distortion and equal intrinsics the
    pair is used as it is; otherwise it is rectified first."""

    def __init__(
        self,
        K_left: np.ndarray,
        T_right_from_left: np.ndarray,
        size: tuple[int, int],
        z_range_m: tuple[float, float] = (0.2, 1.5),
        K_right: np.ndarray | None = None,
        dist_left: Sequence[float] | None = None,
        dist_right: Sequence[float] | None = None,
        roi_margin_px: int = 8,
        sgbm: SGBMConfig = SGBMConfig(),
    ):
        import cv2

        self.size = size
        self.K = np.asarray(K_left, np.float64)
        K_right = self.K if K_right is None else np.asarray(K_right, np.float64)
        T = np.asarray(T_right_from_left, np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise StageError(f"stereo calibration: T_right_from_left must be a finite 4x4, got {T.shape}")
        t = T[:3, 3]
        baseline = float(np.linalg.norm(t))
        if baseline < 1e-6:
            raise StageError(f"stereo calibration has no baseline (|t| = {baseline:g} m); depth cannot be triangulated")
        self.margin = roi_margin_px
        self.sgbm = sgbm
        R = T[:3, :3]
        angle = math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        plain = (
            angle < 0.05
            and abs(t[1]) < 1e-3 * baseline
            and abs(t[2]) < 1e-3 * baseline
            and t[0] < 0
            and not any(dist_left or [])
            and not any(dist_right or [])
            and np.allclose(K_right, self.K)
        )
        self.rectified = plain
        if plain:
            self.P = self.K
            self.R_rect = np.eye(3)
            self.baseline = -float(t[0])
            self.maps = None
        else:
            D1 = np.asarray(dist_left if dist_left else np.zeros(5), np.float64)
            D2 = np.asarray(dist_right if dist_right else np.zeros(5), np.float64)
            R1, R2, P1, P2, _Q, _, _ = cv2.stereoRectify(
                self.K, D1, K_right, D2, size, R, t.reshape(3, 1).copy(), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
            )
            if abs(P2[1, 3]) > 1e-6 * abs(P2[0, 3]) or P2[0, 3] >= 0:
                raise StageError(
                    "stereo calibration: the right camera is not to the right of the left one "
                    f"(rectified P2 = {P2[:, 3].round(4).tolist()}); swap the views or fix T_right_from_left"
                )
            self.P, self.R_rect = P1, R1
            self.baseline = -float(P2[0, 3]) / float(P2[0, 0])
            self.D1 = D1
            self.maps = (
                cv2.initUndistortRectifyMap(self.K, D1, R1, P1, size, cv2.CV_32FC1),
                cv2.initUndistortRectifyMap(K_right, D2, R2, P2, size, cv2.CV_32FC1),
            )
        self.fx = float(self.P[0, 0])
        self.min_disp, self.num_disp = disparity_range(self.fx, self.baseline, *z_range_m)
        self.z_range = z_range_m

    # pixel mapping between the original left view and the rectified one
    def to_rectified(self, uv: np.ndarray) -> np.ndarray:
        if self.maps is None:
            return np.asarray(uv, np.float64)
        import cv2

        pts = np.asarray(uv, np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(pts, self.K, self.D1, R=self.R_rect, P=self.P).reshape(-1, 2)

    def _rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        gl = left if left.ndim == 2 else cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
        gr = right if right.ndim == 2 else cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
        if self.maps is None:
            return gl, gr
        (l1, l2), (r1, r2) = self.maps
        return cv2.remap(gl, l1, l2, cv2.INTER_LINEAR), cv2.remap(gr, r1, r2, cv2.INTER_LINEAR)

    def points_for_pixels(
        self, left: np.ndarray, right: np.ndarray, pixel_sets: Sequence[np.ndarray], extra_boxes: Sequence[Box] = ()
    ) -> list[np.ndarray]:
        """For each (N, 2) array of left-view pixel coordinates (u, v), their 3D points (N, 3) in the left
        camera frame, NaN where no disparity was found or the depth is outside the working range. SGBM
        runs only inside the (merged) boxes around the pixel sets and `extra_boxes`."""
        w, h = self.size
        gl, gr = self._rectify(left, right)
        rect = [self.to_rectified(p) if len(p) else np.zeros((0, 2)) for p in pixel_sets]
        boxes = []
        for r in rect:
            if len(r):
                boxes.append(_box_of(r, self.margin, w, h))
        boxes += [tuple(int(v) for v in b) for b in extra_boxes]
        disp = np.full((h, w), np.nan, np.float32)
        for b in merge_boxes(boxes):
            x0, y0, x1, y1 = b
            disp[y0:y1, x0:x1] = disparity_in_box(gl, gr, b, self.min_disp, self.num_disp, self.sgbm)
        out = []
        for r in rect:
            if not len(r):
                out.append(np.zeros((0, 3), np.float32))
                continue
            ui = np.clip(np.round(r[:, 0]).astype(int), 0, w - 1)
            vi = np.clip(np.round(r[:, 1]).astype(int), 0, h - 1)
            d = disp[vi, ui].astype(np.float64)
            z = self.fx * self.baseline / d
            z[~((z >= self.z_range[0]) & (z <= self.z_range[1]))] = np.nan
            x = (r[:, 0] - self.P[0, 2]) * z / self.P[0, 0]
            y = (r[:, 1] - self.P[1, 2]) * z / self.P[1, 1]
            X = np.stack([x, y, z], axis=1) @ self.R_rect  # rectified -> original left frame: R^T X
            out.append(X.astype(np.float32))
        return out


def _box_of(uv: np.ndarray, margin: int, w: int, h: int) -> Box:
    x0 = int(max(0, np.floor(uv[:, 0].min()) - margin))
    y0 = int(max(0, np.floor(uv[:, 1].min()) - margin))
    x1 = int(min(w, np.ceil(uv[:, 0].max()) + 1 + margin))
    y1 = int(min(h, np.ceil(uv[:, 1].max()) + 1 + margin))
    return x0, y0, x1, y1


# --- dense depth maps (monocular, sensor) --------------------------------------------------------------


def points_from_depth(depth: np.ndarray, uv: np.ndarray, K: np.ndarray, z_range_m: tuple[float, float]) -> np.ndarray:
    """(N, 3) camera-frame points at pixels `uv` of a depth map (metres; 0/NaN = none); NaN outside range."""
    h, w = depth.shape
    ui = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    z = depth[vi, ui].astype(np.float64)
    z[~((z >= z_range_m[0]) & (z <= z_range_m[1]))] = np.nan
    x = (uv[:, 0] - K[0, 2]) * z / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1).astype(np.float32)


class DepthAnythingMetric:
    """transformers' Depth Anything (DepthAnythingForDepthEstimation) with a metric head, from a folder."""

    def __init__(self, weights: str | Path, device: str | None = None):
        from dppipe.vision.backends import load_pretrained

        self.weights = Path(weights)
        self.model, self.processor, self.device = load_pretrained(
            "depth-anything", weights, model_class="AutoModelForDepthEstimation", processor_class="AutoImageProcessor",
            device=device,
        )
        kind = getattr(self.model.config, "depth_estimation_type", None)
        if kind != "metric":
            raise StageError(
                f"depth-anything weights in {self.weights} predict {kind!r} depth; a metric checkpoint is needed "
                "(config depth_estimation_type: 'metric', e.g. Depth-Anything-V2-Metric-*)"
            )

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        """HxW float32 metres."""
        import torch

        h, w = rgb.shape[:2]
        inputs = self.processor(images=rgb, return_tensors="pt").to(self.device)
        with torch.no_grad():
            pred = self.model(pixel_values=inputs["pixel_values"].to(self.model.dtype)).predicted_depth  # (1, h', w')
        pred = torch.nn.functional.interpolate(pred[:, None].float(), size=(h, w), mode="bilinear", align_corners=False)
        return pred[0, 0].cpu().numpy().astype(np.float32)


# --- sampling and lifting -----------------------------------------------------------------------------


def farthest_point_sampling(pts: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of `n` points chosen greedily farthest from those already chosen (first one at random)."""
    N = len(pts)
    if N <= n:
        return np.concatenate([np.arange(N), rng.choice(N, n - N, replace=True)]) if N < n else np.arange(N)
    chosen = np.empty(n, np.int64)
    chosen[0] = rng.integers(N)
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for i in range(1, n):
        chosen[i] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(pts - pts[chosen[i]], axis=1))
    return chosen


def remove_outliers(pts: np.ndarray, nb_neighbors: int = 16, std_ratio: float = 2.0) -> np.ndarray:
    """Boolean inlier mask from open3d's statistical outlier removal."""
    if len(pts) <= nb_neighbors:
        return np.ones(len(pts), bool)
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    _, idx = pc.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    keep = np.zeros(len(pts), bool)
    keep[np.asarray(idx, dtype=np.int64)] = True
    return keep


@dataclasses.dataclass(frozen=True)
class LiftConfig:
    n_points: int = N_POINTS
    sampling: str = "uniform"  # or "fps"
    min_points: int = 16
    erode_px: int = 2
    max_candidates: int = 4096
    outlier_neighbors: int = 16
    outlier_std: float = 2.0


def mask_pixels(mask: np.ndarray, erode_px: int) -> np.ndarray:
    """(N, 2) float (u, v) of mask pixels, eroded by up to `erode_px`: the largest erosion that keeps at
    least half of the mask (a small or thin mask is eroded less, or not at all)."""
    m = mask.astype(bool)
    n = np.count_nonzero(m)
    if erode_px > 0 and n:
        import cv2

        for r in range(erode_px, 0, -1):
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            e = cv2.erode(m.astype(np.uint8), k).astype(bool)
            if np.count_nonzero(e) >= 0.5 * n:
                m = e
                break
    v, u = np.nonzero(m)
    return np.stack([u, v], axis=1).astype(np.float64)


def candidate_pixels(mask: np.ndarray, cfg: LiftConfig, rng: np.random.Generator) -> np.ndarray:
    uv = mask_pixels(mask, cfg.erode_px)
    if len(uv) > cfg.max_candidates:
        uv = uv[np.sort(rng.choice(len(uv), cfg.max_candidates, replace=False))]
    return uv


def sample_points(cam_pts: np.ndarray, cfg: LiftConfig, rng: np.random.Generator) -> np.ndarray | None:
    """From candidate camera-frame points (NaN = no depth): outliers removed, `n_points` sampled; None if
    fewer than `min_points` survive."""
    pts = cam_pts[np.isfinite(cam_pts).all(axis=1)]
    if len(pts) < cfg.min_points:
        return None
    pts = pts[remove_outliers(pts, cfg.outlier_neighbors, cfg.outlier_std)]
    if len(pts) < cfg.min_points:
        return None
    n = cfg.n_points
    if cfg.sampling == "fps":
        idx = farthest_point_sampling(pts, n, rng)
    else:
        idx = rng.choice(len(pts), n, replace=len(pts) < n)
    return pts[idx].astype(np.float32)


def to_world(pts_cam: np.ndarray, T_world_from_cam: np.ndarray) -> np.ndarray:
    T = np.asarray(T_world_from_cam, np.float64)
    return (pts_cam.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


PixelsToPoints = Callable[[list[np.ndarray]], list[np.ndarray]]
"""Per-object (N, 2) pixel arrays of one frame -> per-object (N, 3) camera points (NaN = no depth)."""


def lift_episode(
    masks: np.ndarray,
    valid: np.ndarray,
    depth_frames: Iterable[tuple[int, PixelsToPoints]],
    T_world_from_cam: np.ndarray,
    cfg: LiftConfig = LiftConfig(),
    seed: int = 0,
    progress: Callable[[float, str], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """(points (T, K, n, 3) float32 world, NaN where invalid; valid (T, K); stats).

    `depth_frames` yields (frame index, pixels -> camera points) for the frames that have depth; a frame it
    skips (corrupt, or one view missing) leaves its objects invalid. Sampling is seeded by (seed, t, k)."""
    T, K = valid.shape
    pts_out = np.full((T, K, cfg.n_points, 3), np.nan, np.float32)
    ok = np.zeros((T, K), bool)
    had_depth = np.zeros(T, bool)
    too_few = 0
    for t, to_points in depth_frames:
        if not 0 <= t < T:
            raise StageError(f"depth frame index {t} outside 0..{T - 1}")
        had_depth[t] = True
        ks = [k for k in range(K) if valid[t, k]]
        if not ks:
            continue
        rngs = {k: np.random.default_rng([seed, t, k]) for k in ks}
        pix = [candidate_pixels(masks[t, k], cfg, rngs[k]) for k in ks]
        cam = to_points(pix)
        for k, c in zip(ks, cam):
            s = sample_points(c, cfg, rngs[k])
            if s is None:
                too_few += 1
                continue
            pts_out[t, k] = to_world(s, T_world_from_cam[t])
            ok[t, k] = True
        if progress is not None:
            progress((t + 1) / T, f"depth-lift frame {t + 1}/{T}")
    masked = valid & had_depth[:, None]
    stats = {
        "valid_fraction": float(ok.sum() / max(1, valid.sum())),
        "object_frames_without_depth": int((valid & ~had_depth[:, None]).sum()),
        "object_frames_too_few_points": int(too_few),
        "object_frames_lifted": int(ok.sum()),
        "object_frames_with_mask_and_depth": int(masked.sum()),
    }
    return pts_out, ok, stats


def chamfer_mm(pred: np.ndarray, gt: np.ndarray) -> float:
    """Symmetric mean nearest-neighbour distance between two point sets, in mm (inputs in metres)."""
    from scipy.spatial import cKDTree

    a = pred[np.isfinite(pred).all(axis=1)]
    b = gt[np.isfinite(gt).all(axis=1)]
    if not len(a) or not len(b):
        return float("nan")
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return 1000.0 * 0.5 * (float(da.mean()) + float(db.mean()))


# --- mono: metric geometry from the table plane and the hand ---------------------------------------------


def plane_in_camera(plane_world: Sequence[float], T_world_from_cam: np.ndarray) -> tuple[np.ndarray, float]:
    """The plane n.x + d = 0 (world frame, n the unit normal out of the table top) in the camera frame,
    with n turned to face the camera (d > 0: the camera is above the table)."""
    nw = np.asarray(plane_world[:3], np.float64)
    dw = float(plane_world[3])
    s = np.linalg.norm(nw)
    if not np.isfinite(s) or s < 1e-9 or not np.isfinite(dw):
        raise ConfigError(f"table plane {list(plane_world)} has no usable normal")
    nw, dw = nw / s, dw / s
    T = np.asarray(T_world_from_cam, np.float64)
    n = T[:3, :3].T @ nw
    d = dw + float(nw @ T[:3, 3])
    return (n, d) if d > 0 else (-n, -d)


def _rays(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) rays with z = 1 through pixel centres `uv` (N, 2)."""
    return np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], axis=1)


def _on_facing_planes(rays: np.ndarray, through: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Depth (z) of each ray (N, 3; z = 1) on the vertical plane (normal to the table's `n`) through its
    point of `through` (N, 3, or one (3,) for all) that faces the camera; NaN where a ray runs parallel."""
    P = np.broadcast_to(through, rays.shape)
    h = P - (P @ n)[:, None] * n  # the horizontal part of the view direction: the plane's normal
    h = h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-9)
    den = np.einsum("ij,ij->i", h, rays)
    return np.where(den > 1e-9, np.einsum("ij,ij->i", h, P) / np.where(den > 1e-9, den, 1.0), np.nan)


def table_depth(mask: np.ndarray, K: np.ndarray, n: np.ndarray, d: float) -> np.ndarray:
    """Depth (H, W) metres, NaN outside `mask`, of an object resting on the table plane n.x + d = 0 (camera
    frame): the image is cut into lines along the table's downward direction (the image of gravity at the
    mask), the lowest mask pixel of each line touches the table (ray-plane intersection), and the line's
    pixels lie on the vertical plane through that contact point that faces the camera. An object whose
    lowest pixels reach the image border has no depth (its contact is out of view)."""
    h, w = mask.shape
    out = np.full((h, w), np.nan, np.float32)
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return out
    uv = np.stack([xs, ys], axis=1).astype(np.float64)
    rays = _rays(uv, K)
    c = _rays(uv.mean(axis=0, keepdims=True), K)[0]
    den = float(n @ c)
    if den >= -1e-9:  # the mask's centre looks at or above the horizon: no contact with the table
        return out
    Xc = c * (-d / den)
    g = project(Xc, K) - project(Xc + 0.05 * n, K)
    g /= max(np.linalg.norm(g), 1e-9)
    across = np.round(uv @ np.array([-g[1], g[0]])).astype(np.int64)
    down = uv @ g
    lines, inv = np.unique(across, return_inverse=True)
    order = np.lexsort((down, inv))  # by line, then downward: the last of each line is its lowest pixel
    last = np.r_[np.nonzero(np.diff(inv[order]))[0], len(order) - 1]
    bottom = order[last]  # one pixel index per line
    rb = rays[bottom]
    den_b = rb @ n
    # an object cut by the image border below does not show where it meets the table (and the lines beside
    # the cut end on its sides, not its base): no depth for it in this frame
    bx, by = uv[bottom, 0], uv[bottom, 1]
    if ((bx <= 2) | (bx >= w - 3) | (by <= 2) | (by >= h - 3)).any():  # a margin: lines are not exact columns
        return out
    lam = np.where(den_b < -1e-9, -d / np.where(den_b < -1e-9, den_b, -1.0), np.nan)
    C = rb * lam[:, None]  # contact points, one per line
    out[ys, xs] = _on_facing_planes(rays, C[inv], n)
    return out


def billboard_depth(mask: np.ndarray, K: np.ndarray, n: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Depth (H, W), NaN outside `mask`, of the mask's pixels on the vertical plane (normal to the table's n)
    through `centre` (camera frame) that faces the camera: a held object away from the table."""
    h, w = mask.shape
    out = np.full((h, w), np.nan, np.float32)
    ys, xs = np.nonzero(mask)
    if not len(xs):
        return out
    out[ys, xs] = _on_facing_planes(_rays(np.stack([xs, ys], axis=1).astype(np.float64), K), centre, n)
    return out


class GeometryConfig(Frozen):
    """When the geometry backend calls an object carried (depth_lift's `geometry` param)."""

    touch_px: float = Field(12.0, gt=0, description="A projected hand joint this many pixels from an object's mask "
                            "box touches it.")
    lift_m: float = Field(0.02, gt=0, description="A touch carries the object once the smoothed wrist rises this far "
                          "above its lowest in the touch (m).")
    smooth_frames: int = Field(9, ge=1, description="Window (frames) of the running mean over the tracked wrist.")
    gap_frames: int = Field(5, ge=0, description="Touches this many frames apart or closer are one.")
    low_band_m: float = Field(0.005, ge=0, description="The carry starts at the last frame before the rise whose wrist "
                              "is within this of its lowest, and ends at the first such frame after the descent (m).")
    move_frac: float = Field(0.5, ge=0, description="A carry moves the object's mask centroid at least this fraction "
                             "of the square root of its resting area (pixels) from where it rested.")
    hand_gap_frames: int = Field(60, ge=0, description="Frames without a tracked hand between two with one, filled by "
                                 "linear interpolation (a hand holding an object is often lost then).")
    settle_frames: int = Field(10, ge=1, description="The object's last frames seen before a carry, and first after, "
                               "whose table-plane estimates give its rests.")


def _runs(flags: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """Inclusive (start, end) of the runs of True, runs at most `gap` frames apart merged."""
    from dppipe.vision.handmodel import runs

    out: list[list[int]] = []
    for a, b in runs(flags):
        if out and a - out[-1][1] <= gap:
            out[-1][1] = b
        else:
            out.append([a, b])
    return [(a, b - 1) for a, b in out]


def _smooth(x: np.ndarray, ok: np.ndarray, win: int) -> np.ndarray:
    """Running mean over the valid rows of x (T, 3), window `win`; rows with no valid neighbour are NaN."""
    from scipy.ndimage import uniform_filter1d

    v = np.where(ok[:, None], x, 0.0)
    w = ok.astype(np.float64)
    num = uniform_filter1d(v, win, axis=0, mode="nearest")
    den = uniform_filter1d(w, win, axis=0, mode="nearest")[:, None]
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def geometry_depth(
    masks: np.ndarray,
    valid: np.ndarray,
    K: np.ndarray,
    planes: Sequence[tuple[np.ndarray, float]],
    hand_cam: np.ndarray | None = None,
    hand_valid: np.ndarray | None = None,
    cfg: GeometryConfig = GeometryConfig(),
) -> tuple[Callable[[int, int], np.ndarray], np.ndarray]:
    """Metric depth of every object from a mono video: (depth_of(t, k) -> (H, W) metres, NaN outside the
    mask; carried (T, K) bool).

    An object on the table is lifted by `table_depth` (its mask's lowest pixels touch the table plane, one
    plane per frame in `planes`, camera frame). A carried object is not on the table, so its mask says
    nothing about its distance. A *carry* is a touch (a projected joint of `hand_cam` (T, 21, 3), camera
    frame, near the object's mask box) during which the smoothed wrist rises `lift_m` above its lowest and
    the object's image leaves where it rested (a hand retreating upward after the release carries nothing);
    it runs from the wrist's last low point before the rise to its first after the descent. Over a carry
    the object's reference point (the mean of its table-plane points) moves linearly from where it rested
    before to where it rests after, and its pixels lie on the vertical plane through that point facing the
    camera (`billboard_depth`): only the point's horizontal distance from the camera matters, and the
    monocular wrist's depth drifts by centimetres while it holds an object (the tracker often loses the
    hand exactly then), so the wrist times the carry but does not place it, unless the object is never put
    down in view (then it follows the wrist's displacement, in which a constant depth bias cancels). Frames
    where the tracker lost the hand are interpolated across (`hand_gap_frames`). Without a hand every frame
    is lifted from the table."""
    from dppipe.vision.handmodel import fill_gaps

    T, n_obj = valid.shape
    refs: dict[tuple[int, int], np.ndarray | None] = {}  # reference points only: depth maps are not kept

    def on_table(t: int, k: int) -> np.ndarray:
        n, d = planes[t]
        return table_depth(masks[t, k] > 0, K, n, d)

    def ref_point(t: int, k: int) -> np.ndarray | None:
        if (t, k) not in refs:
            refs[(t, k)] = None
            if valid[t, k]:
                dm = on_table(t, k)
                ys, xs = np.nonzero(np.isfinite(dm))
                if len(xs) >= 4:
                    P = points_from_depth(dm, np.stack([xs, ys], axis=1).astype(np.float64), K, (1e-3, 1e3))
                    refs[(t, k)] = np.nanmean(P, axis=0)
        return refs[(t, k)]

    def rest(k: int, frames: Iterable[int]) -> np.ndarray | None:
        pts = [p for t in frames for p in [ref_point(t, k)] if p is not None]
        return np.median(np.stack(pts), axis=0) if pts else None

    def centroid(k: int, frames: Sequence[int]) -> np.ndarray | None:
        c = [np.argwhere(masks[t, k]).mean(axis=0) for t in frames if masks[t, k].any()]
        return np.median(np.stack(c), axis=0) if c else None

    def area(k: int, frames: Sequence[int]) -> float:
        return float(np.median([np.count_nonzero(masks[t, k]) for t in frames])) if frames else 0.0

    carried = np.zeros((T, n_obj), bool)
    centres: dict[tuple[int, int], np.ndarray] = {}
    if hand_cam is not None and hand_valid is not None and hand_valid.any():
        hv = hand_valid & np.isfinite(hand_cam).all(axis=(1, 2))
        seen = hv
        hand_cam, hv = fill_gaps(np.where(hv[:, None, None], hand_cam, 0.0), hv, cfg.hand_gap_frames)
        wrist = _smooth(np.nan_to_num(hand_cam[:, 0].astype(np.float64)), hv, cfg.smooth_frames)
        height = np.array([float(planes[t][0] @ wrist[t] + planes[t][1]) for t in range(T)])
        uv = project(np.where(hv[:, None, None], hand_cam, np.nan).astype(np.float64), K)  # (T, 21, 2)
        seen_idx = np.nonzero(seen)[0]
        for k in range(n_obj):
            touch = np.zeros(T, bool)
            box = None  # the object's last seen box: a grasped object may vanish inside the hand
            for t in range(T):
                ys, xs = np.nonzero(masks[t, k])
                if len(xs):
                    m = cfg.touch_px
                    box = (xs.min() - m, ys.min() - m, xs.max() + m, ys.max() + m)
                if box is None or not seen[t]:
                    continue
                u, v = uv[t, :, 0], uv[t, :, 1]
                touch[t] = bool(((u >= box[0]) & (u <= box[2]) & (v >= box[1]) & (v <= box[3])).any())
            # a frame whose hand is interpolated touches where the tracked frames on both sides do
            for t in np.nonzero(hv & ~seen)[0]:
                i = np.searchsorted(seen_idx, t)
                touch[t] = bool(touch[seen_idx[i - 1]] and touch[seen_idx[i]])
            for a, b in _runs(touch, cfg.gap_frames):
                hs = height[a : b + 1]
                low = np.where(np.isfinite(hs), hs, np.inf)
                if not np.isfinite(low).any():
                    continue
                up = np.nonzero(hs - np.fmin.accumulate(low) > cfg.lift_m)[0]
                if not len(up):
                    continue  # the wrist never rose: a touch or a push, the object stays on the table
                fall = hs - np.fmin.accumulate(low[::-1])[::-1]
                down = np.nonzero(fall[up[0]:] > cfg.lift_m)[0] + up[0]
                # the lift: the wrist's last low point before it rises; the placing: its first after it sinks
                pre = low[: up[0] + 1]
                t0 = a + int(np.nonzero(pre <= pre.min() + cfg.low_band_m)[0][-1])
                placed = len(down) > 0
                if placed:
                    post = low[down[-1]:]
                    t1 = a + down[-1] + int(np.nonzero(post <= post.min() + cfg.low_band_m)[0][0])
                else:
                    t1 = b + 1
                if t1 <= t0 + 1:
                    continue
                before = [t for t in range(t0, -1, -1) if valid[t, k]][: cfg.settle_frames]
                after = [t for t in range(t1, T) if valid[t, k]][: cfg.settle_frames] if placed else []
                # a hand that rises beside an object it does not move (a retreat after the release) carries
                # nothing: the object's image must leave where it rested
                c0 = centroid(k, before)
                moved = ([np.linalg.norm(centroid(k, [t]) - c0) for t in range(t0 + 1, t1) if masks[t, k].any()]
                         if c0 is not None else [])
                if not moved or max(moved) < cfg.move_frac * np.sqrt(area(k, before)):
                    continue
                start, end = rest(k, before), rest(k, after)
                if start is None:
                    continue
                for t in range(t0 + 1, t1):
                    if end is not None:  # between the two rests: a monocular wrist's depth drifts by centimetres
                        c = start + (t - t0) / (t1 - t0) * (end - start)
                    elif np.isfinite(wrist[t]).all() and np.isfinite(wrist[t0]).all():
                        c = start + (wrist[t] - wrist[t0])  # not put down in view: follow the wrist
                    else:
                        continue
                    carried[t, k] = True
                    centres[(t, k)] = c

    def depth_of(t: int, k: int) -> np.ndarray:
        if carried[t, k]:
            return billboard_depth(masks[t, k] > 0, K, planes[t][0], centres[(t, k)])
        return on_table(t, k)

    return depth_of, carried
