"""Deploy a policy on the simulated robot, with the paper's protocol, and replay demonstrations open loop.

The closed loop (paper, "Deployment"), once per policy call:

1. Perception from the simulation's own sensors: the rendered stereo pair and segmentation masks of the
   left view, through the extraction's own depth-lift code (`dppipe.vision.depth`: ROI stereo SGBM, the
   eroded mask, outlier removal, 128 points per object), in the left camera frame, which is the world
   frame (identity extrinsics). Options: `depth` (the rendered depth map instead of stereo matching, the
   RGB-D path) and `privileged` (128 points on the camera-facing side of the objects' true geometry).
2. The observation, built by `dppipe.policy.inference.PolicyRunner` as `PolicyDataset.batch` builds a
   training sample (the checkpoint's normalisation and language backend): the instruction's embedding,
   each object's name embedding and points (target first), identity extrinsics, the robot's six
   keypoints from forward kinematics of the current joint state as the hand token, and the last contact
   bits (the grip bits in force).
   With `start: demonstrations` (the default) the robot first moves from rest to the training episodes'
   mean first hand (carried by the checkpoint), or to `start_keypoints` when given, so its first hand
   token lies where the demonstrations' do. With `hand_history: commanded` the hand token is the
   keypoints last commanded (the policy's own plan) instead of the FK (a deviation; see DeployConfig).
   A policy whose frame is not "world" gets its origin from the trial's first observation (the target's
   centroid, `scene_origin`, as training takes it from each demonstration's first frame), kept to the end.
3. The policy predicts a chunk of H future keypoint sets (and contact probabilities); each step of the
   chunk is one frame at `policy_fps` after the observation.
4. At every control step (20 Hz; physics at 2 ms, 25 steps per control period) the keypoint target for
   that moment is taken from the chunk (linear interpolation between its frames), turned into joint
   targets by position-only DLS IK on the wrist and five fingertip sites (`MujocoIK`, warm-started from
   the previous solution, in the robot model's frame), and contact-force injection adds the per-finger
   closing offsets ramped in while the predicted contact probability is over the threshold
   (`ForceInjector`). Policies without a contact head (Point Policy) get the same IK without offsets.
   A joint-space policy (the VITRA-style baseline) sees the robot's joint state as its hand token and
   predicts joint angles: its chunk is used directly as joint targets, clipped to the joint limits, with
   no IK and no force injection (it has no contact head).
5. Re-planning: a new chunk when the current one is used up (`control: replan`, the paper's), or every
   `replan_every` steps with temporal ensembling (`control: ensemble`, ACT's: every chunk that covers the
   moment votes, weights exp(-m * i) with i = 0 the oldest).

A trial ends on success (the env's check holds for `success_hold_s`), when the target falls off the
table, or at the timeout (paper: 1 minute for pick and place).

The protocol: per object, the start cells x trials per cell (paper: 4 x 6 = 24), each trial seeded by
(seed, object, cell, trial); the results table has one row per method and one column per object plus
the average, as success rates with Wilson 95% intervals (`results_table`).

Open-loop replay (`replay`): a demonstration's ground-truth six keypoints and contacts, through the
same IK and force injection, on the robot: the ceiling of what the representation allows.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import numpy as np
from pydantic import Field, model_validator

from dppipe.errors import ConfigError, DppipeError, StageError
from dppipe.manifest import Frozen
from dppipe.sim.env import CONTROL_HZ  # the loop steps at the world's control rate

PERCEPTION = ("stereo", "depth", "privileged")


# --- settings ------------------------------------------------------------------------------------------


class DeployConfig(Frozen):
    """How one trial runs (the control loop)."""

    # --- time ---
    timeout_s: float = Field(60.0, gt=0, description="Seconds of simulated time per trial (paper: 1 min for pick and place).")
    policy_fps: float = Field(
        30.0, gt=0, description="Frame rate of the training demonstrations: chunk step j is (j + 1) / fps after the observation."
    )
    success_hold_s: float = Field(0.5, ge=0, description="The env's success check must hold this long to end a trial early.")

    # --- re-planning ---
    control: Literal["replan", "ensemble"] = Field(
        "replan", description="replan: a new chunk when the current one is used up (paper); ensemble: temporal ensembling."
    )
    replan_every: int | None = Field(
        None, ge=1, description="Control steps between policy calls (default: the whole chunk for replan, 1 for ensemble)."
    )
    ensemble_m: float = Field(0.01, ge=0, description="ensemble: weight exp(-m * i) of the i-th oldest chunk (ACT).")

    # --- perception ---
    perception: Literal["stereo", "depth", "privileged"] = Field(
        "stereo", description="stereo: SGBM on the rendered pair (paper); depth: the rendered depth map; "
        "privileged: points on the objects' true geometry (camera-facing side, no occlusion)."
    )
    observe: Literal["target+container", "target", "scene"] = Field(
        "target+container", description="Objects in the observation, target first: the instruction's (target, "
        "container), as extraction lists them for the synthesized demonstrations; the target alone; or the whole "
        "scene + container (<= 4). Must match what the policy was trained on."
    )
    resolution: tuple[int, int] = Field((640, 360), description="Rendered (width, height) of each view.")
    z_range_m: tuple[float, float] = Field((0.2, 1.5), description="Working depth range for lifting (m).")
    object_memory: bool = Field(
        False, description="An object that goes out of sight (the robot hand around it) keeps its last seen points "
        "and stays valid, instead of leaving the policy an empty slot; always on for a policy trained with "
        "object_memory (not in the paper)."
    )

    # --- robot ---
    contact_threshold: float = Field(0.5, gt=0, lt=1, description="Grip bit: the predicted contact probability above this.")
    grip_gate_m: float | None = Field(
        None, gt=0, description="A finger's grip bit comes on only once the robot's fingertip is this close (m) to "
        "the target's points at the last observation, then stays on while the policy's bit does (GripGate); None: "
        "the policy's bits alone. Fingers do not close on air before the hand reaches the object.")
    grip_latch: bool = Field(
        False, description="While a finger's grip bit stays on, its joints keep the most closed target they have had "
        "since the bit came on (ForceInjector latch): the plan cannot open a holding finger; it ramps out with the "
        "closing offset when the bit goes off.")
    ik_iterations: int = Field(50, ge=1, description="Online IK: first-phase iterations per control step (warm-started).")
    ik_polish_iterations: int = Field(25, ge=0, description="Online IK: second-phase iterations.")
    ik_stall_iterations: int = Field(
        3, ge=1, description="Online IK: iterations without progress that end a phase. Human keypoints are rarely "
        "reachable exactly, so a solve ends by stalling, not at its tolerance; the next control step starts from its "
        "solution, so the loop needs fewer than an offline solve (10, IKConfig's): the same replay success "
        "with half the IK time (bench/ik.py ik_online_speedup).")

    # --- start ---
    start_keypoints: tuple[tuple[float, float, float], ...] | None = Field(
        None, description="Home pose as six keypoints (camera frame), e.g. the training demonstrations' mean "
        "first frame: before the trial the robot moves there from rest (hand open, not timed). None: start at rest."
    )
    start: Literal["rest", "demonstrations"] = Field(
        "demonstrations", description="Where a trial starts when start_keypoints is None: rest, the robot's rest "
        "pose; demonstrations, the training episodes' mean first hand that the checkpoint carries (its first "
        "hand token then lies where the demonstrations' do; the robot at rest is 10-14 cm from them, and a policy "
        "started there closes its hand and acts out the carry). Rest where the checkpoint has none (joint-space)."
    )
    home_s: float = Field(1.5, gt=0, description="Seconds of the move to the start keypoints.")

    # --- the hand token ---
    hand_history: Literal["fk", "commanded", "fk+residual"] = Field(
        "fk", description="The hand the policy observes: fk, the robot's keypoints from forward kinematics of its "
        "joint state (paper); commanded, the keypoints it was last commanded to (its own plan, human-shaped: the "
        "robot hand cannot take the human hand's shape, so its FK is outside the training distribution), from "
        "start_keypoints (or the FK at rest) before the first command; fk+residual, the FK plus the last IK "
        "residual per site (the commanded keypoints minus the FK of their IK solution): the robot's actual state "
        "seen as the human-shaped hand it was asked to be, so it follows the robot where it lags or is blocked "
        "and has the training data's shape where it tracks (not in the paper). A joint-space policy: fk or its "
        "joint targets."
    )

    def ik_config(self):
        """The online IK's settings (`dppipe.robot.ik.IKConfig`): the solver's defaults with these iterations."""
        from dppipe.robot.ik import IKConfig

        return IKConfig(iterations=self.ik_iterations, polish_iterations=self.ik_polish_iterations,
                        stall_iterations=self.ik_stall_iterations)

    @model_validator(mode="after")
    def _check_control(self):
        w, h = self.resolution
        if w < 32 or h < 32 or w % 2 or h % 2:
            raise ValueError(f"resolution must be even and at least 32x32, got {w}x{h}")
        if not 0 < self.z_range_m[0] < self.z_range_m[1]:
            raise ValueError(f"z_range_m must satisfy 0 < near < far, got {self.z_range_m}")
        if self.start_keypoints is not None and len(self.start_keypoints) != 6:
            raise ValueError(f"start_keypoints must be six (x, y, z) keypoints, got {len(self.start_keypoints)}")
        return self


class Protocol(Frozen):
    """Which trials run (paper: every object from each of 4 cells, 6 trials each)."""

    task: str = Field("pick-place", description="Task kind (pick-place | multi-object | novel) or a registered task name.")
    objects: tuple[str, ...] = Field(
        ("bottle", "box", "ball", "towel", "teddy"), min_length=1, description="Target objects, one table column each."
    )
    cells: tuple[int, ...] = Field((0, 1, 2, 3), min_length=1, description="Start cells of the 2x2 grid.")
    trials_per_cell: int = Field(6, ge=1, description="Trials per object and cell (paper: 6, so 24 per object).")
    seed: int = Field(0, description="Seed of the trials (start poses, looks, point sampling).")

    @model_validator(mode="after")
    def _check_protocol(self):
        from dppipe.sim import tasks as TK
        from dppipe.sim import world as W

        bad = [c for c in self.cells if not 0 <= c < len(W.CELLS)]
        if bad:
            raise ValueError(f"cells must be in 0..{len(W.CELLS) - 1}, got {list(self.cells)}")
        if len(set(self.cells)) != len(self.cells) or len(set(self.objects)) != len(self.objects):
            raise ValueError(f"cells {list(self.cells)} and objects {list(self.objects)} must not repeat")
        for o in self.objects:
            try:
                TK.resolve(self.task, o)
            except ConfigError as exc:
                raise ValueError(str(exc)) from None
        return self


def trial_seed(seed: int, object_index: int, cell: int, trial: int) -> int:
    """The env seed of one trial: independent streams per (seed, object, cell, trial)."""
    return int(np.random.SeedSequence([seed, object_index, cell, trial]).generate_state(1)[0])


# --- statistics and the table --------------------------------------------------------------------------


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for the default z); (0, 1) without trials."""
    k, n = int(successes), int(trials)
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= k <= n:
        raise ConfigError(f"wilson_interval: successes must be in 0..{n}, got {k}")
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    lo = 0.0 if k == 0 else max(0.0, centre - half)  # exact ends (no round-off at 0 and n)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


