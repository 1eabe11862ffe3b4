"""Deploy (--target sim): the trained policy on the simulated robot, with the paper's protocol.

Paper, "Deployment": the world frame is the static camera's (identity extrinsics); the robot hand's six
keypoints come from forward kinematics of its joint state; the policy's predicted keypoints become joint
targets through position-only damped-least-squares IK on the wrist and fingertip sites, and its contact
logits, through a sigmoid and a threshold, switch a per-finger closing offset that is ramped in so that
force builds gradually; control at 20 Hz. Objects are perceived at every policy call from the
simulation's own stereo pair and segmentation through the extraction's depth-lift code (128 points each).
A joint-space policy (`train arch: joint-space`, the VITRA-style baseline) predicts joint angles from
the joint state: its chunk drives the joints directly (clipped to their limits), without IK or force
injection.

Paper, "Evaluation": each object from each of the 4 start cells of a 2x2 grid, 6 trials per cell (24
per object), a fixed container to the right, a 1-minute timeout per pick and place; single-attempt
success rates. Variants from the task registry: `multi-object` (all four cells occupied, one named
target) and `novel` (another object of the category). The table is in the paper's layout (one row per
method, objects then the average as columns) with Wilson 95% intervals; `attrs.table_markdown` is what
`dppipe deploy --target sim` prints. The loop itself is `dppipe.sim.deploy`.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from dppipe.sim.deploy import DeployConfig, Protocol
from dppipe.stage import ArraySpec, Context, Outputs, Slot, Stage, register


class Params(Protocol, DeployConfig):
    """The protocol (task, objects, cells, trials per cell, seed) and the control loop's settings."""

    # --- reporting ---
    videos: int = Field(2, ge=0, description="Rollout videos to store (mp4 of the left view): first trials first.")
    method: str | None = Field(None, description="Row label of the table (default: the policy's arch).")
    language: Literal["auto", "minilm", "hashed"] = Field(
        "auto",
        description="Text embedder of the observation; auto: the one the policy's training set was tokenized with.",
    )

    def protocol(self) -> Protocol:
        return Protocol(**{k: getattr(self, k) for k in Protocol.model_fields})

    def loop(self) -> DeployConfig:
        return DeployConfig(**{k: getattr(self, k) for k in DeployConfig.model_fields})


@register
class Deploy(Stage):
    name = "deploy"
    version = "3"  # 2: per-trial closest approach and lift; 3: stereo perception with the left-right check
    Params = Params
    mode = "set"
    doc = "a policy -> closed-loop trials on the simulated robot, a success table, rollout videos"
    slots = {"policy": Slot(default="finetune", doc="a train artifact (policy.safetensors)")}

    def outputs(self, p: Params) -> dict[str, ArraySpec]:
        n = "N"
        return {
            "success": ArraySpec("bool", (n,), compress=False, doc="per trial, in order (object, cell, trial)"),
            "object_index": ArraySpec("int64", (n,), compress=False, doc="index into attrs.objects"),
            "cell": ArraySpec("int64", (n,), compress=False, doc="start cell 0..3"),
            "trial": ArraySpec("int64", (n,), compress=False, doc="trial number within the cell"),
            "seed": ArraySpec("int64", (n,), compress=False, doc="the env seed of the trial"),
            "steps": ArraySpec("int64", (n,), compress=False, doc="control steps run (20 Hz)"),
            "policy_calls": ArraySpec("int64", (n,), compress=False),
            "ik_residual_mm": ArraySpec("float32", (n,), compress=False,
                                        doc="median worst-site IK residual over the trial's steps; NaN without IK"),
            "tracking_mm": ArraySpec("float32", (n,), compress=False,
                                     doc="median worst-site distance of the robot's keypoints to their targets; NaN without steps"),
            "closest_mm": ArraySpec("float32", (n,), compress=False,
                                    doc="the grasp point's (thumb and index tips' midpoint) closest approach to the target's centre"),
            "lift_mm": ArraySpec("float32", (n,), compress=False, doc="the target's largest rise above where it started"),
        }

    def run(self, ctx: Context) -> Outputs:
        import time

        import torch

        from dppipe.sim.deploy import evaluate, load_runner, results_table

        p: Params = ctx.params
        art = ctx.inputs["policy"]
        policy = load_runner(art, language=p.language)
        method = p.method or policy.cfg.arch
        out_dir = Path(ctx.scratch or tempfile.mkdtemp(prefix="dppipe-deploy-"))
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # batch-1 inference: threads only contend with the renderer
        t0 = time.perf_counter()
        try:
            ev = evaluate(policy, p.protocol(), p.loop(), videos=p.videos, video_dir=out_dir, progress=ctx.progress)
        finally:
            torch.set_num_threads(threads)
        wall = time.perf_counter() - t0
        counts = ev.counts()
        md, table = results_table({method: counts}, ev.objects, task=p.task)
        row = table["rows"][0]
        metrics = {f"success_{o}": row["cells"][o]["rate"] for o in ev.objects}
        metrics["success_avg"] = row["avg"]["rate"]
        metrics["trials"] = int(len(ev.success))
        metrics["wall_s"] = round(wall, 2)
        metrics["s_per_trial"] = round(wall / max(1, len(ev.success)), 2)
        res = ev.ik_residual_mm[np.isfinite(ev.ik_residual_mm)]
        if len(res):
            metrics["ik_residual_median_mm"] = float(np.median(res))
        # where the failures happen: the hand never reached the target, reached it without lifting, or lifted
        # it and did not place it (the reasons say which ended by a drop)
        metrics.update(ev.progress())
        ends = ", ".join(f"{r} {ev.reasons.count(r)}" for r in dict.fromkeys(ev.reasons))
        md += (f"\nHow the trials ended: {ends}. The grasp point came within "
               f"{metrics['closest_mm_median']:.0f} mm of the target's centre (median); the target rose 2 cm or more "
               f"in {round(metrics['lifted_20mm_fraction'] * len(ev.success))} of {len(ev.success)} trials.\n")
        attrs = {
            "table_markdown": md, "table": table, "method": method, "objects": ev.objects, "task": p.task,
            "reasons": ev.reasons, "policy": art.key, "arch": policy.cfg.arch,
            "videos": sorted(ev.videos),
        }
        return Outputs(
            arrays={"success": ev.success, "object_index": ev.object_index, "cell": ev.cell, "trial": ev.trial,
                    "seed": ev.seed, "steps": ev.steps, "policy_calls": ev.policy_calls,
                    "ik_residual_mm": ev.ik_residual_mm, "tracking_mm": ev.tracking_mm,
                    "closest_mm": ev.closest_mm, "lift_mm": ev.lift_mm},
            attrs=attrs, files=dict(ev.videos), metrics=metrics,
        )
