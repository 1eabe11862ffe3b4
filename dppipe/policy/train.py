"""Training: pretraining (no contacts) and fine-tuning (with the contact channel) of the point policy and
its baselines, on one CPU/GPU, in data-parallel processes (`train_parallel`, DDP) or under `torchrun`.

Optimisation follows the paper: AdamW (lr 1e-4, weight decay 1e-4), LinearLR warm-up from 0.01 over 1k
steps then constant, gradient clip 1.0, bf16 autocast where the device does it well (CUDA with bf16)
and fp32 elsewhere; the optimizer step is always fp32.

A run folder holds:
    policy.safetensors  the final weights; its metadata carries the model config and normalisation
    policy.json         the same config, the training settings, and the final metrics
    state.pt            the last resumable state (model, optimizer, schedule, step, loss history),
                        written atomically every `checkpoint_every` steps; load with weights_only=True
    tb/                 TensorBoard scalars; loss.png: the loss curve

Determinism: the batch of step s is drawn from a generator seeded by (seed, s) and dropout is reseeded
per step, so a run killed after step k and resumed from its last state ends bit for bit where an
uninterrupted run ends.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from dppipe.errors import ConfigError, StageError

STAGES = ("pretrain", "finetune")
WEIGHTS = "policy.safetensors"
CONFIG = "policy.json"
STATE = "state.pt"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    stage: str = "pretrain"  # pretrain | finetune
    arch: str = "dpp"  # dpp | no-ar | point-policy | joint-space
    contact: bool = True  # fine-tuning adds the contact channel (false: the "without contact input" ablation)
    steps: int = 2000
    batch_size: int = 64
    seed: int = 0
    lr: float = 1e-4  # paper
    weight_decay: float = 1e-4  # paper
    warmup_steps: int = 1000  # paper: LinearLR from 0.01 over 1k steps
    warmup_start: float = 0.01
    grad_clip: float = 1.0  # paper
    precision: str = "auto"  # auto | bf16 | fp32
    contact_pos_weight: tuple[float, ...] | None = None  # default: negatives / positives per finger
    checkpoint_every: int = 500
    log_every: int = 10
    eval_every: int = 0  # 0: only at the end
    # early stopping: after this many evaluations (every eval_every steps) without a new best held-out
    # loss (teacher-forced L1), the run stops and keeps the best weights; 0: every step runs
    patience: int = 0
    # what an early-stopped run keeps: the weights of its best held-out loss (true) or its last (false).
    # The held-out loss is an offline one: on 4 demonstrations per object its best weights (step 1,000)
    # never lifted an object in closed loop where the last (step 3,000) succeeded in 16 of 40
    restore_best: bool = True
    val_samples: int = 512
    # Gaussian noise on the hand input tokens (the observed hand and, for the causal archs, the
    # teacher-forced future hands), std in normalisation units (the keypoint scale, ~9 cm on pick and
    # place; joint-space: per-joint scale); the targets stay clean, so the model learns to pull a
    # perturbed hand back onto the demonstrated motion instead of extrapolating its own errors (not in the paper)
    hand_noise: float = 0.0
    # metres per frame under which the hand rests: frames inside a pause, but its last, start no sample
    # (a policy seeing one hand frame cannot tell how long it has rested; see dataset.idle_frames); 0: off
    idle_m: float = 0.0
    # frames between the policy's steps (history and chunk): k > 1 makes a chunk of H steps span k times
    # the demonstration time (the deploy loop reads it from the checkpoint); 1: the demonstrations' rate
    frame_stride: int = 1
    # fine-tuning from a checkpoint: its weights w become init_mix * w + (1 - init_mix) * a fresh
    # initialisation's (1: the checkpoint as it is, the paper; 0: a fresh model with the checkpoint's
    # normalisation). A warm start from a checkpoint trained on little data can fit as well and generalise
    # worse than a fresh start; pulling it part way back to a fresh initialisation keeps some of it (not in the paper)
    init_mix: float = 1.0
    # the observed hand token: "human", the demonstrated keypoints (the paper), or "robot", the robot's
    # view of them (forward kinematics of their IK on `robot`, `dppipe.robot.ik.robot_view`), which is
    # what deploy observes; targets stay the human keypoints either way (not in the paper)
    hand_token: str = "human"
    robot: str = "manifests/robots/openarm_inspire.yaml"
    # decay of an exponential moving average of the weights, updated after every optimizer step (its
    # warm-up: min(ema, (1 + step) / (10 + step))); held-out evaluations, early stopping and the saved
    # policy use the average, training goes on with the raw weights; 0: off (the paper's recipe)
    ema: float = 0.0
    # an object hidden in a frame (a hand around it) is observed at its last seen points, as deploy's
    # LastSeen shows it, instead of as an empty slot (the checkpoint tells deploy; not in the paper)
    object_memory: bool = False

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ConfigError(f"train stage '{self.stage}' is not one of {', '.join(STAGES)}")
        from dppipe.policy.model import ARCHS

        if self.arch not in ARCHS:
            raise ConfigError(f"arch '{self.arch}' is not one of {', '.join(ARCHS)}")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ConfigError(f"precision '{self.precision}' is not one of auto, bf16, fp32")
        if self.steps < 0 or self.batch_size < 1:
            raise ConfigError(f"steps ({self.steps}) must be >= 0 and batch_size ({self.batch_size}) >= 1")
        if self.frame_stride < 1:
            raise ConfigError(f"frame_stride must be >= 1 frames, got {self.frame_stride}")
        if not self.idle_m >= 0:
            raise ConfigError(f"idle_m must be >= 0 metres per frame, got {self.idle_m}")
        if not self.hand_noise >= 0:
            raise ConfigError(f"hand_noise must be >= 0 (a std in normalisation units), got {self.hand_noise}")
        if not 0.0 <= self.init_mix <= 1.0:
            raise ConfigError(f"init_mix must be within [0, 1] (the checkpoint's share of the weights), got {self.init_mix}")
        if self.patience < 0 or (self.patience and not self.eval_every):
            raise ConfigError(f"patience {self.patience} counts evaluations: it needs eval_every > 0 (got {self.eval_every})")
        if self.hand_token not in ("human", "robot"):
            raise ConfigError(f"hand_token '{self.hand_token}' is not one of human, robot")
        if self.hand_token == "robot" and self.arch == "joint-space":
            raise ConfigError("hand_token 'robot' is for keypoint policies; arch 'joint-space' observes joint angles")
        if not 0.0 <= self.ema < 1.0:
            raise ConfigError(f"ema must be within [0, 1) (a decay per step; 0: off), got {self.ema}")
        if self.contact_pos_weight is not None and len(self.contact_pos_weight) != 5:
            raise ConfigError(f"contact_pos_weight needs 5 values, got {self.contact_pos_weight}")

    @property
    def use_contact(self) -> bool:
        return self.stage == "finetune" and self.contact and self.arch not in ("point-policy", "joint-space")


@dataclasses.dataclass
class TrainResult:
    out_dir: Path
    weights: Path
    config: dict  # the contents of policy.json
    metrics: dict
    history: dict = dataclasses.field(default_factory=dict)  # step, loss, l1, bce per log


# --- checkpoints -------------------------------------------------------------------------------------


_ST_DTYPES = {"float32": "F32", "float64": "F64", "float16": "F16", "bfloat16": "BF16", "int64": "I64",
              "int32": "I32", "int16": "I16", "int8": "I8", "uint8": "U8", "bool": "BOOL"}


def save_policy(model, path: Path, extra: Mapping[str, Any]) -> None:
    """Weights as safetensors, with the model config in the metadata (self-describing).

    The file is written here, not by the safetensors library, whose header lists the metadata in a hash
    map's order, which changes from process to process: the same weights must give the same bytes. The
    layout is the standard one (any safetensors reader loads it): an 8-byte little-endian header length,
    the JSON header with sorted keys padded with spaces to a multiple of 8, then each tensor's bytes in
    the order of their names."""
    import torch

    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    meta = {"format": "dppipe.policy/1", "model": json.dumps(model.cfg.to_dict(), sort_keys=True),
            "extra": json.dumps(dict(extra), default=str, sort_keys=True)}
    header: dict[str, Any] = {"__metadata__": meta}
    blobs, offset = [], 0
    for name in sorted(state):
        t = state[name]
        dtype = str(t.dtype).removeprefix("torch.")
        if dtype not in _ST_DTYPES:
            raise ConfigError(f"save_policy: tensor '{name}' has dtype {dtype}, which safetensors cannot hold")
        raw = (t.view(torch.int16) if t.dtype == torch.bfloat16 else t).numpy().tobytes()
        header[name] = {"dtype": _ST_DTYPES[dtype], "shape": list(t.shape), "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        f.write(len(text).to_bytes(8, "little"))
        f.write(text)
        for raw in blobs:
            f.write(raw)
    os.replace(tmp, path)


def _weights_identity(init) -> dict:
    """What a fine-tuning started from, the same in every store: its weights file's name and sha256."""
    from dppipe.manifest import sha256_file

    p = Path(init)
    p = p / WEIGHTS if p.is_dir() else p
    return {"file": p.name, "sha256": sha256_file(p) if p.is_file() else None}


