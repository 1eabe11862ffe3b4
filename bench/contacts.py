"""Contact benchmarks: proposal agreement with ground-truth contacts, and the annotator's load time.

Figures (one JSON line each on stdout):
- contact_f1, contact_f1_<finger>: frame-level F1 of the automatic proposals against the synthesizer's
  ground-truth contacts (goal >= 0.9 on synthesized pick-and-place). The proposals are what
  `dppipe annotate-contacts --auto` makes: the pick-and-place manifest's extraction steps (ingest,
  segment, depth_lift, hand_track) and contact_annotate with its defaults, run through the engine on
  synthesized stereo videos of all five objects, so extraction's errors are in the figure;
  its settings split the loss: F1 with the proposal's grasp frames and every finger
  (f1_grasp_frames_every_finger), and with the fingers the ground truth has touching there
  (f1_grasp_frames_right_fingers: what a perfect choice of fingers would reach with these grasp times);
- contact_onset_error_frames (and contact_offset_error_frames): mean |start| (|stop|) difference between
  each true contact and the proposed one overlapping it most (same proposals);
- contact_f1_gt_inputs: the same proposal function and parameters given the ground-truth hand keypoints
  and the target's points lifted from its ground-truth mask and depth the way depth_lift samples them
  (extraction without its own errors): contact_f1 minus this is what extraction costs, this minus 1 what
  the proposal algorithm misses. Its settings also give F1 with only the hand or only the points
  extracted;
- contact_visibility_auc: whether the hand tracker's `finger_visibility` (share of each digit that looks
  like skin) tells the fingers that touch from those that do not inside the grasp: per episode and
  finger, its median over the extracted grasp interval's tracked frames (`hold_interval` on the
  extracted inputs, `grasp_visibility`), a finger touching if the ground truth has it in contact over
  half the interval; the AUC of "less visible = touching" (0.5: no information, 1: separates). Its
  settings give the fingertip keypoint error by visibility, inside and outside the grasp;
- contact_flexion_auc: whether a finger folded further marks one that does not touch (a finger that finds
  nothing in reach closes on to its joint limits): per episode and finger the median summed flexion
  (`dppipe.contacts.finger_flexion`) of the extracted hand_track joints over the proposal's grasp frames,
  a finger touching if the ground truth has it in contact over half of them; the AUC of "less flexed =
  touching". Its settings give the same from the synthesizer's true joints on the same frames
  (auc_true_joints) and how many grasp frames had extracted joints at all;
- annotator_load_s: from opening the annotator page on a 10 s 640x360 episode until its first frame,
  overlay and timeline are drawn, in headless Chromium (goal < 1 s); annotator_all_frames_s: until every
  frame of it has loaded.

Ground truth: `dppipe.sim.synth.synthesize` (pick-and-place of the five objects in turn, MuJoCo's
contacts between each distal phalanx and the target). The reported figure uses seed 0 (the default);
the proposal parameters were chosen on seed 100 episodes (`--seed 100`), never on seed 0. Without the
synthesizer (or with --fixture) a synthetic pick-and-place trajectory fixture defined below stands in
for contact_f1 (said on stderr and in `settings`).

    python bench/contacts.py [--quick] [--no-browser] [--episodes N] [--seed S] [--synth-dir DIR]
                             [--store DIR] [--workers J] [--fixture] [--stored]
    python bench/contacts.py --synth-dir DIR --grasp-views JPG   # what the camera sees of each grasp

--synth-dir and --store keep the synthesized videos and the extraction's store for a rerun (both are
temporary otherwise); a store made before the extraction code changed holds the old results. --stored
scores proposals from the extraction already in --store without running it (the contact stage alone):
the artifacts the current manifest makes where the store has them, else the ones its index recorded
last (an experiment with other parameters may have run last; stderr and `settings.inputs` say how many).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dppipe import contacts as C  # noqa: E402

MACHINE = f"{os.cpu_count()} cpu, gpu none"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]


def emit(figure: str, value, unit: str, goal: str, settings: dict) -> None:
    print(json.dumps({"figure": figure, "value": value, "unit": unit, "goal": goal, "machine": MACHINE, "settings": settings}), flush=True)


# --- a synthetic pick-and-place fixture ------------------------------------------------------------------

SYNTH_OBJECTS = ("bottle", "box", "ball", "towel", "teddy")  # the paper's five, in its order

# which fingers close on each object (pre-shapes), and the object's size
OBJECTS = {
    "ball": ("sphere", 0.035, (1, 1, 1, 0, 0)),
    "bottle": ("cylinder", 0.033, (1, 1, 1, 1, 1)),
    "box": ("box", 0.04, (1, 1, 1, 1, 0)),
    "towel": ("box", 0.05, (1, 1, 1, 0, 0)),
    "teddy": ("sphere", 0.05, (1, 1, 1, 1, 1)),
}


def _surface(kind: str, r: float, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """n points and outward normals on an object's surface, centred at the origin."""
    if kind == "sphere":
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        return r * v, v
    if kind == "cylinder":  # axis along y (upright in the camera frame), height 4r
        a = rng.uniform(0, 2 * np.pi, n)
        nrm = np.stack([np.cos(a), np.zeros(n), np.sin(a)], 1)
        return r * nrm + np.stack([np.zeros(n), rng.uniform(-2 * r, 2 * r, n), np.zeros(n)], 1), nrm
    face = rng.integers(0, 6, n)  # a cube of half-size r
    p = rng.uniform(-r, r, (n, 3))
    nrm = np.zeros((n, 3))
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    p[np.arange(n), axis] = sign * r
    nrm[np.arange(n), axis] = sign
    return p, nrm


