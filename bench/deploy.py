"""Deploy benchmarks: the open-loop replay ceiling and closed-loop success per object and architecture.

Figures (one JSON line each on stdout, fractions 0-1):
- replay_success_<object> (bottle, box, ball, towel, teddy): synthesized human demonstrations
  (`dppipe.sim.synth.synthesize`) replayed open loop on the robot: their ground-truth six keypoints and
  contacts through the online IK and contact-force injection (the contact bits as grip bits), in a scene
  set to each demonstration's first-frame object poses; the ceiling of what the representation allows.
  Over the demonstrations the synthesizer marks successful (all of them where none is); settings carry
  the rate at the demonstration's own speed and at `--replay-speed`.
- replay_extracted_success_<object>, replay_extracted_success_avg (`--data extracted`): the same replay of what
  extraction made of each demonstration (the training set's keypoints and proposed contacts), in its own
  scene: the ceiling of the extracted route. Settings: the rate with the extracted hand and the true
  contacts, and with the true hand and the extracted contacts.
- success_<arch>_<object>, success_<arch>_avg for dpp, no-ar, point-policy, no-pretrain: the closed loop
  (`dppipe.sim.deploy.evaluate`) with policies trained on the same synthesized demonstrations with the
  same seeds: dpp and no-ar are pretrained on a diverse synthesized corpus (no contacts) and fine-tuned
  with the contact channel; no-pretrain is dpp fine-tuned from scratch; point-policy is trained from
  scratch without contacts and deployed with IK and no closing offsets. The simulated counterpart of the
  paper's Tables 1 and 3, printed as a markdown table on stderr.
- success_joint-space_<object>, success_joint-space_avg: the paper's VITRA-style baseline, the same
  transformer on the robot's joint angles: the demonstrations' keypoints retargeted offline by IK (the
  ik_retarget stage's solver and defaults), trained from scratch (no joint-space pretraining corpus here),
  deployed with its chunks as joint targets (no IK, no force injection).

- success_dpp-<variant>_<object>, success_dpp-<variant>_avg for the multi-object and novel-object
  variants (`--variants`): the dpp policy of the main table on those scenes.

Training data (`--data`, recorded in every figure's settings as `training_data`):
- `extracted` (the default): the demonstrations through the real extraction, as `dppipe run` does:
  ingest -> segment -> depth_lift -> hand_track -> contact_annotate (mode auto) -> tokenize, with
  ik_retarget on the extracted hand tracks for the joint-space dataset (the pretraining corpus: the same
  without contacts), run by the engine into a store under the work folder; the policy observes the
  target and the container, as extraction lists them, and deploys with stereo perception (the paper's).
- `ground-truth`: the synthesizer's ground truth instead: keypoints and contacts as recorded, object
  points lifted from the ground-truth masks and depth maps with the depth-lift code
  (`dppipe.vision.depth.lift_episode`, as the `depth` backend does); deployment perceives the same way
  (`perception: depth`); the target is the one observed object. It measures the policy and the control
  loop without extraction's errors.
The joint-space dataset supervises every frame that has a hand (the IK's least-squares solution, as the
paper feeds VITRA its IK output), not only the frames the IK reaches within 1 cm (on human hands that is
a small share: see `ik_feasible_fraction`).
Everything is small on this shared 2-core CPU; `settings` says how small.

    python bench/deploy.py [--quick] [--work DIR] [--data extracted|ground-truth] [--archs dpp,no-ar,...]
                           [--variants multi-object,novel] [--control replan|ensemble] [--threads N]
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import figure, note, parser  # noqa: E402

OBJECTS = ("bottle", "box", "ball", "towel", "teddy")
ARCHS = ("dpp", "no-ar", "point-policy", "no-pretrain", "joint-space")


def with_joints(ep, kin, T_base_from_cam):
    """`ep` with its keypoints retargeted onto the robot by the offline IK (ik_retarget's defaults); every
    frame with a hand supervises (see the module docstring). Returns (episode, feasibility report)."""
    import dataclasses

    from dppipe.robot.ik import retarget
    from dppipe.robot.kinematics import transform_points
    from stages.ik_retarget import Params as IKParams

    p = IKParams()
    kp = np.asarray(ep.keypoints, np.float64)
    # the MuJoCo solver: the same iteration as the stage's torch default, 3x faster at one trajectory's batch
    r = retarget(transform_points(T_base_from_cam, kp), kin, solver="mujoco", config=p.ik_config())
    return dataclasses.replace(ep, joints=r.q, joints_valid=np.isfinite(kp).all(axis=(1, 2))), r.feasibility


def extracted_datasets(work: Path, demos: Path, diverse: Path, workers: int):
    """The demonstrations and the pretraining corpus through the real extraction, run by the engine (as
    `dppipe run` runs manifests/pick_place.yaml up to tokenize). Returns (fine-tuning arrays, their
    language, pretraining arrays, its language, notes)."""
    from dppipe.manifest import Pipeline, parse
    from dppipe.policy.dataset import JOINT_ARRAYS, REQUIRED
    from dppipe.run import Runner, make_executor, plan
    from dppipe.store import Store

    steps = [
        {"id": "ingest_pre", "stage": "ingest", "sources": "pretrain"},
        {"id": "hand_track_pre", "stage": "hand_track", "inputs": {"source": "ingest_pre"}},
        {"id": "segment_pre", "stage": "segment", "inputs": {"source": "ingest_pre", "hand": "hand_track_pre"}},
        {"id": "depth_lift_pre", "stage": "depth_lift", "inputs": {"source": "ingest_pre", "masks": "segment_pre"}},
        {"id": "tokenize_pre", "stage": "tokenize",
         "inputs": {"objects": "depth_lift_pre", "hand": "hand_track_pre", "source": "ingest_pre"}},
        {"id": "ingest", "stage": "ingest", "sources": "task"},
        {"id": "hand_track", "stage": "hand_track"},
        {"id": "segment", "stage": "segment"},
        {"id": "depth_lift", "stage": "depth_lift"},
        {"id": "ik_retarget", "stage": "ik_retarget", "params": {"solver": "mujoco"}},  # faster at batch 1, same result
        {"id": "contact_annotate", "stage": "contact_annotate", "params": {"mode": "auto"}},
        {"id": "tokenize", "stage": "tokenize"},
    ]
    pipe = parse(Pipeline, {"name": "bench-deploy", "steps": steps}, "bench/deploy.py pipeline")
    store = Store(str(work / "store"))
    pl = plan(pipe, store, {"pretrain": diverse, "task": demos})
    t0 = time.perf_counter()
    ex = make_executor(workers)
    try:
        summary = Runner(store, ex, lambda ev: note(ev.line()) if ev.kind in ("FAIL", "SKIP") else None).run(pl)
    finally:
        ex.close()
    notes = {"extraction_s": round(time.perf_counter() - t0, 1), "extraction_counts": summary.counts(),
             "extraction_failed": [f"{e.step}/{e.episode}: {e.reason}"[:200] for e in summary.failed]}
    note(f"extraction: {notes['extraction_counts']} in {notes['extraction_s']:.0f}s")

    def arrays(step):
        key = summary.keys.get((step, None))
        if key is None:
            raise SystemExit(f"bench/deploy.py: the extraction produced no '{step}' dataset: {notes['extraction_failed']}")
        art = store.open("tokenize", key)
        out = {k: art.array(k) for k in (*REQUIRED, "norm_mean", "norm_scale")}
        if all(art.has(k) for k in JOINT_ARRAYS):
            out.update({k: art.array(k) for k in JOINT_ARRAYS})
            out["joints_valid"] = np.isfinite(out["joints"]).all(axis=1)  # every frame with a hand supervises
        return out, str(art.attrs.get("language", "minilm")), art.attrs.get("joint_names"), list(art.attrs["episodes"])

    ft, ft_lang, joint_names, episodes = arrays("tokenize")
    pre, pre_lang, _, _ = arrays("tokenize_pre")
    notes["episodes"] = episodes
    feas = [store.open("ik_retarget", k).attrs.get("feasibility") or {} for (st, ep), k in summary.keys.items()
            if st == "ik_retarget" and ep is not None]
    n = sum(f.get("n_with_targets", 0) for f in feas)
    if n:
        notes["ik_feasible_fraction_extracted"] = round(sum(f["n_reachable"] for f in feas) / n, 4)
        notes["ik_arm_reachable_fraction_extracted"] = round(
            sum(f.get("arm_reachable_fraction", 0) * f["n_with_targets"] for f in feas) / n, 4)
    return ft, ft_lang, pre, pre_lang, joint_names, notes


def extracted_replay(arrays, episodes: list[str], demos: Path, cfg, speed: float, res, load: float) -> None:
    """`replay_extracted_success_<object>`: the open-loop replay of what extraction made of each demonstration
    (tokenize's keypoints, gaps filled as the policy's inputs are, and the proposed contacts), in the scene of
    its first frame: whether the extracted trajectories themselves can do the task, the ceiling of the
    extracted route. The settings carry the same with one half swapped for the ground truth's, which tells
    the hand from the contacts."""
    from dppipe.sim.deploy import load_demo, replay_demo

    ends = np.asarray(arrays["episode_ends"])
    starts = np.concatenate([[0], ends[:-1]])
    runs: dict[str, dict[str, list[bool]]] = {}
    for name, s, e in zip(episodes, starts, ends):
        folder = demos / name
        truth = load_demo(folder)
        kp, c = np.asarray(arrays["keypoints"][s:e], np.float64), np.asarray(arrays["contacts"][s:e])
        r = runs.setdefault(truth.target, {"extracted": [], "extracted_hand_true_contacts": [], "true_hand_extracted_contacts": []})
        r["extracted"].append(replay_demo(folder, cfg, keypoints=kp, contacts=c, speed=speed).success)
        r["extracted_hand_true_contacts"].append(replay_demo(folder, cfg, keypoints=kp, speed=speed).success)
        r["true_hand_extracted_contacts"].append(replay_demo(folder, cfg, contacts=c, speed=speed).success)
    rates = {}
    for o in OBJECTS:
        if o not in runs:
            continue
        r = {k: float(np.mean(v)) for k, v in runs[o].items()}
        rates[o] = r
        note(f"replay of the extracted {o}: {r} over {len(runs[o]['extracted'])} demos")
        figure(f"replay_extracted_success_{o}", r["extracted"], "fraction", "the ceiling of the extracted route",
               demos=len(runs[o]["extracted"]), speed=speed, resolution=list(res), load_avg_start=round(load, 1),
               **{k: v for k, v in r.items() if k != "extracted"})
    if rates:
        avg = {k: float(np.mean([r[k] for r in rates.values()])) for k in next(iter(rates.values()))}
        figure("replay_extracted_success_avg", avg["extracted"], "fraction", "the ceiling of the extracted route",
               objects=sorted(rates), speed=speed, resolution=list(res), load_avg_start=round(load, 1),
               **{k: v for k, v in avg.items() if k != "extracted"})


def lifted_episode(folder: Path, seed: int, targets_only: bool, contacts: bool):
    """A synthesized demonstration's ground truth as an EpisodeData (object points via depth-lift)."""
    import zarr

    from dppipe.policy.tokenize import EpisodeData
    from dppipe.sim import world as W
    from dppipe.vision import depth as D

    g = zarr.open_group(str(folder / "ground_truth.zarr"), mode="r")
    a = dict(g.attrs)
    masks = np.asarray(g["masks"][...])  # (T, K, H, W)
    depth = np.asarray(g["depth_mm"][...]).astype(np.float32) * float(a.get("depth_scale_m", 0.001))
    names = list(a["names"])
    if targets_only:
        masks, names = masks[:, :1], names[:1]
    w, h = a["image_size"]
    K = W.Camera(width=int(w), height=int(h)).K()
    valid = masks.reshape(*masks.shape[:2], -1).any(-1)
    frames = ((t, (lambda pix, d=depth[t]: [D.points_from_depth(d, q, K, (0.2, 1.5)) for q in pix]))
              for t in range(len(masks)))
    pts, ok, _ = D.lift_episode(masks, valid, frames, np.broadcast_to(np.eye(4), (len(masks), 4, 4)), D.LiftConfig(),
                                seed=seed)
    return EpisodeData(name=folder.name, keypoints=np.asarray(g["keypoints"][...], np.float32),
                       instruction=str(a["instruction"]), points=pts, obj_valid=ok, obj_names=names,
                       contacts=np.asarray(g["contacts"][...]) if contacts else None)


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--work", help="folder for demonstrations, the store and checkpoints (default: a temp folder)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1 on this shared machine)")
    ap.add_argument("--workers", type=int, default=1, help="extraction worker processes (default 1)")
    ap.add_argument("--data", choices=("extracted", "ground-truth"), default="extracted",
                    help="training data: the extraction pipeline's output (default) or the synthesizer's ground truth")
    ap.add_argument("--resolution", type=int, nargs=2, default=None, metavar=("W", "H"),
                    help="synthesized video size (default 320 180: mediapipe needs it; 160 90 for ground-truth)")
    ap.add_argument("--archs", default=",".join(ARCHS), help=f"closed-loop rows (default {','.join(ARCHS)}; 'none')")
    ap.add_argument("--variants", default="", help="also run dpp on these task variants: multi-object,novel")
    ap.add_argument("--objects", default=",".join(OBJECTS), help="closed-loop objects (default all five)")
    ap.add_argument("--replay-speed", type=float, default=0.5, help="replay speed of the demonstrations (1 = theirs)")
    ap.add_argument("--no-replay", action="store_true", help="skip the open-loop replay")
    ap.add_argument("--demos-per-object", type=int, help="fine-tuning demonstrations per object (default 4, quick 1)")
    ap.add_argument("--diverse", type=int, help="pretraining episodes (default 12, quick 10)")
    ap.add_argument("--trials", type=int, help="closed-loop trials per object and start cell (default 1; paper 6)")
    ap.add_argument("--cells", help="closed-loop start cells (default 0,1,2,3; quick 0)")
    ap.add_argument("--timeout", type=float, help="seconds per closed-loop trial (default 30, quick 20; paper 60): at policy_fps 15 a demonstration plays at half speed")
    ap.add_argument("--steps", type=int, help="optimizer steps of each pretraining and fine-tuning (default 800, quick 100)")
    ap.add_argument("--pretrain-steps", type=int, help="optimizer steps of pretraining (default: --steps)")
    ap.add_argument("--policy-fps", type=float, help="deploy: chunk frames per second (default 30 x --replay-speed)")
    ap.add_argument("--control", choices=("replan", "ensemble"), default="replan", help="deploy: re-planning")
    ap.add_argument("--replan-every", type=int, help="deploy: control steps between policy calls (ensemble)")
    ap.add_argument("--perception", choices=("stereo", "depth", "privileged"),
                    help="deploy perception (default: stereo for extracted data, depth for ground truth)")
    ap.add_argument("--tag", default="", help="a suffix for the checkpoint folder (a second training setup)")
    ap.add_argument("--start", choices=("rest", "demo-mean"), default="demo-mean",
                    help="deploy: start at rest, or first move to the fine-tuning demonstrations' mean first hand")
    ap.add_argument("--hand-noise", type=float, default=0.05,
                    help="training: std of the noise on the hand input tokens, normalisation units (0: none, as before)")
    ap.add_argument("--idle-m", type=float, default=0.001,
                    help="training: metres per frame under which the hand rests; a pause's frames but its last start no sample (0: off)")
    ap.add_argument("--hand-history", choices=("fk", "commanded", "fk+residual"), default="fk",
                    help="deploy: the hand token from the robot's FK (paper) or from the commanded keypoints")
    ap.add_argument("--init-mix", type=float, default=1.0,
                    help="training: the pretrained checkpoint's share of dpp's / no-ar's starting weights, the rest fresh (1: as it is)")
    ap.add_argument("--lr", type=float, default=5e-4, help="training: AdamW learning rate (default 5e-4)")
    ap.add_argument("--frame", choices=("world", "target", "target+world"), default="world",
                    help="policy frame of the keypoint archs: world (paper), target (relative to the target's start), target+world")
    ap.add_argument("--hand-token", choices=("human", "robot"), default="human",
                    help="training: the observed hand token of the keypoint archs: the demonstrated keypoints (paper) or "
                         "the robot's view of them (FK of their IK), which deploy observes")
    ap.add_argument("--eval-only", action="store_true",
                    help="deploy the checkpoints an earlier run left in --work (another control setting on the same seeds)")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(args.threads)
    from dppipe.policy import language as L
    from dppipe.policy.inference import PolicyRunner
    from dppipe.policy.tokenize import tokenize
    from dppipe.policy.train import train
    from dppipe.robot.kinematics import RobotKinematics
    from dppipe.sim import world as W
    from dppipe.sim.deploy import DeployConfig, Protocol, evaluate, load_demo, replay_demo, results_table
    from dppipe.sim.synth import synthesize
    from stages.ik_retarget import DEFAULT_ROBOT, resolve_robot_path

    q = args.quick
    extracted = args.data == "extracted"
    res = tuple(args.resolution or ((320, 180) if extracted else (160, 90)))
    n_per_object = args.demos_per_object or (1 if q else 4)  # per object; episode i starts in cell (i // 5) % 4
    n_diverse = args.diverse or (10 if q else 12)
    steps_ft = args.steps or (100 if q else 800)
    steps_pre = args.pretrain_steps or steps_ft
    cells = tuple(int(c) for c in args.cells.split(",")) if args.cells else ((0,) if q else (0, 1, 2, 3))
    trials = args.trials or 1
    timeout = args.timeout or (20.0 if q else 30.0)
    speed = args.replay_speed
    archs = [a for a in args.archs.split(",") if a and a != "none"]
    bad = [a for a in archs if a not in ARCHS]
    if bad:
        raise SystemExit(f"--archs: unknown {bad}; choose from {', '.join(ARCHS)}")
    variants = [v for v in args.variants.split(",") if v]
    objects = tuple(o for o in args.objects.split(",") if o)
    sizes = dict(n_layer=2, n_head=2, n_embd=64, pointnet_width=64, horizon=16)
    opt = dict(batch_size=32, lr=args.lr, warmup_steps=50, checkpoint_every=10**6, val_samples=64, seed=0,
               hand_noise=args.hand_noise, idle_m=args.idle_m)
    token = {"hand_token": args.hand_token}
    work = Path(args.work or tempfile.mkdtemp(prefix="dppipe-bench-deploy-"))
    load = os.getloadavg()[0]
    t_all = time.perf_counter()

    # --- demonstrations -------------------------------------------------------------------------------
    def synth(sub: str, **kw):
        out = work / sub
        meta = out / "synth.json"
        # the ground-truth route reads only ground_truth.zarr: no videos to film (about half the time)
        if meta.is_file() and (json.loads(meta.read_text()).get("videos", True) or not extracted):
            return sorted(p for p in out.iterdir() if (p / "ground_truth.zarr").is_dir())
        t0 = time.perf_counter()
        eps = synthesize(out, resolution=res, seed=0, progress=lambda i, n, name: note(f"synth {sub} {i}/{n} {name}"),
                         videos=extracted, **kw)
        note(f"synth {sub}: {len(eps)} episodes in {time.perf_counter() - t0:.0f}s")
        return eps

    demos = synth("demos", objects=OBJECTS, episodes=len(OBJECTS) * n_per_object)
    diverse = synth("diverse", objects=OBJECTS, episodes=n_diverse, diverse=True)

    # --- open-loop replay -------------------------------------------------------------------------------
    by_obj: dict[str, list] = {o: [] for o in OBJECTS}
    for d in demos:
        by_obj[load_demo(d).target].append(d)
    cfg_replay = DeployConfig(resolution=(64, 36))
    for o in () if args.no_replay else OBJECTS:
        truths = [load_demo(d) for d in by_obj[o]]
        use = [d for d, t in zip(by_obj[o], truths) if t.success] or by_obj[o]
        rates, per = {}, {}
        for sp in sorted({1.0, speed}):
            runs = [replay_demo(d, cfg_replay, speed=sp) for d in use]
            rates[sp] = float(np.mean([r.success for r in runs])) if runs else 0.0
            per[sp] = {d.name: r.reason for d, r in zip(use, runs)}
        note(f"replay {o}: {rates} over {len(use)} demos; {per}")
        figure(f"replay_success_{o}", rates[speed], "fraction", "the ceiling for the closed loop", speed=speed,
               success_at_demo_speed=rates[1.0], demos=len(use),
               demos_synthesized=len(truths), demos_successful=sum(t.success for t in truths),
               approach_s=1.0, hold_s=2.0, control_hz=20, resolution=list(res), load_avg_start=round(load, 1))

    if not archs and not variants and not (extracted and not args.no_replay):
        return
    # --- training data ------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    kin = RobotKinematics.load(resolve_robot_path(DEFAULT_ROBOT))
    data_notes: dict = {}
    if args.eval_only:  # the checkpoints of an earlier run with the same --work, --data and --tag
        ft_arrays = pre_arrays = js_arrays = None
        ft_lang = pre_lang = embed_name = "minilm"  # the tokenizer's default backend, as both data paths use
        data_notes["checkpoints"] = "from an earlier run (--eval-only)"
    elif extracted:
        ft_arrays, ft_lang, pre_arrays, pre_lang, joint_names, data_notes = extracted_datasets(
            work, work / "demos", work / "diverse", args.workers)
        js_arrays = ft_arrays if "joints" in ft_arrays else None
        if not args.no_replay:
            extracted_replay(ft_arrays, data_notes["episodes"], work / "demos", cfg_replay, speed, res, load)
        if not archs and not variants:
            return
        if joint_names is not None and list(joint_names) != list(kin.joint_names):
            raise SystemExit(f"bench/deploy.py: the retargeted joints {joint_names} are not the robot's {kin.joint_names}")
        embed_name = ft_lang
    else:
        ft_eps = [lifted_episode(d, 0, True, True) for d in demos]
        ft_arrays, _ = tokenize(ft_eps, embed=L.embed, val_fraction=0.0)
        T_base_from_cam = kin.T_base_from_camera(W.Camera().T_mj_from_cam())
        retargeted = [with_joints(ep, kin, T_base_from_cam) for ep in ft_eps]
        js_arrays, _ = tokenize([ep for ep, _ in retargeted], embed=L.embed, val_fraction=0.0)
        n_t = sum(f["n_with_targets"] for _, f in retargeted)
        data_notes["ik_feasible_fraction_ground_truth"] = round(sum(f["n_reachable"] for _, f in retargeted) / n_t, 4)
        data_notes["ik_arm_reachable_fraction_ground_truth"] = round(
            sum(f["arm_reachable_fraction"] * f["n_with_targets"] for _, f in retargeted) / n_t, 4)
        pre_arrays, _ = tokenize([lifted_episode(d, 0, False, False) for d in diverse], embed=L.embed, val_fraction=0.0)
        ft_lang = pre_lang = embed_name = "minilm"
    note(f"training data ({args.data}) in {time.perf_counter() - t0:.0f}s: {data_notes}")
    from dppipe.sim.deploy import embedder

    embed = embedder(embed_name)

    def fit(name: str, arrays, language: str, **kw):
        out = work / f"ckpt{args.tag}" / args.data / name
        if (out / "policy.safetensors").is_file():
            return out / "policy.safetensors"
        if arrays is None:
            raise SystemExit(f"bench/deploy.py --eval-only: no checkpoint at {out}")
        t1 = time.perf_counter()
        sz = dict(sizes, frame="world" if kw.get("arch") == "joint-space" else args.frame)
        r = train(arrays, out, sizes=sz, progress=None, language=language, **opt, **kw)
        note(f"train {name}: {time.perf_counter() - t1:.0f}s, final L1 {r.metrics.get('final_l1')}")
        return r.weights

    need = set(archs) | ({"dpp"} if variants else set())
    pre = {}
    if need & {"dpp"}:
        pre["dpp"] = fit("pretrain-dpp", pre_arrays, pre_lang, stage="pretrain", arch="dpp", steps=steps_pre)
    if need & {"no-ar"}:
        pre["no-ar"] = fit("pretrain-no-ar", pre_arrays, pre_lang, stage="pretrain", arch="no-ar", steps=steps_pre)
    recipes = {
        "dpp": lambda: fit("dpp", ft_arrays, ft_lang, stage="finetune", arch="dpp", init=pre["dpp"], steps=steps_ft,
                            init_mix=args.init_mix, **token),
        "no-ar": lambda: fit("no-ar", ft_arrays, ft_lang, stage="finetune", arch="no-ar", init=pre["no-ar"], steps=steps_ft,
                             init_mix=args.init_mix, **token),
        "point-policy": lambda: fit("point-policy", ft_arrays, ft_lang, stage="finetune", arch="point-policy",
                                    steps=steps_ft, **token),
        "no-pretrain": lambda: fit("no-pretrain", ft_arrays, ft_lang, stage="finetune", arch="dpp", steps=steps_ft,
                                   **token),
        "joint-space": lambda: fit("joint-space", js_arrays, ft_lang, stage="finetune", arch="joint-space",
                                   steps=steps_ft, joint_names=list(kin.joint_names)),
    }
    if "joint-space" in need and js_arrays is None and not args.eval_only:
        note("no retargeted joints in the dataset: joint-space skipped")
        need.discard("joint-space")
        archs = [a for a in archs if a != "joint-space"]
    ckpts = {a: recipes[a]() for a in ARCHS if a in need}

    # --- closed loop ---------------------------------------------------------------------------------
    start = None
    if args.start == "demo-mean":
        if ft_arrays is not None:
            ends = np.asarray(ft_arrays["episode_ends"])
            valid = np.asarray(ft_arrays["hand_valid"]).reshape(len(ft_arrays["keypoints"]), -1).all(axis=1)
            firsts = []
            for b, e in zip(np.r_[0, ends[:-1]], ends):  # each episode's first frame with a hand
                ok = np.flatnonzero(valid[b:e])
                if ok.size:
                    firsts.append(b + int(ok[0]))
            first = np.asarray(ft_arrays["keypoints"])[firsts]
        elif not extracted:  # --eval-only on ground truth: the same first frames the training data had
            first = np.stack([load_demo(d).keypoints[0] for d in demos])
        else:
            raise SystemExit("bench/deploy.py: --start demo-mean with --eval-only needs --data ground-truth")
        start = tuple(tuple(float(v) for v in p) for p in np.asarray(first, np.float64).mean(axis=0))
        note(f"start: the mean first hand of {len(first)} demonstrations, wrist {np.round(start[0], 3)}")
    perception = args.perception or ("stereo" if extracted else "depth")
    cfg = DeployConfig(timeout_s=timeout, policy_fps=args.policy_fps or 30.0 * speed, perception=perception,
                       observe="target+container" if extracted else "target", resolution=res, control=args.control,
                       replan_every=args.replan_every, start_keypoints=start, hand_history=args.hand_history,
                       start="rest" if args.start == "rest" else "demonstrations")
    rows = {}
    runs = [(a, "pick-place", a) for a in archs] + [("dpp", v, f"dpp-{v}") for v in variants]
    for arch, task, row in runs:
        proto = Protocol(task=task, objects=objects, cells=cells, trials_per_cell=trials, seed=0)
        t1 = time.perf_counter()
        names = list(kin.joint_names) if arch == "joint-space" else None
        runner = PolicyRunner.load(ckpts[arch], embed=embed)  # with the checkpoint's frame stride and start hand
        if names is not None:
            runner.joint_names = names
        ev = evaluate(runner, proto, cfg)
        wall = time.perf_counter() - t1
        counts = ev.counts()
        rows[row] = counts
        note(f"closed loop {row}: {counts} in {wall:.0f}s; reasons {ev.reasons}")
        common = dict(task=task, training_data=args.data, trials_per_object=len(cells) * trials, cells=list(cells),
                      timeout_s=timeout, policy_fps=cfg.policy_fps, perception=cfg.perception, observe=cfg.observe,
                      resolution=list(res), control=cfg.control, replan_every=cfg.replan_every, start=args.start,
                      model=dict(sizes, frame=runner.cfg.frame),
                      steps_pretrain=steps_pre if arch in ("dpp", "no-ar") else 0, steps_finetune=steps_ft,
                      init_mix=args.init_mix if arch in ("dpp", "no-ar") else None,
                      batch_size=opt["batch_size"], lr=opt["lr"], hand_noise=opt["hand_noise"], idle_m=opt["idle_m"],
                      hand_history=cfg.hand_history, demos_finetune=len(demos),
                      hand_token=args.hand_token if arch != "joint-space" else None,
                      demos_pretrain=len(diverse) if arch in ("dpp", "no-ar") else 0,
                      s_per_trial=round(wall / len(ev.success), 1), load_avg_start=round(load, 1),
                      demos_per_object=n_per_object, **data_notes)
        if arch != "joint-space":
            common["tracking_mm_median"] = float(np.nanmedian(ev.tracking_mm))
        # graded progress where success is rare: how close the thumb-index midpoint came, how many lifted
        prog = ev.progress()
        common["closest_mm_median"] = round(prog["closest_mm_median"], 1)
        common["lifted_20mm_fraction"] = round(prog["lifted_20mm_fraction"], 3)
        for o in objects:
            k, n = counts[o]
            figure(f"success_{row}_{o}", k / n, "fraction", "paper (real robot): dpp 0.958/0.75/0.708/0.875/0.792",
                   successes=k, **common)
        md, table = results_table({row: counts}, objects)
        figure(f"success_{row}_avg", table["rows"][0]["avg"]["rate"], "fraction",
               "paper (real robot): dpp 0.817, no-ar 0.375, no-pretrain 0.675, point-policy 0.084; multi-object 0.80, "
               "novel 0.767; VITRA (joint space): 0.042 on towel, 0.0 on the other four", **common)
    md, _ = results_table(rows, objects, title=f"Closed loop in simulation (synthesized human demonstrations, "
                                               f"{args.data} training data)")
    note(md)
    note(f"bench/deploy.py done in {(time.perf_counter() - t_all) / 60:.1f} min; work folder {work}")


if __name__ == "__main__":
    main()
