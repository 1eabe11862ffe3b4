"""Where the closed loop loses success: a policy deployed in its own training demonstrations' scenes, with
one part of the loop at a time replaced by the demonstration's own (docs/closed_loop.md).

Each scene is set to a synthesized demonstration's first frame (`dppipe.sim.deploy.env_for_demo`); the
policy was trained on those demonstrations, so a policy that reproduced its data would reach the open-loop
replay of the same demonstrations. Modes (one figure each, `closed_loop_in_scene_success_<mode>`):

- replay: the demonstration's keypoints and contacts open loop, at half speed (the ceiling);
- fk: the closed loop as deployed (the hand token is the robot's forward kinematics, the paper's);
- commanded, fk+residual: the other hand tokens of `DeployConfig.hand_history`;
- teacher-obs: the demonstration's hand and contacts as the observation, on its clock (a chunk frame is
  one demonstration frame at the policy rate); teacher-hand and teacher-contacts: only the one of them;
- oracle-contacts: the demonstration's contacts as the grip bits, on its clock.

For every closed-loop mode the bench also says where the robot's grasp went (`closed_loop_grasp_offset_mm_<mode>`):
at the grasp (the first control step whose grip bits hold the thumb and a finger; without one, the closest
approach), the six keypoints the policy commanded, relative to the target, against the demonstration's at its own grasp
(its first frame with the thumb and a finger in contact), the mean over sites; and the same against the
mean grasp of all the demonstrations of that object in `--demos` (`..._to_mean_mm`): a policy that
averages between demonstrations sits nearer the mean than its own scene's demonstration. Their settings
carry when each trial's grip closed (`grip_s`) and, per object, how close the plan's thumb-index midpoint
came to the target against the demonstrations' (to a second past their grasp). What held each carried
object (`closed_loop_carry_kept_<mode>`, the fraction of lifted objects not lost on the way; see `carry`):
which parts of the hand touched it, and, where it was lost, when, how fast the wrist moved and how far
the plan and the robot had opened the hand. Where the robot's thumb and index tips sat as the grip closed,
for every mode, the replay too (`closed_loop_grip_opposed_<mode>`, see `grip_hold`): how often the thumb and
a finger touched the target together while the bits held, and the thumb and index tips' heights above the
target's centre in the grip's first second, per object for successes and failures apart. `--trace DIR` keeps each
trial's per-step trace (`run_trial(trace=True)`, `replay(trace=True)`) as DIR/<mode>/<episode>.npz.

    python bench/closed_loop.py --ckpt POLICY --demos DIR [--modes replay,fk,...] [--episodes 0,1,2]
                                [--resolution 160 90] [--policy-fps 15] [--timeout 30] [--hand-history fk]
                                [--trace DIR]

`--ckpt` is a policy trained on the demonstrations in `--demos` (for example by `bench/deploy.py --data
ground-truth --work W`: W/ckpt<tag>/ground-truth/<arch>, demonstrations in W/demos). Without both the
bench says so and prints nothing.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import figure, note, parser  # noqa: E402

MODES = ("replay", "fk", "commanded", "fk+residual", "teacher-obs", "teacher-hand", "teacher-contacts", "oracle-contacts")


class DemoClock:
    """A policy wrapper that replaces parts of the observation or the chunk with the demonstration's own,
    at the demonstration frame the trial has reached by its clock (frames at the policy rate)."""

    def __init__(self, inner, env, demo, mode: str, fps: float):
        self.inner, self.env, self.demo, self.mode, self.fps = inner, env, demo, mode, fps
        self.cfg, self.start_hand, self.frame_stride = inner.cfg, inner.start_hand, inner.frame_stride
        self.needs_origin, self.joint_names, self.t0 = inner.needs_origin, inner.joint_names, None
        self.object_memory = getattr(inner, "object_memory", False)  # deploy sees as the policy was trained

    def predict(self, **obs):
        t = float(self.env.data.time)
        self.t0 = t if self.t0 is None else self.t0
        T = len(self.demo.keypoints)
        f = int(np.clip(round((t - self.t0) * self.fps), 0, T - 1))
        if self.mode in ("teacher-obs", "teacher-hand"):
            obs["hand"] = self.demo.keypoints[f][None].astype(np.float32)
        if self.mode in ("teacher-obs", "teacher-contacts") and obs.get("contacts") is not None:
            obs["contacts"] = (self.demo.contacts[f][None] > 0).astype(np.float32)
        chunk = self.inner.predict(**obs)
        if self.mode == "oracle-contacts" and chunk.contact_prob is not None:
            fut = np.clip(np.arange(f + 1, f + 1 + len(chunk.contact_prob)), 0, T - 1)
            chunk.contact_prob = (self.demo.contacts[fut] > 0).astype(np.float32)
        return chunk


def demo_grasp(demo) -> tuple[int, np.ndarray] | None:
    """The demonstration's grasp: its first frame with the thumb and a finger touching the target, and the
    six keypoints relative to the target's origin then (camera frame); None if it never grasps."""
    c = np.asarray(demo.contacts) > 0
    hit = np.flatnonzero(c[:, 0] & c[:, 1:].any(1))
    if not len(hit):
        return None
    f = int(hit[0])
    k = demo.names.index(demo.target)
    return f, demo.keypoints[f] - demo.object_poses[f, k, :3, 3]


