"""Running a trained policy on raw observations (metres, world frame), for deploy and evaluation.

    runner = PolicyRunner.load("path/to/policy.safetensors")
    chunk = runner.predict(instruction="pick the ball", obj_names=["ball", "bowl"], obj_points=pts,
                           hand=hand_hist, contacts=contact_hist, T_world_from_cam=np.eye(4))
    chunk.keypoints   # (H, 6, 3) metres, world frame
    chunk.contact_prob  # (H, 5) sigmoid of the contact logits, or None without a contact channel

A policy with frame "target" or "target+world" also takes `origin` (3,) metres, where the target
stood at the trial's start: `scene_origin` (dppipe.policy.dataset) of the first observation, as
training computes it.

A joint-space policy takes `hand` as the robot's last n joint states (n, A) radians and returns
`chunk.joints` (H, A) radians (`chunk.keypoints` is None); `runner.joint_names` is their order.

The observation is normalised exactly as in training (the checkpoint's statistics) and embedded with the
language backend the checkpoint was trained with (recorded in its metadata; MiniLM by default).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from dppipe.errors import ConfigError


@dataclasses.dataclass
class Chunk:
    keypoints: np.ndarray | None  # (H, 6, 3) metres; None for a joint-space policy
    contact_prob: np.ndarray | None  # (H, 5)
    joints: np.ndarray | None = None  # (H, A) radians, joint-space policies only


class PolicyRunner:
    def __init__(self, model, embed: Callable[[Sequence[str]], np.ndarray], joint_names: Sequence[str] | None = None,
                 start_hand: np.ndarray | None = None, frame_stride: int = 1, object_memory: bool = False):
        self.model = model.eval()
        self.embed = embed
        self.cfg = model.cfg
        self.joint_names = None if joint_names is None else list(joint_names)
        # the training episodes' mean first hand ((6, 3) keypoints, or (A,) joints), None if unknown
        self.start_hand = None if start_hand is None else np.asarray(start_hand, np.float64)
        self.frame_stride = int(frame_stride)  # demonstration frames per policy step (history and chunk)
        self.object_memory = bool(object_memory)  # trained on hidden objects at their last seen points

    @property
    def needs_origin(self) -> bool:
        return getattr(self.cfg, "frame", "world") != "world"

    @property
    def joint_space(self) -> bool:
        return self.cfg.joint_space

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", embed=None) -> "PolicyRunner":
        from safetensors import safe_open

        from dppipe.policy import language
        from dppipe.policy.train import WEIGHTS, load_policy

        path = Path(path)
        model = load_policy(path, device)
        file = path / WEIGHTS if path.is_dir() else path
        with safe_open(str(file), framework="pt") as f:
            extra = json.loads((f.metadata() or {}).get("extra", "{}"))
        backend = extra.get("language", "minilm")
        if embed is None:
            embed = {"minilm": language.embed, "hashed": language.hashed_embed}.get(backend)
            if embed is None:
                raise ConfigError(f"{file}: trained with language backend '{backend}', which this version lacks")
        return cls(model, embed, extra.get("joint_names"), extra.get("start_hand"),
                   int((extra.get("train") or {}).get("frame_stride", 1)),
                   bool((extra.get("train") or {}).get("object_memory", False)))

    def batch(self, *, instruction: str, obj_names: Sequence[str], obj_points: np.ndarray | None,
              hand: np.ndarray, contacts: np.ndarray | None = None, T_world_from_cam: np.ndarray | None = None,
              obj_valid: np.ndarray | None = None, origin: np.ndarray | None = None) -> dict:
        """One observation -> a batch of one, as `PolicyDataset.batch` builds it.

        hand (n, 6, 3) or (6, 3): the last n_obs hand keypoints (oldest first; fewer repeat the oldest);
        a joint-space policy: (n, A) or (A,), the last n_obs joint states (radians);
        contacts (n, 5) or (5,): the contact state at those steps (default zeros); obj_points (K, 128, 3)
        with K <= 4 (NaN-free where obj_valid); origin (3,) metres, required unless the policy's frame is "world"."""
        import torch

        cfg = self.cfg
        mean = self.model.norm_mean.cpu().numpy()
        scale = float(self.model.norm_scale.cpu().numpy()[0])
        A = cfg.action_dim
        if cfg.joint_space:
            hand = np.asarray(hand, np.float32)
            if hand.shape[-1] != A:
                raise ConfigError(f"a joint-space policy takes (n, {A}) joint states as the hand, got {hand.shape}")
            hand = hand.reshape(-1, A)
            hand_norm = lambda h: (h - self.model.act_mean.cpu().numpy()) / self.model.act_scale.cpu().numpy()
        else:
            hand = np.asarray(hand, np.float32).reshape(-1, 6, 3)
            hand_norm = lambda h: (h - mean) / scale
        hand = np.concatenate([np.repeat(hand[:1], max(0, cfg.n_obs - len(hand)), 0), hand])[-cfg.n_obs:]
        c = np.zeros((len(hand), 5), np.float32) if contacts is None else np.asarray(contacts, np.float32).reshape(-1, 5)
        c = np.concatenate([np.repeat(c[:1], max(0, cfg.n_obs - len(c)), 0), c])[-cfg.n_obs:]
        K = cfg.max_objects
        names = list(obj_names)
        if len(names) > K:
            raise ConfigError(f"{len(names)} objects given ({names}); the policy has {K} slots")
        pts = np.zeros((K, cfg.n_points, 3), np.float32)
        valid = np.zeros(K, bool)
        if obj_points is not None and names:
            p = np.asarray(obj_points, np.float32)
            if p.shape != (len(names), cfg.n_points, 3):
                raise ConfigError(f"obj_points have shape {p.shape}, expected ({len(names)}, {cfg.n_points}, 3)")
            v = np.ones(len(names), bool) if obj_valid is None else np.asarray(obj_valid, bool).reshape(len(names))
            v &= np.isfinite(p).all(axis=(1, 2))
            pts[: len(names)] = np.where(v[:, None, None], (np.nan_to_num(p) - mean) / scale, 0.0)
            valid[: len(names)] = v
        sem = np.zeros((K, cfg.text_dim), np.float32)
        emb = self.embed([instruction, *names])
        sem[: len(names)] = emb[1:] * valid[: len(names), None]
        X = np.eye(4, dtype=np.float32) if T_world_from_cam is None else np.asarray(T_world_from_cam, np.float32)
        extr = X[:3, :4].copy()
        extr[:, 3] = (extr[:, 3] - mean) / scale
        b = {
            "lang": emb[:1], "obj_sem": sem[None], "obj_pts": pts[None], "obj_valid": valid[None],
            "extr": extr.reshape(1, 12), "hand_obs": hand_norm(hand).reshape(1, cfg.n_obs, A).astype(np.float32),
            "contact_obs": c[None],
        }
        if self.needs_origin:
            if origin is None:
                raise ConfigError(f"this policy works relative to the target's start (frame '{cfg.frame}'): pass "
                                  "origin, dppipe.policy.dataset.scene_origin of the trial's first observation")
            b["origin"] = ((np.asarray(origin, np.float32).reshape(3) - mean) / scale).reshape(1, 3)
        device = self.model.norm_mean.device
        return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in b.items()}

    def predict(self, **obs) -> Chunk:
        import torch

        out = self.model.generate(self.batch(**obs))
        act = self.model.denormalise_hand(out["hand"])[0].cpu().numpy().astype(np.float32)  # (H, 6, 3) | (H, A)
        logits = out["contact_logits"]
        prob = None if logits is None else torch.sigmoid(logits)[0].cpu().numpy()
        if self.cfg.joint_space:
            return Chunk(None, prob, joints=act)
        return Chunk(act, prob)