def load_policy(path: str | Path, device: str = "cpu"):
    """Rebuild a PointPolicy from `policy.safetensors` (or a folder holding one) alone."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    from dppipe.policy.model import PointPolicy, PolicyConfig

    path = Path(path)
    if path.is_dir():
        path = path / WEIGHTS
    if not path.is_file():
        have = sorted(p.name for p in path.parent.iterdir()) if path.parent.is_dir() else []
        raise ConfigError(f"{path}: no policy checkpoint here; the folder holds {have}")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        cfg = PolicyConfig.from_dict(json.loads(meta["model"]))
        state = load_file(str(path), device=device)
    except (KeyError, ValueError, OSError) as exc:
        raise ConfigError(f"{path}: not a dppipe policy checkpoint ({exc})") from exc
    model = PointPolicy(cfg).to(device)
    model.load_state_dict(state, strict=True)
    model.eval()
    return model


def _save_state(path: Path, state: dict) -> None:
    import torch

    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def _load_state(path: Path) -> dict:
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a torn or foreign file: say which
        raise StageError(f"{path}: cannot resume from this training state ({exc}); delete it to restart") from exc


# --- the device and precision ------------------------------------------------------------------------


def pick_precision(requested: str, device) -> str:
    """bf16 where the device does it well (CUDA with bf16 support), else fp32."""
    import torch

    if requested == "fp32":
        return "fp32"
    good = device.type == "cuda" and torch.cuda.is_bf16_supported()
    if requested == "bf16":
        return "bf16" if device.type in ("cuda", "cpu") else "fp32"
    return "bf16" if good else "fp32"


def _dist_env():
    """(rank, world, local_rank) under torchrun, else (0, 1, 0)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