def fixture_episode(seed: int, obj: str, fps: float = 30.0):
    """One pick-and-place as extraction would see it: noisy tracked keypoints and the target's 128
    depth-lifted points (visible side only, depth noise, a few mask-bleed outliers), with ground truth.

    Returns (keypoints (T, 6, 3), points (T, 128, 3), points_valid (T,), hand_valid (T,), truth (T, 5))."""
    rng = np.random.default_rng(seed)
    kind, r, fingers = OBJECTS[obj]
    # timing (seconds): approach, close, hold+lift+carry, release, retreat; randomised like many people
    t_app, t_close, t_hold, t_rel, t_ret = rng.uniform([0.8, 0.15, 1.2, 0.15, 0.5], [1.6, 0.4, 2.5, 0.4, 1.0])
    T = int(round((t_app + t_close + t_hold + t_rel + t_ret) * fps))
    t = np.arange(T) / fps
    start = np.array([rng.uniform(-0.1, 0.05), rng.uniform(0.0, 0.05), rng.uniform(0.45, 0.6)])
    goal = start + np.array([rng.uniform(0.15, 0.25), rng.uniform(-0.08, -0.03), rng.uniform(-0.03, 0.03)])
    # object path: rests, then lifted and carried during the hold, rests at the goal
    s_hold = np.clip((t - t_app - t_close) / t_hold, 0, 1)
    s = 0.5 - 0.5 * np.cos(np.pi * s_hold)
    lift = 0.06 * np.sin(np.pi * s_hold)
    centre = start + (goal - start) * s[:, None]
    centre[:, 1] -= lift
    # grasp directions per fingertip: around the object, mostly sideways (as seen from the camera)
    yaw0 = rng.uniform(-0.4, 0.4)
    spread = np.array([np.pi, 0.0, 0.45, 0.9, 1.35]) * rng.uniform(0.8, 1.1)
    tilt = rng.uniform(-0.5, 0.5, 5)
    ang = yaw0 + spread
    dirs = np.stack([np.cos(ang) * np.cos(tilt), np.sin(tilt), np.sin(ang) * np.cos(tilt)], 1)  # (5, 3)
    pad = 0.008  # fingertip keypoint to the surface when touching
    # per-finger contact onsets / offsets (fingers close and open at slightly different times)
    on = t_app + t_close * rng.uniform(0.6, 1.0, 5)
    off = t_app + t_close + t_hold + t_rel * rng.uniform(0.0, 0.4, 5)
    truth = np.zeros((T, 5), np.uint8)
    kp = np.zeros((T, 6, 3))
    for f in range(5):
        if fingers[f]:
            truth[:, f] = (t >= on[f]) & (t < off[f])
        # gap to the surface: far on approach, closing to pad at onset, opening after offset
        far = 0.06 + 0.15 * np.clip((t_app - t) / t_app, 0, 1)
        closing = np.clip((t - (on[f] - 0.25)) / 0.25, 0, 1)
        opening = np.clip((t - off[f]) / 0.3, 0, 1)
        gap = far + (pad - far) * closing
        gap = gap + (0.07 - gap) * opening
        if not fingers[f]:
            gap = np.maximum(gap, 0.03 + 0.02 * rng.uniform())  # curled away, not touching
        if kind == "sphere":
            reach = r
        elif kind == "cylinder":
            reach = r / max(1e-3, np.hypot(dirs[f, 0], dirs[f, 2])) * 1.0
            reach = min(reach, 2 * r)
        else:
            reach = r / np.abs(dirs[f]).max()
        kp[:, f + 1] = centre + dirs[f] * (reach + gap)[:, None]
    kp[:, 0] = centre + np.array([0.0, -0.09, -0.03]) + (kp[:, 1:].mean(1) - centre) * 0.3
    kp += rng.normal(scale=0.004, size=kp.shape)  # tracker noise
    hand_valid = np.ones(T, bool)
    for _ in range(rng.integers(0, 3)):  # short tracking dropouts
        a = rng.integers(0, T - 4)
        hand_valid[a : a + rng.integers(1, 4)] = False
    kp[~hand_valid] = np.nan
    # object points: the camera-facing side only, depth noise, a few outliers from mask bleeding
    pts = np.full((T, 128, 3), np.nan)
    base, nrm = _surface(kind, r, 2048, rng)
    for i in range(T):
        world = centre[i] + base
        visible = (nrm * (-world)).sum(1) > 0  # facing the camera at the origin
        cand = world[visible]
        pick = cand[rng.choice(len(cand), 128, replace=len(cand) < 128)]
        pick = pick + rng.normal(scale=[0.001, 0.001, 0.004], size=pick.shape)
        bleed = rng.random(128) < 0.02
        pick[bleed, 2] += rng.uniform(0.03, 0.2, bleed.sum())
        pts[i] = pick
    pts_valid = np.ones(T, bool)
    occluded = (truth.sum(1) > 0) & (rng.random(T) < 0.03)  # the hand hides the object now and then
    pts_valid[occluded] = False
    return kp.astype(np.float32), pts.astype(np.float32), pts_valid, hand_valid, truth


def _lift(mask: np.ndarray, depth_m: np.ndarray, K: np.ndarray, rng) -> np.ndarray | None:
    """The target's 128 points from its mask and a depth map, the way depth_lift samples them."""
    from dppipe.vision.depth import LiftConfig, candidate_pixels, sample_points

    cfg = LiftConfig()
    uv = candidate_pixels(mask, cfg, rng)
    if len(uv) == 0:
        return None
    u, v = uv[:, 0].astype(int), uv[:, 1].astype(int)
    z = depth_m[v, u].astype(np.float64)
    z[z <= 0] = np.nan
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    return sample_points(cam, cfg, rng)


