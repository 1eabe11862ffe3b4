"""Hand-track figures: accuracy on synthesized demonstrations, shape consistency and depth jitter on real
clips, agreement with VITRA's labels, speed, and whole-episode extraction time.

    python bench/hands.py [--quick] [--episodes N] [--demos DIR] [--models DIR] [--accuracy-only]
                          [--labelled DIR [--labelled-only]]

Figures (one JSON line each):
- `kp6_error_median_mm`, `kp6_error_p90_mm`: six-keypoint error (camera frame, mm) of the mediapipe
  backend + fixed-shape fit against the synthesizer's ground truth joints, over valid frames;
  `hand_detection_rate`: share of frames where the left view found the hand (`hand_valid_rate` in the
  settings: share that came out valid; `mirrored_rate`: share rejected as the other hand's geometry;
  `tip_error_by_finger_visibility`: the index-to-pinky tip error over valid frames where the stage's
  `finger_visibility` is >= 0.9 and < 0.5).
- `kp6_grasp_error_median_mm` and `kp6_grasp_error_<finger>_mm` (wrist, thumb, index, middle, ring,
  pinky): the same error over the valid frames of each grasp window only (`handmodel.grasp_window`: from
  10 frames before to 15 after the first ground-truth contact of each grasp), where the robot's grasp is
  decided; the all-frames median in the settings beside it.
- `bone_cv_raw_<clip>`, `bone_cv_fit_<clip>` for clips `hand_video` and `vitra`: coefficient of
  variation of each of the 20 bone lengths within the sequence, mean over bones, of MediaPipe's own 3D
  world landmarks (raw) and of our fitted joints (fit: one shape per sequence, so 0 by construction).
- `wrist_depth_jitter_ratio_<clip>`: std of the frame-to-frame change of the wrist's depth, raw over
  fitted. Raw = MediaPipe's world landmarks placed along the viewing rays with their own per-frame
  scale (MediaPipe's translation solve); fitted = our model's wrist. Neither clip has calibration: the
  intrinsics are fx = 0.9 x width (hand_video) and VITRA's intrinsics scaled by 1/3 (vitra).
- `vitra_kp6_2d_error_px`: median pixel distance between our six keypoints and VITRA's labels, both
  projected with VITRA's intrinsics scaled by 1/3 onto the 480x368 clip; `vitra_detection_rate`.
- `fps_mediapipe_<res>` for 640x360 and 1280x720 stereo: stereo frames per second of hand tracking
  with the stage's defaults (detection in both views with fingertip refinement, matching,
  triangulation and the fit; decoding excluded), from the process's CPU time (this machine's cores
  are shared; wall-clock fps is in the settings). The frames are the real hand video resized, the
  right view a shifted copy. `fps_mediapipe_lite_<res>` the same with the lite landmark model, when
  `dppipe models fetch` built it. `hand_fit_ms_per_frame`: the fit's share (640x360), ms CPU per
  stereo frame.
- `labelled_images_2d_error_ratio`, `labelled_images_detection_ratio`, `labelled_images_2d_error_raw`,
  `labelled_images_2d_error_fit` (with `--labelled DIR`: public labelled hand images, 2D keypoints, read by
  bench/labelled_hands.py, which says what it reads and how it crops): each labelled hand goes through the
  stage's mono path as one frame of a user's mono video (MediaPipe with the stage's defaults, then
  `track_from_candidates` with its mono weights), with the data's intrinsics where it has them and fx = 0.9
  x width elsewhere. Per image the 2D error is the median pixel distance over the labelled keypoints divided
  by the labels' box diagonal, of MediaPipe's landmarks (raw) and of the fitted hand projected (fit);
  `_raw` and `_fit` are their medians over the images where the fit is valid, the ratio is fit over raw,
  and the detection ratio is valid fits over images where MediaPipe detected the labelled hand (a detection
  nearer another labelled hand of the image counts for neither). The settings give the per-image ratio's
  median and the share of images the fit made worse, the breakdown per data set, and the same with fx =
  0.9 and 0.41 image widths everywhere (`by_K`; 0.41 is the README sidecar's ratio). Without `--labelled`
  the script says so and skips them.
- `extract_realtime_factor`: video seconds per wall second of the extraction pipeline (ingest,
  segment, depth-lift, hand-track: what `dppipe extract` runs) via `dppipe run --workers 2` on the
  synthesized 640x360 stereo demonstrations, from a cold store. Wall time, so it depends on how busy the
  machine is.

Without the HandLandmarker model (`dppipe models fetch`) nothing can run and the script says so.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, figure, note, parser  # noqa: E402

os.environ.setdefault("MUJOCO_GL", "egl")
DATA = ROOT.parent / "shared" / "data"
VITRA_NPY = DATA / "vitra_example" / "Ego4D_03cc49c3-a7d1-445b-9a2a-545c4fae6843_ep_example.npy"
VITRA_MP4 = DATA / "vitra_example" / "03cc49c3-a7d1-445b-9a2a-545c4fae6843.mp4"
HAND_MP4 = DATA / "hand_video" / "human_hand_video.mp4"


def read_frames(path: Path, n: int | None = None) -> tuple[list[np.ndarray], float]:
    from dppipe.io.video import iter_video, probe_video

    fps = probe_video(path).fps
    return [fr for _, fr in iter_video(path, 0, n)], fps


def bone_cv(joints: np.ndarray) -> float:
    from dppipe.vision.handmodel import bone_lengths

    b = bone_lengths(joints)
    b = b[np.isfinite(b).all(1)]
    return float(np.mean(b.std(0) / b.mean(0))) if len(b) > 1 else float("nan")


def jitter(z: np.ndarray) -> float:
    d = np.diff(z)
    d = d[np.isfinite(d)]
    return float(np.std(d)) if d.size > 1 else float("nan")


def track_clip(frames, fps, K, task: Path):
    from dppipe.vision import hands as H

    cands = H.detect_video(enumerate(frames), len(frames), fps, task)
    return H.track_from_candidates(cands, K)


def clip_figures(name: str, frames, fps, K, task: Path, settings: dict):
    res = track_clip(frames, fps, K, task)
    fit = res.fit
    raw_cv = bone_cv(res.raw_world[res.detected])
    fit_cv = bone_cv(fit.joints[fit.valid])
    jr, jf = jitter(res.raw_placed[:, 0, 2]), jitter(np.where(fit.valid, fit.joints[:, 0, 2], np.nan))
    s = dict(settings, frames=len(frames), detected=float(res.detected.mean()), valid=float(fit.valid.mean()),
             handedness=fit.handedness, handedness_source=res.handedness_source, scale_source=res.shape.scale_source,
             reproj_px_median=float(np.nanmedian(fit.reproj_px)), wrist_jitter_raw_mm=jr * 1000,
             wrist_jitter_fit_mm=jf * 1000)  # fmt: skip
    figure(f"bone_cv_raw_{name}", raw_cv, "fraction", "reference (the issue measured 0.086-0.27)", **s)
    figure(f"bone_cv_fit_{name}", fit_cv, "fraction", "<= 0.02", note="one shape per sequence: 0 by construction", **s)
    figure(f"wrist_depth_jitter_ratio_{name}", jr / jf if jf > 0 else float("nan"), "ratio", ">= 3", **s)
    return res


def vitra_figures(task: Path, quick: bool):
    from dppipe.vision import vitra as V

    if not (VITRA_NPY.exists() and VITRA_MP4.exists()):
        note(f"hands bench: {VITRA_NPY.parent} absent; vitra figures skipped")
        return
    frames, fps = read_frames(VITRA_MP4)
    vh = V.import_hand(VITRA_NPY)
    K = V.scaled_intrinsics(vh.intrinsics, 1 / 3)
    res = clip_figures("vitra", frames, fps, K, task, {"clip": VITRA_MP4.name, "K": "VITRA intrinsics / 3"})
    fit = res.fit
    errs = []
    for t, f in enumerate(vh.frames):
        if 0 <= f < len(frames) and vh.valid[t] and fit.valid[f]:
            ours = V.project(fit.keypoints[f], K)
            theirs = V.project(vh.joints_cam[t][[0, 4, 8, 12, 16, 20]].astype(np.float64), K)
            errs.append(np.linalg.norm(ours - theirs, axis=-1))
    errs = np.array(errs)
    labelled = vh.valid.sum()
    figure("vitra_kp6_2d_error_px", float(np.median(errs)) if errs.size else float("nan"), "px",
           "reference (labels are HaWoR's, ~90% accurate)", frames=int(labelled), matched=len(errs),
           p90=float(np.percentile(errs, 90)) if errs.size else None, image="480x368")  # fmt: skip
    det = np.mean([res.detected[f] for t, f in enumerate(vh.frames) if vh.valid[t] and f < len(frames)])
    figure("vitra_detection_rate", float(det), "fraction", "reference", frames=int(labelled))


FOCAL_GUESSES = (0.9, 0.41)  # image widths: what the bench assumes for uncalibrated clips; the README sidecar's ratio


def labelled_runs(folder: Path, task: Path) -> list[dict]:
    """Each labelled hand of `folder` (bench/labelled_hands.py) through the stage's mono path, as one frame of a
    user's mono video: MediaPipe with the stage's defaults, then `track_from_candidates` with the stage's mono
    weights, once per set of intrinsics (the data's where it has them, and each of `FOCAL_GUESSES`)."""
    import labelled_hands as LH

    from dppipe.vision import hands as H
    from dppipe.vision.vitra import project
    from stages.hand_track import Params

    hands = LH.load(folder)
    p = Params()
    by_image: dict[Path, list] = {}
    for h in hands:
        by_image.setdefault(h.image, []).append(h)
    runs = []
    for i, h in enumerate(hands):
        pr = LH.prepare(h)
        cands = H.detect_video([(0, pr.rgb)], 1, 30.0, task, p.hands_per_frame(), refine_tips=p.refine_tips(False))
        row = {"hand": h, "cropped": pr.cropped, "size": pr.rgb.shape[1::-1], "detected": False, "other_hand": False}
        h_px, w = pr.rgb.shape[:2]
        Ks = {f"guess_{g}": LH.guessed_K(w, h_px, g) for g in FOCAL_GUESSES}
        Ks["data"] = pr.K_data if pr.K_data is not None else Ks[f"guess_{FOCAL_GUESSES[0]}"]
        for name, K in Ks.items():
            res = H.track_from_candidates(cands, K, side=p.hand, model=p.hand_model, weights=p.weights(False),
                                          both_views=p.both_views, mirror_margin=p.mirrored_margin)  # fmt: skip
            raw = res.uv_left[0]
            if not np.isfinite(raw).all():
                break
            if not LH.is_this_hand(raw + pr.offset, h, by_image[h.image]):
                row["other_hand"] = True
                break
            row["detected"] = True
            row["raw"] = LH.error_2d(raw, pr.uv, pr.visible, pr.diag)
            f = res.fit
            fit = LH.error_2d(project(f.joints[0], K), pr.uv, pr.visible, pr.diag) if f.valid[0] else None
            row[name] = {"valid": bool(f.valid[0]), "rejected": bool(f.rejected[0]), "mirrored": bool(res.mirrored[0]),
                         "norm_error": float(f.norm_error[0]), "fx_widths": float(K[0, 0] / w), "fit": fit}  # fmt: skip
        if row["other_hand"] or not row["detected"]:
            what = "another hand detected" if row["other_hand"] else "no detection"
        else:
            d = row["data"]
            fit = f"fit {d['fit']:.3f}" if d["valid"] else f"fit invalid ({d['norm_error']:.2f} palm lengths)"
            what = f"raw {row['raw']:.3f}, {fit}"
        note(f"labelled {i + 1}/{len(hands)} {h.name}: {what}")
        runs.append(row)
    return runs


def labelled_summary(runs: list[dict], K: str) -> dict:
    """The 2D errors (median over images of each image's median keypoint error in label-box diagonals) of the
    raw landmarks and the fitted hand over the same images (those where the fit is valid), their ratio, and
    the detections kept (valid fits over raw detections of the labelled hand)."""
    det = [r for r in runs if r["detected"]]
    both = [r for r in det if r[K]["valid"]]
    raw = np.array([r["raw"] for r in both])
    fit = np.array([r[K]["fit"] for r in both])
    out = {"labelled": len(runs), "detected": len(det), "valid": len(both),
           "rejected_by_norm_check": sum(r[K]["rejected"] for r in det), "mirrored": sum(r[K]["mirrored"] for r in det),
           "raw_error": round(float(np.median(raw)), 4) if raw.size else None,
           "fit_error": round(float(np.median(fit)), 4) if fit.size else None}  # fmt: skip
    out["ratio"] = round(out["fit_error"] / out["raw_error"], 3) if raw.size and out["raw_error"] > 0 else None
    out["detection_ratio"] = round(len(both) / len(det), 3) if det else None
    if raw.size:
        per = fit / np.maximum(raw, 1e-9)
        out["per_image_ratio_median"] = round(float(np.median(per)), 3)
        out["fit_worse_share"] = round(float(np.mean(per > 1.0)), 3)
    rej = [r[K]["norm_error"] for r in det if r[K]["rejected"]]
    if rej:
        out["rejected_norm_error_median"] = round(float(np.median(rej)), 3)
    return out


def labelled_figures(folder: Path | None, task: Path):
    if folder is None:
        note("hands bench: no --labelled folder; labelled_images_* figures skipped")
        return
    import labelled_hands as LH

    runs = labelled_runs(folder, task)
    if not runs:
        note(f"hands bench: --labelled {folder} holds no labelled hand of {', '.join(LH.DATASETS)}; figures skipped")
        return
    main = labelled_summary(runs, "data")
    per_ds = {}
    for ds in LH.DATASETS:
        sub = [r for r in runs if r["hand"].dataset == ds]
        if sub:
            per_ds[ds] = labelled_summary(sub, "data")
    s = {"images": main["labelled"], "detected": main["detected"], "valid": main["valid"],
         "other_hand_detected": sum(r["other_hand"] for r in runs), "cropped": sum(r["cropped"] for r in runs),
         "K": f"the data's where given (rhd, interhand2.6m), else fx = fy = {FOCAL_GUESSES[0]} x width at the centre",
         "image": f"the whole image, or where the hand's keypoint box is under {LH.SMALL_HAND} of its shorter side a "
                  f"square crop {LH.CROP_MARGIN} times the box's longer side around it (no resizing)",
         "error": "per image the median pixel distance over the labelled keypoints / the labels' box diagonal; "
                  "the figures' errors are medians over images",
         "path": "one frame through the stage's mono defaults (MediaPipe, then track_from_candidates)",
         "summary": main, "by_dataset": per_ds,
         "by_K": {k: labelled_summary(runs, k) for k in [f"guess_{g}" for g in FOCAL_GUESSES]}}  # fmt: skip
    figure("labelled_images_2d_error_ratio", main["ratio"], "ratio", "<= 1.0", **s)
    figure("labelled_images_detection_ratio", main["detection_ratio"], "ratio", ">= 1.0", **s)
    figure("labelled_images_2d_error_raw", main["raw_error"], "label box diagonals", "reference", **s)
    figure("labelled_images_2d_error_fit", main["fit_error"], "label box diagonals", "<= raw", **s)


def make_demos(folder: Path, episodes: int | None) -> list[Path]:
    """The demonstrations in `folder`: all of them when `episodes` is None (a folder given with --demos),
    else the first `episodes`, synthesized (seed 0) where there are fewer."""
    existing = sorted(p.parent for p in folder.glob("*/ground_truth.zarr"))
    if episodes is None:
        if not existing:
            raise SystemExit(f"bench/hands.py: --demos {folder} holds no synthesized demonstration (*/ground_truth.zarr)")
        return existing
    if len(existing) >= episodes:
        return existing[:episodes]
    try:
        from dppipe.sim.synth import synthesize
    except ImportError as exc:
        note(f"hands bench: dppipe.sim.synth is unavailable ({exc}); synthesized-demo figures skipped")
        return []
    try:
        return synthesize(folder, episodes=episodes, objects=("bottle", "ball", "box"), seed=0, resolution=(640, 360),
                          progress=lambda i, n, name: note(f"synthesized {i}/{n} {name}"))
    except Exception as exc:
        note(f"hands bench: synthesize failed ({type(exc).__name__}: {exc}); synthesized-demo figures skipped")
        return []


def demo_figures(demos: list[Path], task: Path, store_dir: Path):
    import zarr

    from dppipe.run import run_stage
    from dppipe.store import Store
    from stages.ingest import discover

    from dppipe.vision import handmodel as hm

    store = Store(store_dir)
    errs, det, val, n, mirrored = [], 0, 0, 0, 0.0
    grasp: list[np.ndarray] = []  # (N, 6) mm in each episode's grasp windows
    depths, confs, vis = [], [], []
    for ep in discover(demos[0].parent):
        if demos[0].parent / ep.name not in demos:
            continue
        src = run_stage(store, "ingest", {}, source=ep)
        key = run_stage(store, "hand_track", {"model": str(task)}, inputs={"source": src}, episode=ep.name)
        art = store.open("hand_track", key)
        gt = zarr.open_group(str(demos[0].parent / ep.name / "ground_truth.zarr"), mode="r")
        gt_kp = gt["keypoints"][:].astype(np.float64)
        kp = art.array("joints_cam")[:, [0, 4, 8, 12, 16, 20]].astype(np.float64)
        valid = art.array("valid")
        T = min(len(gt_kp), len(kp))
        errs.append(hm.kp6_errors_mm(kp[:T], gt_kp[:T], valid[:T]) / 1000.0)  # (N, 6) metres
        grasp.append(hm.kp6_errors_mm(kp[:T], gt_kp[:T], valid[:T], hm.grasp_window(gt["contacts"][:T])))
        confs.append(art.array("confidence")[:T][valid[:T]])
        if art.has("finger_visibility"):
            vis.append(art.array("finger_visibility")[:T][valid[:T]])
        depths.append(gt_kp[:T, 0, 2])
        det += art.manifest.metrics["detection_rate"] * T
        mirrored += art.manifest.metrics.get("mirrored_fraction", 0.0) * T
        val += valid[:T].sum()
        n += T
    if not n:
        return
    per_kp = np.concatenate(errs) * 1000 if errs else np.zeros((0, 6))
    e = per_kp.ravel()
    z = np.concatenate(depths)
    s = {"episodes": len(demos), "frames": n, "hand_valid_rate": val / n, "mirrored_rate": mirrored / n, "wrist_depth_m": [float(z.min()), float(z.max())],
         "resolution": "640x360 stereo", "backend": "mediapipe + skeleton fit",
         "median_mm_per_keypoint": np.median(per_kp, 0).round(1).tolist() if len(per_kp) else None,
         "p90_mm_per_keypoint": np.percentile(per_kp, 90, 0).round(1).tolist() if len(per_kp) else None}  # fmt: skip
    conf = np.concatenate(confs) if confs else np.zeros(0)
    for q in (0.2, 0.4):  # what the per-frame confidence buys: the error over the frames at or above q
        m = conf >= q
        if m.any():
            s[f"conf_ge_{q}"] = {"share": round(float(m.mean()), 3), "median_mm": round(float(np.median(per_kp[m])), 2),
                                 "p90_mm": round(float(np.percentile(per_kp[m], 90)), 2)}  # fmt: skip
    if vis and len(per_kp):  # what finger_visibility says about the fingertips' error (index to pinky)
        v = np.concatenate(vis)[:, 1:]
        tips = per_kp[:, 2:]
        s["tip_error_by_finger_visibility"] = {
            name: {"share": round(float(m.mean()), 3), "median_mm": round(float(np.median(tips[m])), 2) if m.any() else None}
            for name, m in (("ge_0.9", v >= 0.9), ("lt_0.5", v < 0.5))
        }  # fmt: skip
    figure("kp6_error_median_mm", float(np.median(e)) if e.size else float("nan"), "mm", "<= 10 at 0.3-0.8 m", **s)
    figure("kp6_error_p90_mm", float(np.percentile(e, 90)) if e.size else float("nan"), "mm", "reference", **s)
    figure("hand_detection_rate", det / n, "fraction", "reference", **s)
    g = np.concatenate(grasp) if grasp else np.zeros((0, 6))
    gs = {"episodes": len(demos), "frames": int(len(g)), "window": list(hm.GRASP_WINDOW),
          "all_frames_median_mm": round(float(np.median(e)), 2) if e.size else None, "resolution": s["resolution"]}
    figure("kp6_grasp_error_median_mm", float(np.median(g)) if g.size else float("nan"), "mm",
           "<= 12 (grasp window: onset -10 to +15 frames)", **gs)
    for i, name in enumerate(hm.KP6_NAMES):
        figure(f"kp6_grasp_error_{name}_mm", float(np.median(g[:, i])) if len(g) else float("nan"), "mm",
               "<= 15" if name == "thumb" else "<= 12", **gs)


def speed_figures(task: Path, quick: bool):
    import cv2

    from dppipe.vision import hands as H
    from stages.hand_track import Params

    if not HAND_MP4.exists():
        note(f"hands bench: {HAND_MP4} absent; fps figures skipped")
        return
    n = 30 if quick else 90
    frames, fps = read_frames(HAND_MP4, n)
    p = Params()  # the stage's defaults: one tracked hand, fingertips refined, the stereo fit's weights
    nh, weights = p.hands_per_frame(), p.weights(stereo=True)
    lite = task.with_name("hand_landmarker_lite.task")
    variants = [("mediapipe", task)] + ([("mediapipe_lite", lite)] if lite.is_file() else [])
    for w, h in ((640, 360), (1280, 720)):
        left = [cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames]
        d = int(0.03 * w)
        right = [np.roll(f, -d, axis=1) for f in left]
        K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
        T_rl = np.eye(4)
        T_rl[0, 3] = -0.06
        for name, model in variants:
            # warm-up: models loaded, torch imported
            wl = H.detect_video(enumerate(left[:3]), 3, fps, model, nh)
            wr = H.detect_video(enumerate(right[:3]), 3, fps, model, nh)
            H.track_from_candidates(wl, K, wr, K, T_rl, weights=weights)
            c0, w0 = time.process_time(), time.perf_counter()
            cl = H.detect_video(enumerate(left), n, fps, model, nh, refine_tips=p.refine_tips(True))
            cr = H.detect_video(enumerate(right), n, fps, model, nh, refine_tips=p.refine_tips(True))
            c1 = time.process_time()
            H.track_from_candidates(cl, K, cr, K, T_rl, weights=weights)
            c2, w2 = time.process_time(), time.perf_counter()
            s = dict(frames=n, num_hands=nh, tip_refine=p.refine_tips(True), fit_iterations=weights.iterations,
                     wall_fps=n / (w2 - w0), detect_ms_per_stereo_frame=(c1 - c0) / n * 1000,
                     fit_ms_per_stereo_frame=(c2 - c1) / n * 1000)  # fmt: skip
            figure(f"fps_{name}_{w}x{h}", n / (c2 - c0), "stereo frames/s (CPU time)", "reference", **s)
            if name == "mediapipe" and (w, h) == (640, 360):
                figure("hand_fit_ms_per_frame", (c2 - c1) / n * 1000, "ms CPU per stereo frame",
                       "small against 66 ms (15 stereo frames/s per worker for all of extraction)", **s)  # fmt: skip


def realtime_figure(demos: list[Path], models: Path, store_dir: Path):
    import zarr

    if not demos:
        return
    # the pipeline runs every episode of the demos' folder (a reused --demos folder may hold more than the
    # accuracy figures use), so the video seconds are counted over all of them
    ran = sorted(p for p in demos[0].parent.iterdir() if (p / "ground_truth.zarr").is_dir())
    seconds = sum(zarr.open_group(str(d / "ground_truth.zarr"), mode="r")["timestamps"].shape[0] / 30.0 for d in ran)
    env = dict(os.environ, DPPIPE_MODELS=str(models))
    manifest = store_dir.parent / "extract_bench.yaml"
    manifest.write_text(
        f"name: extract_bench\nsources: {demos[0].parent}\nsteps:\n  - {{id: ingest, stage: ingest}}\n"
        "  - {id: hand_track, stage: hand_track}\n  - {id: segment, stage: segment}\n"
        "  - {id: depth_lift, stage: depth_lift}\n"
    )  # what `dppipe extract` runs, on just these demos
    cmd = [sys.executable, "-m", "dppipe.cli", "run", str(manifest), "--store", str(store_dir), "--workers", "2"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        note(f"hands bench: the extraction pipeline failed (exit {proc.returncode}); extract_realtime_factor skipped:\n"
             f"{(proc.stderr or proc.stdout)[-1500:]}")  # fmt: skip
        return
    figure("extract_realtime_factor", seconds / wall, "video s per wall s", ">= 1 (640x360 stereo, 2 workers)",
           episodes=len(ran), video_seconds=seconds, wall_s=wall, workers=2)  # fmt: skip


def main():
    p = parser(__doc__)
    p.add_argument("--episodes", type=int, default=None, help="synthesized demonstrations (default 4, quick 1)")
    p.add_argument("--demos", type=Path, default=None, help="a folder of synthesized demos to reuse (all of them, unless --episodes)")
    p.add_argument("--models", type=Path, default=Path(os.environ.get("DPPIPE_MODELS") or ROOT / "models"))
    p.add_argument("--accuracy-only", action="store_true",
                   help="only the synthesized demos' accuracy figures (kp6_*, hand_detection_rate)")
    p.add_argument("--labelled", type=Path, default=None,
                   help="a folder of public labelled hand images (see bench/labelled_hands.py) for the labelled_images_* figures")
    p.add_argument("--labelled-only", action="store_true", help="only the labelled_images_* figures")
    args = p.parse_args()
    task = args.models / "hand_landmarker.task"
    if not task.is_file():
        note(f"hands bench: {task} absent; run `dppipe models fetch` first. No figures.")
        return 1
    quick = args.quick
    if args.labelled_only:
        labelled_figures(args.labelled, task)
        return 0
    if not args.accuracy_only:
        labelled_figures(args.labelled, task)
        if HAND_MP4.exists():
            frames, fps = read_frames(HAND_MP4, 150 if quick else None)
            h, w = frames[0].shape[:2]
            K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
            clip_figures("hand_video", frames, fps, K, task, {"clip": HAND_MP4.name, "K": "fx = 0.9 width (assumed)"})
        else:
            note(f"hands bench: {HAND_MP4} absent; hand_video figures skipped")
        vitra_figures(task, quick)
        speed_figures(task, quick)
    with tempfile.TemporaryDirectory(prefix="dppipe-hands-bench-") as tmp:
        folder = args.demos or Path(tmp) / "demos"
        # a folder given: every demonstration in it (its first four, alphabetically, were balls and bottles only)
        default = None if args.demos and not args.episodes else (1 if quick else 4)
        demos = make_demos(folder, args.episodes or default)
        if demos:
            demo_figures(demos, task, Path(tmp) / "store")
            if not args.accuracy_only:
                realtime_figure(demos, args.models, Path(tmp) / "store-extract")
    return 0


if __name__ == "__main__":
    sys.exit(main())