# --- evaluation --------------------------------------------------------------------------------------


def evaluate(model, ds, *, n_samples: int = 512, batch_size: int = 128, device="cpu",
             use_contact_input: bool = True) -> dict[str, float]:
    """Held-out metrics on `ds`, over a fixed spread of at most `n_samples` samples:
    val_l1_mm (the autoregressive rollout's mean absolute keypoint error, millimetres, per coordinate;
    joint-space: val_l1_rad, the mean absolute joint-angle error in radians), val_l1_tf (teacher-forced L1 in normalised units), and contact accuracy where labelled."""
    import torch

    if len(ds) == 0:
        return {}
    idx = np.unique(np.linspace(0, len(ds) - 1, min(n_samples, len(ds))).round().astype(np.int64))
    was = model.training
    model.eval()
    err_sum = err_n = tf_sum = 0.0
    c_hit = c_n = 0.0
    with torch.no_grad():
        for i in range(0, len(idx), batch_size):
            batch, tgt = ds.batch(idx[i : i + batch_size], device)
            if not use_contact_input:
                batch.pop("contact_obs", None)
            out = model.generate(batch)
            pred = model.denormalise_hand(out["hand"])  # (B, H, 6, 3) metres, or (B, H, A) radians
            gt = model.denormalise_hand(tgt["hand_fut"])
            m = tgt["fut_mask"].float()  # (B, H)
            err = (pred - gt).abs().flatten(2).mean(-1)  # (B, H)
            err_sum += float((err * m).sum()) * (1.0 if model.cfg.joint_space else 1000.0)
            err_n += float(m.sum())
            _, loss = model(batch, tgt)
            tf_sum += float(loss["l1"]) * len(batch["lang"])
            if out["contact_logits"] is not None:
                cm = (tgt["contact_mask"] & tgt["fut_mask"]).float()[..., None]  # (B, H, 1)
                hit = ((out["contact_logits"] > 0).float() == tgt["contact_fut"]).float()
                c_hit += float((hit * cm).sum())
                c_n += float(cm.sum()) * 5
    model.train(was)
    name = "val_l1_rad" if model.cfg.joint_space else "val_l1_mm"
    res = {name: err_sum / max(err_n, 1.0), "val_l1_tf": tf_sum / len(idx)}
    if c_n:
        res["val_contact_acc"] = c_hit / c_n
    return res


# --- the loop ----------------------------------------------------------------------------------------


def add_hand_noise(batch: dict, targets: dict, std: float, rng: np.random.Generator,
                   share: tuple[int, int, int] | None = None) -> None:
    """Noise the hand inputs of one training batch in place (new tensors, the dataset is untouched):
    batch["hand_obs"] += N(0, std^2); targets["hand_fut_in"] = hand_fut + N(0, std^2), the teacher-forced
    inputs of the causal archs. Targets (hand_fut) stay clean. Seeded by `rng`. `share` (rank, world,
    global batch) is a data-parallel rank's part of a global batch (its samples rank::world): the noise is
    drawn for the whole batch and sliced, so every sample gets the noise it gets on one process."""
    import torch

    def noised(x):
        if share is None:
            z = rng.standard_normal(tuple(x.shape))
        else:
            rank, world, n = share
            z = rng.standard_normal((n, *x.shape[1:]))[rank::world]
        return x + torch.from_numpy(z.astype(np.float32) * std).to(x.device)

    batch["hand_obs"] = noised(batch["hand_obs"])
    targets["hand_fut_in"] = noised(targets["hand_fut"])


def fresh_parameters(cfg, seed: int) -> dict:
    """{name: tensor} of a freshly initialised model of `cfg`, drawn from `seed` (torch's global random
    state is left as it was)."""
    import torch

    from dppipe.policy.model import PointPolicy

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return dict(PointPolicy(cfg).named_parameters())