def _cell(k: int, n: int) -> dict:
    lo, hi = wilson_interval(k, n)
    return {"successes": int(k), "trials": int(n), "rate": (k / n) if n else 0.0, "ci95": [lo, hi]}


def results_table(rows: dict[str, dict[str, tuple[int, int]]], objects: Sequence[str], task: str = "pick-place",
                  title: str | None = None) -> tuple[str, dict]:
    """The paper's layout: one row per method, one column per object, then the average.

    `rows`: method -> {object: (successes, trials)}. The average is the mean of the per-object rates (as
    the paper's); its interval is Wilson's on the pooled trials (the same rate when every object has the
    same number of trials). Returns (markdown, JSON-able dict)."""
    objects = list(objects)
    table: dict[str, Any] = {"task": task, "columns": [*objects, "avg"], "unit": "fraction", "rows": []}
    head = ["Method", *[o.capitalize() for o in objects], "Avg."]
    lines = []
    if title:
        lines += [f"**{title}**", ""]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for method, per in rows.items():
        cells = {}
        for o in objects:
            k, n = per.get(o, (0, 0))
            cells[o] = _cell(k, n)
        have = [c for c in cells.values() if c["trials"]]
        K = sum(c["successes"] for c in have)
        N = sum(c["trials"] for c in have)
        avg = _cell(K, N)
        avg["rate"] = float(np.mean([c["rate"] for c in have])) if have else 0.0
        table["rows"].append({"method": method, "cells": cells, "avg": avg})

        def fmt(c):
            if not c["trials"]:
                return "–"
            lo, hi = c["ci95"]
            return f"{100 * c['rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"

        lines.append("| " + " | ".join([method, *[fmt(cells[o]) for o in objects], fmt(avg)]) + " |")
    n_per = sorted({c["trials"] for r in table["rows"] for c in r["cells"].values() if c["trials"]})
    lines += ["", f"Success rate (%) [Wilson 95% interval]; {task}; trials per object: "
              + ", ".join(str(n) for n in n_per) + "."]
    return "\n".join(lines) + "\n", table


