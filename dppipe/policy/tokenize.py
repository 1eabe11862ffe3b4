"""Episodes -> one tokenized dataset: concatenated per-frame arrays, `episode_ends`, a text table,
normalisation statistics and a seeded train/val split by episode.

What a tokenized dataset holds (N frames over E episodes, K = 4 object slots, U distinct texts):

    keypoints        (N, 6, 3) float32  world frame; invalid frames filled by interpolation in the episode
    hand_valid       (N,)      bool     the frames supervised: the tracker's validity (interpolated fills
                                        never), plus the carried grasp frames where `carry_supervise`
    hand_carried     (N,)      bool     frames set by the rigid-grasp carry (`carry`, see
                                        `dppipe.vision.grasp.carry_hold`)
    points           (N, K, 128, 3) float32  zeros in empty slots
    obj_valid        (N, K)    bool
    obj_text         (E, K)    int32    row of text_emb for each object name, -1 for an empty slot
    text             (N,)      int32    row of text_emb for the frame's instruction
    text_emb         (U, 384)  float32  one embedding per distinct text (names and instructions)
    T_world_from_cam (N, 4, 4) float32
    contacts         (N, 5)    uint8    zeros where there are no labels
    contact_valid    (N,)      bool     the frame has contact labels
    episode_ends     (E,)      int64    exclusive end of each episode
    is_val           (E,)      bool     the held-out episodes
    norm_mean (3,), norm_scale (1,) float32: keypoint statistics of the training episodes

With joint angles (the joint-space baseline: the demonstrations retargeted by IK, every episode or none):

    joints           (N, A)    float32  actuated joint angles (rad); non-finite frames filled like keypoints
    joints_valid     (N,)      bool     IK reached the frame (only these are supervised)
    joint_mean (A,), joint_scale (A,) float32: per-joint statistics of the training episodes

Sources: `EpisodeData` built by the tokenize stage from extraction artifacts (depth_lift, hand_track,
contact_annotate, ingest), or `load_vitra` for VITRA-1M annotation files.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from dppipe.errors import ConfigError

MAX_OBJECTS = 4
N_POINTS = 128
KEYPOINT_JOINTS = (0, 4, 8, 12, 16, 20)  # wrist, thumb, index, middle, ring, pinky tips


@dataclasses.dataclass
class EpisodeData:
    """One episode, as the tokenizer reads it. Arrays are not modified."""

    name: str
    keypoints: np.ndarray  # (T, 6, 3) world, NaN where invalid
    instruction: str | list[tuple[str, int, int]]  # one text, or captions over half-open frame ranges
    hand_valid: np.ndarray | None = None  # (T,) bool; default: finite keypoints
    points: np.ndarray | None = None  # (T, K, 128, 3) world, NaN where invalid
    obj_valid: np.ndarray | None = None  # (T, K) bool
    obj_names: Sequence[str] = ()
    T_world_from_cam: np.ndarray | None = None  # (T, 4, 4) or (4, 4); default identity
    contacts: np.ndarray | None = None  # (T, 5) uint8
    joints: np.ndarray | None = None  # (T, A) robot joint angles retargeted by IK (joint-space baseline)
    joints_valid: np.ndarray | None = None  # (T,) bool: IK reached the frame; default: finite joints
    palm: np.ndarray | None = None  # (T, 3) world, the hand tracker's palm centre (`palm`), NaN where unknown
    palm_dir: np.ndarray | None = None  # (T, 3) world, wrist -> palm centre (`palm_dir`), NaN where unknown

    @property
    def n_frames(self) -> int:
        return int(self.keypoints.shape[0])


def _fill_hand(kp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Linear interpolation over time across invalid frames (nearest value at the ends)."""
    T = kp.shape[0]
    out = kp.reshape(T, -1).astype(np.float64)  # (T, 18)
    t = np.arange(T)
    good = np.flatnonzero(valid)
    for c in range(out.shape[1]):
        out[:, c] = np.interp(t, good, out[good, c])
    return out.reshape(T, 6, 3).astype(np.float32)