def mix_with_fresh(model, share: float, seed: int = 0) -> None:
    """In place: every parameter of `model` becomes share * itself + (1 - share) * a fresh initialisation's
    of the same config (`fresh_parameters` with `seed`); buffers (the normalisation) stay."""
    import torch

    fresh = fresh_parameters(model.cfg, seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            p.mul_(share).add_(fresh[name].to(p.device, p.dtype), alpha=1.0 - share)


def build_model(tc: TrainConfig, sizes: Mapping[str, Any], init: str | Path | None, ds_stats, joint_stats=None):
    """The model to train: fresh (`init` None) or from a pretrained checkpoint, with the contact channel
    added for fine-tuning. Returns (model, normalisation (mean, scale)). A joint-space model takes its
    action width and per-joint statistics from `joint_stats` (mean (A,), scale (A,)) when fresh, and
    keeps its checkpoint's when fine-tuned (a keypoint checkpoint cannot seed it: other action space)."""
    from dppipe.policy.model import PointPolicy, PolicyConfig

    if init is not None:
        model = load_policy(init)
        if model.cfg.arch != tc.arch:
            raise ConfigError(f"{init}: the init checkpoint is arch '{model.cfg.arch}', this run is '{tc.arch}'")
        clash = {k: (v, getattr(model.cfg, k)) for k, v in sizes.items() if getattr(model.cfg, k) != v}
        if clash:
            raise ConfigError(f"{init}: sizes differ from the init checkpoint's (given, checkpoint): {clash}")
        if tc.init_mix < 1.0:
            mix_with_fresh(model, tc.init_mix, tc.seed)
        if tc.use_contact and not model.cfg.use_contact:
            model.add_contact_channel()
        elif model.cfg.use_contact and not tc.use_contact:
            raise ConfigError(f"{init}: the init checkpoint has a contact channel; this run has none")
        model.train()
        return model, (model.norm_mean.numpy().copy(), model.norm_scale.numpy().copy())
    try:
        extra = {} if joint_stats is None else {"action_dim": int(np.asarray(joint_stats[0]).size)}
        cfg = PolicyConfig(arch=tc.arch, use_contact=tc.use_contact, **extra, **dict(sizes))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"model sizes {dict(sizes)}: {exc}") from exc
    model = PointPolicy(cfg)
    model.set_normalisation(*ds_stats)
    if cfg.joint_space:
        if joint_stats is None:
            raise ConfigError("arch 'joint-space' needs joint statistics (a dataset tokenized with the 'joints' slot)")
        model.set_action_normalisation(*joint_stats)
    return model, ds_stats


