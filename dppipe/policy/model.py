"""The Dexterous Point Policy: a PointNet, an autoregressive transformer over hand keypoints, and the
contact channel; plus the paper's two baselines under the same config.

Read top to bottom, like nanoGPT's model.py:

1. `PolicyConfig`, the whole model in one dataclass (its dict is stored in every checkpoint).
2. `PointNet`, one geometry token per object from its 128 points.
3. `SelfAttention`, `MLP`, `Block`: a pre-LN transformer block with an optional KV cache.
4. `PointPolicy`: tokens, forward (teacher forcing, loss), generate (autoregressive rollout).

Tokens of one sample, in order (K = 4 object slots, n = n_obs observed steps, H = horizon):

    [language, sem_1, geo_1, ..., sem_K, geo_K, extrinsics, hand_{t-n+1} ... hand_t, hand_{t+1} ... hand_{t+H-1}]
     \_________________________ prefix, P = 2 + 2K _________/ \__ observation __/ \___ teacher-forced ___/

arch "dpp" (causal): the output at hand_{t+j} predicts hand_{t+j+1}, j = 0 .. H-1. In training the future
hand tokens are the ground truth (teacher forcing); `generate` feeds each prediction back, with a KV cache.
arch "no-ar" (bidirectional): H learned query tokens follow the observation; each one's output is one
future step, all decoded at once by an MLP head. It keeps the contact channel and can be pretrained.
arch "point-policy" (bidirectional, the Point Policy baseline): the hand enters as six keypoint tokens
(each keypoint's last n positions, projected) after the prefix, all tokens attend to each other, and an
MLP head reads each keypoint's whole chunk (H x 3) from its token. No contact channel.
arch "joint-space" (causal, the paper's VITRA-style baseline): dpp's transformer, but the hand token and
the action are the robot's `action_dim` actuated joint angles (the human demonstrations retargeted by
IK) instead of the six keypoints. No contact channel; it cannot start from a keypoint checkpoint.

Keypoints enter and leave the model normalised: (x - mean) / scale with a per-axis mean and one scalar
scale, the same transform for hand and object points (they share the world frame). Joint angles
(joint-space) have their own per-joint mean and scale (`act_mean`, `act_scale`). The statistics are
stored as buffers, so a checkpoint maps normalised predictions back to metres (or radians) on its own.

Frames (`frame`; "world" is the paper's, the others are not in the paper):
- "target": the model subtracts a per-episode origin, `batch["origin"]`, where the target (the first
  object slot) stood at the episode's start, the centroid of its points there (`dppipe.policy.dataset.scene_origin`).
  The hand, the object points and the camera's position enter relative to it and the predicted hands get
  it back: a scene moved on the table gives the same motion moved (a translation-equivariant policy). It
  reaches for the object where it is, not where the demonstrations' objects were on average; but where a
  place in the world is the goal (the container), it must work that out from the camera's position in
  the extrinsics token, and it carries less precisely.
- "target+world": as "target", and each hand token's embedding adds a projection of its world position,
  so the reach reads the hand's offset from the target and the carry reads where the hand is in the room.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ARCHS = ("dpp", "no-ar", "point-policy", "joint-space")
FRAMES = ("world", "target", "target+world")
CAUSAL = ("dpp", "joint-space")
HAND_DIM = 18  # 6 keypoints x 3
CONTACT_DIM = 5  # thumb, index, middle, ring, pinky


@dataclass
class PolicyConfig:
    arch: str = "dpp"  # dpp | no-ar | point-policy | joint-space
    n_layer: int = 4
    n_head: int = 4
    n_embd: int = 128
    horizon: int = 16  # H, future steps per chunk (paper: 16)
    n_obs: int = 1  # observed hand steps, the current one included (paper: 1)
    max_objects: int = 4  # K object slots (paper: at most 4)
    n_points: int = 128  # points per object (paper: 128)
    text_dim: int = 384  # all-MiniLM-L6-v2 embedding width
    pointnet_width: int = 128
    dropout: float = 0.0
    use_contact: bool = False  # the fine-tuning contact channel (input projector + output head)
    action_dim: int = HAND_DIM  # per hand token: 18 (6 keypoints x 3), or the robot's joints (joint-space)
    frame: str = "world"  # world (paper) | target | target+world: relative to the target's start (see above)

    def __post_init__(self):
        if self.arch not in ARCHS:
            raise ValueError(f"arch '{self.arch}' is not one of {', '.join(ARCHS)}")
        if self.n_embd % self.n_head:
            raise ValueError(f"n_embd {self.n_embd} is not divisible by n_head {self.n_head}")
        if self.arch == "point-policy" and self.use_contact:
            raise ValueError("arch 'point-policy' has no contact channel (use_contact must be false)")
        if self.arch == "joint-space" and self.use_contact:
            raise ValueError("arch 'joint-space' has no contact channel (use_contact must be false)")
        if self.arch != "joint-space" and self.action_dim != HAND_DIM:
            raise ValueError(f"arch '{self.arch}' acts on the six keypoints: action_dim must be {HAND_DIM}, got {self.action_dim}")
        if self.frame not in FRAMES:
            raise ValueError(f"frame '{self.frame}' is not one of {', '.join(FRAMES)}")
        if self.arch == "joint-space" and self.frame != "world":
            raise ValueError("arch 'joint-space' acts on joint angles, which no translation moves: frame must be 'world'")
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {self.action_dim}")
        if self.horizon < 1 or self.n_obs < 1:
            raise ValueError(f"horizon ({self.horizon}) and n_obs ({self.n_obs}) must be >= 1")

    @property
    def n_prefix(self) -> int:
        return 2 + 2 * self.max_objects  # language, K x (semantic, geometry), extrinsics

    @property
    def causal(self) -> bool:
        return self.arch in CAUSAL

    @property
    def joint_space(self) -> bool:
        return self.arch == "joint-space"

    @property
    def block_size(self) -> int:
        if self.causal:
            return self.n_prefix + self.n_obs + self.horizon - 1
        if self.arch == "no-ar":
            return self.n_prefix + self.n_obs + self.horizon
        return self.n_prefix + 6  # six keypoint tokens

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown PolicyConfig keys {unknown}; valid keys: {', '.join(sorted(names))}")
        return cls(**d)


# --- the geometry encoder ----------------------------------------------------------------------------


class PointNet(nn.Module):
    """Shared per-point MLP, then a max over the points: (..., N, 3) -> (..., n_embd), one token per cloud.

    The policy encodes only the object slots that hold an object (`PointPolicy.embed_prefix`): an empty
    slot's token is a zero embedding whatever its points, so encoding it was wasted work (on pick and
    place half to three quarters of the per-point cost, the largest share of a training step)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        w = cfg.pointnet_width
        self.mlp = nn.Sequential(
            nn.Linear(3, w // 2), nn.GELU(), nn.Linear(w // 2, w), nn.GELU(), nn.Linear(w, w)
        )
        self.out = nn.Sequential(nn.LayerNorm(w), nn.Linear(w, cfg.n_embd))

    def forward(self, pts):
        feat = self.mlp(pts)  # (..., N, w)
        feat = feat.amax(dim=-2)  # (..., w): max over the points (amax: no argmax indices to keep)
        return self.out(feat)  # (..., n_embd)


# --- the transformer ---------------------------------------------------------------------------------


class KVCache:
    """Keys and values of the tokens seen so far, one (k, v) per layer."""

    def __init__(self, n_layer: int):
        self.kv: list[tuple[torch.Tensor, torch.Tensor] | None] = [None] * n_layer

    @property
    def length(self) -> int:
        return 0 if self.kv[0] is None else self.kv[0][0].size(2)


class SelfAttention(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.c_attn = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)
        self.c_proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.n_head = cfg.n_head
        self.dropout = cfg.dropout
        self.resid_dropout = nn.Dropout(cfg.dropout) if cfg.dropout > 0 else nn.Identity()

    def forward(self, x, causal: bool, cache: KVCache | None = None, layer: int = 0):
        B, T, C = x.size()
        qkv = self.c_attn(x).view(B, T, 3, self.n_head, C // self.n_head)  # (B, T, 3, nh, hs)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # 3 x (B, nh, T, hs)
        past = 0
        if cache is not None:
            prev = cache.kv[layer]
            if prev is not None:
                past = prev[0].size(2)
                k = torch.cat([prev[0], k], dim=2)  # (B, nh, past + T, hs)
                v = torch.cat([prev[1], v], dim=2)
            cache.kv[layer] = (k, v)
        mask, is_causal = None, False
        if causal and T > 1:
            if past == 0:
                is_causal = True
            else:  # new queries sit at the end: query i sees keys 0 .. past + i
                mask = torch.ones(T, past + T, dtype=torch.bool, device=x.device).tril(diagonal=past)
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, is_causal=is_causal, dropout_p=self.dropout if self.training else 0.0
        )  # (B, nh, T, hs)
        y = y.transpose(1, 2).reshape(B, T, C)  # (B, T, C)
        return self.resid_dropout(self.c_proj(y))


class MLP(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.c_fc = nn.Linear(cfg.n_embd, 4 * cfg.n_embd)
        self.c_proj = nn.Linear(4 * cfg.n_embd, cfg.n_embd)
        self.dropout = nn.Dropout(cfg.dropout) if cfg.dropout > 0 else nn.Identity()

    def forward(self, x):
        return self.dropout(self.c_proj(F.gelu(self.c_fc(x))))


class Block(nn.Module):
    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.n_embd)
        self.attn = SelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.n_embd)
        self.mlp = MLP(cfg)

    def forward(self, x, causal: bool, cache: KVCache | None = None, layer: int = 0):
        x = x + self.attn(self.ln_1(x), causal, cache, layer)
        x = x + self.mlp(self.ln_2(x))
        return x