# --- the policy ----------------------------------------------------------------------------------------


def load_runner(art, language: str = "auto"):
    """A `dppipe.policy.inference.PolicyRunner` from a train artifact (its `policy.safetensors`), embedding
    texts with the backend its training set was tokenized with (`language_of`) unless one is named."""
    from dppipe.policy.inference import PolicyRunner
    from dppipe.policy.train import WEIGHTS

    if WEIGHTS not in art.manifest.files:
        raise StageError(
            f"artifact {art.stage}/{art.key[:12]} holds no '{WEIGHTS}' (files: {', '.join(art.manifest.files) or 'none'}); "
            "the policy slot needs a train artifact"
        )
    lang = language if language != "auto" else language_of(art)
    return PolicyRunner.load(art.file_path(WEIGHTS), embed=embedder(lang))


def embedder(language: str) -> Callable[[Sequence[str]], np.ndarray]:
    from dppipe.policy import language as L

    if language == "minilm":
        return L.embed
    if language == "hashed":
        return L.hashed_embed
    raise ConfigError(f"language backend '{language}' is not one of minilm, hashed")


def language_of(art) -> str:
    """The language backend of the dataset a policy was trained on: its own attrs, else its `dataset`
    input's (the tokenize artifact's attrs['language']), else minilm (the tokenizer's default)."""
    lang = art.attrs.get("language")
    if lang:
        return str(lang)
    store = getattr(art, "store", None)
    for key in art.input_keys().get("dataset", []) if hasattr(art, "input_keys") else []:
        if store is None:
            break
        try:
            ds = store.open(store.find(key), key)
        except DppipeError:  # lineage not in this store (a copied artifact): fall back to the default
            continue
        if ds.attrs.get("language"):
            return str(ds.attrs["language"])
    return "minilm"


# --- perception ----------------------------------------------------------------------------------------


OBSERVE = ("target+container", "target", "scene")


def observed_objects(env, observe: str = "target+container") -> list[str]:
    """The objects the policy is told about, target first: the ones the instruction names (the target and
    the container, as the synthesizer's sidecars and the object-name lexicon list them), the target
    alone, or every object of the scene plus the container (at most four)."""
    from dppipe.sim import world as W

    if observe == "target+container":
        return [env.target, W.CONTAINER_NAME]
    if observe == "target":
        return [env.target]
    if observe == "scene":
        return [*env.object_names, W.CONTAINER_NAME][:4]
    raise ConfigError(f"observe '{observe}' is not one of {', '.join(OBSERVE)}")


class Perception:
    """Points of the named objects in the current simulation state: (points (K, 128, 3) camera = world
    frame, NaN where invalid; valid (K,)), in the order of `names` (default: the target and the container)."""

    def __init__(self, env, mode: str = "stereo", z_range_m: tuple[float, float] = (0.2, 1.5), seed: int = 0,
                 names: Sequence[str] | None = None):
        from dppipe.sim import world as W
        from dppipe.vision import depth as D

        if mode not in PERCEPTION:
            raise ConfigError(f"perception '{mode}' is not one of {', '.join(PERCEPTION)}")
        self.env, self.mode, self.z_range, self.seed = env, mode, tuple(z_range_m), seed
        self.names = list(names) if names is not None else observed_objects(env)
        missing = [n for n in self.names if n not in env.object_names and n != W.CONTAINER_NAME]
        if missing:
            raise ConfigError(f"perception: objects {missing} are not in the scene; it has "
                              f"{[*env.object_names, W.CONTAINER_NAME]}")
        self.geoms = W.object_geoms(env.model, self.names)
        self.K = env.camera.K()
        self.size = (env.camera.width, env.camera.height)
        self.cfg = D.LiftConfig()  # the depth_lift stage's defaults
        self.calls = 0
        self.geo = None
        if mode == "stereo":
            st = env.sidecar().stereo
            self.geo = D.StereoDepth(self.K, st.T(), self.size, self.z_range)

    def masks(self) -> np.ndarray:
        """(K, H, W) uint8 visible masks of the named objects, left view (MuJoCo segmentation)."""
        from dppipe.sim.env import segment_objects

        return segment_objects(self.env._r(), self.env.data, self.geoms)

    def __call__(self) -> tuple[np.ndarray, np.ndarray]:
        from dppipe.vision import depth as D

        env = self.env
        K = len(self.names)
        call, self.calls = self.calls, self.calls + 1
        if self.mode == "privileged":
            rng = np.random.default_rng([self.seed, call])
            pts = np.stack([surface_points(env, g, self.cfg.n_points, rng) for g in self.geoms])
            return pts.astype(np.float32), np.ones(K, bool)
        masks = self.masks()
        valid = masks.reshape(K, -1).any(axis=1)
        if self.mode == "stereo":
            left, right = env.render_stereo()
            fn = lambda pix: self.geo.points_for_pixels(left, right, pix)  # noqa: E731
        else:
            depth = env.depth()
            fn = lambda pix: [D.points_from_depth(depth, q, self.K, self.z_range) for q in pix]  # noqa: E731
        pts, ok, _ = D.lift_episode(masks[None], valid[None], [(0, fn)], np.eye(4)[None], self.cfg,
                                    seed=int(np.random.SeedSequence([self.seed, call]).generate_state(1)[0]))
        return pts[0], ok[0]


class LastSeen:
    """A perception that remembers: each object out of sight keeps the points it was last seen with and
    stays valid (one never seen stays invalid)."""

    def __init__(self, perceive):
        self.perceive, self.last, self.seen = perceive, None, None

    def __call__(self) -> tuple[np.ndarray, np.ndarray]:
        pts, ok = self.perceive()
        pts, ok = np.array(pts, copy=True), np.asarray(ok, bool)
        if self.last is None:
            self.last, self.seen = pts.copy(), np.zeros_like(ok)
        self.last[ok] = pts[ok]
        self.seen |= ok
        held = self.seen & ~ok
        pts[held] = self.last[held]
        return pts, ok | held


_GEOM = {"sphere": 2, "capsule": 3, "ellipsoid": 4, "cylinder": 5, "box": 6}