def _deterministic(fn):
    """Run `fn` with torch's deterministic algorithms (ops with a deterministic variant use it; a warning
    names any that has none), so the same seed gives the same weights; the process's setting is restored."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import torch

        before = torch.are_deterministic_algorithms_enabled()
        torch.use_deterministic_algorithms(True, warn_only=True)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.use_deterministic_algorithms(before)

    return wrapper


@_deterministic
def train(
    arrays: Mapping[str, np.ndarray],
    out_dir: str | Path,
    *,
    stage: str = "pretrain",
    arch: str = "dpp",
    init: str | Path | None = None,
    sizes: Mapping[str, Any] | None = None,
    progress: Callable[[float, str], None] | None = None,
    stop_after: int | None = None,
    language: str = "minilm",
    joint_names: list[str] | None = None,
    **train_kw,
) -> TrainResult:
    """Train a policy on a tokenized dataset (`arrays`, see dppipe.policy.tokenize) into `out_dir`.

    stage "pretrain" trains without contacts; "finetune" adds the contact channel (arch dpp / no-ar).
    `init` is a pretrained checkpoint (file or folder) to start from, None for from scratch. `sizes` are
    PolicyConfig fields (n_layer, n_head, n_embd, n_obs, horizon, ...). Other keywords are TrainConfig
    fields. A run resumes from `out_dir/state.pt` when one is there. `stop_after` ends the run after that
    many steps without the final save (what a kill leaves behind; for tests). `language` names the
    embedding backend of the dataset's texts; it is stored with the weights so inference embeds alike.
    arch "joint-space" trains on the dataset's `joints` (IK-retargeted, see dppipe.policy.tokenize), from
    scratch or from a joint-space checkpoint; `joint_names` (their order) is stored with the weights.
    """
    import torch
    import torch.distributed as dist

    from dppipe.policy.dataset import PolicyDataset

    tc = TrainConfig(stage=stage, arch=arch, **train_kw)
    sizes = dict(sizes or {})
    out = Path(out_dir)
    rank, world, local_rank = _dist_env()
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)

    torch.manual_seed(tc.seed)
    stats = (np.asarray(arrays["norm_mean"], np.float32), np.asarray(arrays["norm_scale"], np.float32))
    joint_stats = None
    if tc.arch == "joint-space":
        lack = [k for k in ("joints", "joints_valid", "joint_mean", "joint_scale") if k not in arrays]
        if lack:
            raise StageError(f"arch 'joint-space' trains on IK-retargeted joints; the tokenized dataset lacks {lack} "
                             "(tokenize with the 'joints' slot fed by ik_retarget)")
        joint_stats = (np.asarray(arrays["joint_mean"], np.float32), np.asarray(arrays["joint_scale"], np.float32))
    if init is None and tc.init_mix < 1.0:
        raise ConfigError(f"init_mix {tc.init_mix} mixes a checkpoint with a fresh initialisation; this run has no "
                          "init checkpoint (leave init_mix at 1)")
    model, (mean, scale) = build_model(tc, sizes, init, stats, joint_stats)
    model.to(device)
    cfg = model.cfg
    if tc.hand_token == "robot" and "robot_keypoints" not in arrays:
        arrays = dict(arrays, robot_keypoints=robot_keypoints(arrays, tc.robot))
    ds_kw = dict(n_obs=cfg.n_obs, horizon=cfg.horizon, mean=mean, scale=scale, idle_m=tc.idle_m, stride=tc.frame_stride,
                 object_memory=tc.object_memory,
                 hand_token=tc.hand_token)
    if cfg.joint_space:
        ds_kw.update(action="joints", joint_mean=model.act_mean.cpu().numpy(), joint_scale=model.act_scale.cpu().numpy())
    train_ds = PolicyDataset(arrays, split="train", **ds_kw)
    val_ds = PolicyDataset(arrays, split="val", **ds_kw)
    if len(train_ds) == 0:
        raise StageError("the tokenized dataset has no training sample (no valid hand frame outside the val split)")
    if cfg.use_contact:
        if not train_ds.has_contacts:
            raise StageError("fine-tuning with the contact channel needs contact labels; the dataset has none "
                             "(add contact_annotate artifacts, or train with contact=false)")
        pw = tc.contact_pos_weight if tc.contact_pos_weight is not None else train_ds.contact_pos_weight()
        model.contact_pos_weight.copy_(torch.as_tensor(np.asarray(pw, np.float32)))
    precision = pick_precision(tc.precision, device)

    decay = [p for p in model.parameters() if p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.dim() < 2]
    # fused AdamW (one kernel over all parameters; CPU and CUDA): at the demo's size the per-tensor
    # optimizer step was ~8% of a CPU training step
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": tc.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=tc.lr, fused=device.type in ("cpu", "cuda"),
    )
    sched = torch.optim.lr_scheduler.LinearLR(
        opt, start_factor=tc.warmup_start, end_factor=1.0, total_iters=max(tc.warmup_steps, 1)
    )

    history: dict[str, list] = {"step": [], "loss": [], "l1": [], "bce": []}
    step = 0
    params = list(model.parameters())
    raw = [p.detach() for p in params]  # views of the parameters' storage, for the average's update
    # the weights' moving average (tc.ema), one tensor per parameter; None: off
    ema = [p.clone() for p in raw] if tc.ema > 0 else None
    if tc.patience and not len(val_ds):
        raise ConfigError("patience (early stopping) needs held-out episodes (a dataset tokenized with val_fraction > 0)")
    # early stopping: the best held-out loss so far, its step, its weights, and evaluations since
    best: dict[str, Any] = {"val": math.inf, "step": 0, "model": None, "since": 0}
    state_path = out / STATE
    if state_path.is_file():
        st = _load_state(state_path)
        if st["train"] != _jsonable(dataclasses.asdict(tc)) or st["model_cfg"] != cfg.to_dict():
            raise StageError(f"{state_path}: was written by a run with other settings; delete it to restart")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optim"])
        sched.load_state_dict(st["sched"])
        step = int(st["step"])
        history = {k: list(v) for k, v in st["history"].items()}
        if ema is not None:
            ema = [t.to(device) for t in st["ema"]]
        if "best" in st:
            best = dict(st["best"])

    ddp_model = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ddp_model = DDP(model, device_ids=[local_rank] if device.type == "cuda" else None)

    writer = None
    if rank == 0:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"), purge_step=step if step else None)

    def save_state():
        if rank == 0:
            _save_state(state_path, {
                "model": model.state_dict(), "optim": opt.state_dict(), "sched": sched.state_dict(),
                "step": step, "history": history, "train": _jsonable(dataclasses.asdict(tc)),
                "model_cfg": cfg.to_dict(), **({"best": best} if tc.patience else {}),
                **({"ema": ema} if ema is not None else {}),
            })

    @contextlib.contextmanager
    def averaged():
        """The model with the moving average's weights inside the block, its raw weights again after."""
        if ema is None:
            yield
            return
        kept = [p.clone() for p in raw]
        with torch.no_grad():
            torch._foreach_copy_(params, ema)
        try:
            yield
        finally:
            with torch.no_grad():
                torch._foreach_copy_(params, kept)

    ac_dtype = torch.bfloat16 if precision == "bf16" else None
    model.train()
    t0, n_seen, t_start_step = None, 0, step
    while step < tc.steps:
        rng = np.random.default_rng([tc.seed, step])
        idx = rng.integers(0, len(train_ds), tc.batch_size)[rank::world]  # each rank its share of one global batch
        torch.manual_seed(tc.seed * 1_000_003 + step)
        batch, tgt = train_ds.batch(idx, device)
        if tc.hand_noise > 0:
            add_hand_noise(batch, tgt, tc.hand_noise, np.random.default_rng([tc.seed, step, 1]),
                           share=(rank, world, tc.batch_size) if world > 1 else None)
        if world > 1:  # each rank divides by the global batch's mask counts (see PointPolicy.loss)
            counts = torch.stack([tgt["fut_mask"].sum(), (tgt["contact_mask"] & tgt["fut_mask"]).sum()
                                  if "contact_mask" in tgt else tgt["fut_mask"].sum()]).to(torch.float64)
            dist.all_reduce(counts)
            tgt["loss_denominators"] = (counts / world).clamp_min(1.0 / world).to(torch.float32)
        with torch.autocast(device.type, dtype=ac_dtype or torch.float32, enabled=ac_dtype is not None):
            _, losses = ddp_model(batch, tgt)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
        sched.step()
        step += 1
        if ema is not None:
            with torch.no_grad():
                torch._foreach_lerp_(ema, raw, 1.0 - min(tc.ema, (1 + step) / (10 + step)))
        if step == t_start_step + 2:  # time from the third step: the first ones warm up
            t0, n_seen = time.perf_counter(), 0
        elif t0 is not None:
            n_seen += len(idx) * world
        if step % tc.log_every == 0 or step == tc.steps:
            vals = {k: float(v.detach()) for k, v in losses.items()}
            if world > 1:  # the global batch's loss, the ranks' mean (equal shares)
                names = sorted(vals)
                both = torch.tensor([vals[k] for k in names], dtype=torch.float64, device=device)
                dist.all_reduce(both)
                vals = {k: float(v) / world for k, v in zip(names, both)}
            history["step"].append(step)
            history["loss"].append(vals["total"])
            history["l1"].append(vals["l1"])
            history["bce"].append(vals.get("bce", float("nan")))
            if writer is not None:
                for k, v in vals.items():
                    writer.add_scalar(f"train/{k}", v, step)
                writer.add_scalar("train/lr", sched.get_last_lr()[0], step)
            if progress is not None and rank == 0:
                progress(step / max(tc.steps, 1), f"step {step} loss {vals['total']:.4f}")
        stop = False
        if tc.eval_every and step % tc.eval_every == 0 and rank == 0 and len(val_ds):
            with averaged():
                ev = evaluate(model, val_ds, n_samples=tc.val_samples, device=device)
                snapshot = ({k: v.detach().clone() for k, v in model.state_dict().items()}
                            if tc.patience and ev["val_l1_tf"] < best["val"] else None)
            for k, v in ev.items():
                writer.add_scalar(f"val/{k}", v, step)
            history.setdefault("val_step", []).append(step)
            history.setdefault("val_l1_tf", []).append(ev["val_l1_tf"])
            if tc.patience:
                if snapshot is not None:
                    best.update(val=ev["val_l1_tf"], step=step, since=0, model=snapshot)
                else:
                    best["since"] += 1
                stop = best["since"] >= tc.patience
        if world > 1 and tc.patience and tc.eval_every and step % tc.eval_every == 0 and len(val_ds):
            flag = torch.tensor([int(stop)], device=device)  # rank 0 evaluated: every rank stops with it
            dist.broadcast(flag, 0)
            stop = bool(flag.item())
        if step % tc.checkpoint_every == 0 or stop:
            save_state()
        if stop:
            break
        if stop_after is not None and step >= stop_after:
            if writer is not None:
                writer.close()
            return TrainResult(out, out / WEIGHTS, {}, {"stopped_at": step})
    save_state()
    if ema is not None:  # the policy is the average
        with torch.no_grad():
            torch._foreach_copy_(params, ema)
    if tc.patience and tc.restore_best and best["model"] is not None:  # the weights of the best held-out loss
        model.load_state_dict(best["model"])

    metrics: dict[str, Any] = {"steps": step, "precision": precision, "n_params": model.n_params(),
                               "world_size": world, "device": device.type,
                               "train_samples": len(train_ds), "val_samples": len(val_ds)}
    if tc.patience:
        metrics["best_step"], metrics["best_val_l1_tf"] = int(best["step"]), float(best["val"])
        metrics["stopped_early"] = step < tc.steps
    if history["loss"]:
        metrics["final_loss"] = history["loss"][-1]
        metrics["final_l1"] = history["l1"][-1]
    if t0 is not None and n_seen:
        metrics["train_samples_per_s"] = n_seen / (time.perf_counter() - t0)
    if cfg.use_contact:
        metrics["contact_pos_weight"] = [float(x) for x in model.contact_pos_weight]
    doc: dict = {}
    if rank == 0:
        ev = evaluate(model, val_ds, n_samples=tc.val_samples, device=device) if len(val_ds) else {}
        metrics.update(ev)
        for k, v in ev.items():
            writer.add_scalar(f"val/{k}", v, step)
        writer.close()
        _plot(history, out / "loss.png")
        doc = {"model": cfg.to_dict(), "train": _jsonable(dataclasses.asdict(tc)),
               "init": None if init is None else _weights_identity(init),
               "normalisation": _norm_doc(model, mean, scale),
               # timing stays out of the file (same weights, same bytes); it is in the returned metrics
               "metrics": {k: v for k, v in metrics.items() if k != "train_samples_per_s"}}
        doc["language"] = language
        doc["start_hand"] = first_hand(arrays, joints=cfg.joint_space)
        if cfg.joint_space:
            doc["joint_names"] = None if joint_names is None else list(joint_names)
        save_policy(model, out / WEIGHTS, {"train": doc["train"], "normalisation": doc["normalisation"],
                                           "language": language, "joint_names": doc.get("joint_names"),
                                           "start_hand": doc["start_hand"]})
        (out / CONFIG).write_text(json.dumps(doc, indent=2, sort_keys=True, default=str))
    if world > 1:
        dist.barrier()
    return TrainResult(out, out / WEIGHTS, doc, metrics, history)


