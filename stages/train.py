"""Train: pretraining without contacts, then fine-tuning with the contact channel.

Paper, "Policy" and "Training": an autoregressive transformer over [language, 4 x (semantic, geometry),
extrinsics, hand_t ... hand_{t+H-1}] predicts hand_{t+1 ... t+H}, H = 16, with an L1 loss on the six
keypoints; teacher forcing in training, its own predictions fed back at inference (KV cache).
Pretraining runs on a large corpus without contacts (VITRA-1M or the synthesizer's diverse corpus).
Fine-tuning on task demonstrations adds the contact projector (two-layer MLP, last layer zero, added to
the hand embedding: step 0 predicts exactly what the pretrained model does) and the contact head
(5 logits, BCE with a positive-class weight, its gradient stopped at the backbone).
AdamW lr 1e-4, weight decay 1e-4, LinearLR warm-up from 0.01 over 1k steps, gradient clip 1.0, bf16
autocast on CUDA, fp32 on a CPU (recorded in the metrics as `precision`).

Baselines and ablations under the same params: `arch: point-policy` (bidirectional, whole chunk from one
readout token, no contact channel, from scratch), `arch: no-ar` (non-causal, parallel MLP head over H
query tokens, keeps contacts and pretraining), `arch: joint-space` (the paper's VITRA-style baseline:
dpp's transformer on the robot's joint angles, from a dataset tokenized with IK-retargeted `joints`; no
contact channel; from scratch, or from a joint-space pretraining, never a keypoint one), no `init` input (`--from none`: no pretraining), and
`contact: false` (fine-tuning without the contact channel).

The artifact holds `policy.safetensors` (weights; the model config in its metadata), `policy.json`
(model config, training settings, normalisation, metrics), `loss.png` and the TensorBoard events; its
attrs carry the model config and normalisation, so deploy rebuilds the model from the artifact alone.
A killed run resumes from its last state (`<store>/.resume/train/<key>/`) with identical results.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from dppipe.errors import StageError
from dppipe.manifest import Frozen
from dppipe.stage import ArraySpec, Context, Outputs, Slot, Stage, register

SIZE_FIELDS = ("n_layer", "n_head", "n_embd", "pointnet_width", "horizon", "n_obs", "dropout", "frame")


class Params(Frozen):
    stage: Literal["pretrain", "finetune"] = Field("pretrain", description="pretrain: no contacts; finetune: adds the contact channel.")
    arch: Literal["dpp", "no-ar", "point-policy", "joint-space"] = Field(
        "dpp", description="dpp: the autoregressive policy; no-ar: non-causal parallel head; point-policy: the baseline; "
        "joint-space: dpp on IK-retargeted robot joints (needs a dataset tokenized with the joints slot)."
    )
    contact: bool = Field(
        True, description="finetune: add the contact channel (false: the without-contact ablation; point-policy has none)."
    )

    # --- model size (None: the init checkpoint's, else the default) ---
    n_layer: int | None = Field(None, ge=1, description="Transformer blocks (default 4).")
    n_head: int | None = Field(None, ge=1, description="Attention heads (default 4).")
    n_embd: int | None = Field(None, ge=8, description="Model width d (default 128).")
    pointnet_width: int | None = Field(None, ge=8, description="PointNet hidden width (default 128).")
    horizon: int | None = Field(None, ge=1, description="H, future steps per chunk (default 16, paper).")
    n_obs: int | None = Field(None, ge=1, description="Observed hand steps incl. the current one (default 1, paper).")
    dropout: float | None = Field(None, ge=0.0, lt=1.0, description="Dropout (default 0).")
    frame: Literal["world", "target", "target+world"] | None = Field(
        None, description="Coordinates the policy works in (default world, the paper's): target = relative to where "
        "the target stood at the episode's start, so a scene moved on the table gives the same motion moved; "
        "target+world = that, and each hand token also embeds its world position (see dppipe.policy.model). "
        "Not for joint-space."
    )

    # --- optimisation (paper: AdamW 1e-4 / 1e-4, warm-up 1k from 0.01, clip 1.0) ---
    steps: int = Field(2000, ge=0, description="Optimizer steps (paper: 100k pretraining, 400k fine-tuning).")
    batch_size: int = Field(64, ge=1, description="Global batch (paper: 256 pretraining, 128 fine-tuning).")
    seed: int = Field(0, description="Seed of the initialisation, the batches and dropout.")
    lr: float = Field(1e-4, gt=0, description="AdamW learning rate (paper).")
    weight_decay: float = Field(1e-4, ge=0, description="AdamW weight decay on matrices (paper).")
    warmup_steps: int = Field(1000, ge=0, description="LinearLR warm-up length (paper).")
    grad_clip: float = Field(1.0, gt=0, description="Gradient-norm clip (paper).")
    precision: Literal["auto", "bf16", "fp32"] = Field("auto", description="auto: bf16 autocast on CUDA with bf16, else fp32.")
    contact_pos_weight: tuple[float, float, float, float, float] | None = Field(
        None, description="BCE positive-class weight per finger; default negatives/positives in the labels."
    )

    # --- robustness of the rollout (not in the paper; 0 turns each off) ---
    hand_noise: float = Field(
        0.0, ge=0, description="Std of Gaussian noise on the hand input tokens (observed and teacher-forced), in "
        "normalisation units (about 9 cm on pick and place); targets stay clean, so the model learns to return "
        "to the demonstrated motion from a perturbed hand instead of compounding its own errors."
    )
    idle_m: float = Field(
        0.0, ge=0, description="Metres per frame under which the hand rests: frames inside a pause, except its "
        "last, start no sample (a policy seeing one hand frame cannot know how long it has rested, and learns to "
        "stay where a demonstration paused)."
    )

    ema: float = Field(
        0.0, ge=0, lt=1, description="Decay per step of a moving average of the weights (warm-up: min(ema, (1 + step) / "
        "(10 + step))): held-out evaluations, early stopping and the saved policy use the average, training the raw "
        "weights (0: off, the paper's recipe; not in the paper otherwise)."
    )

    object_memory: bool = Field(
        False, description="An object hidden in a frame (a hand around it) is observed at its last seen points, as "
        "deploy then shows it too, instead of as an empty slot (not in the paper; docs/closed_loop.md)."
    )

    hand_token: Literal["human", "robot"] = Field(
        "human", description="The observed hand token in training: human, the demonstrated keypoints (paper); robot, "
        "the robot's view of them (forward kinematics of their IK on `robot`), which is what deploy observes. "
        "Targets stay the human keypoints (not in the paper; see docs/closed_loop.md)."
    )
    robot: str = Field("manifests/robots/openarm_inspire.yaml", description="Robot manifest of hand_token robot.")

    init_mix: float = Field(
        1.0, ge=0, le=1, description="Fine-tuning from `init`: the checkpoint's share of the starting weights, the rest a "
        "fresh initialisation's (1: the checkpoint as it is, the paper; not in the paper otherwise)."
    )

    # --- how long ---
    eval_every: int = Field(0, ge=0, description="Steps between held-out evaluations (0: only at the end).")
    patience: int = Field(
        0, ge=0, description="Early stopping: evaluations without a new best held-out loss (teacher-forced L1) before "
        "the run stops and keeps its best weights; needs eval_every and held-out episodes (0: all steps run)."
    )

    restore_best: bool = Field(
        True, description="Early stopping: keep the weights of the best held-out loss (true) or the last ones "
        "(false; an offline loss can rank closed-loop behaviour badly, see docs/closed_loop.md)."
    )

    # --- where it runs ---
    processes: int = Field(
        1, ge=1, description="Data-parallel training processes (DDP: gloo, one per CPU core; NCCL, one per GPU), each "
        "taking its share of every global batch; the same steps as one process up to float summation order. Worth "
        "it when this training has the cores to itself."
    )

    # --- bookkeeping ---
    checkpoint_every: int = Field(500, ge=1, description="Steps between resumable states.")
    val_samples: int = Field(512, ge=1, description="Held-out samples for the final val metrics.")

    def sizes(self) -> dict:
        return {k: getattr(self, k) for k in SIZE_FIELDS if getattr(self, k) is not None}


@register
class Train(Stage):
    name = "train"
    version = "2"  # 2: fused AdamW and the PointNet over valid object slots only (same model, other bytes)
    Params = Params
    mode = "set"
    doc = "tokenized dataset (+ a pretrained checkpoint) -> a policy checkpoint"
    slots = {
        "dataset": Slot(default="tokenize", doc="the tokenized training set"),
        "init": Slot(default="pretrain", optional=True, doc="a pretraining checkpoint to fine-tune from"),
    }

    def outputs(self, p: Params) -> dict[str, ArraySpec]:
        return {"history": ArraySpec("float32", ("S", 3), doc="step, L1, contact BCE (NaN without contacts) per log")}

    def run(self, ctx: Context) -> Outputs:
        from dppipe.policy.dataset import JOINT_ARRAYS, REQUIRED
        from dppipe.policy.train import CONFIG, WEIGHTS, train_parallel

        p: Params = ctx.params
        ds = ctx.inputs["dataset"]
        arrays = {k: ds.array(k) for k in (*REQUIRED, "norm_mean", "norm_scale")}
        if p.arch == "joint-space":
            lack = [k for k in JOINT_ARRAYS if not ds.has(k)]
            if lack:
                raise StageError(f"arch 'joint-space': the dataset {ds.key} lacks {lack}; tokenize it with the "
                                 "'joints' slot (ik_retarget artifacts of every episode)")
            arrays.update({k: ds.array(k) for k in JOINT_ARRAYS})
        init_art = ctx.inputs.get("init")
        if init_art is not None and init_art.stage != "train":
            raise StageError(f"slot 'init' must be a train artifact, got a '{init_art.stage}' artifact")
        init = None if init_art is None else init_art.file_path(WEIGHTS)
        work = _resume_dir(ds, ctx)
        kw = p.model_dump(exclude={"stage", "arch", "processes", *SIZE_FIELDS})
        language = ds.attrs.get("language", "minilm")
        import torch

        threads = torch.get_num_threads()
        per_process = int(os.environ.get("DPPIPE_TRAIN_THREADS", "1"))
        if not torch.cuda.is_available():  # small batches on a shared CPU: threads only wait on each other
            torch.set_num_threads(per_process)
        try:
            res = train_parallel(arrays, work, processes=p.processes, threads=per_process, stage=p.stage, arch=p.arch,
                                 init=init, sizes=p.sizes(), progress=ctx.progress,
                                 log_every=max(1, min(50, p.steps // 100)), language=language,
                                 joint_names=ds.attrs.get("joint_names"), **kw)
        finally:
            torch.set_num_threads(threads)
        # move the results out of the resume folder (into the run's scratch) and drop it
        keep = Path(ctx.scratch or tempfile.mkdtemp(prefix="dppipe-train-"))
        files = {}
        for name in (WEIGHTS, CONFIG, "loss.png"):
            shutil.copyfile(work / name, keep / name)
            files[name] = str(keep / name)
        for i, ev in enumerate(sorted((work / "tb").glob("events.out.tfevents.*"))):
            shutil.copyfile(ev, keep / f"tensorboard-{i}.tfevents")
            files[f"tensorboard-{i}.tfevents"] = str(keep / f"tensorboard-{i}.tfevents")
        shutil.rmtree(work, ignore_errors=True)
        doc = res.config
        h = res.history
        history = np.stack([np.asarray(h["step"], np.float32), np.asarray(h["l1"], np.float32),
                            np.asarray(h["bce"], np.float32)], axis=1).reshape(-1, 3)
        attrs = {"model": doc["model"], "normalisation": doc["normalisation"], "train": doc["train"],
                 "init": None if init_art is None else init_art.key, "weights": WEIGHTS, "language": language}
        if p.arch == "joint-space":
            attrs["joint_names"], attrs["robot"] = ds.attrs.get("joint_names"), ds.attrs.get("robot")
        return Outputs(arrays={"history": history}, attrs=attrs, files=files, metrics=res.metrics)


def _resume_dir(ds, ctx: Context) -> Path:
    """A folder that survives a kill, keyed by this run's key: `<store>/.resume/train/<key>` on a local
    store, else under the system temp folder."""
    store = getattr(ds, "store", None)
    if store is not None and getattr(store, "local", False):
        d = Path(store.root) / ".resume" / "train" / ctx.key
    else:
        d = Path(tempfile.gettempdir()) / "dppipe-resume" / "train" / ctx.key
    d.mkdir(parents=True, exist_ok=True)
    return d
