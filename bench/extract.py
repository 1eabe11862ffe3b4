"""Object extraction figures on synthesized demonstrations (their ground truth masks and depth).

    python bench/extract.py [--quick] [--episodes N] [--demos DIR]

Figures (one JSON line each):
- `mask_iou`: prompted segmentation against the ground-truth visible masks, mean over every (frame,
  object) where at least a quarter of the object is visible (visible area >= 0.25 x its median visible
  area in the episode: a bottle hidden in the fist is rightly reported lost); a frame where we report
  the object invalid counts as IoU 0. `mask_iou_all_visible` counts every frame with any visible pixel.
- `object_points_error_mm`: stereo depth-lift, median over valid (frame, object) (same visibility rule) of the symmetric
  Chamfer distance between our 128 points and the ground-truth visible surface (the ground-truth depth
  lifted inside the ground-truth mask).
- `object_valid_fraction`: share of visible (frame, object) pairs that came out valid.
- `fps_prompted_<res>`, `fps_stereo_<res>` for 640x360 and 1280x720: frames per second of the
  segmentation tracker and of ROI stereo + lifting (decoding excluded), from the process's CPU time
  (this machine's 2 cores are shared, so wall time mostly measures the neighbours; wall-clock fps is in
  the settings). 1280x720 frames are the
  640x360 renders upscaled 2x (the cost depends on pixels, not content).
- `fps_stereo_fullframe_<res>`: full-frame SGBM over the same disparity range, for comparison.

The demonstrations come from `dppipe.sim.synth.synthesize`; without it (or MuJoCo rendering) the figures
are skipped with a message on stderr.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import figure, note, parser  # noqa: E402

os.environ.setdefault("MUJOCO_GL", "egl")


def make_demos(folder: Path, episodes: int) -> list[Path]:
    try:
        from dppipe.sim.synth import synthesize
    except ImportError as exc:
        note(f"extract bench: dppipe.sim.synth is unavailable ({exc}); object figures skipped")
        return []
    existing = sorted(p.parent for p in folder.glob("*/ground_truth.zarr"))
    if len(existing) >= episodes:
        return existing[:episodes]
    t0 = time.perf_counter()
    try:
        eps = synthesize(folder, episodes=episodes, objects=("bottle", "ball", "box"), seed=0, resolution=(640, 360),
                         progress=lambda i, n, name: note(f"synthesized {i}/{n} {name}"))
    except Exception as exc:  # MuJoCo without a GL context, etc.
        note(f"extract bench: synthesize failed ({type(exc).__name__}: {exc}); object figures skipped")
        return []
    note(f"synthesized {len(eps)} demos in {time.perf_counter() - t0:.0f} s")
    return eps


def gt_surface(depth_mm: np.ndarray, mask: np.ndarray, K: np.ndarray, n: int, rng) -> np.ndarray:
    v, u = np.nonzero(mask.astype(bool) & (depth_mm > 0))
    if len(u) > n:
        pick = rng.choice(len(u), n, replace=False)
        u, v = u[pick], v[pick]
    z = depth_mm[v, u].astype(np.float64) / 1000.0
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)


def accuracy(demos: list[Path], store_dir: Path) -> dict:
    import zarr

    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.vision.depth import chamfer_mm
    from dppipe.vision.segment import mask_iou
    from stages.ingest import discover

    store = Store(store_dir)
    folder = demos[0].parent
    ious, ious_all, errs, n_vis, n_valid = [], [], [], 0, 0
    rng = np.random.default_rng(0)
    wall = {"segment": 0.0, "depth_lift": 0.0}
    frames_total = 0
    for ep in discover(folder):
        if Path(folder / ep.name) not in demos:
            continue
        src = run_stage(store, "ingest", {}, source=ep)
        t0 = time.perf_counter()
        seg = run_stage(store, "segment", {}, inputs={"source": src}, episode=ep.name)
        wall["segment"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        dl = run_stage(store, "depth_lift", {"z_min_m": 0.25, "z_max_m": 1.2}, inputs={"source": src, "masks": seg},
                       episode=ep.name)
        wall["depth_lift"] += time.perf_counter() - t0
        s, d = store.open("segment", seg), store.open("depth_lift", dl)
        gt = zarr.open_group(str(folder / ep.name / "ground_truth.zarr"), mode="r")
        gt_names = list(gt.attrs["names"])
        gt_masks = gt["masks"][:]
        depth = gt["depth_mm"][:]
        K = store.open("ingest", src).attrs["sidecar"]["intrinsics"]
        K = np.array([[K["fx"], 0, K["cx"]], [0, K["fy"], K["cy"]], [0, 0, 1.0]])
        masks, valid = s.array("masks"), s.array("valid")
        pts, pvalid = d.array("points"), d.array("valid")
        frames_total += len(masks)
        for k, name in enumerate(s.attrs["names"]):
            if name not in gt_names:
                continue
            g = gt_names.index(name)
            area = gt_masks[:, g].reshape(len(gt_masks), -1).sum(1)
            med = float(np.median(area[area > 0])) if (area > 0).any() else 0.0
            for t in range(len(masks)):
                if area[t] == 0:
                    continue
                iou = mask_iou(masks[t, k], gt_masks[t, g]) if valid[t, k] else 0.0
                ious_all.append(iou)
                if area[t] < 0.25 * med:
                    continue
                n_vis += 1
                ious.append(iou)
                if pvalid[t, k]:
                    n_valid += 1
                    surf = gt_surface(depth[t], gt_masks[t, g], K, 512, rng)
                    if len(surf):
                        errs.append(chamfer_mm(pts[t, k], surf))
    return {"iou": float(np.mean(ious)) if ious else float("nan"),
            "iou_p10": float(np.percentile(ious, 10)) if ious else float("nan"),
            "iou_all": float(np.mean(ious_all)) if ious_all else float("nan"),
            "err": float(np.median(errs)) if errs else float("nan"),
            "err_p90": float(np.percentile(errs, 90)) if errs else float("nan"),
            "valid": n_valid / max(1, n_vis), "pairs": n_vis, "frames": frames_total, "wall": wall}


def speed(demo: Path, n_frames: int) -> list[tuple[str, float, dict]]:
    import cv2

    from dppipe.io.sidecar import Sidecar
    from dppipe.io.video import iter_video
    from dppipe.vision import depth as D
    from dppipe.vision import segment as S

    sc = Sidecar.model_validate_json((demo / "episode.json").read_text())
    left = [f for _, f in iter_video(demo / "left.mp4", 0, n_frames)]
    right = [f for _, f in iter_video(demo / "right.mp4", 0, n_frames)]
    out = []
    # warm up: imports (scipy, open3d) and OpenCV's first calls are not per-frame costs
    warm = [S.PromptSpec(p.name, tuple(p.box), frame=0) for p in sc.prompts if p.box]
    ws = S.segment_prompted(enumerate(left[:3]), 3, tuple(sc.image_size), warm)
    D.sample_points(np.random.default_rng(0).normal(size=(200, 3)), D.LiftConfig(), np.random.default_rng(0))
    del ws
    for scale, res in ((1, "640x360"), (2, "1280x720")):
        L = [cv2.resize(f, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR) if scale > 1 else f for f in left]
        R = [cv2.resize(f, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR) if scale > 1 else f for f in right]
        h, w = L[0].shape[:2]
        prompts = [S.PromptSpec(p.name, tuple(v * scale for v in p.box), frame=0) for p in sc.prompts if p.box]
        t0, c0 = time.perf_counter(), time.process_time()
        res_seg = S.segment_prompted(enumerate(L), len(L), (w, h), prompts)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        out.append((f"fps_prompted_{res}", len(L) / dc,
                    {"frames": len(L), "objects": len(prompts), "wall_fps": round(len(L) / dt, 2)}))
        K = sc.intrinsics.matrix() * np.array([[scale], [scale], [1]])
        geo = D.StereoDepth(K, sc.stereo.T(), (w, h), (0.25, 1.2))
        cfg = D.LiftConfig()
        t0, c0 = time.perf_counter(), time.process_time()
        for t in range(len(L)):
            ks = [k for k in range(len(prompts)) if res_seg.valid[t, k]]
            rngs = [np.random.default_rng([0, t, k]) for k in ks]
            pix = [D.candidate_pixels(res_seg.masks[t, k], cfg, r) for k, r in zip(ks, rngs)]
            cam = geo.points_for_pixels(L[t], R[t], pix)
            for c, r in zip(cam, rngs):
                D.sample_points(c, cfg, r)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        out.append((f"fps_stereo_{res}", len(L) / dc,
                    {"frames": len(L), "disparities": [geo.min_disp, geo.num_disp], "roi": "mask boxes",
                     "wall_fps": round(len(L) / dt, 2)}))
        sg = cv2.StereoSGBM_create(minDisparity=geo.min_disp, numDisparities=geo.num_disp, blockSize=5, P1=200,
                                   P2=800, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        gl = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in L[:10]]
        gr = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in R[:10]]
        t0, c0 = time.perf_counter(), time.process_time()
        for a, b in zip(gl, gr):
            sg.compute(a, b)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        out.append((f"fps_stereo_fullframe_{res}", len(gl) / dc,
                    {"frames": len(gl), "disparities": [geo.min_disp, geo.num_disp], "wall_fps": round(len(gl) / dt, 2)}))
    return out


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--episodes", type=int, default=None, help="demos to synthesize (default 4; 2 with --quick)")
    ap.add_argument("--demos", type=Path, default=None, help="reuse synthesized demos in this folder")
    args = ap.parse_args()
    n = args.episodes or (2 if args.quick else 4)
    work = Path(tempfile.mkdtemp(prefix="dppipe-bench-extract-"))
    demos = make_demos(args.demos or (work / "demos"), n)
    if not demos:
        return
    acc = accuracy(demos, work / "store")
    settings = {"episodes": len(demos), "frames": acc["frames"], "pairs": acc["pairs"], "resolution": "640x360",
                "segment": "prompted", "depth": "stereo"}
    figure("mask_iou", round(acc["iou"], 4), "IoU", ">= 0.85", p10=round(acc["iou_p10"], 4), **settings)
    figure("mask_iou_all_visible", round(acc["iou_all"], 4), "IoU", "informative", **settings)
    figure("object_points_error_mm", round(acc["err"], 2), "mm", "lower is better (Chamfer to the visible surface)",
           p90=round(acc["err_p90"], 2), **settings)
    figure("object_valid_fraction", round(acc["valid"], 4), "fraction", "close to 1", **settings)
    for name, value, st in speed(demos[0], 30 if args.quick else 90):
        figure(name, round(value, 2), "frames/s", "real time (30) or better", **st)


if __name__ == "__main__":
    main()
