"""Deploy benchmarks: the open-loop replay ceiling and closed-loop success per object and architecture.

Figures (one JSON line each on stdout, fractions 0-1):
- replay_success_<object> (bottle, box, ball, towel, teddy): synthesized human demonstrations
  (`dppipe.sim.synth.synthesize`) replayed open loop on the robot: their ground-truth six keypoints and
  contacts through the online IK and contact-force injection (the contact bits as grip bits), in a scene
  set to each demonstration's first-frame object poses; the ceiling of what the representation allows.
  Over the demonstrations the synthesizer marks successful (all of them where none is); settings carry
  the rate at the demonstration's own speed and at `--replay-speed`.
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

Training data are the demonstrations' ground truth, not the extraction pipeline's output: keypoints and
contacts as recorded, object points lifted from the ground-truth masks and depth maps with the
depth-lift code (`dppipe.vision.depth.lift_episode`, as the `depth` backend does); deployment perceives
the same way (`perception: depth`, the rendered depth map and segmentation), so the figures measure the
policy and the control loop, not extraction. The target is the one observed object in both.
Everything is small on this shared 2-core CPU; `settings` says how small.

    python bench/deploy.py [--quick] [--work DIR] [--threads N]
"""

from __future__ import annotations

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
    """`ep` with its keypoints retargeted onto the robot by the offline IK (ik_retarget's defaults)."""
    import dataclasses

    from dppipe.robot.ik import retarget
    from dppipe.robot.kinematics import transform_points
    from stages.ik_retarget import Params as IKParams

    p = IKParams()
    r = retarget(transform_points(T_base_from_cam, np.asarray(ep.keypoints, np.float64)), kin, solver=p.solver,
                 config=p.ik_config())
    return dataclasses.replace(ep, joints=r.q, joints_valid=r.reachable), float(r.reachable.mean())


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
    ap.add_argument("--work", help="folder for demonstrations and checkpoints (default: a temp folder)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1 on this shared machine)")
    ap.add_argument("--replay-speed", type=float, default=0.5, help="replay speed of the demonstrations (1 = theirs)")
    ap.add_argument("--demos-per-object", type=int, help="fine-tuning demonstrations per object (default 4, quick 1)")
    ap.add_argument("--diverse", type=int, help="pretraining episodes (default 12, quick 10)")
    ap.add_argument("--trials", type=int, help="closed-loop trials per object and start cell (default 1; paper 6)")
    ap.add_argument("--timeout", type=float, help="seconds per closed-loop trial (default 15, quick 10; paper 60)")
    ap.add_argument("--steps", type=int, help="optimizer steps of each pretraining and fine-tuning (default 800, quick 100)")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(args.threads)
    from dppipe.policy import language as L
    from dppipe.policy.tokenize import tokenize
    from dppipe.policy.train import load_policy, train
    from dppipe.policy.inference import PolicyRunner
    from dppipe.sim.deploy import DeployConfig, Protocol, evaluate, load_demo, replay_demo, results_table
    from dppipe.robot.kinematics import RobotKinematics
    from dppipe.sim import world as W
    from dppipe.sim.synth import synthesize
    from stages.ik_retarget import DEFAULT_ROBOT, resolve_robot_path

    q = args.quick
    res = (160, 90)
    n_per_object = args.demos_per_object or (1 if q else 4)  # per object; episode i starts in cell (i // 5) % 4
    n_diverse = args.diverse or (10 if q else 12)
    steps_pre = steps_ft = args.steps or (100 if q else 800)
    cells = (0,) if q else (0, 1, 2, 3)
    trials = args.trials or 1
    timeout = args.timeout or (10.0 if q else 15.0)
    speed = args.replay_speed
    sizes = dict(n_layer=2, n_head=2, n_embd=64, pointnet_width=64, horizon=16)
    opt = dict(batch_size=32, lr=5e-4, warmup_steps=50, checkpoint_every=10**6, val_samples=64, seed=0)
    work = Path(args.work or tempfile.mkdtemp(prefix="dppipe-bench-deploy-"))
    load = os.getloadavg()[0]
    t_all = time.perf_counter()

    # --- demonstrations -------------------------------------------------------------------------------
    def synth(sub: str, **kw):
        out = work / sub
        if (out / "synth.json").is_file():
            return sorted(p for p in out.iterdir() if (p / "ground_truth.zarr").is_dir())
        t0 = time.perf_counter()
        eps = synthesize(out, resolution=res, seed=0, progress=lambda i, n, name: note(f"synth {sub} {i}/{n} {name}"),
                         **kw)
        note(f"synth {sub}: {len(eps)} episodes in {time.perf_counter() - t0:.0f}s")
        return eps

    demos = synth("demos", objects=OBJECTS, episodes=len(OBJECTS) * n_per_object)
    diverse = synth("diverse", objects=OBJECTS, episodes=n_diverse, diverse=True)

    # --- open-loop replay -------------------------------------------------------------------------------
    by_obj: dict[str, list] = {o: [] for o in OBJECTS}
    for d in demos:
        by_obj[load_demo(d).target].append(d)
    cfg_replay = DeployConfig(resolution=(64, 36))
    for o in OBJECTS:
        truths = [load_demo(d) for d in by_obj[o]]
        use = [d for d, t in zip(by_obj[o], truths) if t.success] or by_obj[o]
        rates = {}
        for sp in sorted({1.0, speed}):
            ok = [replay_demo(d, cfg_replay, speed=sp).success for d in use]
            rates[sp] = float(np.mean(ok)) if ok else 0.0
        note(f"replay {o}: {rates} over {len(use)} demos")
        figure(f"replay_success_{o}", rates[speed], "fraction", "the ceiling for the closed loop", speed=speed,
               success_at_demo_speed=rates[1.0], demos=len(use),
               demos_synthesized=len(truths), demos_successful=sum(t.success for t in truths),
               approach_s=1.0, hold_s=2.0, control_hz=20, load_avg_start=round(load, 1))

    # --- training ----------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    ft_eps = [lifted_episode(d, 0, True, True) for d in demos]
    ft_arrays, _ = tokenize(ft_eps, embed=L.embed, val_fraction=0.0)
    kin = RobotKinematics.load(resolve_robot_path(DEFAULT_ROBOT))
    T_base_from_cam = kin.T_base_from_camera(W.Camera().T_mj_from_cam())
    retargeted = [with_joints(ep, kin, T_base_from_cam) for ep in ft_eps]
    js_arrays, _ = tokenize([ep for ep, _ in retargeted], embed=L.embed, val_fraction=0.0)
    reach = float(np.mean([f for _, f in retargeted]))
    note(f"retargeted {len(ft_eps)} demonstrations by IK: {reach:.1%} of frames reachable")
    pre_arrays, _ = tokenize([lifted_episode(d, 0, False, False) for d in diverse], embed=L.embed, val_fraction=0.0)
    note(f"tokenized {len(demos)} + {len(diverse)} episodes in {time.perf_counter() - t0:.0f}s")

    def fit(name: str, arrays, **kw):
        out = work / "ckpt" / name
        if (out / "policy.safetensors").is_file():
            return out / "policy.safetensors"
        t1 = time.perf_counter()
        r = train(arrays, out, sizes=sizes, progress=None, **opt, **kw)
        note(f"train {name}: {time.perf_counter() - t1:.0f}s, final L1 {r.metrics.get('final_l1')}")
        return r.weights

    pre_dpp = fit("pretrain-dpp", pre_arrays, stage="pretrain", arch="dpp", steps=steps_pre)
    pre_noar = fit("pretrain-no-ar", pre_arrays, stage="pretrain", arch="no-ar", steps=steps_pre)
    ckpts = {
        "dpp": fit("dpp", ft_arrays, stage="finetune", arch="dpp", init=pre_dpp, steps=steps_ft),
        "no-ar": fit("no-ar", ft_arrays, stage="finetune", arch="no-ar", init=pre_noar, steps=steps_ft),
        "point-policy": fit("point-policy", ft_arrays, stage="finetune", arch="point-policy", steps=steps_ft),
        "no-pretrain": fit("no-pretrain", ft_arrays, stage="finetune", arch="dpp", steps=steps_ft),
        "joint-space": fit("joint-space", js_arrays, stage="finetune", arch="joint-space", steps=steps_ft,
                           joint_names=list(kin.joint_names)),
    }

    # --- closed loop ---------------------------------------------------------------------------------
    cfg = DeployConfig(timeout_s=timeout, policy_fps=30.0 * speed, perception="depth", observe="target", resolution=res)
    proto = Protocol(objects=OBJECTS, cells=cells, trials_per_cell=trials, seed=0)
    rows = {}
    for arch, path in ckpts.items():
        t1 = time.perf_counter()
        names = list(kin.joint_names) if arch == "joint-space" else None
        ev = evaluate(PolicyRunner(load_policy(path), L.embed, joint_names=names), proto, cfg)
        wall = time.perf_counter() - t1
        counts = ev.counts()
        rows[arch] = counts
        note(f"closed loop {arch}: {counts} in {wall:.0f}s; reasons {ev.reasons}")
        common = dict(trials_per_object=len(cells) * trials, cells=list(cells), timeout_s=timeout,
                      policy_fps=cfg.policy_fps, perception=cfg.perception, observe=cfg.observe, resolution=list(res),
                      control=cfg.control, model=sizes, steps_pretrain=steps_pre if arch in ("dpp", "no-ar") else 0,
                      steps_finetune=steps_ft, batch_size=opt["batch_size"], lr=opt["lr"],
                      demos_finetune=len(demos), demos_pretrain=len(diverse) if arch in ("dpp", "no-ar") else 0,
                      s_per_trial=round(wall / len(ev.success), 1))
        if arch == "joint-space":  # no keypoint targets to track; the share of demonstration frames IK reached
            common["ik_reachable_fraction"] = round(reach, 4)
        else:
            common["tracking_mm_median"] = float(np.nanmedian(ev.tracking_mm))
        for o in OBJECTS:
            k, n = counts[o]
            figure(f"success_{arch}_{o}", k / n, "fraction", "paper (real robot): dpp 0.958/0.75/0.708/0.875/0.792",
                   successes=k, **common)
        md, table = results_table({arch: counts}, OBJECTS)
        figure(f"success_{arch}_avg", table["rows"][0]["avg"]["rate"], "fraction",
               "paper (real robot): dpp 0.817, no-ar 0.375, no-pretrain 0.675, point-policy 0.084; VITRA (joint space): 0.042 on towel, 0.0 on the other four", **common)
    md, _ = results_table(rows, OBJECTS, title="Closed loop in simulation (synthesized human demonstrations)")
    note(md)
    note(f"bench/deploy.py done in {(time.perf_counter() - t_all) / 60:.1f} min; work folder {work}")


if __name__ == "__main__":
    main()
