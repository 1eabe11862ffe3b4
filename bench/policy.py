"""Policy benchmarks: training throughput, chunk latency with and without the KV cache, held-out L1.

Figures (one JSON line each on stdout):
- train_samples_per_s: training samples per second of the demo's model (2 layers, width 64, frame
  target+world, fine-tuning with the contact channel; batch 64, fp32 on a CPU) through `train()`, the
  median of alternated runs; train_samples_per_s_reference: the same loop with the reference object
  encoder (every slot through the PointNet), and train_speedup_vs_reference their ratio;
  train_samples_per_s_2threads (two torch threads), train_samples_per_s_ddp2 (two data-parallel
  processes of one thread each, the train stage's `processes: 2`, the one-process rate measured right beside it and their
  ratio in its settings) and train_samples_per_s_default_size (4 x 128);
- chunk_latency_ms_kv / chunk_latency_ms_nokv: one 16-step autoregressive chunk (batch 1, default size,
  contact channel on), with the KV cache and recomputing the whole sequence per step (goal <= 20 ms
  with the cache, so 20 Hz control has room); the median of repeated runs, the best run in settings;
- val_l1_mm_<arch> for dpp, no-ar, point-policy: mean absolute keypoint error (mm, per coordinate) of
  the autoregressive (dpp) or parallel (baselines) 16-step chunk on held-out fine-tuning episodes;
  dpp and no-ar are pretrained on a contact-free corpus and fine-tuned with the contact channel,
  point-policy is trained from scratch on the fine-tuning episodes;
- val_l1_mm_dpp_without_contact_input: dpp with the same pretraining, fine-tuned without the contact
  channel (the paper reports lower trajectory loss with it); and contact_l1_ratio = with / without.

Demonstrations: with `--synth-pre DIR --synth-ft DIR` (folders written by `dppipe.sim.synth.synthesize`,
the first with diverse=True), the ground-truth arrays of those demonstrations: keypoints and contacts as
recorded, object points lifted from the ground-truth masks and depth (no extraction models in the loop).
Without them, `dppipe.policy.synthetic` reach-grasp-lift trajectories. `settings.data` says which. The machine is shared: the load average
at the start is in `settings`, and torch runs `--threads` threads (default 1: two threads on two busy
cores spin against each other).

    python bench/policy.py [--quick] [--threads N] [--only latency] [--synth-pre DIR --synth-ft DIR]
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


def _latency(model, batch, use_cache: bool, reps: int) -> dict:
    """Median wall time (the figure), the best run, and the median CPU time of this thread (what the
    chunk costs without the preemption a shared machine adds), all in ms."""
    for _ in range(3):
        model.generate(batch, use_cache=use_cache)
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.thread_time()
        model.generate(batch, use_cache=use_cache)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return {"median": float(np.median(wall)) * 1000, "best_ms": round(float(np.min(wall)) * 1000, 2),
            "cpu_ms_median": round(float(np.median(cpu)) * 1000, 2)}


def synth_episode(folder: Path, rng: np.random.Generator):
    """One synthesized demonstration's ground truth as an EpisodeData: keypoints and contacts as
    recorded, object points lifted from the ground-truth masks and depth (128 pixels sampled uniformly
    per visible object and frame, back-projected with the left intrinsics; world = left camera)."""
    import json

    import zarr

    from dppipe.policy.tokenize import EpisodeData

    side = json.loads((folder / "episode.json").read_text())
    g = zarr.open_group(str(folder / "ground_truth.zarr"), mode="r")
    kp = np.asarray(g["keypoints"][...], np.float32)  # (T, 6, 3)
    masks = np.asarray(g["masks"][...])  # (T, K, H, W)
    depth = np.asarray(g["depth_mm"][...]).astype(np.float32) * float(g.attrs.get("depth_scale_m", 0.001))
    K = side["intrinsics"]
    T, k = masks.shape[:2]
    pts = np.full((T, k, 128, 3), np.nan, np.float32)
    valid = np.zeros((T, k), bool)
    for t in range(T):
        for j in range(k):
            v, u = np.nonzero(masks[t, j] & (depth[t] > 0))
            if len(u) < 8:
                continue
            pick = rng.integers(0, len(u), 128)
            z = depth[t, v[pick], u[pick]]
            pts[t, j] = np.stack([(u[pick] - K["cx"]) * z / K["fx"], (v[pick] - K["cy"]) * z / K["fy"], z], -1)
            valid[t, j] = True
    names = list(g.attrs["names"])
    return EpisodeData(name=folder.name, keypoints=kp, instruction=str(g.attrs["instruction"]), points=pts,
                       obj_valid=valid, obj_names=names, contacts=np.asarray(g["contacts"][...]))


def synth_arrays(folder: Path, contacts: bool, val_fraction: float, seed: int):
    from dppipe.policy.language import embed
    from dppipe.policy.tokenize import tokenize

    rng = np.random.default_rng(seed)
    eps = [synth_episode(d, rng) for d in sorted(folder.iterdir()) if (d / "ground_truth.zarr").is_dir()]
    if not contacts:
        for e in eps:
            e.contacts = None
    return tokenize(eps, embed=embed, val_fraction=val_fraction, seed=seed)[0], len(eps)


def ddp_throughput(arrays, tmp: Path, sizes: dict, steps: int) -> float | None:
    """Samples per second of two data-parallel processes (`train_parallel`, what the train stage's
    `processes: 2` runs; each process one thread, half of every batch of 64) on the same data and model;
    None (with a note) where the process group cannot start here."""
    from dppipe.policy.train import train_parallel

    try:
        r = train_parallel(arrays, tmp / "ddp", processes=2, threads=1, stage="finetune", arch="dpp", sizes=sizes,
                           steps=steps, batch_size=64, hand_noise=0.05, log_every=steps)
    except Exception as exc:  # noqa: BLE001 - a bench reports and goes on
        note(f"policy bench: two data-parallel processes failed here ({exc}); train_samples_per_s_ddp2 omitted")
        return None
    return float(r.metrics["train_samples_per_s"])


def main() -> None:
    ap = parser(__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--only", choices=["latency", "throughput"], default=None,
                    help="print only the latency figures, or those and the training throughput")
    ap.add_argument("--pretrain-steps", type=int, default=400)
    ap.add_argument("--finetune-steps", type=int, default=400)
    ap.add_argument("--synth-pre", help="folder of dppipe.sim.synth episodes (diverse=True) for pretraining")
    ap.add_argument("--synth-ft", help="folder of dppipe.sim.synth task episodes for fine-tuning / validation")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from dppipe.policy.dataset import PolicyDataset
    from dppipe.policy.model import PointPolicy, PolicyConfig
    from dppipe.policy.synthetic import make_arrays
    from dppipe.policy.train import train

    load = os.getloadavg()[0]
    common = {"threads": args.threads, "load_avg_1min": round(load, 2), "quick": args.quick}
    default = PolicyConfig()
    sizes = {} if not args.quick else dict(n_layer=2, n_head=2, n_embd=64, pointnet_width=64)

    # --- latency (default size even in --quick: it is the figure's definition) ---
    arrays, _ = make_arrays(n=2, T=40)
    ds = PolicyDataset(arrays, split="all")
    batch, _ = ds.batch(np.arange(1))
    torch.manual_seed(0)
    m = PointPolicy(PolicyConfig(use_contact=True)).eval()
    reps = 10 if args.quick else 40
    lat = dict(common, n_layer=default.n_layer, n_embd=default.n_embd, n_head=default.n_head,
               horizon=default.horizon, n_params=m.n_params(), batch=1, reps=reps)
    kv = _latency(m, batch, True, reps)
    nokv = _latency(m, batch, False, reps)
    figure("chunk_latency_ms_kv", round(kv.pop("median"), 2), "ms", "<= 20 ms on this CPU", **kv, **lat)
    figure("chunk_latency_ms_nokv", round(nokv.pop("median"), 2), "ms", "(reference for the KV cache)", **nokv, **lat)
    if args.only == "latency":
        return

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # --- training throughput: the demo's model through train() (the stage's own loop), batch 64 ---
        steps = 12 if args.quick else 60
        demo_sizes = dict(n_layer=2, n_head=2, n_embd=64, pointnet_width=64, frame="target+world")
        tp_arrays, _ = make_arrays(n=8, T=60, val_fraction=0.0, seed=3)
        valid_share = float(np.asarray(tp_arrays["obj_valid"]).mean())

        def throughput(name, sizes_, reference=False, threads=args.threads):
            from dppipe.policy.model import PointPolicy as PP

            fast = PP.encode_objects
            if reference:  # every object slot through the PointNet, empty ones masked afterwards
                PP.encode_objects = lambda self, pts, v: self.pointnet(pts) * v[..., None].to(pts.dtype)
            torch.set_num_threads(threads)
            try:
                r = train(tp_arrays, tmp / name, stage="finetune", arch="dpp", sizes=sizes_, steps=steps,
                          batch_size=64, log_every=steps, val_samples=8, hand_noise=0.05)
            finally:
                PP.encode_objects = fast
                torch.set_num_threads(args.threads)
            return r.metrics["train_samples_per_s"], r.metrics

        # alternate the two paths so a load change on this shared machine hits both alike
        fast_runs, ref_runs = [], []
        for rep in range(1 if args.quick else 3):
            fast_runs.append(throughput(f"fast{rep}", demo_sizes)[0])
            ref_runs.append(throughput(f"ref{rep}", demo_sizes, reference=True)[0])
        fast_sps, ref_sps = float(np.median(fast_runs)), float(np.median(ref_runs))
        tp = dict(common, batch=64, steps=steps, model=demo_sizes, stage="finetune (contact channel)",
                  object_slots_valid_share=round(valid_share, 3), runs=len(fast_runs),
                  data="dppipe.policy.synthetic episodes (1-2 objects of 4 slots)")
        figure("train_samples_per_s", round(fast_sps, 1), "samples/s", ">= 2,000 (demo model, batch 64, 2-core CPU)",
               all_runs=[round(x, 1) for x in fast_runs], **tp)
        figure("train_samples_per_s_reference", round(ref_sps, 1), "samples/s",
               "(the same loop encoding every object slot: the reference path)",
               all_runs=[round(x, 1) for x in ref_runs], **tp)
        figure("train_speedup_vs_reference", round(fast_sps / ref_sps, 3), "ratio", "> 1", **tp)
        two, _ = throughput("fast_2threads", demo_sizes, threads=2)
        figure("train_samples_per_s_2threads", round(two, 1), "samples/s", "(report: both cores, one process)",
               **dict(tp, threads=2, runs=1))
        ddp = ddp_throughput(tp_arrays, tmp, demo_sizes, steps)
        if ddp is not None:
            one, _ = throughput("fast_beside_ddp", demo_sizes)  # the one-process baseline right beside it
            figure("train_samples_per_s_ddp2", round(ddp, 1), "samples/s",
                   "(both cores: two data-parallel processes, one thread each, gloo: the train stage's processes 2)",
                   one_process=round(one, 1), speedup=round(ddp / one, 3), **dict(tp, threads=1, processes=2, runs=1))
        big, mt = throughput("default_size", {})
        figure("train_samples_per_s_default_size", round(big, 1), "samples/s",
               "(measure; paper: 100k steps x 256 in 36 A100-hours)",
               **dict(tp, model=PolicyConfig().to_dict(), n_params=mt["n_params"], runs=1))
        if args.only == "throughput":
            return

        # --- held-out L1 per arch ---
        s_pre, s_ft = (40, 40) if args.quick else (args.pretrain_steps, args.finetune_steps)
        if args.synth_pre and args.synth_ft:
            pre_arrays, n_pre = synth_arrays(Path(args.synth_pre), False, 0.0, 1)
            ft_arrays, n_ft = synth_arrays(Path(args.synth_ft), True, 0.25, 2)
            data = ("dppipe.sim.synth demonstrations, ground-truth arrays (keypoints, contacts; object points "
                    "lifted from ground-truth masks and depth), MiniLM embeddings")
        else:
            n_pre, n_ft = (16, 8) if args.quick else (96, 32)
            pre_arrays, _ = make_arrays(n=n_pre, T=40, contacts=False, val_fraction=0.0, seed=1)
            ft_arrays, _ = make_arrays(n=n_ft, T=40, contacts=True, val_fraction=0.25, seed=2)
            data = "dppipe.policy.synthetic reach-grasp-lift trajectories (no --synth-pre/--synth-ft given)"
        # fine-tuning keeps the pretrained normalisation; use one for all runs so the numbers compare
        ft_arrays["norm_mean"], ft_arrays["norm_scale"] = pre_arrays["norm_mean"], pre_arrays["norm_scale"]
        opt = dict(lr=1e-3, warmup_steps=50, batch_size=32, log_every=50, val_samples=256)
        settings = dict(common, data=data,
                        pretrain_episodes=n_pre, finetune_episodes=n_ft, pretrain_steps=s_pre,
                        finetune_steps=s_ft, **{k: v for k, v in opt.items() if k != "log_every"}, **sizes)
        pre = {}
        for arch in ("dpp", "no-ar"):
            t0 = time.perf_counter()
            train(pre_arrays, tmp / f"pre-{arch}", stage="pretrain", arch=arch, sizes=sizes, steps=s_pre, **opt)
            pre[arch] = tmp / f"pre-{arch}"
            note(f"pretrained {arch} in {time.perf_counter() - t0:.0f} s")
        runs = {
            "dpp": dict(arch="dpp", init=pre["dpp"]),
            "no-ar": dict(arch="no-ar", init=pre["no-ar"]),
            "point-policy": dict(arch="point-policy", sizes=sizes),
            "dpp_without_contact_input": dict(arch="dpp", init=pre["dpp"], contact=False),
        }
        val = {}
        for name, kw in runs.items():
            t0 = time.perf_counter()
            r = train(ft_arrays, tmp / f"ft-{name}", stage="finetune", steps=s_ft, **opt, **kw)
            val[name] = r.metrics["val_l1_mm"]
            note(f"{name}: val L1 {val[name]:.2f} mm ({time.perf_counter() - t0:.0f} s)")
            figure(f"val_l1_mm_{name}", round(val[name], 3), "mm", "lower is better (paper: dpp best)", **settings,
                   val_contact_acc=r.metrics.get("val_contact_acc"))
        figure("contact_l1_ratio", round(val["dpp"] / val["dpp_without_contact_input"], 3), "ratio",
               "< 1 (the contact input lowers trajectory L1)", **settings)


if __name__ == "__main__":
    main()