def closest_approach(keypoints: np.ndarray, target: np.ndarray) -> float:
    """The thumb-index midpoint's closest approach to the target's origin, metres ((T, 6, 3), (T, 3))."""
    return float(np.linalg.norm(keypoints[:, 1:3].mean(1) - target, axis=1).min())


def trial_grasp(trace: dict, site: str = "commanded") -> tuple[int, np.ndarray, bool]:
    """A trial's grasp from its trace: the first step whose grip bits hold the thumb and a finger (else the
    closest approach of the thumb-index midpoint), the keypoints relative to the target then (`site`
    "commanded": the policy's plan, in the human keypoints' space, so the robot hand's own shape does
    not enter; "robot": the robot's keypoints), and whether the grip bits closed."""
    hit = np.flatnonzero(opposed(trace["grip"]))
    rel = trace[site] - trace["target"][:, None]
    if len(hit):
        return int(hit[0]), rel[hit[0]], True
    s = int(np.argmin(np.linalg.norm(rel[:, 1:3].mean(1), axis=1)))
    return s, rel[s], False


PARTS = ("thumb", "index", "middle", "ring", "pinky", "palm")


def opposed(flags: np.ndarray) -> np.ndarray:
    """(T,) bool: the thumb and at least one finger, from per-step grip bits (T, 5) or touching parts (T, 6)."""
    f = np.asarray(flags) > 0
    return f[:, 0] & f[:, 1:5].any(1)


def grip_hold(trace: dict, window_s: float = 1.0) -> dict | None:
    """Where the robot's thumb and index tips sit as the grip closes, from a trial's trace; None if the grip
    bits never held the thumb and a finger. Heights (metres, along the trace's `up`) above the target's
    origin, medians over the first `window_s` seconds of that grip; `opposed`: the fraction of the steps
    whose bits hold the thumb and a finger in which the thumb and a finger touch the target together."""
    on = opposed(trace["grip"])
    if not on.any():
        return None
    t = np.asarray(trace["t"], np.float64)
    s0 = int(np.flatnonzero(on)[0])
    w = on & (t >= t[s0]) & (t < t[s0] + window_s)
    h = (np.asarray(trace["robot"], np.float64)[:, 1:3] - np.asarray(trace["target"], np.float64)[:, None]) @ trace["up"]
    return {"thumb_m": float(np.median(h[w, 0])), "index_m": float(np.median(h[w, 1])),
            "opposed": float(opposed(trace["touch"])[on].mean())}


def aperture(keypoints: np.ndarray) -> np.ndarray:
    """(T,) the mean distance of the four fingertips from the thumb tip, metres ((T, 6, 3) keypoints)."""
    return np.linalg.norm(keypoints[:, 2:6] - keypoints[:, 1:2], axis=-1).mean(-1)


