"""Training samples from a tokenized dataset (see `dppipe.policy.tokenize` for its arrays).

A sample is one frame t of one episode: the observation (instruction, the objects at t, the extrinsics
at t, the hand at t-n+1 .. t) and the targets (the hand at t+1 .. t+H); with `stride` k the steps are k
frames apart (t-(n-1)k .. t, t+k .. t+Hk: a chunk spans k times as long; deploy reads the stride from
the checkpoint). Steps before the episode start
repeat its first frame; steps after its end repeat its last (the hand holds still), as in
diffusion_policy's replay buffer. Targets at frames the tracker did not see are masked out of the loss.

`action="joints"` (the joint-space baseline) uses the IK-retargeted joint angles (`joints`, (N, A)) as the
hand token and target instead of the keypoints, normalised per joint (`joint_mean`, `joint_scale`);
frames IK could not reach (`joints_valid` false) are neither sample starts nor supervised targets.

Every batch carries `origin` (B, 3), normalised: the episode's origin for a policy whose frame is not
"world", where its target (the first object slot) stood at the start (`episode_origins`); a world-frame
policy ignores it.

`hand_token="robot"`: the observed hand (`hand_obs`) is the robot's own view of the demonstrated hand,
`robot_keypoints` (N, 6, 3): forward kinematics of the IK solution (`dppipe.robot.ik.robot_view`), which
is what deploy feeds the policy (the robot's FK); the targets and the teacher-forced future hands stay
the human keypoints, which the policy predicts and the robot's IK follows (not in the paper).

`idle_m` > 0: frames inside a pause of the hand (no keypoint moving more than idle_m per frame), except
its last, start no sample (see `idle_frames`; not in the paper).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from dppipe.errors import ConfigError
from dppipe.policy.tokenize import episode_of_frame

REQUIRED = ("keypoints", "hand_valid", "points", "obj_valid", "obj_text", "text", "text_emb",
            "T_world_from_cam", "contacts", "contact_valid", "episode_ends", "is_val")

JOINT_ARRAYS = ("joints", "joints_valid", "joint_mean", "joint_scale")  # the joint-space baseline's


def idle_frames(keypoints: np.ndarray, episode_ends: np.ndarray, idle_m: float) -> np.ndarray:
    """(N,) bool: frame t is idle when no keypoint moves more than `idle_m` metres from t to t+1: it is
    inside a pause and not its last frame, from which the hand moves on (an episode's last frame is never
    idle; nor is a frame without a hand).

    A policy that sees only the current hand (n_obs 1) cannot tell how long the hand has rested: the
    frames of a pause are the same observation with different futures (rest k more frames, then go), and
    the L1-optimal prediction from it is to rest, so in the closed loop the robot stays there for good.
    Starting samples only at a pause's last frame teaches it to go on; the targets keep their pauses."""
    kp = np.asarray(keypoints, np.float64).reshape(len(keypoints), -1, 3)
    step = np.linalg.norm(np.diff(kp, axis=0), axis=-1).max(-1)  # (N-1,) largest keypoint move to the next frame
    still = np.zeros(len(kp), bool)
    still[:-1] = step < idle_m  # np.nan < x is False: a frame without a hand is never idle
    ends = np.asarray(episode_ends, np.int64)
    still[ends - 1] = False  # no frame after an episode's last
    return still


def last_seen_frames(obj_valid: np.ndarray, episode_ends: np.ndarray) -> np.ndarray:
    """(N, K) int: for each frame and object slot, the frame itself where the object is seen there, else
    the last earlier frame of the same episode that saw it, else the frame itself (never seen yet)."""
    ov = np.asarray(obj_valid, bool)
    n = len(ov)
    idx = np.where(ov, np.arange(n)[:, None], -1)
    starts = np.r_[0, np.asarray(episode_ends, np.int64)[:-1]]
    out = np.empty_like(idx)
    for b, e in zip(starts, episode_ends):
        out[b:e] = np.maximum.accumulate(idx[b:e], axis=0)  # the latest seen frame so far
    return np.where(out >= 0, out, np.arange(n)[:, None])


def scene_origin(points: np.ndarray, valid, wrist=None) -> np.ndarray | None:
    """The origin of a target-frame policy from one observation: the centroid of the target's points
    (the first slot of `points` (K, N, 3), metres, where `valid` (K,) says it was seen and its points are finite);
    without a target, the `wrist` (3,) given, else None. Training and deploy both call this."""
    p = np.asarray(points, np.float64)
    if len(p) and bool(np.asarray(valid).reshape(-1)[0]) and np.isfinite(p[0]).all():
        return p[0].mean(axis=0)
    if wrist is not None and np.isfinite(np.asarray(wrist, np.float64)).all():
        return np.asarray(wrist, np.float64).reshape(3)
    return None