# --- data-parallel processes on this machine --------------------------------------------------------


def train_parallel(arrays: Mapping[str, np.ndarray], out_dir: str | Path, *, processes: int = 1,
                   progress: Callable[[float, str], None] | None = None, threads: int = 1, **kw) -> TrainResult:
    """`train` in `processes` data-parallel processes (DDP: gloo on a CPU, one process per core; NCCL with
    one GPU each), each taking its share (samples rank::processes) of every global batch, as torchrun runs
    it; gradients are averaged, so a step is the one-process step on the same global batch up to float
    summation order. `threads` is each process's torch threads. Rank 0 writes the run folder; `progress`
    hears from it. processes 1 is `train` itself. The ranks are spawned: a script that calls this must do
    so under `if __name__ == "__main__":`, as for any spawned process."""
    if processes < 1:
        raise ConfigError(f"train_parallel: processes must be >= 1, got {processes}")
    if processes == 1:
        return train(arrays, out_dir, progress=progress, **kw)
    import shutil
    import socket
    import tempfile

    import torch
    import torch.multiprocessing as mp

    if torch.cuda.is_available() and processes > torch.cuda.device_count():
        raise ConfigError(f"train_parallel: {processes} processes, but this machine has "
                          f"{torch.cuda.device_count()} GPUs (one process per GPU)")
    with socket.socket() as sock:  # a free port for the process group's rendezvous
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    # the ranks read the dataset from a file: the arrays are not pickled down each spawn pipe (twice the
    # memory; and a child that dies before reading its pipe, as in a script without a main guard, left
    # the parent blocked writing to it)
    tmp = Path(tempfile.mkdtemp(prefix="dppipe-ddp-"))
    try:
        data = tmp / "dataset.npz"
        np.savez(data, **{k: np.asarray(v) for k, v in arrays.items()})
        queue = mp.get_context("spawn").SimpleQueue()
        run = mp.start_processes(_parallel_rank, args=(processes, port, str(data), str(out_dir), kw, threads, queue),
                                 nprocs=processes, join=False, start_method="spawn")
        config, metrics, history = _await_ranks(run, queue, progress)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out = Path(out_dir)
    return TrainResult(out, out / WEIGHTS, config, metrics, history)