def carry(trace: dict, moved_m: float = 0.10, slip_m: float = 0.03) -> dict | None:
    """What held the target in a trial's carry, from its trace; None if it was never carried.

    Carried: the target moved `moved_m` from where it stood. The hold starts at the first step the target
    has moved 2 cm; the fingertips touching it then (the thumb if none) hold it. The object is lost at the
    first later step it is `slip_m` further from every one of them than at the start of the hold, while
    the grip bits still hold the thumb and a finger (a release over the bowl opens the bits first);
    distances, so turning the hand with the object in it is no slip. Returns, over the hold up to the loss (or its
    end): the fraction of steps each part of the hand touched the target, the fraction with the thumb
    opposing a finger, the wrist's median speed; at the loss, its time, the wrist's speed, and how far the
    plan's and the robot's apertures (`aperture`) opened from the grasp."""
    tgt = np.asarray(trace["target"], np.float64)
    moved = np.linalg.norm(tgt - tgt[0], axis=1)
    if moved.max() < moved_m:
        return None
    rob = np.asarray(trace["robot"], np.float64)
    cmd = np.asarray(trace["commanded"], np.float64)
    touch = np.asarray(trace["touch"]) > 0
    g = np.asarray(trace["grip"]) > 0
    t = np.asarray(trace["t"], np.float64)
    s0 = int(np.flatnonzero(moved > 0.02)[0])
    tips = np.flatnonzero(touch[s0, :5]) + 1 if touch[s0, :5].any() else np.array([1])
    dist = np.linalg.norm(tgt[:, None] - rob[:, tips], axis=-1)  # (T, k) from the holding fingertips
    slip = (dist - dist[s0]).min(axis=1)
    opposed_bits = opposed(g)
    after = np.arange(len(t)) > s0
    lost = np.flatnonzero(after & (slip > slip_m) & opposed_bits)
    released = np.flatnonzero(after & ~opposed_bits)
    s1 = int(lost[0]) if len(lost) and (not len(released) or lost[0] < released[0]) else None
    end = s1 if s1 is not None else (int(released[0]) if len(released) else len(t))
    hold = slice(s0, max(end, s0 + 1))
    speed = np.r_[0.0, np.linalg.norm(np.diff(rob[:, 0], axis=0), axis=1) / np.diff(t)]
    out = dict(start_s=round(float(t[s0]), 2), hold_s=round(float(t[end - 1] - t[s0]) if end > s0 else 0.0, 2),
               touch={p: round(float(touch[hold, k].mean()), 2) for k, p in enumerate(PARTS)},
               opposed=round(float(opposed(touch)[hold].mean()), 2),
               wrist_speed_median=round(float(np.median(speed[hold])), 3), lost=s1 is not None)
    if s1 is not None:
        before = slice(max(s0, s1 - 20), s1 + 1)  # the second before the loss
        out.update(lost_s=round(float(t[s1]), 2), wrist_speed_at_loss=round(float(speed[before].max()), 3),
                   touch_before_loss={p: round(float(touch[before, k].mean()), 2) for k, p in enumerate(PARTS)},
                   plan_opened_mm=round(float((aperture(cmd[s1:s1 + 1]) - aperture(cmd[s0:s0 + 1]))[0] * 1e3), 1),
                   robot_opened_mm=round(float((aperture(rob[s1:s1 + 1]) - aperture(rob[s0:s0 + 1]))[0] * 1e3), 1))
    return out


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", help="the policy (policy.safetensors or its folder)")
    ap.add_argument("--demos", help="the synthesized demonstrations it was trained on")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--episodes", help="indices of the demonstrations to use (default all; quick the first 2)")
    ap.add_argument("--resolution", type=int, nargs=2, default=(160, 90))
    ap.add_argument("--policy-fps", type=float, default=15.0)
    ap.add_argument("--timeout", type=float, default=30.0)
    ap.add_argument("--hand-history", choices=("fk", "commanded", "fk+residual"), default="fk",
                    help="the hand token of the teacher-obs and oracle-contacts modes between the demonstration's (default fk)")
    ap.add_argument("--control", choices=("replan", "ensemble"), default="replan",
                    help="chunk execution (DeployConfig.control): a new chunk when one is used up, or temporal ensembling")
    ap.add_argument("--replan-every", type=int, help="control steps between policy calls (DeployConfig.replan_every)")
    ap.add_argument("--grip-gate", type=float, help="metres: a finger's grip bit comes on only with its fingertip this "
                    "near the target's observed points (DeployConfig.grip_gate_m)")
    ap.add_argument("--grip-latch", action="store_true", help="a holding finger does not open under the plan "
                    "(DeployConfig.grip_latch)")
    ap.add_argument("--contact-threshold", type=float, default=0.5,
                    help="grip bit: the predicted contact probability above this (DeployConfig.contact_threshold)")
    ap.add_argument("--perception", choices=("depth", "stereo", "privileged"), default="depth",
                    help="how the loop sees the objects (DeployConfig.perception; privileged: the true geometry's "
                         "camera-facing points, no occlusion by the robot hand)")
    ap.add_argument("--object-memory", action="store_true", help="an object out of sight keeps its last seen "
                    "points (DeployConfig.object_memory)")
    ap.add_argument("--trace", help="keep each closed-loop trial's per-step trace here (DIR/<mode>/<episode>.npz)")
    args = ap.parse_args()
    if not args.ckpt or not args.demos or not Path(args.ckpt).exists() or not Path(args.demos).is_dir():
        note("bench/closed_loop.py: needs --ckpt (a policy) and --demos (the demonstrations it was trained on); skipped")
        return
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from dppipe.policy.inference import PolicyRunner
    from dppipe.sim.deploy import DeployConfig, embedder, env_for_demo, load_demo, replay_demo, run_trial

    modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise SystemExit(f"--modes: unknown {bad}; choose from {', '.join(MODES)}")
    demos = sorted(p for p in Path(args.demos).iterdir() if (p / "ground_truth.zarr").is_dir())
    idx = [int(i) for i in args.episodes.split(",")] if args.episodes else list(range(2 if args.quick else len(demos)))
    runner = PolicyRunner.load(args.ckpt, embed=embedder("minilm"))
    # every demonstration's grasp (relative to its target), per object: the mean a policy might average to
    grasps: dict[str, list[np.ndarray]] = {}
    demo_depth: dict[str, list[float]] = {}  # and how close the demonstrations' hands come to the target
    truths = {d: load_demo(d) for d in demos}  # read once: the grasp statistics and the trials use them
    for d, truth in truths.items():
        g = demo_grasp(truth)
        if g is not None:
            grasps.setdefault(truth.target, []).append(g[1])
            k = truth.names.index(truth.target)
            demo_depth.setdefault(truth.target, []).append(
                closest_approach(truth.keypoints[: g[0] + 30], truth.object_poses[: g[0] + 30, k, :3, 3]) * 1e3)
    mean_grasp = {o: np.mean(v, 0) for o, v in grasps.items()}
    res = tuple(args.resolution)
    load = os.getloadavg()[0]
    for mode in modes:
        t0 = time.perf_counter()
        hh = mode if mode in ("commanded", "fk+residual") else "fk" if mode == "fk" else args.hand_history
        per: dict[str, list[bool]] = {}
        reasons, offsets, to_mean, closed, lag = [], [], [], [], []
        depth: dict[str, list[float]] = {}  # per object: the plan's closest approach (mm)
        grip_s: list[float] = []
        carries: dict[str, dict] = {}  # per carried trial: what held the target (see `carry`)
        holds: dict[str, dict] = {}  # per gripping trial: where thumb and index sat as it closed (`grip_hold`)
        for i in idx:
            d = demos[i]
            demo = truths[d]
            if mode == "replay":
                r = replay_demo(d, DeployConfig(resolution=(64, 36)), speed=args.policy_fps / demo.fps, trace=True)
            else:
                cfg = DeployConfig(timeout_s=args.timeout, policy_fps=args.policy_fps, perception=args.perception,
                                   object_memory=args.object_memory, observe="target", resolution=res, hand_history=hh,
                                   contact_threshold=args.contact_threshold, grip_latch=args.grip_latch,
                                   grip_gate_m=args.grip_gate, control=args.control, replan_every=args.replan_every)
                env = env_for_demo(demo, res)
                try:
                    r = run_trial(DemoClock(runner, env, demo, mode, args.policy_fps), env, cfg, seed=0, trace=True)
                finally:
                    env.close()
                dg = demo_grasp(demo)
                if dg is not None and r.trace["commanded"].shape[1:] == (6, 3):  # keypoint policies
                    s, rel, shut = trial_grasp(r.trace)
                    offsets.append(float(np.linalg.norm(rel - dg[1], axis=-1).mean() * 1e3))
                    to_mean.append(float(np.linalg.norm(rel - mean_grasp[demo.target], axis=-1).mean() * 1e3))
                    closed.append(shut)
                    # seconds after the demonstration's grasp at the trial's speed (the demo plays at policy fps)
                    lag.append(float(r.trace["t"][s] - dg[0] / args.policy_fps))
                    grip_s.append(round(float(r.trace["t"][s]), 2))
                    depth.setdefault(demo.target, []).append(
                        closest_approach(r.trace["commanded"], r.trace["target"]) * 1e3)
            if args.trace:
                out = Path(args.trace) / mode
                out.mkdir(parents=True, exist_ok=True)
                np.savez(out / f"{d.name}.npz", **r.trace)
            c = carry(r.trace)
            if c is not None:
                carries[d.name] = {"object": demo.target, "success": bool(r.success), **c}
            h = grip_hold(r.trace)
            if h is not None:
                holds[d.name] = {"object": demo.target, "success": bool(r.success), **h}
            per.setdefault(demo.target, []).append(bool(r.success))
            reasons.append(f"{d.name}: {r.reason}")
            note(f"{mode} {d.name}: {r.reason}")
        ok = sum(sum(v) for v in per.values())
        n = sum(len(v) for v in per.values())
        figure(f"closed_loop_in_scene_success_{mode}", round(ok / n, 4), "fraction",
               "reaches the replay's (the loop keeps what the policy learnt)", successes=ok, trials=n,
               per_object={o: [sum(v), len(v)] for o, v in per.items()}, ckpt=Path(args.ckpt).name,
               resolution=list(res), policy_fps=args.policy_fps, timeout_s=args.timeout, hand_history=hh,
               contact_threshold=args.contact_threshold, grip_latch=args.grip_latch, grip_gate_m=args.grip_gate,
               perception=args.perception, object_memory=args.object_memory, control=args.control,
               replan_every=args.replan_every, s_per_trial=round((time.perf_counter() - t0) / n, 1), load_avg_start=round(load, 2),
               reasons=reasons)
        if carries:
            kept = [c for c in carries.values() if not c["lost"]]
            lost = [c for c in carries.values() if c["lost"]]

            def mean_touch(cs, key="touch"):
                return {p: round(float(np.mean([c[key][p] for c in cs])), 2) for p in PARTS} if cs else {}

            figure(f"closed_loop_carry_kept_{mode}", round(len(kept) / len(carries), 4), "fraction",
                   "1: what the hand lifts it carries to the bowl", carried=len(carries), lost=len(lost),
                   placed=sum(c["success"] for c in carries.values()),
                   touch_kept=mean_touch(kept), touch_lost=mean_touch(lost),
                   touch_before_loss=mean_touch(lost, "touch_before_loss"),
                   opposed_kept=round(float(np.mean([c["opposed"] for c in kept])), 2) if kept else None,
                   opposed_lost=round(float(np.mean([c["opposed"] for c in lost])), 2) if lost else None,
                   per_trial=carries, ckpt=Path(args.ckpt).name, load_avg_start=round(load, 2))
        if holds:
            def summary(hs):
                return {"trials": len(hs), "index_mm": round(float(np.median([h["index_m"] for h in hs])) * 1e3, 1),
                        "thumb_mm": round(float(np.median([h["thumb_m"] for h in hs])) * 1e3, 1),
                        "opposed": round(float(np.median([h["opposed"] for h in hs])), 2)} if hs else None

            by_obj = {o: {k: summary([h for h in holds.values() if h["object"] == o and h["success"] == ok])
                          for k, ok in (("success", True), ("failure", False))}
                      for o in sorted({h["object"] for h in holds.values()})}
            figure(f"closed_loop_grip_opposed_{mode}", round(float(np.median([h["opposed"] for h in holds.values()])), 2),
                   "fraction", "1: while the grip bits hold, the thumb and a finger touch the target", trials=len(holds),
                   per_object=by_obj,
                   per_trial={k: {"object": h["object"], "success": h["success"], "index_mm": round(h["index_m"] * 1e3, 1),
                                  "thumb_mm": round(h["thumb_m"] * 1e3, 1), "opposed": round(h["opposed"], 2)}
                              for k, h in holds.items()},
                   ckpt=Path(args.ckpt).name, load_avg_start=round(load, 2))
        if offsets:
            common = dict(trials=len(offsets), per_trial=[round(v, 1) for v in offsets],
                          grip_closed_fraction=round(float(np.mean(closed)), 3),
                          grasp_lag_s_median=round(float(np.median(lag)), 2), grip_s=grip_s,
                          plan_closest_mm_per_object={o: round(float(np.median(v)), 1) for o, v in depth.items()},
                          demo_closest_mm_per_object={o: round(float(np.median(v)), 1) for o, v in demo_depth.items()},
                          ckpt=Path(args.ckpt).name,
                          demos_per_object={o: len(v) for o, v in grasps.items()}, load_avg_start=round(load, 2))
            figure(f"closed_loop_grasp_offset_mm_{mode}", round(float(np.median(offsets)), 1), "mm",
                   "small: the robot grasps where the demonstration did", **common)
            figure(f"closed_loop_grasp_offset_to_mean_mm_{mode}", round(float(np.median(to_mean)), 1), "mm",
                   "above the offset to the scene's own demonstration (no averaging between demonstrations)",
                   **{**common, "per_trial": [round(v, 1) for v in to_mean]})


if __name__ == "__main__":
    main()