def _clean_points(pts: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Replace NaN points of a valid object by its valid points (cyclically); a slot with fewer than one
    valid point becomes empty. Returns new arrays; empty slots are zeros."""
    pts = np.array(pts, dtype=np.float32, copy=True)  # (T, K, N, 3)
    valid = np.array(valid, dtype=bool, copy=True)  # (T, K)
    finite = np.isfinite(pts).all(-1)  # (T, K, N)
    T, K, N, _ = pts.shape
    for t, k in zip(*np.nonzero(valid)):
        good = np.flatnonzero(finite[t, k])
        if good.size == 0:
            valid[t, k] = False
        elif good.size < N:
            pts[t, k] = pts[t, k][good[np.arange(N) % good.size]]
    pts[~valid] = 0.0
    return pts, valid


def _frame_texts(instr, T: int, where: str) -> list[str]:
    if isinstance(instr, str):
        return [instr] * T
    spans = [(str(s), int(a), int(b)) for s, a, b in instr if int(b) > int(a)]
    if not spans:
        raise ConfigError(f"{where}: no caption covers any frame (captions: {instr!r})")
    out = []
    for t in range(T):
        inside = [s for s, a, b in spans if a <= t < b]
        if inside:
            out.append(inside[0])
        else:  # nearest caption
            dist = [min(abs(t - a), abs(t - (b - 1))) for _, a, b in spans]
            out.append(spans[int(np.argmin(dist))][0])
    return out


def split_episodes(n_episodes: int, val_fraction: float, seed: int) -> np.ndarray:
    """(E,) bool, True for held-out episodes: a seeded choice of round(val_fraction * E) of them (at
    least one when there are two or more episodes and val_fraction > 0)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ConfigError(f"val_fraction must be in [0, 1), got {val_fraction}")
    is_val = np.zeros(n_episodes, bool)
    if n_episodes < 2 or val_fraction == 0.0:
        return is_val
    n_val = min(n_episodes - 1, max(1, int(round(val_fraction * n_episodes))))
    is_val[np.random.default_rng(seed).permutation(n_episodes)[:n_val]] = True
    return is_val


def tokenize(
    episodes: Sequence[EpisodeData],
    *,
    embed: Callable[[Sequence[str]], np.ndarray] | None = None,
    val_fraction: float = 0.1,
    seed: int = 0,
    carry: bool = False,
    carry_supervise: bool = True,
    progress: Callable[[float, str], None] | None = None,
) -> tuple[dict[str, np.ndarray], dict]:
    """Tokenize `episodes` into (arrays, attrs); see the module doc for the arrays. `embed` maps texts to
    (n, 384) embeddings (default: MiniLM, `dppipe.policy.language.embed`). Episodes without a single
    valid hand frame are left out and named in attrs["dropped"].

    `carry`: in episodes with contacts, the hand through each grasp (two or more fingers in contact) is
    the hand at the grasp's onset moved rigidly along the palm's track (`ep.palm`, else the valid
    frames' wrist; `dppipe.vision.grasp.carry_hold`) and turned about the line of sight as the palm turns
    (`ep.palm_dir`, where given), instead of the tracker's frames, which the held
    object hides, and straight-line fills; those frames are supervised where `carry_supervise`."""
    if embed is None:
        from dppipe.policy.language import embed
    texts: dict[str, int] = {}

    def text_id(s: str) -> int:
        return texts.setdefault(s, len(texts))

    cols: dict[str, list[np.ndarray]] = {k: [] for k in (
        "keypoints", "hand_valid", "hand_carried", "points", "obj_valid", "text", "T_world_from_cam", "contacts", "contact_valid")}
    obj_text, names, obj_names, ends, dropped = [], [], [], [], []
    with_joints = [ep.joints is not None for ep in episodes]
    if any(with_joints) and not all(with_joints):
        lack = [ep.name for ep, j in zip(episodes, with_joints) if not j]
        raise ConfigError(f"joint angles are given for some episodes but not for {lack[:5]} "
                          f"({len(lack)} of {len(episodes)}); retarget every episode or none")
    if any(with_joints):
        cols["joints"], cols["joints_valid"] = [], []
    total = 0
    for i, ep in enumerate(episodes):
        where = f"episode '{ep.name}'"
        kp = np.asarray(ep.keypoints)
        if kp.ndim != 3 or kp.shape[1:] != (6, 3):
            raise ConfigError(f"{where}: keypoints have shape {kp.shape}, expected (T, 6, 3)")
        T = kp.shape[0]
        valid = np.isfinite(kp).all(axis=(1, 2))
        if ep.hand_valid is not None:
            valid &= np.asarray(ep.hand_valid, bool).reshape(T)
        if T == 0 or not valid.any():
            dropped.append(ep.name)
            continue
        carried = np.zeros(T, bool)
        if carry and ep.contacts is not None:
            from dppipe.vision.grasp import carry_hold

            c = np.asarray(ep.contacts)
            if c.shape != (T, 5):
                raise ConfigError(f"{where}: contacts have shape {c.shape}, expected ({T}, 5)")
            palm = None if ep.palm is None else np.asarray(ep.palm, np.float64).reshape(T, 3)
            pdir = None if ep.palm_dir is None else np.asarray(ep.palm_dir, np.float64).reshape(T, 3)
            X = np.eye(4) if ep.T_world_from_cam is None else np.asarray(ep.T_world_from_cam, np.float64)
            axis = np.broadcast_to(X[..., :3, 2], (T, 3)) if X.shape in ((4, 4), (T, 4, 4)) else None  # line of sight
            kp, carried = carry_hold(kp, valid, c, palm, valid, pdir, axis)
        cols["keypoints"].append(_fill_hand(kp, valid | carried))
        cols["hand_valid"].append(valid | carried if carry_supervise else valid)
        cols["hand_carried"].append(carried)
        if ep.joints is not None:
            q = np.asarray(ep.joints, np.float32)
            if q.ndim != 2 or q.shape[0] != T:
                raise ConfigError(f"{where}: joints have shape {q.shape}, expected ({T}, n_joints)")
            jvalid = np.isfinite(q).all(1)
            if ep.joints_valid is not None:
                jvalid &= np.asarray(ep.joints_valid, bool).reshape(T)
            finite = np.isfinite(q).all(1)
            if not finite.any():
                raise ConfigError(f"{where}: no frame has finite joint angles")
            t = np.arange(T)
            q = np.stack([np.interp(t, np.flatnonzero(finite), q[finite, c]) for c in range(q.shape[1])], 1)
            cols["joints"].append(q.astype(np.float32))
            cols["joints_valid"].append(jvalid & valid)

        pts = np.zeros((T, MAX_OBJECTS, N_POINTS, 3), np.float32)
        ovalid = np.zeros((T, MAX_OBJECTS), bool)
        ids = np.full(MAX_OBJECTS, -1, np.int32)
        ep_names = list(ep.obj_names)
        if ep.points is not None:
            p = np.asarray(ep.points)
            if p.ndim != 4 or p.shape[0] != T or p.shape[2:] != (N_POINTS, 3):
                raise ConfigError(f"{where}: points have shape {p.shape}, expected ({T}, K, {N_POINTS}, 3)")
            k = p.shape[1]
            if k > MAX_OBJECTS:
                raise ConfigError(f"{where}: {k} objects, at most {MAX_OBJECTS} are tokenized")
            if len(ep_names) != k:
                raise ConfigError(f"{where}: {k} object slots but {len(ep_names)} names {ep_names}")
            v = np.ones((T, k), bool) if ep.obj_valid is None else np.asarray(ep.obj_valid, bool).reshape(T, k)
            pts[:, :k], ovalid[:, :k] = _clean_points(p, v)
            ids[:k] = [text_id(n) for n in ep_names]
        cols["points"].append(pts)
        cols["obj_valid"].append(ovalid)
        obj_text.append(ids)
        obj_names.append(ep_names)

        cols["text"].append(np.array([text_id(s) for s in _frame_texts(ep.instruction, T, where)], np.int32))
        X = np.eye(4) if ep.T_world_from_cam is None else np.asarray(ep.T_world_from_cam, np.float64)
        if X.shape == (4, 4):
            X = np.broadcast_to(X, (T, 4, 4))
        if X.shape != (T, 4, 4) or not np.isfinite(X).all():
            raise ConfigError(f"{where}: T_world_from_cam has shape {X.shape} (or non-finite values), expected ({T}, 4, 4)")
        cols["T_world_from_cam"].append(X.astype(np.float32))
        if ep.contacts is not None:
            c = np.asarray(ep.contacts)
            if c.shape != (T, 5):
                raise ConfigError(f"{where}: contacts have shape {c.shape}, expected ({T}, 5)")
            cols["contacts"].append((c > 0).astype(np.uint8))
            cols["contact_valid"].append(np.ones(T, bool))
        else:
            cols["contacts"].append(np.zeros((T, 5), np.uint8))
            cols["contact_valid"].append(np.zeros(T, bool))
        names.append(ep.name)
        total += T
        ends.append(total)
        if progress is not None:
            progress((i + 1) / len(episodes), ep.name)
    if not names:
        raise ConfigError(
            f"no episode has a valid hand frame ({len(episodes)} given"
            + (f": {', '.join(dropped[:5])}" if dropped else "") + ")"
        )
    if "joints" in cols and len({q.shape[1] for q in cols["joints"]}) > 1:
        raise ConfigError(f"episodes have different joint counts {sorted({q.shape[1] for q in cols['joints']})}")
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    text_list = list(texts)
    emb = np.asarray(embed(text_list), np.float32).reshape(len(text_list), -1)
    arrays["text_emb"] = emb
    arrays["obj_text"] = np.stack(obj_text)
    arrays["episode_ends"] = np.asarray(ends, np.int64)
    arrays["is_val"] = split_episodes(len(names), val_fraction, seed)
    mean, scale = normalisation(arrays)
    arrays["norm_mean"], arrays["norm_scale"] = mean, scale
    if "joints" in arrays:
        arrays["joint_mean"], arrays["joint_scale"] = joint_normalisation(arrays)
    attrs = {
        "episodes": names,
        "texts": text_list,
        "obj_names": obj_names,
        "dropped": dropped,
        "n_frames": int(total),
        "n_episodes": len(names),
        "n_val_episodes": int(arrays["is_val"].sum()),
        "n_contact_frames": int(arrays["contact_valid"].sum()),
        "n_carried_frames": int(arrays["hand_carried"].sum()),
    }
    if "joints" in arrays:
        attrs["n_joint_frames"] = int(arrays["joints_valid"].sum())
    return arrays, attrs


def episode_of_frame(episode_ends: np.ndarray) -> np.ndarray:
    """(N,) int: the episode index of every frame."""
    ends = np.asarray(episode_ends)
    return np.repeat(np.arange(len(ends)), np.diff(np.concatenate([[0], ends])))


def normalisation(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis mean and one scalar scale (RMS distance from the mean, per axis) of the training
    episodes' valid keypoints; all episodes when none is held out."""
    ep = episode_of_frame(arrays["episode_ends"])
    use = arrays["hand_valid"] & ~arrays["is_val"][ep]
    if not use.any():
        use = arrays["hand_valid"]
    kp = arrays["keypoints"][use].reshape(-1, 3).astype(np.float64)
    mean = kp.mean(0)
    scale = np.sqrt(((kp - mean) ** 2).mean())
    return mean.astype(np.float32), np.array([max(scale, 1e-3)], np.float32)


def joint_normalisation(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint mean and standard deviation (at least 1e-3 rad) of the training episodes' reachable
    frames; all reachable frames when none is held out (all frames when none is reachable)."""
    ep = episode_of_frame(arrays["episode_ends"])
    ok = arrays["joints_valid"]
    use = ok & ~arrays["is_val"][ep]
    if not use.any():
        use = ok if ok.any() else np.ones_like(ok)
    q = arrays["joints"][use].astype(np.float64)
    return q.mean(0).astype(np.float32), np.maximum(q.std(0), 1e-3).astype(np.float32)


# --- VITRA-1M -----------------------------------------------------------------------------------------


def load_vitra(path: str | Path, hands: Sequence[str] = ("right",)) -> list[EpisodeData]:
    """One VITRA-1M episode annotation (a pickled dict in a .npy, read with the restricted unpickler) ->
    one EpisodeData per requested hand that has a kept frame. Keypoints are `joints_worldspace` joints
    [0, 4, 8, 12, 16, 20] in VITRA's world frame, valid where `kept_frames`; T_world_from_cam is the
    inverse of `extrinsics` (world -> camera); captions come from `text[hand]` by frame range.
    The episode is named `<video_name>:<hand>`; objects are attached later (`with_objects`)."""
    from dppipe.io.safe_pickle import safe_load

    path = Path(path)
    d = safe_load(path)
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: a VITRA annotation is a dict, got {type(d).__name__}")
    missing = [k for k in ("extrinsics", "text") if k not in d]
    if missing:
        raise ConfigError(f"{path}: VITRA annotation lacks {missing}; keys: {sorted(d)}")
    ext = np.asarray(d["extrinsics"], np.float64)  # (T, 4, 4) world -> camera
    T_world_from_cam = np.linalg.inv(ext)
    video = str(d.get("video_name", path.stem))
    out = []
    for hand in hands:
        if hand not in ("left", "right"):
            raise ConfigError(f"VITRA hand '{hand}' is not 'left' or 'right'")
        h = d.get(hand)
        if not isinstance(h, dict) or "joints_worldspace" not in h:
            continue
        joints = np.asarray(h["joints_worldspace"], np.float64)  # (T, 21, 3)
        if joints.ndim != 3 or joints.shape[1:] != (21, 3) or joints.shape[0] != ext.shape[0]:
            raise ConfigError(f"{path}: {hand}.joints_worldspace has shape {joints.shape}, expected ({ext.shape[0]}, 21, 3)")
        kept = np.asarray(h.get("kept_frames", np.ones(len(joints))), bool)
        kp = joints[:, list(KEYPOINT_JOINTS)].astype(np.float32)  # (T, 6, 3)
        valid = kept & np.isfinite(kp).all(axis=(1, 2))
        if not valid.any():
            continue
        captions = [(str(s), int(r[0]), int(r[1])) for s, r in d["text"].get(hand, [])]
        if not any(b > a for _, a, b in captions):
            raise ConfigError(f"{path}: the {hand} hand has kept frames but no caption covering a frame")
        out.append(EpisodeData(
            name=f"{video}:{hand}", keypoints=kp, hand_valid=valid, instruction=captions,
            T_world_from_cam=T_world_from_cam,
        ))
    return out


def vitra_frames(path: str | Path) -> np.ndarray:
    """The video frame index of each annotated frame (`video_decode_frame`), to pick object points."""
    from dppipe.io.safe_pickle import safe_load

    return np.asarray(safe_load(Path(path))["video_decode_frame"], np.int64)


def with_objects(ep: EpisodeData, points: np.ndarray, valid: np.ndarray, names: Sequence[str],
                 frames: np.ndarray | None = None) -> EpisodeData:
    """`ep` with object points taken from an extraction of its video: frame `frames[t]` of `points`
    (T_video, K, 128, 3) for annotated frame t (default: the first T). Frames outside the video are
    empty slots."""
    T = ep.n_frames
    frames = np.arange(T) if frames is None else np.asarray(frames, np.int64)
    pts = np.asarray(points)
    inside = (frames >= 0) & (frames < pts.shape[0])
    f = np.clip(frames, 0, pts.shape[0] - 1)
    p = pts[f].astype(np.float32)  # (T, K, 128, 3)
    v = np.asarray(valid, bool)[f] & inside[:, None]  # (T, K)
    return dataclasses.replace(ep, points=p, obj_valid=v, obj_names=list(names))