def _await_ranks(run, queue, progress) -> tuple:
    """Wait for the spawned ranks, passing rank 0's progress on; its (config, metrics, history)."""
    import torch.multiprocessing as mp

    done = None

    def drain():
        nonlocal done
        while not queue.empty():
            msg = queue.get()
            if msg[0] == "progress" and progress is not None:
                progress(msg[1], msg[2])
            elif msg[0] == "done":
                done = msg[1:]

    try:
        while not run.join(timeout=0.25):
            drain()
    except mp.ProcessExitedException as exc:  # died before train() could raise (at import, or killed)
        raise StageError(f"train_parallel: {exc} (a script that calls it needs `if __name__ == \"__main__\":`; "
                         "the rank's stderr says more)") from exc
    drain()
    if done is None:
        raise StageError("train_parallel: the processes ended without rank 0's result")
    return done


def _parallel_rank(rank: int, world: int, port: int, data: str, out_dir: str, kw: dict, threads: int, queue) -> None:
    import torch
    import torch.distributed as dist

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(threads)
    prog = (lambda f, msg: queue.put(("progress", f, msg))) if rank == 0 else None
    try:
        res = train(load_arrays(data), out_dir, progress=prog, **kw)
        if rank == 0:
            queue.put(("done", res.config, res.metrics, res.history))
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def robot_keypoints(arrays: Mapping[str, np.ndarray], robot: str) -> np.ndarray:
    """(N, 6, 3): the robot's view of the dataset's hands (`dppipe.robot.ik.robot_view`, with deploy's online
    IK settings), the keypoints in the simulated world's camera frame (the frame deploy works in)."""
    from dppipe.robot.ik import robot_view
    from dppipe.robot.kinematics import RobotKinematics
    from dppipe.robot.manifest import resolve_robot_path
    from dppipe.sim.deploy import DeployConfig
    from dppipe.sim.world import Camera

    kin = RobotKinematics.load(resolve_robot_path(robot))
    d = DeployConfig()
    cfg = d.ik_config()
    return robot_view(np.asarray(arrays["keypoints"]), kin, kin.T_base_from_camera(Camera().T_mj_from_cam()),
                      np.asarray(arrays["episode_ends"]), solver="mujoco", config=cfg).astype(np.float32)