def proposal_kwargs(p) -> dict:
    """The contact_annotate Params that `propose_contacts` takes."""
    from stages.contact_annotate import PROPOSAL_PARAMS

    return {k: getattr(p, k) for k in PROPOSAL_PARAMS}


def synthesized(n: int, seed: int, resolution: tuple[int, int], folder: Path) -> list[Path]:
    """n pick-and-place demonstrations (the five objects in turn) in `folder`, reused if already there."""
    from dppipe.sim.synth import synthesize

    os.environ.setdefault("MUJOCO_GL", "egl")
    want = {"task": "pick-place", "objects": list(SYNTH_OBJECTS), "episodes": n, "seed": seed, "diverse": False,
            "resolution": list(resolution)}
    meta = folder / "synth.json"
    if meta.exists() and json.loads(meta.read_text()) == want:
        return sorted(p.parent for p in folder.glob("*/ground_truth.zarr"))
    t0 = time.perf_counter()
    dirs = synthesize(folder, objects=list(SYNTH_OBJECTS), episodes=n, seed=seed, resolution=resolution,
                      progress=lambda i, k, name: print(f"bench/contacts: synthesized {name} ({i}/{k})", file=sys.stderr))
    print(f"bench/contacts: synthesized {n} episodes in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return dirs


def extract_and_propose(folder: Path, store_dir: Path, workers: int = 1, contact_params: dict | None = None):
    """Run the pick-and-place manifest's steps up to contact_annotate on the episodes in `folder`
    through the engine (what `dppipe annotate-contacts --auto` runs) -> (store, {episode: {step: key}})."""
    from dppipe.manifest import load_pipeline
    from dppipe.run import Runner, make_executor, plan
    from dppipe.store import Store

    os.environ.setdefault("DPPIPE_MODELS", str(ROOT / "models"))  # the HandLandmarker `dppipe models fetch` built
    pipe, _ = load_pipeline(ROOT / "manifests" / "pick_place.yaml")
    want = ("ingest", "segment", "depth_lift", "hand_track", "contact_annotate")
    steps = [s for s in pipe.steps if s.step_id in want]
    if contact_params:
        steps = [s.model_copy(update={"params": {**s.params, **contact_params}}) if s.step_id == "contact_annotate" else s
                 for s in steps]
    pipe = pipe.model_copy(update={"steps": steps, "synth": {}})
    store = Store(store_dir)
    pl = plan(pipe, store, {"task": Path(folder)})
    t0 = time.perf_counter()
    ex = make_executor(workers)
    try:
        summary = Runner(store, ex).run(pl)
    finally:
        ex.close()
    for e in summary.failed:
        print(f"bench/contacts: {e.step} failed on {e.episode}: {e.reason}", file=sys.stderr)
    ran = summary.counts().get("RUN", 0)
    print(f"bench/contacts: extraction + proposals: {ran} ran, {summary.counts().get('HIT', 0)} cached, "
          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
    keys: dict[str, dict[str, str]] = {}
    for (step, ep), key in summary.keys.items():
        if ep:
            keys.setdefault(ep, {})[step] = key
    return store, keys


STORED_STEPS = ("ingest", "depth_lift", "hand_track")


def manifest_keys(folder: Path, store) -> dict[str, dict[str, str]]:
    """{episode: {step: key}} of the pick-and-place manifest's ingest .. hand_track steps on the episodes
    in `folder` (current code and manifest, planned, not run), for the artifacts `store` already holds;
    {} where the folder cannot be planned (no sidecars). A store's index records the extraction that
    last ran, which may be an experiment with other parameters; these are the ones the manifest makes."""
    from dppipe.errors import DppipeError
    from dppipe.manifest import load_pipeline
    from dppipe.run import plan

    os.environ.setdefault("DPPIPE_MODELS", str(ROOT / "models"))  # the HandLandmarker `dppipe models fetch` built
    pipe, _ = load_pipeline(ROOT / "manifests" / "pick_place.yaml")
    want = ("segment",) + STORED_STEPS
    pipe = pipe.model_copy(update={"steps": [s for s in pipe.steps if s.step_id in want], "synth": {}})
    try:
        pl = plan(pipe, store, {"task": Path(folder)})
    except DppipeError as exc:
        print(f"bench/contacts: cannot plan the manifest on {folder} ({exc}); using the store's index", file=sys.stderr)
        return {}
    keys: dict[str, dict[str, str]] = {}
    for it in pl.items:
        if it.episode and it.step.step_id in STORED_STEPS and store.exists(it.stage.name, it.key):
            keys.setdefault(it.episode, {})[it.step.step_id] = it.key
    return keys


def stored_and_propose(folder: Path, store_dir: Path, from_index: dict[str, int] | None = None):
    """Proposals from the extraction already in a store, without running it again (so a change to an
    extraction stage's code elsewhere does not re-extract): per episode of `folder` the ingest,
    depth_lift and hand_track artifacts that the current manifest makes where the store has them
    (`manifest_keys`), else the ones its index last recorded (said on stderr), and contact_annotate
    (current code, defaults) run on them -> (store, {episode: {step: key}}); `from_index`, if given,
    gets {step: how many episodes took the index's artifact}."""
    from dppipe.run import run_stage
    from dppipe.store import Store

    store = Store(store_dir)
    planned = manifest_keys(folder, store)
    keys: dict[str, dict[str, str]] = {}
    from_index = {} if from_index is None else from_index
    for ep in sorted(p.parent.name for p in Path(folder).glob("*/ground_truth.zarr")):
        k, missing = {}, []
        for step in STORED_STEPS:
            key = planned.get(ep, {}).get(step)
            if key is None:
                spec = store.last_spec(step, ep)
                key = spec.key if spec is not None and store.exists(step, spec.key) else None
                if key is not None:
                    from_index[step] = from_index.get(step, 0) + 1
            if key is None:
                missing.append(step)
            k[step] = key
        if missing:
            print(f"bench/contacts: {store_dir} has no {', '.join(missing)} artifact for {ep}; it counts as no contact",
                  file=sys.stderr)
            continue
        k["contact_annotate"] = run_stage(store, "contact_annotate", {}, episode=ep, inputs={
            "objects": k["depth_lift"], "hand": k["hand_track"], "source": k["ingest"]})
        keys[ep] = k
    if from_index:
        print("bench/contacts: not made by the current manifest (its index's last artifact instead): "
              + ", ".join(f"{step} {n} episodes" for step, n in from_index.items()), file=sys.stderr)
    return store, keys


def flexion_evidence(grasp: np.ndarray, truth: np.ndarray, joints_gt: np.ndarray, joints_x: np.ndarray | None,
                     valid_x: np.ndarray | None) -> dict | None:
    """One episode's `contact_flexion_auc` inputs: over the proposal's grasp frames `grasp` (T,) bool, per
    finger the median summed flexion (`dppipe.contacts.finger_flexion`) of the true joints and of the
    extracted ones (frames where they are finite and valid; NaN without), whether it touches there (the
    ground truth over half the frames), and how many grasp frames had extracted joints. None without a
    grasp."""
    g = np.asarray(grasp, bool)
    if not g.any():
        return None
    out = {"touching": np.asarray(truth)[g].mean(0) > 0.5,
           "gt": np.nanmedian(C.finger_flexion(joints_gt)[g], axis=0), "extracted": np.full(5, np.nan), "frames": 0,
           "grasp_frames": int(g.sum())}
    if joints_x is not None:
        fx = C.finger_flexion(joints_x)
        ok = g & np.isfinite(fx).all(1) & (np.ones(len(g), bool) if valid_x is None else np.asarray(valid_x, bool))
        out["frames"] = int(ok.sum())
        if ok.any():
            out["extracted"] = np.median(fx[ok], axis=0)
    return out


def _flexion_auc(ev: list[dict], which: str) -> tuple[float, dict]:
    """Pooled and per-finger AUC of "less flexed = touching" over episodes (NaN scores left out)."""
    score = np.array([-e[which] for e in ev])  # (E, 5)
    touch = np.array([e["touching"] for e in ev])
    per = {f: auc(score[:, i], touch[:, i]) for i, f in enumerate(C.FINGERS)}
    return auc(score.ravel(), touch.ravel()), {f: round(a, 3) if np.isfinite(a) else None for f, a in per.items()}


def extracted_visibility(store, keys: dict[str, str]) -> np.ndarray | None:
    """The hand artifact's finger_visibility (T, 5), None where it has none (older artifacts, other backends)."""
    hand = store.open("hand_track", keys["hand_track"])
    return np.asarray(hand.array("finger_visibility"), np.float64) if hand.has("finger_visibility") else None


def auc(score, label) -> float:
    """P(score of a positive > score of a negative), ties half; NaN scores left out; NaN without both."""
    score, label = np.asarray(score, np.float64), np.asarray(label, bool)
    keep = np.isfinite(score)
    pos, neg = score[keep & label], score[keep & ~label]
    if not len(pos) or not len(neg):
        return float("nan")
    return float(((pos[:, None] > neg[None]) + 0.5 * (pos[:, None] == neg[None])).mean())


def visibility_evidence(kp_x, pts_x, pv_x, hv_x, vis, kp_gt, truth, kw) -> dict | None:
    """One episode's `contact_visibility_auc` inputs: per finger the median visibility over the extracted
    grasp and whether it touches there; fingertip errors (m) and visibilities in and outside the grasp."""
    pts = np.where(np.asarray(pv_x, bool)[:, None, None], np.asarray(pts_x, np.float64), np.nan)
    if kw["jump_m"] > 0:
        pts = C.drop_jumps(pts, kw["jump_m"])
    kp = np.asarray(kp_x, np.float64)
    held = C.hold_interval(kp, pts, hv_x, fingers=2, k=kw["k"], arrive_m=kw["hold_arrive_m"],
                           reach_m=kw["hold_reach_m"], moved_m=kw["hold_moved_m"])
    if held is None or held[1] <= held[0]:
        return None
    s, e = held
    err = np.linalg.norm(kp[:, 1:] - np.asarray(kp_gt, np.float64)[:, 1:], axis=-1)  # (T, 5)
    ok = np.isfinite(err).all(1) & (vis.sum(1) > 0)
    if hv_x is not None:
        ok &= np.asarray(hv_x, bool)
    inside = np.zeros(len(kp), bool)
    inside[s:e] = True
    return {"median": C.grasp_visibility(vis, held, hv_x), "touching": truth[s:e].mean(0) > 0.5,
            "err_in": err[ok & inside], "vis_in": vis[ok & inside], "err_out": err[ok & ~inside], "vis_out": vis[ok & ~inside]}


def _error_by_visibility(err: np.ndarray, vis: np.ndarray) -> dict:
    out = {}
    for lo, hi in ((0.0, 0.5), (0.5, 0.9), (0.9, 1.01)):
        m = (vis >= lo) & (vis < hi)
        out[f"[{lo}, {min(hi, 1.0)}{')' if hi < 1 else ']'}"] = {
            "finger_frames": int(m.sum()), "median_mm": round(1000 * float(np.median(err[m])), 1) if m.any() else None}
    return out


def extracted_inputs(store, keys: dict[str, str]):
    """The extracted (keypoints, target points, points valid, hand valid) of one episode's artifacts."""
    hand, obj = store.open("hand_track", keys["hand_track"]), store.open("depth_lift", keys["depth_lift"])
    j = 0  # the target comes first in `names`
    return (hand.array("keypoints"), obj.array("points")[:, j], obj.array("valid")[:, j],
            hand.array("valid") if hand.has("valid") else None)


def load_synthesized(dirs, seed: int = 0):
    """Synthesized episode folders -> per episode (keypoints, points, points_valid, hand_valid, truth): the
    ground-truth hand, and the target's points lifted from its ground-truth mask and depth."""
    import zarr

    from dppipe.io.sidecar import Sidecar

    rng = np.random.default_rng(seed)
    out = []
    for ep in dirs:
        g = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
        sc = Sidecar.model_validate_json((ep / "episode.json").read_text())
        K = sc.intrinsics.matrix()
        kp = np.asarray(g["keypoints"][...], np.float32)
        truth = np.asarray(g["contacts"][...], np.uint8)
        j = list(g.attrs["names"]).index(g.attrs["target"])
        masks = g["masks"]
        depth = g["depth_mm"]
        T = kp.shape[0]
        pts = np.full((T, 128, 3), np.nan, np.float32)
        pv = np.zeros(T, bool)
        for t in range(T):
            p = _lift(np.asarray(masks[t, j]), np.asarray(depth[t]) * 0.001, K, rng)
            if p is not None:
                pts[t], pv[t] = p, True
        out.append((kp, pts, pv, np.ones(T, bool), truth))
    return out


def _true_joints(ep: Path) -> np.ndarray:
    import zarr

    return np.asarray(zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")["joints"][...], np.float64)


def _succeeded(ep: Path) -> bool:
    import zarr

    return bool(zarr.open_group(str(ep / "ground_truth.zarr"), mode="r").attrs.get("success", True))


def _f1_of(preds, truths) -> dict:
    return C.f1_scores(np.concatenate(preds), np.concatenate(truths))


def finger_split(pred: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the proposal's loss lies: its grasp frames (any finger proposed) with every finger, and with
    the fingers that the ground truth has touching over more than half of them -> two (T, 5) labels."""
    grasp = np.asarray(pred).astype(bool).any(1)
    every = np.repeat(grasp[:, None], 5, axis=1)
    right = every & (np.asarray(truth)[grasp].astype(bool).mean(0) > 0.5 if grasp.any() else np.zeros(5, bool))
    return every.astype(np.uint8), right.astype(np.uint8)


def _settings_params(p) -> dict:
    return proposal_kwargs(p)


def bench_f1_synth(n: int, seed: int, quick: bool, synth_dir: Path | None, store_dir: Path | None, workers: int,
                   stored: bool = False) -> None:
    from stages.contact_annotate import Params

    p = Params()
    kw = proposal_kwargs(p)
    res = (320, 180) if quick else (640, 360)
    with tempfile.TemporaryDirectory(prefix="dppipe-bench-contacts-") as tmp:
        synth_dir = Path(synth_dir or Path(tmp) / "videos")
        store_dir = Path(store_dir or Path(tmp) / "store")
        dirs = synthesized(n, seed, res, synth_dir)
        from_index: dict[str, int] = {}
        if stored:
            store, keys = stored_and_propose(synth_dir, store_dir, from_index)
        else:
            store, keys = extract_and_propose(synth_dir, store_dir, workers)
        gt = load_synthesized(dirs, seed)
        names, truths, preds, gt_preds, mixed_hand, mixed_pts, per_episode = [], [], [], [], [], [], {}
        inferred = [0, 0]  # proposed contact frames without a tracked hand, proposed contact frames
        vis_ev = []  # visibility_evidence per episode with finger_visibility
        flex_ev = []  # flexion_evidence per episode with extracted joints
        for d, (kp_gt, pts_gt, pv_gt, hv_gt, truth) in zip(dirs, gt):
            k = keys.get(d.name, {})
            if "contact_annotate" not in k:
                print(f"bench/contacts: no proposal for {d.name} (extraction failed); it counts as no contact", file=sys.stderr)
                pred = np.zeros_like(truth)
                kp_x = pts_x = None
            else:
                art = store.open("contact_annotate", k["contact_annotate"])
                pred = np.asarray(art.array("contacts"))
                if art.has("inferred"):
                    inferred[0] += int(np.asarray(art.array("inferred")).astype(bool).sum())
                    inferred[1] += int(pred.any(1).sum())
                kp_x, pts_x, pv_x, hv_x = extracted_inputs(store, k)
                vis = extracted_visibility(store, k)
                if vis is not None and (ev := visibility_evidence(kp_x, pts_x, pv_x, hv_x, vis, kp_gt, truth, kw)):
                    vis_ev.append(ev)
                hand = store.open("hand_track", k["hand_track"])
                if hand.has("joints") and (fe := flexion_evidence(pred.any(1), truth, _true_joints(d),
                                                                   np.asarray(hand.array("joints"), np.float64), hv_x)):
                    flex_ev.append(fe)
            g_pred, _ = C.propose_contacts(kp_gt, pts_gt, pv_gt, hv_gt, **kw)
            names.append(d.name)
            truths.append(truth)
            preds.append(pred)
            gt_preds.append(g_pred)
            if kp_x is not None:  # one side extracted, the other ground truth
                mixed_hand.append(C.propose_contacts(kp_x, pts_gt, pv_gt, hv_x, **kw)[0])
                mixed_pts.append(C.propose_contacts(kp_gt, pts_x, pv_x, hv_gt, **kw)[0])
            else:
                mixed_hand.append(np.zeros_like(truth))
                mixed_pts.append(np.zeros_like(truth))
            per_episode[d.name] = {"extracted": round(C.f1_scores(pred, truth)["all"], 3),
                                   "gt_inputs": round(C.f1_scores(g_pred, truth)["all"], 3),
                                   "demo_succeeded": _succeeded(d)}
    truth = np.concatenate(truths)
    pred = np.concatenate(preds)
    f1 = C.f1_scores(pred, truth)
    f1_gt = _f1_of(gt_preds, truths)
    edges = C.edge_errors(pred, truth)  # episodes are concatenated; truth is 0 at their ends, so runs never merge
    base = {"ground_truth": f"dppipe.sim.synth pick-place {res[0]}x{res[1]}, seed {seed}, objects {', '.join(SYNTH_OBJECTS)} in turn",
            "episodes": len(names), "frames": int(truth.shape[0]), "seed": seed,
            "tuned_on": "seed 100 episodes (not these)", "params": _settings_params(p),
            "true_contact_fraction": round(float(truth.mean()), 4), "load_average": round(os.getloadavg()[0], 2)}
    how = ("the store's existing ingest, depth_lift, hand_track artifacts (--stored: extraction not re-run; the "
           "current manifest's where the store has them, " + (", ".join(f"{st} of {n} episodes" for st, n in from_index.items())
           or "none") + " from the index's last run instead), contact_annotate (defaults)" if stored else
           "manifests/pick_place.yaml ingest, segment, depth_lift, hand_track, contact_annotate (defaults) through the engine")
    settings = {**base, "inputs": f"extracted: {how}", "per_episode_f1": per_episode,
                "f1_extracted_hand_gt_points": round(_f1_of(mixed_hand, truths)["all"], 4),
                "f1_gt_hand_extracted_points": round(_f1_of(mixed_pts, truths)["all"], 4),
                "inferred_contact_frames": round(inferred[0] / inferred[1], 4) if inferred[1] else None}
    split = [finger_split(p_, t_) for p_, t_ in zip(preds, truths)]
    settings["f1_grasp_frames_every_finger"] = round(_f1_of([a for a, _ in split], truths)["all"], 4)
    settings["f1_grasp_frames_right_fingers"] = round(_f1_of([b for _, b in split], truths)["all"], 4)
    ok = [i for i, n in enumerate(names) if per_episode[n]["demo_succeeded"]]
    if ok and len(ok) < len(names):  # a failed demonstration (the object slipped) has odd contacts
        settings["f1_successful_demos_only"] = round(_f1_of([preds[i] for i in ok], [truths[i] for i in ok])["all"], 4)
        settings["f1_gt_inputs_successful_demos_only"] = round(
            _f1_of([gt_preds[i] for i in ok], [truths[i] for i in ok])["all"], 4)
    emit("contact_f1", round(f1["all"], 4), "fraction", ">= 0.9 on synthesized pick-and-place", settings)
    for name in C.FINGERS:
        emit(f"contact_f1_{name}", round(f1[name], 4), "fraction", ">= 0.9", settings)
    es = {**settings, "matched": edges["matched"], "missed": edges["missed"], "true_contacts": edges["true_contacts"]}
    emit("contact_onset_error_frames", round(edges["onset_mean"], 3), "frames", "small (a few frames)", es)
    emit("contact_offset_error_frames", round(edges["offset_mean"], 3), "frames", "small (a few frames)", es)
    gs = {**base, "inputs": "ground-truth hand keypoints; target points lifted from ground-truth masks and depth",
          "per_finger": {k: round(v, 4) for k, v in f1_gt.items() if k != "all"},
          "onset_error_frames": round(C.edge_errors(np.concatenate(gt_preds), truth)["onset_mean"], 3)}
    emit("contact_f1_gt_inputs", round(f1_gt["all"], 4), "fraction", "(the proposal algorithm alone; no goal)", gs)
    if flex_ev:
        a_gt, per_gt = _flexion_auc(flex_ev, "gt")
        a_x, per_x = _flexion_auc(flex_ev, "extracted")
        fs = {**base, "inputs": "summed flexion (dppipe.contacts.finger_flexion) over the extracted proposal's grasp frames: "
              "value from the extracted hand_track joints, auc_true_joints from the synthesizer's joints on the same frames",
              "auc_true_joints": round(a_gt, 4) if np.isfinite(a_gt) else None, "per_finger_true_joints": per_gt,
              "per_finger_extracted": per_x, "fingers_touching": int(sum(e["touching"].sum() for e in flex_ev)),
              "fingers_not_touching": int(sum((~e["touching"]).sum() for e in flex_ev)),
              "grasp_frames": int(sum(e["grasp_frames"] for e in flex_ev)),
              "grasp_frames_with_extracted_joints": int(sum(e["frames"] for e in flex_ev))}
        emit("contact_flexion_auc", round(a_x, 4) if np.isfinite(a_x) else None, "fraction",
             "(diagnostic: does a finger folded further mark one that does not touch? 0.5 = no information)", fs)
    if vis_ev:
        med = np.concatenate([v["median"] for v in vis_ev])
        touch = np.concatenate([v["touching"] for v in vis_ev])
        per = {f: auc(-np.array([v["median"][i] for v in vis_ev]), [v["touching"][i] for v in vis_ev])
               for i, f in enumerate(C.FINGERS)}
        per = {f: round(a, 3) if np.isfinite(a) else None for f, a in per.items()}  # None: all touch or none
        cat = {k: np.concatenate([v[k] for v in vis_ev]).ravel() for k in ("err_in", "vis_in", "err_out", "vis_out")}
        vs = {**base, "inputs": "extracted hand_track finger_visibility; grasp from hold_interval on the extracted inputs",
              "episodes_with_visibility": len(vis_ev), "fingers_touching": int(touch.sum()),
              "fingers_not_touching": int((~touch).sum()),
              "median_visibility_touching": round(float(np.nanmedian(med[touch])), 3) if touch.any() else None,
              "median_visibility_not_touching": round(float(np.nanmedian(med[~touch])), 3) if (~touch).any() else None,
              "per_finger_auc": per,
              "fingertip_error_by_visibility_in_grasp": _error_by_visibility(cat["err_in"], cat["vis_in"]),
              "fingertip_error_by_visibility_outside": _error_by_visibility(cat["err_out"], cat["vis_out"])}
        a = auc(-med, touch)
        emit("contact_visibility_auc", round(a, 4) if np.isfinite(a) else None, "fraction",
             "(diagnostic: 0.5 = no information on which fingers touch)", vs)
    else:
        print("bench/contacts: no hand artifact has finger_visibility; contact_visibility_auc left out", file=sys.stderr)


def bench_f1_fixture(n: int, seed: int) -> None:
    from stages.contact_annotate import Params

    p = Params()
    names = list(OBJECTS)
    eps = [fixture_episode(seed + i, names[i % len(names)]) for i in range(n)]
    truth = np.concatenate([e[4] for e in eps])
    pred = np.concatenate([C.propose_contacts(kp, pts, pv, hv, **proposal_kwargs(p))[0] for kp, pts, pv, hv, _ in eps])
    f1 = C.f1_scores(pred, truth)
    edges = C.edge_errors(pred, truth)
    settings = {"ground_truth": "fixture (bench/contacts.py): trajectories, not extraction", "episodes": n, "seed": seed,
                "frames": int(truth.shape[0]), "params": _settings_params(p)}
    emit("contact_f1", round(f1["all"], 4), "fraction", ">= 0.9 on synthesized pick-and-place", settings)
    for name in C.FINGERS:
        emit(f"contact_f1_{name}", round(f1[name], 4), "fraction", ">= 0.9", settings)
    emit("contact_onset_error_frames", round(edges["onset_mean"], 3), "frames", "small (a few frames)", settings)


def bench_f1(n: int, seed: int, quick: bool, synth_dir: Path | None, store_dir: Path | None, workers: int,
             use_fixture: bool, stored: bool = False) -> None:
    if not use_fixture:
        try:
            from dppipe.sim import synth

            have = hasattr(synth, "synthesize")
        except ImportError:
            have = False
        if have:
            return bench_f1_synth(n, seed, quick, synth_dir, store_dir, workers, stored)
        print("bench/contacts: dppipe.sim.synth.synthesize is not there; using the synthetic pick-and-place "
              "fixture in bench/contacts.py", file=sys.stderr)
    bench_f1_fixture(n, seed)


# --- annotator load time -----------------------------------------------------------------------------------


def _episode_store(tmp: Path, n_frames: int, size: tuple[int, int]):
    """A store with one ingested 640x360 episode, hand and object artifacts, and its auto proposal."""
    from dppipe.manifest import KeySpec
    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.testing import ingest_folder, make_episode

    make_episode(tmp / "videos", name="ep0", n_frames=n_frames, size=size)
    store = Store(tmp / "store")
    src = ingest_folder(store, tmp / "videos")["ep0"]
    kp, pts, pv, hv, _ = fixture_episode(0, "bottle")
    T = n_frames
    idx = np.arange(T) % kp.shape[0]
    kp, pts, pv, hv = kp[idx], pts[idx], pv[idx], hv[idx]
    joints = np.repeat(kp[:, :1], 21, axis=1)  # a 21-joint skeleton: joints along wrist -> tip lines
    for f in range(5):
        for j in range(4):
            joints[:, 1 + 4 * f + j] = kp[:, 0] + (kp[:, f + 1] - kp[:, 0]) * (j + 1) / 4
    with store.writer(KeySpec(stage="hand_track", version="bench", inputs={"source": src}), "ep0") as w:
        w.write_array("keypoints", kp)
        w.write_array("joints", joints)
        w.write_array("joints_cam", joints)
        w.write_array("valid", hv)
        hand = w.key
    points = np.stack([pts, pts + np.float32(0.2)], axis=1)  # (T, 2, 128, 3)
    with store.writer(KeySpec(stage="depth_lift", version="bench", inputs={"source": src}), "ep0") as w:
        w.write_array("points", points)
        w.write_array("valid", np.stack([pv, pv], 1))
        w.attrs["names"] = ["bottle", "bowl"]
        obj = w.key
    run_stage(store, "contact_annotate", {}, inputs={"objects": obj, "hand": hand, "source": src}, episode="ep0")
    return store


def bench_load(quick: bool) -> None:
    if not os.path.exists(CHROMIUM):
        print(f"bench/contacts: no Chromium at {CHROMIUM}; annotator_load_s not measured", file=sys.stderr)
        return
    from playwright.sync_api import sync_playwright

    from dppipe.annotate.server import make_server

    fps, seconds, size = 30.0, 10.0, (640, 360)
    n = int(fps * seconds)
    with tempfile.TemporaryDirectory() as d:
        store = _episode_store(Path(d), n, size)
        runs = 1 if quick else 5
        cold, warm, full, wall = [], [], [], []
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            for _ in range(runs):
                srv = make_server(store)  # a fresh server: nothing read, projected or decoded yet
                threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
                for label in ("cold", "warm"):
                    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
                    page = ctx.new_page()
                    t0 = time.perf_counter()
                    page.goto(srv.url + "#ep0")
                    page.wait_for_selector("body[data-ready='ep0']", state="attached", timeout=60000)
                    t_wall = time.perf_counter() - t0
                    page.wait_for_selector(f"body[data-frames-loaded='{n}']", state="attached", timeout=120000)
                    timing = page.evaluate("window.dppAnnot.S.timing")  # ms since the navigation started
                    ctx.close()
                    if label == "cold":
                        cold.append(timing["ready"] / 1000)
                        full.append(timing["allFrames"] / 1000)
                        wall.append(t_wall)
                    else:
                        warm.append(timing["ready"] / 1000)
                srv.shutdown()
                srv.server_close()
            browser.close()
    med = lambda xs: round(float(np.median(xs)), 3)  # noqa: E731
    settings = {"frames": n, "fps": fps, "size": list(size), "runs": runs, "browser": "chromium headless (Debian)",
                "measured": "navigation start -> first frame, overlay and timeline drawn (browser clock), fresh server",
                "cold_runs_s": [round(x, 3) for x in cold], "warm_s": med(warm),
                "with_playwright_roundtrip_s": med(wall), "load_average": round(os.getloadavg()[0], 2)}
    emit("annotator_load_s", med(cold), "s", "< 1 s for a 10 s 640x360 episode", settings)
    emit("annotator_all_frames_s", med(full), "s", "(all 300 frames decoded and loaded; no goal)", settings)


def grasp_views(synth_dir: Path, out: Path, after_frames: int = 15) -> Path:
    """A picture of what the camera sees of each demonstration's grasp: the left view around the true hand
    `after_frames` frames after its first contact, captioned with the object and the fingers that touch
    (the ground truth: th in mi ri pi). In most, the fingers are behind the back of the hand, which is
    why no extracted signal tells which of them touch (docs/BENCHMARKS.md, "Contacts, seventh session")."""
    import av
    import cv2
    import zarr

    from dppipe.io.sidecar import Sidecar

    tiles = []
    for ep in sorted(p.parent for p in Path(synth_dir).glob("*/ground_truth.zarr")):
        g = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
        c = np.asarray(g["contacts"][...])
        on = np.flatnonzero(c.any(1))
        if not len(on):
            continue
        t = min(int(on[0]) + after_frames, len(c) - 1)
        K = Sidecar.model_validate_json((ep / "episode.json").read_text()).intrinsics.matrix()
        J = np.asarray(g["joints"][t], np.float64)
        uv = (J @ K.T)[:, :2] / J[:, 2:3]
        with av.open(str(ep / "left.mp4")) as f:
            img = next(fr.to_ndarray(format="rgb24") for i, fr in enumerate(f.decode(video=0)) if i == t)
        cx, cy = uv.mean(0)
        H, W = img.shape[:2]
        x0, y0 = int(np.clip(cx - 60, 0, W - 120)), int(np.clip(cy - 60, 0, H - 120))
        tile = cv2.resize(img[y0:y0 + 120, x0:x0 + 120], (240, 240), interpolation=cv2.INTER_LINEAR)
        touch = [f for f, v in zip(C.FINGERS, c[on[0]:on[-1] + 1].mean(0) > 0.5) if v]
        tile = np.concatenate([tile, np.full((34, 240, 3), 255, np.uint8)])
        cv2.putText(tile, g.attrs["target"], (4, 254), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(tile, " ".join(f[:2] for f in touch), (4, 270), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(tile)
    if not tiles:
        raise SystemExit(f"bench/contacts: no synthesized demonstrations with contacts in {synth_dir}")
    cols = 5
    tiles += [np.full_like(tiles[0], 255)] * (-len(tiles) % cols)
    grid = np.concatenate([np.concatenate(tiles[i:i + cols], 1) for i in range(0, len(tiles), cols)], 0)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), grid[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer episodes and one browser run")
    ap.add_argument("--no-browser", action="store_true", help="skip annotator_load_s")
    ap.add_argument("--episodes", type=int, default=None, help="episodes, the five objects in turn (default 5 quick, 10 full)")
    ap.add_argument("--seed", type=int, default=0, help="synthesis seed (0: the reported figure; 100: the tuning set)")
    ap.add_argument("--synth-dir", type=Path, default=None, help="keep (and reuse) the synthesized episodes here")
    ap.add_argument("--store", type=Path, default=None, help="keep (and reuse) the extraction's store here")
    ap.add_argument("--workers", "-j", type=int, default=1, help="extraction worker processes")
    ap.add_argument("--fixture", action="store_true", help="use the trajectory fixture, not the synthesizer")
    ap.add_argument("--stored", action="store_true", help="propose from the extraction already in --store (the artifacts "
                    "its index last recorded per episode) instead of running it: measures a contact change alone")
    ap.add_argument("--grasp-views", type=Path, default=None, metavar="JPG",
                    help="only draw what the camera sees of each grasp in --synth-dir (with the touching fingers) to an image file")
    a = ap.parse_args()
    if a.grasp_views is not None:
        if a.synth_dir is None:
            ap.error("--grasp-views needs --synth-dir (the synthesized demonstrations)")
        print(f"bench/contacts: wrote {grasp_views(a.synth_dir, a.grasp_views)}", file=sys.stderr)
        return
    if a.stored and (a.store is None or a.synth_dir is None):
        ap.error("--stored needs --store and --synth-dir (the extraction to reuse and its demonstrations)")
    bench_f1(a.episodes or (5 if a.quick else 10), a.seed, a.quick, a.synth_dir, a.store, a.workers, a.fixture, a.stored)
    if not a.no_browser:
        bench_load(a.quick)


if __name__ == "__main__":
    main()
