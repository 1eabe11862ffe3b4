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

from dppipe.errors import ConfigError, StageError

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