def first_hand(arrays: Mapping[str, np.ndarray], joints: bool = False) -> list | None:
    """The mean first hand of the training episodes (each one's first frame with a hand): six keypoints
    [[x, y, z] x 6] in the world frame, or the joint angles for `joints`; None without one. Deploy can
    start the robot there (`DeployConfig.start: demonstrations`), where the policy's first hand token is in
    its training distribution."""
    ends = np.asarray(arrays["episode_ends"], np.int64)
    is_val = np.asarray(arrays["is_val"], bool)
    valid = np.asarray(arrays["hand_valid"], bool)
    key = "joints" if joints else "keypoints"
    if key not in arrays:
        return None
    x = np.asarray(arrays[key], np.float64)
    if joints and "joints_valid" in arrays:
        valid = valid & np.asarray(arrays["joints_valid"], bool)
    firsts = []
    for e, (b, end) in enumerate(zip(np.r_[0, ends[:-1]], ends)):
        ok = np.flatnonzero(valid[b:end])
        if ok.size and not is_val[e]:
            firsts.append(x[b + int(ok[0])])
    if not firsts:
        return None
    return np.mean(firsts, axis=0).round(6).tolist()


def _norm_doc(model, mean, scale) -> dict:
    doc = {"mean": [float(x) for x in np.ravel(mean)], "scale": float(np.ravel(scale)[0])}
    if model.cfg.joint_space:
        doc["joint_mean"] = [float(x) for x in model.act_mean.cpu()]
        doc["joint_scale"] = [float(x) for x in model.act_scale.cpu()]
    return doc


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d, default=list))


def _plot(history: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if history["step"]:
        ax.plot(history["step"], history["l1"], label="L1 (normalised)")
        bce = np.asarray(history["bce"], float)
        if np.isfinite(bce).any():
            ax.plot(history["step"], bce, label="contact BCE")
        ax.set_yscale("log")
        ax.legend(loc="upper right")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# --- entry point for torchrun ------------------------------------------------------------------------


def load_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """A tokenized dataset from an .npz file or a tokenize artifact's zarr folder."""
    path = Path(path)
    if path.suffix == ".npz" and path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    if (path / "zarr.json").is_file():
        import zarr

        g = zarr.open_group(str(path), mode="r", zarr_format=3)
        return {k: np.asarray(g[k][...]) for k in g.array_keys()}
    raise ConfigError(f"{path}: not a tokenized dataset (an .npz file or a tokenize artifact folder)")


def main(argv: list[str] | None = None) -> None:
    """`torchrun --nproc_per_node N -m dppipe.policy.train --data D --out DIR [--stage ...]`: data-parallel
    training (DDP; gloo on CPUs, NCCL on GPUs), each rank taking its share of every global batch."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m dppipe.policy.train", description=main.__doc__)
    ap.add_argument("--data", required=True, help="tokenized dataset: .npz or a tokenize artifact folder")
    ap.add_argument("--out", required=True, help="run folder (resumes from its state.pt)")
    ap.add_argument("--stage", default="pretrain", choices=STAGES)
    ap.add_argument("--arch", default="dpp")
    ap.add_argument("--init", default=None, help="a pretrained policy.safetensors (or its folder)")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", action="append", default=[], metavar="NAME=INT", help="a PolicyConfig size, e.g. n_embd=256")
    ap.add_argument("--frame", default=None, help="PolicyConfig frame: world (default), target or target+world")
    ap.add_argument("--hand-noise", type=float, default=0.0, help="std of the noise on the hand input tokens")
    ap.add_argument("--ema", type=float, default=0.0, help="decay of the weights' moving average, which is saved (0: off)")
    ap.add_argument("--log-every", type=int, default=None, help="steps between logged losses")
    args = ap.parse_args(argv)
    sizes = {}
    for item in args.size:
        name, _, value = item.partition("=")
        sizes[name] = float(value) if name == "dropout" else int(value)
    if args.frame:
        sizes["frame"] = args.frame
    extra = {} if args.log_every is None else {"log_every": args.log_every}
    res = train(load_arrays(args.data), args.out, stage=args.stage, arch=args.arch, init=args.init, sizes=sizes,
                steps=args.steps, batch_size=args.batch_size, seed=args.seed, hand_noise=args.hand_noise, ema=args.ema,
                **extra)
    if _dist_env()[0] == 0:
        print(json.dumps(res.metrics, sort_keys=True))


if __name__ == "__main__":
    main()