def _head(n_in: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, n_in), nn.GELU(), nn.Linear(n_in, n_out))


# --- the policy --------------------------------------------------------------------------------------


class PointPolicy(nn.Module):
    """All three archs. A batch is a dict of tensors (see `dppipe.policy.dataset` for how one is built):

    lang (B, 384), obj_sem (B, K, 384), obj_pts (B, K, 128, 3) normalised, obj_valid (B, K) bool,
    extr (B, 12) = T_world_from_cam[:3, :4] with normalised translation, hand_obs (B, n, A) normalised
    (A = action_dim: 18 keypoint coordinates, or the joint angles of joint-space),
    contact_obs (B, n, 5) float {0, 1}; origin (B, 3) normalised, read by the frames other than "world".
    Targets: hand_fut (B, H, 18) normalised, fut_mask (B, H) bool, and for the contact loss
    contact_fut (B, H, 5) with contact_mask (B, H) bool; optionally hand_fut_in (B, H, 18), the
    teacher-forced inputs when they differ from hand_fut (training with input noise).
    """

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        C = cfg.n_embd
        self.lang_proj = nn.Linear(cfg.text_dim, C)
        self.sem_proj = nn.Linear(cfg.text_dim, C)
        self.pointnet = PointNet(cfg)
        self.extr_proj = nn.Linear(12, C)
        if cfg.arch == "point-policy":
            self.kp_proj = nn.Linear(3 * cfg.n_obs, C)  # one token per keypoint: its last n positions
            if cfg.frame == "target+world":  # the keypoint's world positions too, added to its embedding
                self.kp_world_proj = nn.Linear(3 * cfg.n_obs, C)
        else:
            self.hand_proj = nn.Linear(cfg.action_dim, C)  # hand projector 18 (or n joints) -> d
            if cfg.frame == "target+world":  # the hand's world position too, added to its embedding
                self.hand_world_proj = nn.Linear(cfg.action_dim, C)
        self.wpe = nn.Embedding(cfg.block_size, C)
        self.drop = nn.Dropout(cfg.dropout) if cfg.dropout > 0 else nn.Identity()
        self.h = nn.ModuleList([Block(cfg) for _ in range(cfg.n_layer)])
        self.ln_f = nn.LayerNorm(C)
        if cfg.causal:
            self.action_head = _head(C, cfg.action_dim)
        elif cfg.arch == "no-ar":
            self.queries = nn.Parameter(torch.zeros(cfg.horizon, C))
            self.action_head = _head(C, HAND_DIM)
        else:
            self.action_head = _head(C, cfg.horizon * 3)  # per keypoint token: its H future positions
        self.apply(self._init_weights)
        for pn, p in self.named_parameters():  # GPT-2's scaled init of the residual projections
            if pn.endswith("c_proj.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * cfg.n_layer))
        if cfg.arch == "no-ar":
            nn.init.normal_(self.queries, std=0.02)
        # normalisation of keypoints and points: (x - mean) / scale, set from the dataset
        self.register_buffer("norm_mean", torch.zeros(3))
        self.register_buffer("norm_scale", torch.ones(1))
        if cfg.joint_space:  # joint angles: (q - act_mean) / act_scale per joint
            self.register_buffer("act_mean", torch.zeros(cfg.action_dim))
            self.register_buffer("act_scale", torch.ones(cfg.action_dim))
        if cfg.use_contact:
            self.add_contact_channel()

    def add_contact_channel(self):
        """The fine-tuning contact channel. The projector's last layer starts at zero, so a model with a
        fresh channel predicts exactly what it did without one."""
        C = self.cfg.n_embd
        self.cfg = dataclasses.replace(self.cfg, use_contact=True)
        self.contact_proj = nn.Sequential(nn.Linear(CONTACT_DIM, C), nn.GELU(), nn.Linear(C, C))
        self._init_weights(self.contact_proj[0])
        nn.init.zeros_(self.contact_proj[2].weight)
        nn.init.zeros_(self.contact_proj[2].bias)
        self.contact_head = _head(C, CONTACT_DIM)
        self.contact_head.apply(self._init_weights)
        self.register_buffer("contact_pos_weight", torch.ones(CONTACT_DIM))
        ref = self.lang_proj.weight
        self.contact_proj.to(ref.device)
        self.contact_head.to(ref.device)
        self.contact_pos_weight = self.contact_pos_weight.to(ref.device)

    @staticmethod
    def _init_weights(module):
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # --- tokens ---------------------------------------------------------------------------------------
    def embed_prefix(self, batch) -> torch.Tensor:
        """language, K x (semantic, geometry), extrinsics: (B, P, C). Empty slots are zero embeddings."""
        B, K = batch["obj_valid"].shape
        lang = self.lang_proj(batch["lang"])[:, None]  # (B, 1, C)
        valid = batch["obj_valid"][..., None].to(lang.dtype)  # (B, K, 1)
        sem = self.sem_proj(batch["obj_sem"]) * valid  # (B, K, C)
        geo = self.encode_objects(batch["obj_pts"], batch["obj_valid"])  # (B, K, C)
        objs = torch.stack([sem, geo], dim=2).reshape(B, 2 * K, -1)  # (B, 2K, C): sem_1, geo_1, sem_2, ...
        extr = self.extr_proj(batch["extr"])[:, None]  # (B, 1, C)
        return torch.cat([lang, objs, extr], dim=1)  # (B, P, C)

    def encode_objects(self, pts, valid) -> torch.Tensor:
        """Geometry tokens (B, K, C) of points (B, K, N, 3): the PointNet over the valid slots only,
        zeros elsewhere (the same tokens as encoding every slot and masking, at the cost of the valid ones)."""
        B, K = valid.shape
        C = self.cfg.n_embd
        v = valid.reshape(-1)  # (B K,)
        flat = pts.reshape(B * K, *pts.shape[2:])  # (B K, N, 3)
        if bool(v.all()):
            return self.pointnet(flat).view(B, K, C)
        idx = v.nonzero().squeeze(1)  # (M,)
        enc = self.pointnet(flat.index_select(0, idx))  # (M, C)
        out = enc.new_zeros(B * K, C).index_copy(0, idx, enc)  # (B K, C)
        return out.view(B, K, C)

    def embed_hand(self, hand, contact=None, o18=None) -> torch.Tensor:
        """hand (B, n, 18), contact (B, n, 5) -> (B, n, C); the contact embedding is ADDED."""
        x = self.hand_proj(hand)  # (B, n, C)
        if self.cfg.frame == "target+world":
            x = x + self.hand_world_proj(hand + o18[:, None])
        if self.cfg.use_contact and contact is not None:
            x = x + self.contact_proj(contact)
        return x

    def backbone(self, tok, causal: bool, cache: KVCache | None = None):
        """tok (B, T, C) without positions -> final hidden states (B, T, C)."""
        past = 0 if cache is None else cache.length
        x = self.drop(tok + self.wpe.weight[past : past + tok.size(1)])  # (B, T, C) + (T, C)
        for i, block in enumerate(self.h):
            x = block(x, causal, cache, i)
        return self.ln_f(x)

    def heads(self, h, hand_in):
        """Hidden states -> (hand (B, H, 18), contact logits (B, H, 5) or None). Hands are predicted as a
        step from `hand_in` (the input token for dpp, the current hand for the baselines). The contact
        head reads detached hidden states: its loss stops at the backbone."""
        cfg = self.cfg
        if cfg.arch == "point-policy":
            B = h.size(0)
            step = self.action_head(h).view(B, 6, cfg.horizon, 3)  # (B, 6, H, 3)
            step = step.transpose(1, 2).reshape(B, cfg.horizon, HAND_DIM)  # (B, H, 18)
            return hand_in + step, None
        hand = hand_in + self.action_head(h)  # (B, H, 18)
        logits = self.contact_head(h.detach()) if cfg.use_contact else None  # (B, H, 5)
        return hand, logits

    # --- the frame ------------------------------------------------------------------------------------
    def origin(self, batch) -> torch.Tensor | None:
        """(B, 18): the frame's origin tiled over the six keypoints (normalised), None in the world frame."""
        if self.cfg.frame == "world":
            return None
        o = batch.get("origin")
        if o is None:
            raise ValueError(f"a frame '{self.cfg.frame}' policy needs batch['origin'] (B, 3): the target's start centroid")
        return o.to(batch["hand_obs"].dtype).repeat(1, 6)  # (B, 18)

    @staticmethod
    def to_frame(batch, o18: torch.Tensor) -> dict:
        """The observation with the origin subtracted from the hand, the points and the camera position."""
        o = o18[:, :3]  # (B, 3)
        b = dict(batch)
        b["hand_obs"] = batch["hand_obs"] - o18[:, None]  # (B, n, 18)
        b["obj_pts"] = batch["obj_pts"] - o[:, None, None]  # (B, K, N, 3); empty slots are masked anyway
        extr = batch["extr"].clone()
        extr[:, 3::4] -= o  # the translation column of the flattened (3, 4)
        b["extr"] = extr
        return b

    # --- training -------------------------------------------------------------------------------------
    def forward(self, batch, targets=None):
        """Teacher-forced pass. Returns ({"hand": (B, H, 18), "contact_logits": (B, H, 5) | None}, loss).
        `loss` is None without targets, else a dict with "total", "l1" and (with contacts) "bce". Hands in
        and out are in the normalised world frame whatever `frame` is."""
        o18 = self.origin(batch)
        if o18 is None:
            return self._forward(batch, targets)
        batch = self.to_frame(batch, o18)
        if targets is not None:
            targets = dict(targets)
            for k in ("hand_fut", "hand_fut_in"):
                if k in targets:
                    targets[k] = targets[k] - o18[:, None]
        out, loss = self._forward(batch, targets, o18)  # the L1 is the same in either frame
        return dict(out, hand=out["hand"] + o18[:, None]), loss

    def _forward(self, batch, targets=None, o18=None):
        cfg = self.cfg
        n, H = cfg.n_obs, cfg.horizon
        prefix = self.embed_prefix(batch)  # (B, P, C)
        cur = batch["hand_obs"][:, -1:]  # (B, 1, 18)
        if cfg.arch == "point-policy":
            B = prefix.size(0)
            kp = batch["hand_obs"].view(B, n, 6, 3).transpose(1, 2).reshape(B, 6, 3 * n)  # (B, 6, 3n)
            kp_tok = self.kp_proj(kp)  # (B, 6, C)
            if cfg.frame == "target+world":
                kp_tok = kp_tok + self.kp_world_proj(kp + o18[:, None, :3].repeat(1, 1, n))
            h = self.backbone(torch.cat([prefix, kp_tok], dim=1), causal=False)[:, -6:]  # (B, 6, C)
            hand, logits = self.heads(h, cur)
            out = {"hand": hand, "contact_logits": logits}
            return (out, None) if targets is None else (out, self.loss(out, targets))
        obs = self.embed_hand(batch["hand_obs"], batch.get("contact_obs"), o18)  # (B, n, C)
        if cfg.causal:
            if targets is not None:
                # teacher forcing: the ground truth, or a noised copy of it (`hand_fut_in`, training noise)
                fut_in = targets.get("hand_fut_in", targets["hand_fut"])[:, : H - 1]  # (B, H-1, 18)
                c_in = targets.get("contact_fut")
                c_in = None if c_in is None else c_in[:, : H - 1]
            else:
                raise ValueError(f"arch '{cfg.arch}' needs targets for a teacher-forced pass; use generate() instead")
            tok = torch.cat([prefix, obs, self.embed_hand(fut_in, c_in, o18)], dim=1)  # (B, P + n + H-1, C)
            h = self.backbone(tok, causal=True)[:, -H:]  # (B, H, C): outputs at hand_t .. hand_{t+H-1}
            hand_in = torch.cat([cur, fut_in], dim=1)  # (B, H, 18)
        else:  # no-ar: H learned queries, decoded in parallel
            B = prefix.size(0)
            q = self.queries[None].expand(B, -1, -1)  # (B, H, C)
            h = self.backbone(torch.cat([prefix, obs, q], dim=1), causal=False)[:, -H:]  # (B, H, C)
            hand_in = cur
        hand, logits = self.heads(h, hand_in)
        out = {"hand": hand, "contact_logits": logits}
        if targets is None:
            return out, None
        return out, self.loss(out, targets)

    def loss(self, out, targets):
        """Masked means over the batch. `targets["loss_denominators"]` (data-parallel training): the global
        batch's (hand, contact) mask counts divided by the ranks, in place of this part's own counts, so the
        ranks' averaged gradients are the whole batch's."""
        den = targets.get("loss_denominators")
        mask = targets["fut_mask"].to(out["hand"].dtype)  # (B, H)
        err = (out["hand"].float() - targets["hand_fut"].float()).abs().mean(-1)  # (B, H)
        l1 = (err * mask).sum() / (mask.sum().clamp_min(1.0) if den is None else den[0])
        losses = {"l1": l1, "total": l1}
        if out["contact_logits"] is not None and "contact_fut" in targets:
            cmask = (targets["contact_mask"] & targets["fut_mask"]).to(torch.float32)  # (B, H)
            bce = F.binary_cross_entropy_with_logits(
                out["contact_logits"].float(),
                targets["contact_fut"].float(),
                pos_weight=self.contact_pos_weight,
                reduction="none",
            ).mean(-1)  # (B, H)
            bce = (bce * cmask).sum() / (cmask.sum().clamp_min(1.0) if den is None else den[1])
            losses["bce"] = bce
            losses["total"] = l1 + bce  # lambda = 1 (paper)
        return losses

    # --- inference ------------------------------------------------------------------------------------
    @torch.inference_mode()
    def generate(self, batch, use_cache: bool = True, teacher=None):
        """One chunk: {"hand": (B, H, 18) normalised, "contact_logits": (B, H, 5) | None}.

        dpp rolls out H steps, feeding each predicted hand (and, with the contact channel, its predicted
        contact bits) back as the next token, with a KV cache unless `use_cache` is false. `teacher`
        ({"hand_fut", "contact_fut"}) feeds the ground truth instead, for testing against `forward`.
        The baselines decode the chunk in one pass. Hands in and out are in the normalised world frame.
        """
        cfg = self.cfg
        if not cfg.causal:
            return self.forward(batch)[0]
        o18 = self.origin(batch)
        if o18 is None:
            return self._generate(batch, use_cache, teacher)
        batch = self.to_frame(batch, o18)
        if teacher is not None:
            teacher = dict(teacher, hand_fut=teacher["hand_fut"] - o18[:, None])
        out = self._generate(batch, use_cache, teacher, o18)
        return dict(out, hand=out["hand"] + o18[:, None])

    def _generate(self, batch, use_cache: bool, teacher, o18=None):
        cfg = self.cfg
        H = cfg.horizon
        prefix = self.embed_prefix(batch)  # (B, P, C)
        obs = self.embed_hand(batch["hand_obs"], batch.get("contact_obs"), o18)  # (B, n, C)
        hand_in = batch["hand_obs"][:, -1]  # (B, 18)
        cache = KVCache(cfg.n_layer) if use_cache else None
        seq = torch.cat([prefix, obs], dim=1)  # (B, P + n, C)
        h = self.backbone(seq, causal=True, cache=cache)[:, -1:]  # (B, 1, C)
        hands, logits = [], []
        for j in range(H):
            hand, logit = self.heads(h, hand_in[:, None])  # (B, 1, 18), (B, 1, 5) | None
            hands.append(hand)
            if logit is not None:
                logits.append(logit)
            if j == H - 1:
                break
            if teacher is not None:
                hand_in = teacher["hand_fut"][:, j]  # (B, 18)
                c = teacher.get("contact_fut")
                c = None if c is None else c[:, j : j + 1].to(hand.dtype)
            else:
                hand_in = hand[:, 0]  # (B, 18)
                c = None if logit is None else (logit > 0).to(hand.dtype)  # sigmoid > 0.5
            tok = self.embed_hand(hand_in[:, None], c, o18)  # (B, 1, C)
            if use_cache:
                h = self.backbone(tok, causal=True, cache=cache)  # (B, 1, C)
            else:
                seq = torch.cat([seq, tok], dim=1)
                h = self.backbone(seq, causal=True)[:, -1:]
        out_logits = torch.cat(logits, dim=1) if logits else None
        return {"hand": torch.cat(hands, dim=1), "contact_logits": out_logits}

    # --- normalisation --------------------------------------------------------------------------------
    def set_normalisation(self, mean, scale):
        self.norm_mean.copy_(torch.tensor(np.asarray(mean, np.float32).reshape(3)))
        self.norm_scale.copy_(torch.tensor(np.asarray(scale, np.float32).reshape(1)))

    def set_action_normalisation(self, mean, scale):
        """Per-joint statistics of a joint-space policy."""
        A = self.cfg.action_dim
        self.act_mean.copy_(torch.tensor(np.asarray(mean, np.float32).reshape(A)))
        self.act_scale.copy_(torch.tensor(np.asarray(scale, np.float32).reshape(A)))

    def denormalise_hand(self, hand):
        """(..., 18) normalised -> (..., 6, 3) metres; joint-space: (..., A) normalised -> (..., A) radians."""
        if self.cfg.joint_space:
            return hand * self.act_scale + self.act_mean
        kp = hand.reshape(*hand.shape[:-1], 6, 3)
        return kp * self.norm_scale + self.norm_mean
