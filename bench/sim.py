"""Simulation benchmarks (issue 3): oracle success per object, synthesized-demo success, MediaPipe detection
on synthesized videos, synthesis speed, physics and render speed. One JSON line per figure on stdout.

    python bench/sim.py [--quick] [--synth-only] [--hand-model hand_landmarker.task]

`--synth-only` prints only the synthesizer's figures (synth_success, synth_s_per_10s_demo[_160x90],
synth_s_per_10s_demo_ground_truth[_160x90] and synth_speedup_ground_truth[_160x90]: the same episode filmed
and written as ground truth alone, `synthesize(videos=False)`; synth_hand_detection), for re-measuring
them after a change to the synthesizer.

`synth_hand_detection` needs a MediaPipe HandLandmarker model (`--hand-model`, or $DPPIPE_HAND_LANDMARKER);
without one that figure is not printed (a note goes to stderr).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def machine() -> str:
    return f"{os.cpu_count()} cpu, gpu none (EGL offscreen)"


def emit(figure, value, unit, goal, **settings):
    settings["loadavg_1m"] = round(os.getloadavg()[0], 2)  # shared machines: context for the timings
    print(json.dumps({"figure": figure, "value": value, "unit": unit, "goal": goal, "machine": machine(),
                      "settings": settings}), flush=True)


def oracle(trials_per_cell: int):
    from dppipe.sim.env import RobotEnv
    from dppipe.sim.oracle import Oracle
    from dppipe.sim.world import CATEGORIES, CELLS

    for obj in CATEGORIES:
        ok, failures = [], []
        for cell in range(len(CELLS)):
            for k in range(trials_per_cell):
                env = RobotEnv("pick-place", obj, cell=cell, seed=1000 + 10 * cell + k, resolution=(32, 18))
                o = Oracle(env, np.random.default_rng(k))
                ok.append(o.pick_place())
                if not ok[-1]:
                    failures.append({"cell": cell, "trial": k, "why": o.outcome, "plan": o.log[0]})
        emit(f"oracle_success_{obj}", float(np.mean(ok)), "fraction", ">= 0.95",
             trials=len(ok), cells=len(CELLS), per_cell=trials_per_cell, failures=failures)


def synth_success(n: int):
    from dppipe.sim.synth import plan_episode, run_plan
    from dppipe.sim.world import CATEGORIES

    ok = []
    for i in range(n):
        plan = plan_episode(i, "pick-place", list(CATEGORIES), 100, False)
        demo, _, success = run_plan(plan, (32, 18), render=False, seed=100)
        demo.close()
        ok.append(success)
    emit("synth_success", float(np.mean(ok)), "fraction", ">= 0.95", episodes=n, objects=list(CATEGORIES),
         note="physics identical to rendered synthesis; rendering skipped")


def _fetched_model() -> str | None:
    """The model `dppipe models fetch` built (`make test` / `make demo` build it), if there is one."""
    try:
        from dppipe.vision.models import hand_landmarker_model

        return str(hand_landmarker_model()[0])
    except Exception:
        return None


def synth_speed_and_detection(hand_model: str | None, n_detect: int):
    from dppipe.sim.synth import synthesize

    import zarr

    with tempfile.TemporaryDirectory() as tmp:
        # filmed and ground truth alone, alternated so a load change on this shared machine hits both alike
        runs: dict[tuple, list[float]] = {}
        for rep in range(2):
            for res in ((640, 360), (160, 90)):
                for videos in (True, False):
                    t = time.perf_counter()
                    eps = synthesize(Path(tmp) / f"{rep}_{res[0]}_{videos}", objects=["ball"], episodes=1, seed=5,
                                     resolution=res, videos=videos)
                    runs.setdefault((res, videos), []).append(time.perf_counter() - t)
        T = zarr.open_group(str(eps[0] / "ground_truth.zarr"), mode="r")["joints"].shape[0]
        per10 = {k: min(v) * 10.0 / (T / 30.0) for k, v in runs.items()}  # the best of 2: the least disturbed
        for res in ((640, 360), (160, 90)):
            tag = "" if res == (640, 360) else f"_{res[0]}x{res[1]}"
            emit(f"synth_s_per_10s_demo{tag}", round(per10[(res, True)], 2), "s", "<= 30", resolution=list(res),
                 demo_seconds=round(T / 30.0, 2), includes="physics, 2 RGB + segmentation + depth renders, H.264, zarr",
                 runs=[round(x, 2) for x in runs[(res, True)]])
            emit(f"synth_s_per_10s_demo_ground_truth{tag}", round(per10[(res, False)], 2), "s",
                 "(the ground truth alone: videos=False, the ground-truth routes' corpus)", resolution=list(res),
                 demo_seconds=round(T / 30.0, 2), includes="physics, segmentation + depth render, zarr",
                 runs=[round(x, 2) for x in runs[(res, False)]])
            emit(f"synth_speedup_ground_truth{tag}", round(per10[(res, True)] / per10[(res, False)], 3), "ratio",
                 "> 1 (filmed / ground truth alone, same episode, same run)", resolution=list(res))
        if hand_model is None:
            print("synth_hand_detection: no HandLandmarker model given (--hand-model); figure omitted", file=sys.stderr)
            return
        objects = ["bottle", "box", "ball", "towel", "teddy"]
        eps = synthesize(Path(tmp) / "det", objects=objects, episodes=n_detect, seed=6, resolution=(640, 360))
        rate, frames = detection_rate(hand_model, eps)
        emit("synth_hand_detection", round(rate, 4), "fraction of frames", ">= 0.90", episodes=len(eps),
             frames=frames, views="left+right", detector="MediaPipe HandLandmarker (full models)")


def detection_rate(model_path: str, episodes) -> tuple[float, int]:
    import av
    import mediapipe as mp
    from mediapipe.tasks import python as mpt
    from mediapipe.tasks.python import vision

    opts = vision.HandLandmarkerOptions(base_options=mpt.BaseOptions(model_asset_path=model_path), num_hands=1,
                                        running_mode=vision.RunningMode.VIDEO)
    hits = total = 0
    for ep in episodes:
        for view in ("left.mp4", "right.mp4"):
            det = vision.HandLandmarker.create_from_options(opts)
            with av.open(str(ep / view)) as c:
                for i, frame in enumerate(c.decode(video=0)):
                    img = mp.Image(image_format=mp.ImageFormat.SRGB, data=np.ascontiguousarray(frame.to_ndarray(format="rgb24")))
                    r = det.detect_for_video(img, int(i * 1000 / 30))
                    hits += bool(r.hand_landmarks)
                    total += 1
            det.close()
    return hits / max(total, 1), total


def physics_and_render():
    import mujoco

    from dppipe.sim.env import RobotEnv

    env = RobotEnv("multi-object", "ball", cell=0, seed=0, resolution=(640, 360))
    n = 5000
    t = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(env.model, env.data)
    emit("physics_steps_per_s", round(n / (time.perf_counter() - t), 1), "steps/s", "faster is better",
         scene="robot + 4 objects + bowl", timestep=env.model.opt.timestep)
    env.render_stereo()
    k = 10
    t = time.perf_counter()
    for _ in range(k):
        env.render_stereo()
    emit("render_ms_per_stereo_pair", round((time.perf_counter() - t) / k * 1000, 1), "ms", "lower is better",
         resolution=[640, 360], renderer=os.environ.get("MUJOCO_GL"))
    env.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 trial per cell, fewer episodes")
    ap.add_argument("--hand-model", default=os.environ.get("DPPIPE_HAND_LANDMARKER") or _fetched_model())
    ap.add_argument("--synth-only", action="store_true", help="only the synthesizer's figures")
    a = ap.parse_args()
    if not a.synth_only:
        physics_and_render()
        oracle(1 if a.quick else 6)
    synth_success(5 if a.quick else 50)
    synth_speed_and_detection(a.hand_model, 1 if a.quick else 5)


if __name__ == "__main__":
    main()
