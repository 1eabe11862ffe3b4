"""The scaling study: closed-loop success and the offline loss against the amount of data, side by side.

On the ground-truth route (the synthesizer's keypoints and contacts, object points lifted from its masks
and depth maps, deploy perceiving through the rendered depth: the policy and the loop without
extraction's errors), for each number of demonstrations per object in `--demos` and each method in
`--archs` (dpp: pretrained on the diverse corpus, then fine-tuned; no-pretrain: fine-tuned from scratch),
a policy is trained until its held-out loss stops falling (evaluations every `--eval-every` steps, stopping
after `--patience` without a new best, at most `--max-steps`; `--keep` last (the default) or best weights:
the best held-out loss's weights were far worse policies, docs/closed_loop.md) and tried in the
simulated world with the paper's protocol. Then, at the largest task set, dpp with pretraining corpora of
`--pretrain-sizes` episodes (0: no-pretrain).

The demonstration sets are nested (the first n per object of one synthesized set; episode i has object
i mod 5 and start cell (i div 5) mod 4), and so are the pretraining corpora (the first m of one diverse
corpus: random tasks, objects, cells, camera poses and hands, `dppipe.sim.synth` with diverse=True).

Figures (one JSON line each):
- scaling_success_<arch>_<n>: closed-loop success over every object, cell and trial, with its Wilson
  interval, the offline losses (final training L1, best held-out L1, normalised; held-out rollout L1 mm),
  the steps trained and the graded progress (closest approach, share lifted) in its settings;
- scaling_val_l1_mm_<arch>_<n>: the held-out autoregressive rollout error of the same policy;
- success_<arch>_gt_avg: scaling_success_<arch>_<n> again at the largest n (the figure's name in the goals);
- scaling_pretrain_success_<m>: dpp at the largest set with m pretraining episodes (m = 0: no-pretrain);
- and the picture (`--plot`, default <work>/scaling.png): success against demonstrations per object, one
  line per method, Wilson bars, beside the held-out loss. `--from-results FILE` trains nothing and draws
  it from the figures recorded in a results file instead, each setting's training seeds pooled (their
  own rates as dots), so one picture holds runs made separately.

    python bench/scaling.py [--quick] [--work DIR] [--demos 4,20,100] [--archs dpp,no-pretrain]
                            [--pretrain-sizes 0,100,1000] [--trials 1] [--hand-token human|robot]
                            [--hand-history fk|commanded|fk+residual] [--hand-noise 0.05] [--seed 0] [--plot PNG]
    python bench/scaling.py --from-results bench/results/scaling.jsonl [--where k=v,...] --plot PNG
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
ARCHS = ("dpp", "no-pretrain")


def ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def episode_index(folder: Path) -> int:
    """A synthesized episode's index, the number its name ends with (`pick-place_ball_0002` -> 2): the
    nested subsets are the first episodes in this order (by name they would be one object's first)."""
    tail = folder.name.rsplit("_", 1)[-1]
    return int(tail) if tail.isdigit() else 10**9


def synth(folder: Path, episodes: int, diverse: bool, seed: int, resolution, workers: int = 1) -> list[Path]:
    """`episodes` synthesized demonstrations in `folder` (reused when a run left them there)."""
    from dppipe.sim.synth import synthesize

    have = sorted((p for p in folder.iterdir() if (p / "ground_truth.zarr").is_dir()), key=episode_index) \
        if folder.is_dir() else []
    meta = folder / "synth.json"
    if meta.is_file() and len(have) >= episodes:
        old = json.loads(meta.read_text())
        if old.get("diverse") == diverse and old.get("seed") == seed and list(old.get("resolution")) == list(resolution):
            return have[:episodes]
    t0 = time.perf_counter()
    eps = synthesize(folder, objects=OBJECTS, episodes=episodes, seed=seed, diverse=diverse, resolution=resolution,
                     videos=False, workers=workers,  # the ground-truth route reads ground_truth.zarr alone
                     progress=lambda i, n, name: note(f"synth {folder.name} {i}/{n} {name}") if i % 10 == 0 else None)
    note(f"synth {folder.name}: {episodes} episodes in {time.perf_counter() - t0:.0f}s")
    return eps


def datasets(folders: list[Path], contacts: bool, val_fraction: float, cache: Path, targets_only: bool):
    """Ground-truth episodes (lifted once, cached as .npz per episode) -> a tokenized dataset."""
    from bench.deploy import lifted_episode
    from dppipe.policy import language as L
    from dppipe.policy.tokenize import EpisodeData, tokenize

    cache.mkdir(parents=True, exist_ok=True)
    eps = []
    for d in folders:
        f = cache / f"{d.name}.npz"
        if f.is_file():
            z = np.load(f, allow_pickle=False)
            ep = EpisodeData(name=d.name, keypoints=z["keypoints"], instruction=str(z["instruction"]),
                             points=z["points"], obj_valid=z["obj_valid"], obj_names=list(z["obj_names"]),
                             contacts=z["contacts"])
        else:
            ep = lifted_episode(d, 0, targets_only, True)
            part = f.with_name(f"{f.stem}.{os.getpid()}.part.npz")  # whole or absent for a run beside this one
            np.savez(part, keypoints=ep.keypoints, instruction=np.array(ep.instruction), points=ep.points,
                     obj_valid=ep.obj_valid, obj_names=np.array(ep.obj_names), contacts=ep.contacts)
            os.replace(part, f)
        if not contacts:
            ep.contacts = None
        eps.append(ep)
    return tokenize(eps, embed=L.embed, val_fraction=val_fraction, seed=0)[0]


def wilson(k: int, n: int) -> tuple[float, float]:
    from dppipe.sim.deploy import wilson_interval

    return wilson_interval(k, n)


DEFAULT_WHERE = "trials_per_cell=6,hand_history=commanded,max_steps=15000"


def parse_where(text: str) -> dict:
    """`key=value,...` over a figure's settings; values read as JSON where they parse (6, 0.15, "x")."""
    out = {}
    for item in (x for x in text.split(",") if x.strip()):
        k, sep, v = item.partition("=")
        if not sep:
            raise SystemExit(f"--where: {item!r} is not key=value")
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v.strip()
    return out


def pooled_rows(path: Path, where: dict) -> list[dict]:
    """The recorded `scaling_success_<arch>_<n>` and `scaling_pretrain_success_<m>` figures of `path` (a
    bench/results JSON-lines file) whose settings match `where`, one row per method, pretraining corpus,
    fine-tuning hand noise, weight average and object memory (where used) and demonstrations per object:
    the training seeds' trials pooled (successes and trials summed, Wilson interval of the pool), each
    seed's own rate kept in `seeds`, the held-out rollout L1 their mean. A setting recorded twice with one seed (a rerun) counts once, its newest line."""
    latest: dict[tuple, dict] = {}
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
        except json.JSONDecodeError as exc:
            raise SystemExit(f"{path}:{i}: not a JSON line ({exc.msg})")
        name, s = d.get("figure", ""), d.get("settings", {})
        if not name.startswith(("scaling_success_", "scaling_pretrain_success_")) \
                or any(s.get(k) != v for k, v in where.items()):
            continue
        if name.startswith("scaling_pretrain_success_"):  # the corpus sweep: dpp, or no-pretrain at m = 0
            arch = "dpp" if s.get("pretrain_episodes") else "no-pretrain"
        else:
            arch = name[len("scaling_success_"):].rsplit("_", 1)[0]
        n = s["demos_per_object"]
        label = (arch + (f" ({s['pretrain_episodes']:,} pretraining episodes)" if s.get("pretrain_episodes") else "")
                 + f", hand noise {s.get('hand_noise_finetune', 0.05):g}" + (f", ema {s['ema']:g}" if s.get("ema") else "")
                 + (", object memory" if s.get("object_memory") else ""))
        latest[(label, n, s.get("seed") or 0)] = s
    groups: dict[tuple, list[dict]] = {}
    for (label, n, seed), s in latest.items():
        groups.setdefault((label, n), []).append(dict(s, seed=seed))
    rows = []
    for (label, n), ss in sorted(groups.items()):
        k, t = sum(s["successes"] for s in ss), sum(s["trials"] for s in ss)
        lo, hi = wilson(k, t)
        vals = [s["val_l1_mm"] for s in ss if s.get("val_l1_mm") is not None]
        rows.append(dict(arch=label, n=n, successes=k, trials=t, rate=k / t,
                         ci95=[round(lo, 4), round(hi, 4)], val_l1_mm=float(np.mean(vals)) if vals else None,
                         seeds={int(s["seed"]): round(s["successes"] / s["trials"], 4) for s in ss}))
    return rows


def plot(rows: list[dict], path: Path) -> None:
    """Success against demonstrations per object, one line per method (Wilson bars; each training seed's
    own rate a dot where rows pool several), beside the held-out loss."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = sorted({r["arch"] for r in rows})
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4 + 0.25 * len(lines)), dpi=100)
    for i, arch in enumerate(lines):
        rs = sorted((r for r in rows if r["arch"] == arch), key=lambda r: r["n"])
        dodge = 1.0 + 0.04 * (i - (len(lines) - 1) / 2)  # side by side on the log axis, not on top of each other
        n = np.array([r["n"] for r in rs], float) * dodge
        p = np.array([r["rate"] for r in rs])
        lo = np.array([r["ci95"][0] for r in rs])
        hi = np.array([r["ci95"][1] for r in rs])
        line = ax.errorbar(n, p, yerr=[p - lo, hi - p], marker="o", capsize=4,
                           label=arch + (" (seeds pooled)" if any(len(r.get("seeds", {})) > 1 for r in rs) else ""))
        colour = line.lines[0].get_color()
        for r in rs:
            if len(r.get("seeds", {})) > 1:
                ax.scatter([r["n"] * dodge] * len(r["seeds"]), list(r["seeds"].values()), s=12, alpha=0.5, color=colour)
        vs = [(r["n"], r["val_l1_mm"]) for r in rs if r.get("val_l1_mm") is not None]
        if vs:
            bx.plot(*zip(*vs), marker="o", color=colour)
    ns = sorted({r["n"] for r in rows})
    for a in (ax, bx):
        a.set_xscale("log")
        a.set_xticks(ns, [str(n) for n in ns])
        a.minorticks_off()
        a.set_xlabel("demonstrations per object")
        a.grid(alpha=0.3)
    ax.set_ylim(0, 1)
    ax.set_ylabel("closed-loop success [Wilson 95%]")
    bx.set_ylabel("held-out rollout L1 (mm)")
    ax.set_title("success (ground-truth route)")
    bx.set_title("offline loss")
    fig.legend(*ax.get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.045 * ((len(lines) + 1) // 2) + 0.03, 1, 1))  # room for the legend below
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--work", help="folder for demonstrations, checkpoints and the plot (default: a temp folder)")
    ap.add_argument("--demos", help="demonstrations per object (default 4,20,100; quick 1)")
    ap.add_argument("--archs", default=",".join(ARCHS), help="methods (dpp, no-pretrain)")
    ap.add_argument("--pretrain-sizes", help="pretraining corpus sizes at the largest set (default 0,100,1000; quick none)")
    ap.add_argument("--pretrain-episodes", type=int, help="dpp's pretraining corpus in the demonstrations sweep "
                                                           "(default 100; quick 4)")
    ap.add_argument("--trials", type=int, default=1, help="closed-loop trials per object and cell (paper 6)")
    ap.add_argument("--cells", default="0,1,2,3", help="closed-loop start cells")
    ap.add_argument("--objects", default=",".join(OBJECTS))
    ap.add_argument("--timeout", type=float, help="seconds per trial (default 30; quick 3)")
    ap.add_argument("--max-steps", type=int, help="most optimizer steps per training (default 40000; quick 20)")
    ap.add_argument("--pretrain-steps", type=int, help="pretraining steps (default 5000; quick 20)")
    ap.add_argument("--eval-every", type=int, help="steps between held-out evaluations (default 500; quick 10)")
    ap.add_argument("--patience", type=int, default=4, help="evaluations without a better held-out loss before stopping")
    ap.add_argument("--keep", choices=("best", "last"), default="last",
                    help="an early-stopped run's weights: its best held-out loss's, or its last (docs/closed_loop.md)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--hand-noise", type=float, default=0.05,
                    help="fine-tuning: std of the noise on the hand input tokens, normalisation units (default 0.05)")
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--object-memory", action="store_true",
                    help="fine-tuning: a hidden object is observed at its last seen points (TrainConfig.object_memory)")
    ap.add_argument("--ema", type=float, default=0.0,
                    help="fine-tuning: decay of the weights' moving average, which is evaluated and kept (0: off)")
    ap.add_argument("--idle-m", type=float, default=0.001,
                    help="metres per frame under which the hand rests: such frames start no sample but a rest's last "
                         "(train idle_m; 0 keeps every frame)")
    ap.add_argument("--hand-token", choices=("human", "robot"), default="human",
                    help="training's observed hand token (see dppipe.policy.dataset)")
    ap.add_argument("--hand-history", choices=("fk", "commanded", "fk+residual"), default="fk",
                    help="deploy's observed hand token (see dppipe.sim.deploy.DeployConfig)")
    ap.add_argument("--size", choices=("demo", "tiny"), help="model size (default demo; quick tiny)")
    ap.add_argument("--model", default="", help="PolicyConfig sizes over --size's, e.g. n_embd=128,pointnet_width=128 "
                                                "(use another --work: checkpoint names do not carry the size)")
    ap.add_argument("--resolution", type=int, nargs=2, help="synthesized and rendered size (default 160 90; quick 64 36)")
    ap.add_argument("--seed", type=int, default=0, help="training seed (initialisation, batches, noise): its spread "
                                                      "is part of a setting's uncertainty")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--processes", type=int, default=1,
                    help="data-parallel training processes (dppipe.policy.train.train_parallel; 2 on this 2-core CPU "
                         "when nothing else runs)")
    ap.add_argument("--synth-workers", type=int, default=os.cpu_count() or 1,
                    help="processes synthesizing demonstrations at once (default: one per core)")
    ap.add_argument("--plot", help="the picture (default <work>/scaling.png)")
    ap.add_argument("--from-results", metavar="JSONL",
                    help="train nothing: draw --plot from the scaling_success figures recorded in this file "
                         "(bench/results/scaling.jsonl), training seeds pooled, and print the pooled rows")
    ap.add_argument("--where", default=DEFAULT_WHERE,
                    help=f"with --from-results: settings a figure must have, key=value,... (default {DEFAULT_WHERE})")
    args = ap.parse_args()
    if args.from_results:
        src = Path(args.from_results)
        if not src.is_file():
            raise SystemExit(f"--from-results: {src} is not a file")
        rows = pooled_rows(src, parse_where(args.where))
        if not rows:
            raise SystemExit(f"{src}: no scaling_success figure has the settings {args.where}")
        out = Path(args.plot or "scaling.png")
        plot(rows, out)
        for r in rows:
            print(json.dumps(r))
        note(f"{len(rows)} pooled rows from {src}; plot {out}")
        return
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(args.threads)
    from dppipe.policy.inference import PolicyRunner
    from dppipe.policy.train import train_parallel
    from dppipe.sim.deploy import DeployConfig, Protocol, embedder, evaluate

    q = args.quick
    demos_n = ints(args.demos) if args.demos else ([1] if q else [4, 20, 100])
    archs = [a for a in args.archs.split(",") if a]
    bad = [a for a in archs if a not in ARCHS]
    if bad:
        raise SystemExit(f"--archs: unknown {bad}; choose from {', '.join(ARCHS)}")
    pre_sizes = ints(args.pretrain_sizes) if args.pretrain_sizes is not None else ([] if q else [0, 100, 1000])
    n_pre = args.pretrain_episodes if args.pretrain_episodes is not None else (4 if q else 100)
    res = tuple(args.resolution or ((64, 36) if q else (160, 90)))
    timeout = args.timeout or (3.0 if q else 30.0)
    max_steps = args.max_steps or (20 if q else 40000)
    pre_steps = args.pretrain_steps or (20 if q else 5000)
    eval_every = args.eval_every or (10 if q else 500)
    sizes = (dict(n_layer=1, n_head=1, n_embd=16, pointnet_width=16) if (args.size or ("tiny" if q else "demo")) == "tiny"
             else dict(n_layer=2, n_head=2, n_embd=64, pointnet_width=64))
    sizes["frame"] = "target+world"
    for item in (x for x in args.model.split(",") if x):
        k, _, v = item.partition("=")
        sizes[k.strip()] = float(v) if k.strip() == "dropout" else int(v)
    cells = tuple(ints(args.cells))
    objects = tuple(o for o in args.objects.split(",") if o)
    work = Path(args.work or tempfile.mkdtemp(prefix="dppipe-bench-scaling-"))
    load = os.getloadavg()[0]
    t_all = time.perf_counter()

    demos = synth(work / "demos", 5 * max(demos_n), False, 0, res, args.synth_workers)
    need_pre = max([n_pre if "dpp" in archs else 0, *pre_sizes])
    diverse = synth(work / "diverse", need_pre, True, 100, res, args.synth_workers) if need_pre else []
    opt = dict(batch_size=args.batch_size, lr=args.lr, warmup_steps=50, checkpoint_every=10**6, val_samples=256,
               hand_noise=0.05, idle_m=args.idle_m, seed=args.seed)
    ft_opts = {"hand_noise": args.hand_noise, "ema": args.ema, "object_memory": args.object_memory}
    embed = embedder("minilm")

    def pretrain(m: int):
        out = work / "ckpt" / (f"pretrain-{m}" + (f"-seed{args.seed}" if args.seed else ""))
        if not (out / "policy.safetensors").is_file():
            arrays = datasets(diverse[:m], False, 0.0, work / "lifted", False)
            t0 = time.perf_counter()
            train_parallel(arrays, out, processes=args.processes, threads=args.threads, stage="pretrain", arch="dpp",
                           sizes=sizes, steps=pre_steps, **opt)
            note(f"pretrain on {m} episodes: {time.perf_counter() - t0:.0f}s")
        return out

    def finetune(n: int, m: int):
        """dpp fine-tuned on n demonstrations per object from a pretraining on m episodes (0: none)."""
        name = (f"ft-n{n}-pre{m}-{args.hand_token}" + ("-last" if args.keep == "last" else "")
                + (f"-noise{args.hand_noise:g}" if args.hand_noise != 0.05 else "")
                + (f"-ema{args.ema:g}" if args.ema else "") + ("-memory" if args.object_memory else "")
                + (f"-seed{args.seed}" if args.seed else ""))
        out = work / "ckpt" / name
        if not (out / "policy.safetensors").is_file():
            arrays = datasets(demos[: 5 * n], True, 0.1 if n > 1 else 0.0, work / "lifted", True)
            init = pretrain(m) if m else None  # fine-tuning keeps the pretrained model's normalisation
            es = (dict(eval_every=eval_every, patience=args.patience, restore_best=args.keep == "best")
                  if np.asarray(arrays["is_val"]).any() else {})
            t0 = time.perf_counter()
            r = train_parallel(arrays, out, processes=args.processes, threads=args.threads, stage="finetune", arch="dpp",
                               init=init, sizes=None if init else sizes, steps=max_steps, hand_token=args.hand_token,
                               **es, **{**opt, **ft_opts})
            note(f"{name}: {time.perf_counter() - t0:.0f}s, {r.metrics['steps']} steps, best val "
                 f"{r.metrics.get('best_val_l1_tf')}, final L1 {r.metrics.get('final_l1')}")
        return out

    def trial(ckpt: Path):
        doc = json.loads((ckpt / "policy.json").read_text())
        runner = PolicyRunner.load(ckpt, embed=embed)
        cfg = DeployConfig(timeout_s=timeout, policy_fps=15.0, perception="depth", observe="target", resolution=res,
                           hand_history=args.hand_history)
        proto = Protocol(task="pick-place", objects=objects, cells=cells, trials_per_cell=args.trials, seed=0)
        t0 = time.perf_counter()
        ev = evaluate(runner, proto, cfg)
        k, n = int(ev.success.sum()), len(ev.success)
        lo, hi = wilson(k, n)
        m = doc["metrics"]
        prog = ev.progress()
        return dict(successes=k, trials=n, rate=k / n, ci95=[round(lo, 4), round(hi, 4)],
                    per_object={o: list(v) for o, v in ev.counts().items()},
                    steps=m["steps"], best_step=m.get("best_step"), final_l1=m.get("final_l1"),
                    best_val_l1_tf=m.get("best_val_l1_tf"), val_l1_mm=m.get("val_l1_mm"),
                    train_samples=m.get("train_samples"), closest_mm_median=round(prog["closest_mm_median"], 1),
                    lifted_20mm_fraction=round(prog["lifted_20mm_fraction"], 3),
                    s_per_trial=round((time.perf_counter() - t0) / n, 1))

    common = dict(route="ground-truth", seed=args.seed, hand_token=args.hand_token, hand_history=args.hand_history, keep=args.keep,
                  hand_noise_finetune=args.hand_noise, ema=args.ema, object_memory=args.object_memory,
                  idle_m=args.idle_m, processes=args.processes,
                  model=sizes, batch_size=opt["batch_size"],
                  lr=opt["lr"], max_steps=max_steps, eval_every=eval_every, patience=args.patience,
                  pretrain_steps=pre_steps, trials_per_cell=args.trials, cells=list(cells), objects=list(objects),
                  timeout_s=timeout, resolution=list(res), load_avg_start=round(load, 2))
    rows = []
    for n in demos_n:
        for arch in archs:
            r = trial(finetune(n, n_pre if arch == "dpp" else 0))
            rows.append(dict(arch=arch, n=n, **r))
            note(f"{arch} at {n} per object: {r['successes']}/{r['trials']} {r['ci95']}, val {r['val_l1_mm']} mm, "
                 f"steps {r['steps']}")
            figure(f"scaling_success_{arch}_{n}", round(r["rate"], 4), "fraction",
                   "rises with the data toward the replay ceiling (0.8-1.0); dpp >= 0.9 at 100 per object",
                   demos_per_object=n, pretrain_episodes=n_pre if arch == "dpp" else 0, **r, **common)
            figure(f"scaling_val_l1_mm_{arch}_{n}", r["val_l1_mm"], "mm", "falls with the data",
                   demos_per_object=n, steps=r["steps"], **common)
            if n == max(demos_n):  # the issue's name for the ground-truth rate at the largest set
                figure(f"success_{arch}_gt_avg", round(r["rate"], 4), "fraction", "dpp >= 0.9; dpp > no-pretrain",
                       demos_per_object=n, successes=r["successes"], trials=r["trials"], ci95=r["ci95"], **common)
    top = max(demos_n)
    for m in pre_sizes:
        r = trial(finetune(top, m))
        figure(f"scaling_pretrain_success_{m}", round(r["rate"], 4), "fraction",
               "rises with the pretraining corpus (paper: pretraining lifts pick and place 0.675 -> 0.817)",
               demos_per_object=top, pretrain_episodes=m, **r, **common)
    plot_path = Path(args.plot or work / "scaling.png")
    plot(rows, plot_path)
    (work / "scaling.json").write_text(json.dumps({"rows": rows, "settings": common}, indent=1))
    note(f"bench/scaling.py done in {(time.perf_counter() - t_all) / 60:.1f} min; plot {plot_path}; work {work}")


if __name__ == "__main__":
    main()