def episode_origins(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """(E, 3) metres: each episode's origin, `scene_origin` at its first frame where the target was seen
    (else at its first frame with a hand, the wrist; else zeros)."""
    ends = np.asarray(arrays["episode_ends"], np.int64)
    pts, ov = arrays["points"], np.asarray(arrays["obj_valid"], bool)
    has_target = np.asarray(arrays["obj_text"])[:, 0] >= 0  # (E,)
    kp = np.asarray(arrays["keypoints"])
    hv = np.asarray(arrays["hand_valid"], bool).reshape(len(kp), -1)
    out = np.zeros((len(ends), 3))
    for e, (b, end) in enumerate(zip(np.r_[0, ends[:-1]], ends)):
        seen = np.flatnonzero(ov[b:end, 0]) if has_target[e] else np.zeros(0, np.int64)
        hands = np.flatnonzero(hv[b:end].all(axis=1))
        o = None
        if seen.size:
            o = scene_origin(pts[b + seen[0]], [True])
        if o is None and hands.size:
            o = scene_origin(pts[b + hands[0]], [False], wrist=kp[b + hands[0], 0])
        if o is not None:
            out[e] = o
    return out


class PolicyDataset:
    """Index of samples of one split, and a `batch(indices)` that gathers them as torch tensors.

    `mean` / `scale` normalise keypoints, points and the extrinsics' translation; pass the pretrained
    model's when fine-tuning, so the model sees the coordinates it was trained on.
    """

    def __init__(self, arrays: Mapping[str, np.ndarray], *, split: str = "train", n_obs: int = 1,
                 horizon: int = 16, mean=None, scale=None, action: str = "keypoints",
                 joint_mean=None, joint_scale=None, idle_m: float = 0.0, stride: int = 1,
                 hand_token: str = "human", object_memory: bool = False):
        missing = [k for k in REQUIRED if k not in arrays]
        if missing:
            raise ConfigError(f"tokenized dataset lacks arrays {missing}; it has {sorted(arrays)}")
        if action not in ("keypoints", "joints"):
            raise ConfigError(f"action '{action}' is not one of keypoints, joints")
        if action == "joints":
            lack = [k for k in JOINT_ARRAYS if k not in arrays]
            if lack:
                raise ConfigError(f"a joint-space dataset needs arrays {lack} (tokenize with the 'joints' slot, "
                                  f"ik_retarget artifacts); it has {sorted(arrays)}")
        if hand_token not in ("human", "robot"):
            raise ConfigError(f"hand_token '{hand_token}' is not one of human, robot")
        if hand_token == "robot" and action != "keypoints":
            raise ConfigError("hand_token 'robot' is for keypoint policies (a joint-space policy observes joints)")
        if hand_token == "robot" and "robot_keypoints" not in arrays:
            raise ConfigError("hand_token 'robot' needs the dataset's robot_keypoints (dppipe.robot.ik.robot_view)")
        if split not in ("train", "val", "all"):
            raise ConfigError(f"split '{split}' is not one of train, val, all")
        self.a = {k: np.asarray(v) for k, v in arrays.items()}  # views, no copies
        if int(stride) < 1:
            raise ConfigError(f"stride must be >= 1 frames, got {stride}")
        self.n_obs, self.horizon, self.stride = n_obs, horizon, int(stride)
        self.mean = np.asarray(arrays["norm_mean"] if mean is None else mean, np.float32).reshape(3)
        self.scale = float(np.asarray(arrays["norm_scale"] if scale is None else scale).reshape(-1)[0])
        ends = np.asarray(arrays["episode_ends"], np.int64)
        starts = np.concatenate([[0], ends[:-1]])
        ep = episode_of_frame(ends)
        self.ep_start, self.ep_end, self.ep = starts[ep], ends[ep], ep  # per frame
        is_val = np.asarray(arrays["is_val"], bool)[ep]
        self.action = action
        self.target_valid = np.asarray(arrays["hand_valid"], bool)
        if action == "joints":
            self.target_valid = self.target_valid & np.asarray(arrays["joints_valid"], bool)
        keep = self.target_valid.copy()
        if split == "train":
            keep &= ~is_val
        elif split == "val":
            keep &= is_val
        if idle_m > 0:  # of each run of idle frames only the last (where the motion resumes) starts a sample
            keep &= ~idle_frames(np.asarray(arrays["keypoints"]), ends, idle_m)
        self.index = np.flatnonzero(keep)  # frames that start a sample
        # normalised copies, made once
        if action == "joints":
            jm = np.asarray(arrays["joint_mean"] if joint_mean is None else joint_mean, np.float32).reshape(-1)
            js = np.asarray(arrays["joint_scale"] if joint_scale is None else joint_scale, np.float32).reshape(-1)
            q = np.asarray(arrays["joints"], np.float32)  # (N, A)
            if q.shape[1:] != jm.shape:
                raise ConfigError(f"joints have shape {q.shape}, the joint statistics {jm.shape}")
            self.joint_mean, self.joint_scale = jm, js
            self.kp = (q - jm) / js  # (N, A): the hand token is the joint state
        else:
            self.kp = ((np.asarray(arrays["keypoints"], np.float32) - self.mean) / self.scale).reshape(-1, 18)
        self.kp_obs = self.kp  # the observed hand token: the same as the targets' unless hand_token is "robot"
        if hand_token == "robot":
            rk = ((np.asarray(arrays["robot_keypoints"], np.float32) - self.mean) / self.scale).reshape(-1, 18)
            if rk.shape != self.kp.shape:
                raise ConfigError(f"robot_keypoints have {rk.shape[0]} frames, keypoints {self.kp.shape[0]}")
            self.kp_obs = np.where(np.isfinite(rk).all(1, keepdims=True), rk, self.kp)  # unknown: the human hand
        emb = np.asarray(arrays["text_emb"], np.float32)
        self.emb = np.concatenate([emb, np.zeros((1, emb.shape[1]), np.float32)])  # row -1 = zeros
        X = np.asarray(arrays["T_world_from_cam"], np.float32)
        extr = X[:, :3, :4].copy()  # (N, 3, 4)
        extr[:, :, 3] = (extr[:, :, 3] - self.mean) / self.scale
        self.extr = extr.reshape(-1, 12)
        self.origins = ((episode_origins(arrays) - self.mean) / self.scale).astype(np.float32)  # (E, 3)
        # object_memory: the frame whose points each frame's object slot shows (where the object is hidden,
        # the last frame of its episode that saw it, as deploy's LastSeen does); None: every frame its own
        self.obj_src = last_seen_frames(arrays["obj_valid"], ends) if object_memory else None

    def __len__(self) -> int:
        return len(self.index)

    @property
    def has_contacts(self) -> bool:
        return bool(np.asarray(self.a["contact_valid"])[self.index].any())

    def contact_pos_weight(self) -> np.ndarray:
        """(5,) negatives / positives per finger over this split's labelled frames (1 where a finger is
        never or always in contact), the BCE positive-class weight."""
        lab = np.asarray(self.a["contact_valid"], bool)[self.index]
        c = np.asarray(self.a["contacts"])[self.index][lab].astype(np.float64)  # (M, 5)
        pos = c.sum(0)
        neg = len(c) - pos
        w = np.where((pos > 0) & (neg > 0), neg / np.maximum(pos, 1), 1.0)
        return w.astype(np.float32)

    def batch(self, idx: np.ndarray, device="cpu"):
        """Samples `self.index[idx]` -> (batch, targets), dicts of tensors on `device`."""
        import torch

        t = self.index[np.asarray(idx, np.int64)]  # (B,)
        s, e = self.ep_start[t], self.ep_end[t]
        n, H, k = self.n_obs, self.horizon, self.stride
        hist = np.clip(t[:, None] + k * np.arange(-n + 1, 1), s[:, None], e[:, None] - 1)  # (B, n)
        fut = np.clip(t[:, None] + k * np.arange(1, H + 1), s[:, None], e[:, None] - 1)  # (B, H)
        a = self.a
        obj_text = a["obj_text"][self.ep[t]]  # (B, K), -1 = empty
        if self.obj_src is None:
            pts, valid = a["points"][t], a["obj_valid"][t]
        else:  # each slot from the frame that last saw its object
            src = self.obj_src[t]  # (B, K)
            slot = np.arange(src.shape[1])[None]
            pts, valid = a["points"][src, slot], a["obj_valid"][src, slot]
        pts = (pts.astype(np.float32) - self.mean) / self.scale  # (B, K, 128, 3)
        valid = valid.astype(bool) & (obj_text >= 0)  # (B, K)
        pts[~valid] = 0.0
        contacts, cvalid = a["contacts"], a["contact_valid"]
        batch = {
            "lang": self.emb[a["text"][t]],  # (B, 384)
            "obj_sem": self.emb[obj_text],  # (B, K, 384)
            "obj_pts": pts,
            "obj_valid": valid,
            "extr": self.extr[t],  # (B, 12)
            "hand_obs": self.kp_obs[hist],  # (B, n, 18) or (B, n, A)
            "contact_obs": contacts[hist].astype(np.float32),  # (B, n, 5)
            "origin": self.origins[self.ep[t]],  # (B, 3)
        }
        targets = {
            "hand_fut": self.kp[fut],  # (B, H, 18) or (B, H, A)
            "fut_mask": self.target_valid[fut],  # (B, H)
            "contact_fut": contacts[fut].astype(np.float32),  # (B, H, 5)
            "contact_mask": cvalid[fut].astype(bool),  # (B, H)
        }
        conv = lambda d: {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in d.items()}
        return conv(batch), conv(targets)