def _geom_area(t: int, s: np.ndarray) -> float:
    if t == _GEOM["sphere"]:
        return 4 * math.pi * s[0] ** 2
    if t == _GEOM["capsule"]:
        return 4 * math.pi * s[0] * s[1] + 4 * math.pi * s[0] ** 2
    if t == _GEOM["ellipsoid"]:
        a, b, c = s[:3]
        p = 1.6075
        return 4 * math.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)
    if t == _GEOM["cylinder"]:
        return 4 * math.pi * s[0] * s[1] + 2 * math.pi * s[0] ** 2
    if t == _GEOM["box"]:
        return 8 * (s[0] * s[1] + s[0] * s[2] + s[1] * s[2])
    return 0.0


def _sample_geom(t: int, s: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n surface points and outward normals of a primitive, in its own frame."""
    if t in (_GEOM["sphere"], _GEOM["ellipsoid"]):
        u = rng.standard_normal((n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        ax = np.full(3, s[0]) if t == _GEOM["sphere"] else s[:3]
        nrm = u / ax
        return u * ax, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    if t == _GEOM["box"]:
        h = s[:3]
        areas = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]])
        axis = rng.choice(3, n, p=areas / areas.sum())
        sign = rng.choice([-1.0, 1.0], n)
        p = rng.uniform(-1, 1, (n, 3)) * h
        nrm = np.zeros((n, 3))
        p[np.arange(n), axis] = sign * h[axis]
        nrm[np.arange(n), axis] = sign
        return p, nrm
    r, hh = s[0], s[1]
    side = 4 * math.pi * r * hh
    ends = 2 * math.pi * r**2 if t == _GEOM["cylinder"] else 4 * math.pi * r**2
    on_side = rng.random(n) < side / (side + ends)
    th = rng.uniform(0, 2 * math.pi, n)
    p = np.stack([r * np.cos(th), r * np.sin(th), rng.uniform(-hh, hh, n)], axis=1)
    nrm = np.stack([np.cos(th), np.sin(th), np.zeros(n)], axis=1)
    m = ~on_side
    if m.any():
        k = int(m.sum())
        if t == _GEOM["cylinder"]:
            rad = r * np.sqrt(rng.random(k))
            a = rng.uniform(0, 2 * math.pi, k)
            sg = rng.choice([-1.0, 1.0], k)
            p[m] = np.stack([rad * np.cos(a), rad * np.sin(a), sg * hh], axis=1)
            nrm[m] = np.stack([np.zeros(k), np.zeros(k), sg], axis=1)
        else:  # capsule caps: hemispheres at +-hh
            u = rng.standard_normal((k, 3))
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            p[m] = r * u + np.outer(np.sign(u[:, 2]), [0, 0, hh])
            nrm[m] = u
    return p, nrm


def surface_points(env, gids: np.ndarray, n: int, rng: np.random.Generator, candidates: int = 2048) -> np.ndarray:
    """(n, 3) points on the camera-facing side of the true geometry of geoms `gids` (one object), camera
    frame (privileged: no occlusion, no depth noise)."""
    from dppipe.sim import world as W

    m, d = env.model, env.data
    types = m.geom_type[gids]
    areas = np.array([_geom_area(int(t), m.geom_size[g]) for t, g in zip(types, gids)])
    if not areas.sum() > 0:
        raise StageError(f"geoms {list(gids)} have no primitive geometry to sample (meshes are not sampled)")
    which = rng.choice(len(gids), candidates, p=areas / areas.sum())
    P, N = np.zeros((candidates, 3)), np.zeros((candidates, 3))
    for i, g in enumerate(gids):
        sel = np.flatnonzero(which == i)
        if not len(sel):
            continue
        p, nrm = _sample_geom(int(types[i]), m.geom_size[g], len(sel), rng)
        R = d.geom_xmat[g].reshape(3, 3)
        P[sel] = p @ R.T + d.geom_xpos[g]
        N[sel] = nrm @ R.T
    cam = env.camera.left_pos()
    facing = np.einsum("ij,ij->i", N, cam - P) > 0
    pool = P[facing] if facing.sum() >= n // 4 else P
    pick = rng.choice(len(pool), n, replace=len(pool) < n)
    return W.to_cam(env.T_cam_from_mj, pool[pick])


# --- the control loop ----------------------------------------------------------------------------------


@dataclasses.dataclass
class TrialResult:
    success: bool
    steps: int  # control steps run
    time_s: float  # simulated seconds
    reason: str  # success | timeout | dropped | demo-end
    policy_calls: int = 0
    ik_residual_mm: float = float("nan")  # median over control steps of the worst site's IK residual
    tracking_mm: float = float("nan")  # median over control steps of the worst site's distance to its target
    frames: list | None = None  # left-view RGB frames when recording
    closest_mm: float = float("nan")  # closest approach of the thumb-index midpoint to the target's origin
    lift_mm: float = float("nan")  # the target's largest rise above its start height
    # with `trace`: per control step, camera frame, `commanded` (N, 6, 3) the keypoint targets sent to IK,
    # `robot` (N, 6, 3) the robot's keypoints after the step, `target` (N, 3) the target object's origin,
    # `grip` (N, 5) the grip bits, `touch` (N, 6) which of thumb..pinky and the palm touch the target,
    # `t` (N,) seconds, `up` (3,) the world's up direction (joint-space policies: `commanded` holds joint
    # targets)
    trace: dict | None = None


class _Robot:
    """IK and force injection for one env: camera-frame keypoints -> actuated joint targets."""

    def __init__(self, env, cfg: DeployConfig, kin=None):
        from dppipe.robot.ik import MujocoIK
        from dppipe.robot.inject import ForceInjector
        from dppipe.robot.kinematics import RobotKinematics

        if kin is None:
            kin = RobotKinematics.from_manifest(env.robot, env.robot.model_path())
        if list(kin.joint_names) != list(env.actuated_joints):
            raise ConfigError(f"robot kinematics joints {kin.joint_names} differ from the env's {env.actuated_joints}")
        self.kin = kin
        self.T_base_from_cam = kin.T_base_from_camera(env.camera.T_mj_from_cam())
        self.ik = MujocoIK(kin, cfg.ik_config())
        self.inject = ForceInjector(kin, dt=1.0 / CONTROL_HZ, threshold=cfg.contact_threshold, latch=cfg.grip_latch)
        self.q = env.qpos()
        self.residuals: list[float] = []
        self.errors: list[float] = []
        self.offset = np.zeros((6, 3))  # camera frame: the last IK target minus the FK of its solution
        self._R_cam_from_base = np.linalg.inv(self.T_base_from_cam)[:3, :3]
        self.env = env
        self._last_target = None

    def targets(self, keypoints_cam: np.ndarray, bits: np.ndarray | None = None) -> np.ndarray:
        """IK of camera-frame keypoints (6, 3), warm-started; plus the closing offsets of `bits` (5,) when
        given (None: no contact channel, no offsets)."""
        from dppipe.robot.kinematics import transform_points

        self._last_target = np.asarray(keypoints_cam, np.float64)
        x = transform_points(self.T_base_from_cam, keypoints_cam)
        self.q = self.ik.solve(x, self.q)
        res = self.ik.last_residual
        if np.isfinite(res).any():
            self.residuals.append(float(np.nanmax(res)))
        # into the camera frame (a rotation: offsets are differences of points)
        self.offset = np.nan_to_num(self.ik.last_offset) @ self._R_cam_from_base.T
        if bits is not None:
            return self.inject.update_bits(bits, self.q)
        return self.q.copy()

    def joint_targets(self, q: np.ndarray) -> np.ndarray:
        """A joint-space policy's joint angles, clipped to the actuated joints' limits (no IK)."""
        self.q = self.kin.clip(np.asarray(q, np.float64))
        self._last_target = None
        return self.q.copy()

    def after_step(self) -> np.ndarray:
        """The robot's keypoints after a control step; records how far they are from the step's target."""
        kp = self.env.keypoints()
        if self._last_target is not None:
            self.errors.append(float(np.nanmax(np.linalg.norm(kp - self._last_target, axis=1))))
        return kp

    def residual_mm(self) -> float:
        return float(np.median(self.residuals) * 1e3) if self.residuals else float("nan")

    def tracking_mm(self) -> float:
        return float(np.median(self.errors) * 1e3) if self.errors else float("nan")


def _target_fell(env) -> bool:
    from dppipe.sim import world as W

    return bool(W.object_position(env.model, env.data, env.target)[2] < -0.05)


class _Trace:
    """A trial's per-step log (TrialResult.trace): what was commanded, where the robot and the target went,
    the grip bits and what touches the target, plus `up` (3,), the world's up direction in the camera frame."""

    KEYS = ("commanded", "robot", "target", "grip", "touch", "t")

    def __init__(self, env):
        self.env = env
        self.log: dict[str, list] = {k: [] for k in self.KEYS}

    def add(self, commanded, robot_kp, target_cam, grip, t: float) -> None:
        for k, v in zip(self.KEYS, (commanded, robot_kp, target_cam, grip, self.env.touching(), t)):
            self.log[k].append(np.array(v, np.float32))

    def result(self) -> dict:
        out = {k: np.stack(v) for k, v in self.log.items()}
        out["up"] = (np.asarray(self.env.T_cam_from_mj)[:3, :3] @ np.array([0.0, 0.0, 1.0])).astype(np.float32)
        return out


class GripGate:
    """Grip bits that come on only near the object: a finger's bit (thumb..pinky) passes once the robot's
    fingertip is within `radius_m` of one of the target's observed points, and then stays passed while the
    policy's bit stays on (the observed points go stale once the object moves with the hand)."""

    def __init__(self, radius_m: float):
        self.radius = float(radius_m)
        self.passed = np.zeros(5, bool)
        self.points = np.zeros((0, 3))

    def observe(self, target_points: np.ndarray) -> None:
        """The target's points at an observation ((N, 3) camera frame, NaN rows where invalid); an observation
        without any (the hand hides the object as it closes in) keeps the last points seen."""
        p = np.asarray(target_points, np.float64).reshape(-1, 3)
        p = p[np.isfinite(p).all(1)]
        if len(p):
            self.points = p

    def __call__(self, bits: np.ndarray, fingertips: np.ndarray) -> np.ndarray:
        """The policy's bits (5,) and the robot's five fingertips (5, 3) camera frame -> the gated bits."""
        bits = np.asarray(bits, bool)
        if len(self.points):
            d = np.linalg.norm(np.asarray(fingertips, np.float64)[:, None] - self.points[None], axis=-1).min(1)
            near = d < self.radius
        else:
            near = np.zeros(5, bool)  # nothing seen of the target: no finger is near it
        self.passed = (self.passed | near) & bits
        return bits & self.passed


class _Chunk:
    """A predicted chunk (keypoints (H, 6, 3), or joint angles (H, A) of a joint-space policy) and where it
    sits in time: frame j at t0 + (j + 1) / fps; frame -1 is the hand at the observation."""

    def __init__(self, t0: float, fps: float, current: np.ndarray, kp: np.ndarray, prob: np.ndarray | None):
        self.t0, self.fps = t0, fps
        self.kp = np.concatenate([current[None], kp])  # (H + 1, 6, 3) or (H + 1, A)
        self.prob = prob  # (H, 5) contact probabilities | None
        self.H = len(kp)

    def covers(self, t: float) -> bool:
        return (t - self.t0) * self.fps - 1 <= self.H - 1 + 1e-9

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray | None]:
        f = float(np.clip((t - self.t0) * self.fps, 0.0, self.H))  # index into kp with the current hand at 0
        i = min(int(math.floor(f)), self.H - 1)
        a = f - i
        kp = (1 - a) * self.kp[i] + a * self.kp[i + 1]
        p = None if self.prob is None else self.prob[int(np.clip(round(f) - 1, 0, self.H - 1))]
        return kp, p


