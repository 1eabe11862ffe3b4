"""Object extraction figures on synthesized demonstrations (their ground truth masks and depth).

    python bench/extract.py [--quick] [--episodes N] [--demos DIR] [--mono N] [--mono-demos DIR] [--mono-only]

The demonstrations are pick-and-place episodes of all five objects in turn (bottle, box, ball, towel,
teddy; 10 episodes, two of each, or 5 with --quick), 640x360 stereo.

Figures (one JSON line each):
- `mask_iou`: prompted segmentation (the segment stage, as `dppipe extract` runs it, with the hand_track
  stage's hand as its `hand` input; `--no-hand` leaves it out) against the
  synthesizer's ground-truth masks (the object's geoms in MuJoCo's segmentation render of the left
  view: visible pixels only, the hand's occlusion already cut out). Mean over every (frame, object)
  where at least a quarter of the object is visible (visible area >= 0.25 x its median visible area in
  the episode: a bottle hidden in the fist is rightly reported lost); a frame where we report the object
  invalid counts as IoU 0. `mask_iou_<object>` per object; `mask_iou_all_visible` counts every frame
  with any visible pixel; `mask_iou_valid` only the frames we report valid (the tracker's quality when
  it answers), with the shares of missed and extra pixels.
- `object_points_error_mm`: stereo depth-lift, median over valid (frame, object) (same visibility rule) of the symmetric
  Chamfer distance between our 128 points and the ground-truth visible surface (the ground-truth depth
  lifted inside the ground-truth mask).
- `mono_object_points_error_mm`: the same on mono demonstrations (`synthesize(layout="mono")`, the left view
  alone) with depth-lift's default for mono, `geometry`: no learned depth, the table plane from the sidecar
  and the hand track for carried objects.
- `object_valid_fraction`: share of visible (frame, object) pairs that came out valid.
- `fps_prompted_<res>`, `fps_stereo_<res>` for 640x360 and 1280x720: frames per second of the
  segmentation tracker and of ROI stereo + lifting (decoding excluded), from the process's CPU time
  (this machine's 2 cores are shared, so wall time mostly measures the neighbours; wall-clock fps is in
  the settings). 1280x720 frames are the
  640x360 renders upscaled 2x (the cost depends on pixels, not content).
- `fps_stereo_fullframe_<res>`: full-frame SGBM over the same disparity range, for comparison.
- `object_ms_per_frame_<part>` (CPU ms per 640x360 stereo frame): `decode` (both views, as the segment and
  depth-lift stages decode them: left for segment, left + right for depth-lift), `segment` (the
  tracker), `stereo` (ROI SGBM), `lift` (mask pixels, open3d outlier removal, sampling) and `total`;
  `object_budget_share`: total over the per-worker real-time budget at 30 fps with 2 workers (66.7 ms).
- `extract_objects_realtime_factor`: video seconds per wall second of the object half of `dppipe extract`
  (ingest, segment, depth-lift) through the engine exactly as a user runs it: a `dppipe run` subprocess
  with `--workers 2` on the demos folder from a cold store (interpreter start, worker spawn, imports and
  decoding included). Wall time: it depends on the machine's load, recorded in the settings.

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
OBJECTS = ("bottle", "ball", "box", "towel", "teddy")


def load() -> float:
    return round(os.getloadavg()[0], 2)


def make_demos(folder: Path, episodes: int, layout: str = "stereo_pair") -> list[Path]:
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
        eps = synthesize(folder, episodes=episodes, objects=OBJECTS, seed=0, resolution=(640, 360), layout=layout,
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


def hand_model() -> Path | None:
    from dppipe.vision.models import default_models_dir

    task = default_models_dir() / "hand_landmarker.task"
    return task if task.is_file() else None


def accuracy(demos: list[Path], store_dir: Path, use_hand: bool = True) -> dict:
    import zarr

    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.vision.depth import chamfer_mm
    from dppipe.vision.segment import mask_iou
    from stages.ingest import discover

    store = Store(store_dir)
    folder = demos[0].parent
    ious, ious_all, errs, n_vis, n_valid = [], [], [], 0, 0
    per_obj: dict[str, list[float]] = {}
    ious_valid, missed, extra, gt_px = [], 0, 0, 0
    rng = np.random.default_rng(0)
    wall = {"hand_track": 0.0, "segment": 0.0, "depth_lift": 0.0}
    task = hand_model() if use_hand else None
    if use_hand and task is None:
        note("extract bench: no hand_landmarker.task (`dppipe models fetch`); segmenting without the hand input")
    frames_total = 0
    for ep in discover(folder):
        if Path(folder / ep.name) not in demos:
            continue
        src = run_stage(store, "ingest", {}, source=ep)
        inputs = {"source": src}
        if task is not None:
            t0 = time.perf_counter()
            inputs["hand"] = run_stage(store, "hand_track", {"model": str(task)}, inputs={"source": src}, episode=ep.name)
            wall["hand_track"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        seg = run_stage(store, "segment", {}, inputs=inputs, episode=ep.name)
        wall["segment"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        dl = run_stage(store, "depth_lift", {"z_min_m": 0.25, "z_max_m": 1.2},
                       inputs={"source": src, "masks": seg, **({"hand": inputs["hand"]} if "hand" in inputs else {})},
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
                per_obj.setdefault(name, []).append(iou)
                if valid[t, k]:
                    ious_valid.append(iou)
                    m, g_ = masks[t, k].astype(bool), gt_masks[t, g].astype(bool)
                    missed += int(np.count_nonzero(g_ & ~m))
                    extra += int(np.count_nonzero(m & ~g_))
                    gt_px += int(np.count_nonzero(g_))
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
            "valid": n_valid / max(1, n_vis), "pairs": n_vis, "frames": frames_total, "wall": wall,
            "per_object": {n: (float(np.mean(v)), len(v)) for n, v in sorted(per_obj.items())},
            "iou_valid": float(np.mean(ious_valid)) if ious_valid else float("nan"),
            "missed": missed / max(1, gt_px), "extra": extra / max(1, gt_px), "hand": task is not None}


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


def object_breakdown(demo: Path, n_frames: int) -> dict[str, float]:
    """CPU ms per frame of each part of the object side at 640x360 stereo (see the module docstring)."""
    from dppipe.io.sidecar import Sidecar
    from dppipe.io.video import iter_video
    from dppipe.vision import depth as D
    from dppipe.vision import segment as S

    sc = Sidecar.model_validate_json((demo / "episode.json").read_text())
    c0 = time.process_time()
    left = [f for _, f in iter_video(demo / "left.mp4", 0, n_frames)]
    c1 = time.process_time()
    right = [f for _, f in iter_video(demo / "right.mp4", 0, n_frames)]
    c2 = time.process_time()
    n = len(left)
    prompts = [S.PromptSpec(p.name, tuple(p.box), frame=0) for p in sc.prompts if p.box]
    c3 = time.process_time()
    seg = S.segment_prompted(enumerate(left), n, tuple(sc.image_size), prompts)
    c4 = time.process_time()
    geo = D.StereoDepth(sc.intrinsics.matrix(), sc.stereo.T(), tuple(sc.image_size), (0.25, 1.2))
    cfg = D.LiftConfig()
    t_stereo = t_lift = 0.0
    for t in range(n):
        ks = [k for k in range(len(prompts)) if seg.valid[t, k]]
        a = time.process_time()
        rngs = [np.random.default_rng([0, t, k]) for k in ks]
        pix = [D.candidate_pixels(seg.masks[t, k], cfg, r) for k, r in zip(ks, rngs)]
        b = time.process_time()
        cam = geo.points_for_pixels(left[t], right[t], pix)
        c = time.process_time()
        for p_, r in zip(cam, rngs):
            D.sample_points(p_, cfg, r)
        d = time.process_time()
        t_stereo += c - b
        t_lift += (b - a) + (d - c)
    ms = lambda x: 1000.0 * x / n  # noqa: E731
    # segment decodes the left view, depth-lift both: three decodes per frame
    parts = {"decode": ms(2 * (c1 - c0) + (c2 - c1)), "segment": ms(c4 - c3), "stereo": ms(t_stereo), "lift": ms(t_lift)}
    parts["total"] = sum(parts.values())
    parts["frames"] = n
    return parts


def realtime_objects(folder: Path, store_dir: Path) -> tuple[float, dict] | None:
    """The object half of `dppipe extract` through a `dppipe run --workers 2` subprocess on every episode
    of `folder`, cold store."""
    import subprocess

    import zarr

    from common import ROOT

    demos = sorted(p.parent for p in folder.glob("*/ground_truth.zarr"))
    seconds = sum(zarr.open_group(str(d / "ground_truth.zarr"), mode="r")["timestamps"].shape[0] / 30.0 for d in demos)
    manifest = store_dir.parent / "extract_objects_bench.yaml"
    manifest.write_text(
        f"name: extract_objects_bench\nsources: {folder}\nsteps:\n  - {{id: ingest, stage: ingest}}\n"
        "  - {id: segment, stage: segment}\n  - {id: depth_lift, stage: depth_lift}\n"
    )
    cmd = [sys.executable, "-m", "dppipe.cli", "run", str(manifest), "--store", str(store_dir), "--workers", "2"]
    l0 = load()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        note(f"extract bench: the object pipeline failed (exit {proc.returncode}); extract_objects_realtime_factor "
             f"skipped:\n{(proc.stderr or proc.stdout)[-1500:]}")
        return None
    return seconds / wall, {"episodes": len(demos), "video_seconds": round(seconds, 1), "wall_s": round(wall, 1),
                            "workers": 2, "load_before": l0, "load_after": load()}


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--episodes", type=int, default=None, help="demos to synthesize (default 4; 2 with --quick)")
    ap.add_argument("--demos", type=Path, default=None, help="reuse synthesized demos in this folder")
    ap.add_argument("--no-hand", action="store_true", help="segment without the hand tracker's input")
    ap.add_argument("--mono", type=int, default=None, help="mono demos for mono_object_points_error_mm (default as "
                                                             "--episodes; 0: none)")
    ap.add_argument("--mono-demos", type=Path, default=None, help="reuse synthesized mono demos in this folder")
    ap.add_argument("--mono-only", action="store_true", help="only the mono figure")
    args = ap.parse_args()
    n = args.episodes or (5 if args.quick else 10)
    work = Path(tempfile.mkdtemp(prefix="dppipe-bench-extract-"))
    n_mono = n if args.mono is None else args.mono
    if n_mono:
        mono = make_demos(args.mono_demos or (work / "mono"), n_mono, layout="mono")
        if mono:
            m = accuracy(mono, work / "mono_store", use_hand=not args.no_hand)
            figure("mono_object_points_error_mm", round(m["err"], 2), "mm", "<= 15 (Chamfer to the visible surface)",
                   p90=round(m["err_p90"], 2), valid_fraction=round(m["valid"], 4), episodes=len(mono),
                   frames=m["frames"], pairs=m["pairs"], resolution="640x360", layout="mono",
                   depth="geometry (table plane; a carry, timed by the tracked wrist, moves between rests)",
                   hand=m["hand"], load=load())
    if args.mono_only:
        return
    folder = args.demos or (work / "demos")
    demos = make_demos(folder, n)
    if not demos:
        return
    acc = accuracy(demos, work / "store", use_hand=not args.no_hand)
    settings = {"episodes": len(demos), "frames": acc["frames"], "pairs": acc["pairs"], "resolution": "640x360",
                "segment": "prompted" + (" + hand_track" if acc["hand"] else ""), "depth": "stereo", "load": load()}
    figure("mask_iou", round(acc["iou"], 4), "IoU", ">= 0.85", p10=round(acc["iou_p10"], 4), **settings)
    for name, (v, pairs) in acc["per_object"].items():
        figure(f"mask_iou_{name}", round(v, 4), "IoU", ">= 0.85", pairs=pairs)
    figure("mask_iou_all_visible", round(acc["iou_all"], 4), "IoU", "informative", **settings)
    figure("mask_iou_valid", round(acc["iou_valid"], 4), "IoU", "informative (frames reported valid)",
           missed_share=round(acc["missed"], 4), extra_share=round(acc["extra"], 4), **settings)
    figure("object_points_error_mm", round(acc["err"], 2), "mm", "lower is better (Chamfer to the visible surface)",
           p90=round(acc["err_p90"], 2), **settings)
    figure("object_valid_fraction", round(acc["valid"], 4), "fraction", "close to 1", **settings)
    for name, value, st in speed(demos[0], 30 if args.quick else 90):
        figure(name, round(value, 2), "frames/s", "real time (30) or better", load=load(), **st)
    parts = object_breakdown(demos[0], 60 if args.quick else 150)
    frames = parts.pop("frames")
    for part, v in parts.items():
        figure(f"object_ms_per_frame_{part}", round(v, 2), "CPU ms per stereo frame", "small next to 66.7",
               frames=frames, resolution="640x360", load=load())
    figure("object_budget_share", round(parts["total"] / (1000.0 / 15.0), 3), "fraction",
           "small (per-worker budget 66.7 ms at 30 fps, 2 workers)", frames=frames)
    rt = realtime_objects(folder, work / "rt_store")
    if rt is not None:
        figure("extract_objects_realtime_factor", round(rt[0], 3), "video s per wall s", ">= 1 (with the hands: "
               "extract_realtime_factor in bench/hands.py)", **rt[1])


if __name__ == "__main__":
    main()