def home(env, robot: "_Robot", keypoints: np.ndarray, seconds: float) -> None:
    """Move the robot from where it is to the keypoints (6, 3) camera frame, linearly in keypoint space with a
    smoothstep, hand open (no closing offsets), then hold a quarter of the time so it settles."""
    start = env.keypoints()
    n = max(1, int(round(seconds * CONTROL_HZ)))
    for k in range(n + n // 4):
        s = min(1.0, (k + 1) / n)
        s = s * s * (3 - 2 * s)
        env.step(robot.targets((1 - s) * start + s * keypoints))
    robot.residuals.clear()


def start_pose(policy, cfg: DeployConfig) -> np.ndarray | None:
    """The six keypoints (6, 3) a trial first moves to, or None to start at rest: `start_keypoints` when
    given, else with `start: demonstrations` the policy's `start_hand` when it is six keypoints."""
    if cfg.start_keypoints is not None:
        return np.asarray(cfg.start_keypoints, np.float64)
    if cfg.start == "demonstrations":
        hand = getattr(policy, "start_hand", None)
        if hand is not None and np.shape(hand) == (6, 3) and np.isfinite(hand).all():
            return np.asarray(hand, np.float64)
    return None


def run_trial(policy, env, cfg: DeployConfig = DeployConfig(), *, seed: int = 0, record: bool = False,
              kin=None, progress: Callable[[float, str], None] | None = None, trace: bool = False) -> TrialResult:
    """One closed-loop trial of `policy` in `env` (freshly reset) until success, a drop or the timeout;
    `trace` keeps what each control step commanded and what the robot and the target did (TrialResult.trace)."""
    from dppipe.policy.dataset import scene_origin
    from dppipe.sim import world as W
    dt = 1.0 / CONTROL_HZ
    robot = _Robot(env, cfg, kin)
    start = start_pose(policy, cfg)
    if start is not None:
        home(env, robot, start, cfg.home_s)
    joint_space = bool(getattr(policy.cfg, "joint_space", False))
    if joint_space:
        names_q = getattr(policy, "joint_names", None)
        if names_q is not None and list(names_q) != list(env.actuated_joints):
            raise ConfigError(f"the joint-space policy acts on joints {list(names_q)}; this robot's are "
                              f"{list(env.actuated_joints)}")
        if policy.cfg.action_dim != len(env.actuated_joints):
            raise ConfigError(f"the joint-space policy predicts {policy.cfg.action_dim} joints; this robot has "
                              f"{len(env.actuated_joints)} ({list(env.actuated_joints)})")
    names = observed_objects(env, cfg.observe)
    perceive = Perception(env, cfg.perception, cfg.z_range_m, seed=seed, names=names)
    if cfg.object_memory or getattr(policy, "object_memory", False):  # a policy trained so sees so
        perceive = LastSeen(perceive)
    n_steps = int(round(cfg.timeout_s * CONTROL_HZ))
    step_fps = cfg.policy_fps / int(getattr(policy, "frame_stride", 1) or 1)  # the policy's steps per second
    every = cfg.replan_every or (1 if cfg.control == "ensemble" else None)
    hold = max(1, int(round(cfg.success_hold_s * CONTROL_HZ)))
    # per control step, at its start: the hand token (keypoints, or the joint state of a joint-space policy)
    commanded = cfg.hand_history == "commanded"
    residual = cfg.hand_history == "fk+residual" and not joint_space
    if joint_space:
        first = robot.q.copy() if commanded else env.qpos()
    elif commanded and start is not None:
        first = start
    elif residual:
        first = env.keypoints() + robot.offset  # the home move's last residual (zeros without one)
    else:
        first = env.keypoints()
    hist_kp, hist_c = [first], [np.zeros(5, np.uint8)]
    chunks: list[_Chunk] = []
    frames = [] if record else None
    last_call, calls, ok_run, reason, step = -10**9, 0, 0, "timeout", 0
    origin = None  # a target-frame policy's origin, from the first observation
    z0 = float(W.object_position(env.model, env.data, env.target)[2])
    closest, lift = np.inf, 0.0
    log = _Trace(env) if trace else None
    gate = GripGate(cfg.grip_gate_m) if cfg.grip_gate_m and not joint_space else None
    kp = env.keypoints()
    for step in range(n_steps):
        t = step * dt
        current = chunks[-1] if chunks else None
        due = current is None or not current.covers(t + dt) or (every is not None and step - last_call >= every)
        if due:
            pts, valid = perceive()
            if gate is not None:
                gate.observe(pts[0])  # the target comes first
            # the hand history at the policy's frame spacing (repeat the first frame before the start)
            back = [max(0, step - int(round(k * CONTROL_HZ / step_fps))) for k in range(policy.cfg.n_obs - 1, -1, -1)]
            hand = np.stack([hist_kp[b] for b in back])
            con = np.stack([hist_c[b] for b in back])
            extra = {}
            if getattr(policy, "needs_origin", False):  # frame "target": where the target stood at the start
                if origin is None:
                    origin = scene_origin(pts, valid, wrist=None if joint_space else hist_kp[step][0])
                extra["origin"] = origin
            chunk = policy.predict(instruction=env.instruction, obj_names=names, obj_points=pts, obj_valid=valid,
                                   hand=hand, contacts=con, **extra)
            act = chunk.joints if joint_space else chunk.keypoints
            chunks.append(_Chunk(t, step_fps, hist_kp[step], act.astype(np.float64), chunk.contact_prob))
            if cfg.control == "replan":
                chunks = chunks[-1:]
            last_call, calls = step, calls + 1
        live = [c for c in chunks if c.covers(t + dt)] or chunks[-1:]
        if cfg.control == "ensemble":
            w = np.exp(-cfg.ensemble_m * np.arange(len(live)))
            w /= w.sum()
            parts = [c.at(t + dt) for c in live]
            target = sum(wi * p[0] for wi, p in zip(w, parts))
            prob = None if parts[0][1] is None else sum(wi * p[1] for wi, p in zip(w, parts))
            chunks = live
        else:
            target, prob = live[-1].at(t + dt)
        if joint_space:
            ctrl = robot.joint_targets(target)
        else:
            bits = None if prob is None else prob > cfg.contact_threshold
            if gate is not None and bits is not None:
                bits = gate(bits, kp[1:6])  # the robot's fingertips after the last step
            ctrl = robot.targets(target, bits=bits)
        env.step(ctrl)
        kp = robot.after_step()
        if commanded:
            hist_kp.append(robot.q.copy() if joint_space else np.asarray(target, np.float64).copy())
        elif residual:
            hist_kp.append(kp + robot.offset)
        else:
            hist_kp.append(env.qpos() if joint_space else kp)
        hist_c.append(robot.inject.grip.astype(np.uint8))
        p_obj = W.object_position(env.model, env.data, env.target)
        p_cam = W.to_cam(env.T_cam_from_mj, p_obj[None])[0]
        closest = min(closest, float(np.linalg.norm(p_cam - kp[1:3].mean(0))))
        lift = max(lift, float(p_obj[2]) - z0)
        if log is not None:
            log.add(target, kp, p_cam, robot.inject.grip, t + dt)
        if record:
            frames.append(env.render_stereo()[0])
        if progress is not None and step % 20 == 0:
            progress(step / n_steps, f"t={t:.1f}s")
        if env.success():
            ok_run += 1
            if ok_run >= hold:
                reason = "success"
                break
        else:
            ok_run = 0
        if _target_fell(env):
            reason = "dropped"
            break
    success = reason == "success" or (reason == "timeout" and env.success())
    return TrialResult(bool(success), step + 1, (step + 1) * dt, "success" if success else reason, calls,
                       robot.residual_mm(), robot.tracking_mm(), frames, closest * 1e3, lift * 1e3,
                       None if log is None else log.result())


# --- the protocol ----------------------------------------------------------------------------------------


LIFTED_MM = 20.0  # a target that rose this far was picked up (the progress figures' threshold)


@dataclasses.dataclass
class Evaluation:
    """Every trial of a protocol run, in order (object, cell, trial)."""

    objects: list[str]
    success: np.ndarray  # (N,) bool
    object_index: np.ndarray  # (N,) int64
    cell: np.ndarray  # (N,) int64
    trial: np.ndarray  # (N,) int64
    seed: np.ndarray  # (N,) int64 env seeds
    steps: np.ndarray  # (N,) int64 control steps
    policy_calls: np.ndarray  # (N,) int64
    ik_residual_mm: np.ndarray  # (N,) float32, NaN when no IK ran
    tracking_mm: np.ndarray  # (N,) float32: median distance of the robot's keypoints to their targets
    reasons: list[str]
    videos: dict[str, str]  # file name -> local path
    closest_mm: np.ndarray | None = None  # (N,) float32: the grasp point's closest approach to the target
    lift_mm: np.ndarray | None = None  # (N,) float32: the target's largest rise

    def counts(self) -> dict[str, tuple[int, int]]:
        return {o: (int(self.success[self.object_index == i].sum()), int((self.object_index == i).sum()))
                for i, o in enumerate(self.objects)}

    def progress(self, lifted_mm: float = LIFTED_MM) -> dict[str, float]:
        """Graded progress where success is rare: the median closest approach of the grasp point (thumb and
        index tips' midpoint) to the target's centre, mm, and the share of trials whose target rose more than
        `lifted_mm`: a hand that never reached, reached without lifting, or lifted and did not place."""
        closest = np.asarray(self.closest_mm, np.float64)
        lift = np.asarray(self.lift_mm, np.float64)
        return {"closest_mm_median": float(np.nanmedian(closest)) if np.isfinite(closest).any() else float("nan"),
                "lifted_20mm_fraction": float(np.mean(lift > lifted_mm)) if len(lift) else float("nan")}


def video_trials(protocol: Protocol, n: int) -> set[tuple[int, int, int]]:
    """Which trials are filmed: the first of each object in its first cell, then onward, n in all."""
    order = sorted(((t, ci, oi) for oi in range(len(protocol.objects)) for ci in range(len(protocol.cells))
                    for t in range(protocol.trials_per_cell)))
    return {(oi, protocol.cells[ci], t) for t, ci, oi in order[:n]}


def evaluate(policy, protocol: Protocol = Protocol(), cfg: DeployConfig = DeployConfig(), *,
             videos: int = 0, video_dir: str | Path | None = None, robot=None,
             progress: Callable[[float, str], None] | None = None) -> Evaluation:
    """Run the protocol: every object x cell x trial, each in a fresh seeded env."""
    from dppipe.robot.kinematics import RobotKinematics
    from dppipe.sim.env import RobotEnv, load_manifest

    if videos and video_dir is None:
        raise ConfigError("evaluate: videos > 0 needs a video_dir")
    manifest = load_manifest(robot)
    kin = RobotKinematics.from_manifest(manifest, manifest.model_path())
    film = video_trials(protocol, videos)
    rows: dict[str, list] = {k: [] for k in ("success", "object_index", "cell", "trial", "seed", "steps", "calls", "res", "track",
                                             "closest", "lift")}
    reasons, vids = [], {}
    total = len(protocol.objects) * len(protocol.cells) * protocol.trials_per_cell
    done = 0
    for oi, obj in enumerate(protocol.objects):
        for cell in protocol.cells:
            for t in range(protocol.trials_per_cell):
                s = trial_seed(protocol.seed, oi, cell, t)
                env = RobotEnv(protocol.task, obj, cell=cell, seed=s, resolution=tuple(cfg.resolution), robot=manifest)
                try:
                    rec = (oi, cell, t) in film
                    res = run_trial(policy, env, cfg, seed=s, record=rec, kin=kin)
                finally:
                    env.close()
                if rec and res.frames:
                    from dppipe.io.write import write_mp4

                    name = f"rollout_{obj}_cell{cell}_trial{t}_{'ok' if res.success else 'fail'}.mp4"
                    path = Path(video_dir) / name
                    write_mp4(path, res.frames, fps=CONTROL_HZ)
                    vids[name] = str(path)
                for k, v in (("success", res.success), ("object_index", oi), ("cell", cell), ("trial", t), ("seed", s),
                             ("steps", res.steps), ("calls", res.policy_calls), ("res", res.ik_residual_mm),
                             ("track", res.tracking_mm), ("closest", res.closest_mm), ("lift", res.lift_mm)):
                    rows[k].append(v)
                reasons.append(res.reason)
                done += 1
                if progress is not None:
                    progress(done / total, f"{obj} cell {cell} trial {t}: {res.reason}")
    return Evaluation(
        objects=list(protocol.objects), success=np.array(rows["success"], bool),
        object_index=np.array(rows["object_index"], np.int64), cell=np.array(rows["cell"], np.int64),
        trial=np.array(rows["trial"], np.int64), seed=np.array(rows["seed"], np.int64),
        steps=np.array(rows["steps"], np.int64), policy_calls=np.array(rows["calls"], np.int64),
        ik_residual_mm=np.array(rows["res"], np.float32), tracking_mm=np.array(rows["track"], np.float32),
        reasons=reasons, videos=vids, closest_mm=np.array(rows["closest"], np.float32),
        lift_mm=np.array(rows["lift"], np.float32),
    )


# --- open-loop replay ------------------------------------------------------------------------------------


def replay(env, keypoints: np.ndarray, contacts: np.ndarray, fps: float, *, cfg: DeployConfig = DeployConfig(),
           approach_s: float = 1.0, hold_s: float = 2.0, speed: float = 1.0, record: bool = False,
           kin=None, trace: bool = False) -> TrialResult:
    """Open loop: a demonstration's six keypoints (T, 6, 3) camera frame and contacts (T, 5), at `fps`,
    through IK and force injection (the ground-truth contact bits as grip bits) on the robot in `env`.

    The robot first moves from its rest pose to the demonstration's first keypoints over `approach_s`
    (linearly in keypoint space, hand open), then follows the demonstration at its own speed; after its
    end the last targets are held for `hold_s` and the env's success check decides. Frames where the
    demonstration's keypoints are NaN hold the previous target. `speed` < 1 plays it slower. `trace` keeps
    the per-step log run_trial keeps (TrialResult.trace), with the demonstration's contacts as the grip."""
    from dppipe.sim import world as W

    if not speed > 0:
        raise ConfigError(f"replay: speed must be > 0, got {speed}")
    kp = np.asarray(keypoints, np.float64)
    c = np.asarray(contacts)
    if kp.ndim != 3 or kp.shape[1:] != (6, 3) or c.shape != (len(kp), 5):
        raise ConfigError(f"replay: keypoints must be (T, 6, 3) and contacts (T, 5); got {kp.shape} and {c.shape}")
    good = np.isfinite(kp).all(axis=(1, 2))
    if not good.any():
        raise ConfigError("replay: the demonstration has no frame with all six keypoints")
    first = int(np.argmax(good))
    for t in range(first + 1, len(kp)):  # hold through gaps
        if not good[t]:
            kp[t] = kp[t - 1]
    dt = 1.0 / CONTROL_HZ
    robot = _Robot(env, cfg, kin)
    start = env.keypoints()
    frames = [] if record else None
    n_app = max(1, int(round(approach_s * CONTROL_HZ)))
    duration = (len(kp) - 1 - first) / fps / speed
    n_demo = int(math.floor(duration * CONTROL_HZ)) + 1
    n_hold = int(round(hold_s * CONTROL_HZ))
    step = 0
    reason = "demo-end"
    log = _Trace(env) if trace else None
    for step in range(n_app + n_demo + n_hold):
        if step < n_app:
            s = (step + 1) / n_app
            s = s * s * (3 - 2 * s)
            target, bits = (1 - s) * start + s * kp[first], np.zeros(5, bool)
        else:
            f = min((step - n_app) * dt * fps * speed + first, len(kp) - 1)
            i = min(int(math.floor(f)), len(kp) - 2) if len(kp) > 1 else 0
            a = f - i
            target = kp[i] if len(kp) == 1 else (1 - a) * kp[i] + a * kp[i + 1]
            bits = c[int(round(f))] > 0
        env.step(robot.targets(target, bits=bits))
        got = robot.after_step()
        if log is not None:
            p_cam = W.to_cam(env.T_cam_from_mj, W.object_position(env.model, env.data, env.target)[None])[0]
            log.add(target, got, p_cam, robot.inject.grip, (step + 1) * dt)
        if record:
            frames.append(env.render_stereo()[0])
        if _target_fell(env):
            reason = "dropped"
            break
    ok = env.success()
    return TrialResult(bool(ok), step + 1, (step + 1) * dt, "success" if ok else reason, 0, robot.residual_mm(),
                       robot.tracking_mm(), frames, trace=None if log is None else log.result())


# --- replaying a synthesized demonstration ----------------------------------------------------------------


@dataclasses.dataclass
class DemoTruth:
    """What replay needs from a synthesized episode's `ground_truth.zarr`."""

    keypoints: np.ndarray  # (T, 6, 3) camera frame
    contacts: np.ndarray  # (T, 5) uint8
    object_poses: np.ndarray  # (T, K, 4, 4) camera frame, body origins
    names: list[str]
    target: str
    task: str
    cell: int | None
    fps: float
    success: bool  # did the human demonstration itself succeed


def load_demo(folder: str | Path) -> DemoTruth:
    """Read `<folder>/ground_truth.zarr` (written by `dppipe.sim.synth`)."""
    import zarr

    path = Path(folder) / "ground_truth.zarr"
    try:
        g = zarr.open_group(str(path), mode="r")
        a = dict(g.attrs)
        arr = {k: np.asarray(g[k][...]) for k in ("keypoints", "contacts", "object_poses")}
    except Exception as exc:
        raise ConfigError(f"{path}: not a synthesized ground truth ({exc})") from exc
    missing = [k for k in ("names", "target", "fps") if k not in a]
    if missing:
        raise ConfigError(f"{path}: attrs lack {missing}; attrs: {sorted(a)}")
    return DemoTruth(arr["keypoints"], arr["contacts"], arr["object_poses"], list(a["names"]), str(a["target"]),
                     str(a.get("task", "pick-place")), a.get("cell"), float(a["fps"]), bool(a.get("success", True)))


def env_for_demo(demo: DemoTruth, resolution: tuple[int, int] = (320, 180), seed: int = 0, robot=None):
    """A RobotEnv with the demonstration's objects at their first-frame poses (the robot at rest)."""
    from dppipe.sim.env import RobotEnv

    if demo.task != "pick-place":
        raise ConfigError(f"replay: only pick-place demonstrations are replayed, this one is '{demo.task}'")
    cell = 0 if demo.cell is None else int(demo.cell)
    env = RobotEnv("pick-place", demo.target, cell=cell, seed=seed, resolution=tuple(resolution), robot=robot)
    m, d, mj = env.model, env.data, env.mj
    T_mj_from_cam = env.camera.T_mj_from_cam()
    for k, name in enumerate(demo.names):
        if name not in env.object_names:
            raise ConfigError(f"replay: object '{name}' of the demonstration is not in the robot scene {env.object_names}")
        P = T_mj_from_cam @ demo.object_poses[0, k].astype(np.float64)
        q = np.zeros(4)
        mj.mju_mat2Quat(q, P[:3, :3].reshape(-1).copy())
        adr = m.jnt_qposadr[m.joint(f"{name}/free").id]
        d.qpos[adr:adr + 3] = P[:3, 3] + np.array([0, 0, 0.001])
        d.qpos[adr + 3:adr + 7] = q
    d.qvel[:] = 0
    mj.mj_forward(m, d)
    for _ in range(100):  # settle
        mj.mj_step(m, d)
    return env


def replay_demo(folder: str | Path, cfg: DeployConfig = DeployConfig(), *, keypoints: np.ndarray | None = None,
                contacts: np.ndarray | None = None, record: bool = False, kin=None, **kw) -> TrialResult:
    """Open-loop replay of one synthesized demonstration on the robot, in a scene set to its start.

    By default its ground-truth keypoints and contacts; `keypoints` (T, 6, 3) camera frame and/or `contacts`
    (T, 5) replace them, e.g. with what extraction made of the demonstration's video (frames beyond the
    ground truth's are dropped): whether the extracted trajectory itself can do the task."""
    demo = load_demo(folder)
    kp = demo.keypoints if keypoints is None else np.asarray(keypoints)
    c = demo.contacts if contacts is None else np.asarray(contacts)
    T = min(len(kp), len(c))
    if len(kp) != len(c) and (keypoints is None) == (contacts is None):
        raise ConfigError(f"replay {folder}: {len(kp)} frames of keypoints but {len(c)} of contacts")
    env = env_for_demo(demo, tuple(cfg.resolution))
    try:
        return replay(env, kp[:T], c[:T], demo.fps, cfg=cfg, record=record, kin=kin, **kw)
    finally:
        env.close()
