"""Segment: a mask per task-relevant object per frame, tracked through the episode.

Paper, "Observations": the task text and the first frame give the task-relevant objects (a VLM lists
their names, at most four, the target first); each is segmented by text query and tracked through the
video. Here:

- names: the sidecar's `objects` when it has them, else the prompts' names (backend `prompted`), else
  `dppipe.vision.objects` from the instruction: `lexicon` (offline) or `qwen-vl` (first frame +
  instruction -> a JSON list of names).
- masks: `prompted` (offline default) starts from first-frame box/click prompts (the sidecar's `prompts`,
  or this step's `prompts` for the episode, e.g. drawn in the annotator) and tracks by optical flow,
  GrabCut and a colour model; `sam3` queries transformers' SAM3 video model with each name.
- the hand (optional slot `hand`, the hand_track step when it comes earlier in the pipeline): with
  `prompted`, each frame's tracked joints are projected into the left image and drawn as a hand mask
  (`dppipe.vision.segment.hand_mask`: capsules along the bones, the palm polygon). By default only the
  optical flow ignores corners on the hand (they follow the hand, not the object). `hand_cut` also
  takes the hand to be in front of the object: its pixels are cut out of the masks and kept out of
  GrabCut's and the colour model's statistics, and the object's part under it is carried along. It is
  off by default: on the synthesized grasps the fingers wrap round the object, and cutting the whole
  hand outline lowered mask IoU (see docs/BENCHMARKS.md). Frames without a valid hand, or no hand input
  at all, segment as before.

An object that is lost in a frame is invalid there, with an empty mask; a corrupt frame makes every object
invalid in it. Filling short gaps is an explicit option (`fill_gaps`) and filled frames are flagged in
`interpolated`. An episode whose target object is found in no frame fails (`require_target`).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from dppipe.errors import StageError
from dppipe.io.sidecar import Prompt
from dppipe.manifest import Backend, Frozen, sha256_hex
from dppipe.stage import ArraySpec, Context, Outputs, Slot, Stage, register


class Params(Frozen):
    # --- which objects ---
    objects: Literal["auto", "lexicon", "qwen-vl"] = Field(
        "auto",
        description=(
            "Where the object names come from. auto: the sidecar's `objects`, else the prompts' names (prompted), "
            "else the lexicon. lexicon: nouns of the instruction (offline). qwen-vl: Qwen3-VL on the first frame."
        ),
    )
    max_objects: int = Field(4, ge=1, le=4, description="At most this many objects, target first (paper: K <= 4).")
    vocabulary: dict[str, list[str]] = Field(
        default_factory=dict, description="Extra lexicon entries: canonical name -> synonyms (multi-word allowed)."
    )
    qwen_weights: str | None = Field(
        None, description="qwen-vl: a folder name under $DPPIPE_MODELS (or a path) holding Qwen3-VL weights."
    )

    # --- how they are segmented ---
    backend: Literal["prompted", "sam3"] = Field(
        "prompted", description="prompted: prompts + flow/GrabCut/colour tracking (offline); sam3: SAM3 video."
    )
    prompts: dict[str, list[Prompt]] = Field(
        default_factory=dict,
        description="prompted: episode name -> first-frame prompts, replacing the sidecar's for that episode.",
    )
    weights: str | None = Field(None, description="sam3: a folder name under $DPPIPE_MODELS (or a path).")
    fill_gaps: int = Field(
        0, ge=0, description="Fill runs of at most this many lost frames between two found ones (flagged in "
        "`interpolated`); 0 = never fill."
    )
    require_target: bool = Field(True, description="Fail the episode when the target object is never found.")

    # --- prompted tracker ---
    min_colour_score: float = Field(0.55, gt=0, lt=1, description="prompted: mean P(object|colour) a mask needs.")
    min_overlap: float = Field(0.3, gt=0, lt=1, description="prompted: IoU with the flow-warped mask a mask needs.")
    use_hand: bool = Field(True, description="prompted: use the hand input (when bound): flow ignores the hand's corners.")
    hand_cut: bool = Field(
        False, description="prompted, hand: the hand is in front of the objects: cut it out of their masks and keep it "
        "out of their colour models (lowered mask IoU on synthesized grasps, where fingers wrap behind the object).",
    )
    finger_radius: float = Field(
        0.1, gt=0, le=0.3,
        description="prompted, hand: a finger's radius as a share of the palm length (wrist to middle knuckle).",
    )
    hand_margin_px: int = Field(
        4, ge=0, le=30, description="prompted, hand: the hand mask grown by this many pixels for the flow (and hand_cut's colour models)."
    )

    @model_validator(mode="after")
    def _check(self):
        if self.backend == "sam3" and not self.weights:
            raise ValueError("backend 'sam3' needs 'weights' (a folder under $DPPIPE_MODELS or a path)")
        if self.objects == "qwen-vl" and not self.qwen_weights:
            raise ValueError("objects 'qwen-vl' needs 'qwen_weights' (a folder under $DPPIPE_MODELS or a path)")
        return self


def _digest(p: Params) -> str | None:
    from dppipe.vision.backends import check_weights, weights_digest

    parts = []
    if p.backend == "sam3":
        parts.append("sam3:" + weights_digest(check_weights("sam3", p.weights)))
    if p.objects == "qwen-vl":
        parts.append("qwen-vl:" + weights_digest(check_weights("qwen-vl", p.qwen_weights)))
    if not parts:
        return None
    return parts[0].split(":", 1)[1] if len(parts) == 1 else sha256_hex("\n".join(parts))


def object_names(p: Params, src, first_frame: np.ndarray | None, prompts: list[Prompt]) -> list[str]:
    from dppipe.vision import objects as O

    sc = src.sidecar
    if p.objects == "auto":
        if sc.objects:
            return list(dict.fromkeys(sc.objects))[: p.max_objects]
        if p.backend == "prompted" and prompts:
            return list(dict.fromkeys(pr.name for pr in prompts))[: p.max_objects]
    if p.objects == "qwen-vl":
        if first_frame is None:
            raise StageError(f"episode {src.name}: qwen-vl needs the first frame, which does not decode")
        return O.QwenVLNamer(p.qwen_weights).names(first_frame, sc.instruction, p.max_objects)
    names = O.lexicon_names(sc.instruction, p.vocabulary or None, p.max_objects)
    if not names:
        raise StageError(
            f"episode {src.name}: no known object noun in the instruction {sc.instruction!r}; add it to "
            "`vocabulary`, list `objects` in the sidecar, or use objects: qwen-vl"
        )
    return names


class _HandMasks:
    """Frame t -> the tracked hand's pixels in the left image (None where the hand is invalid)."""

    def __init__(self, joints_cam: np.ndarray, valid: np.ndarray, K: np.ndarray, size, p: Params):
        self.j, self.valid, self.K, self.size, self.p = joints_cam, valid, K, size, p
        self.used = 0

    def __call__(self, t: int):
        from dppipe.vision.segment import hand_mask

        if t >= len(self.valid) or not self.valid[t]:
            return None
        m = hand_mask(self.j[t], self.K, self.size, self.p.finger_radius)
        self.used += m is not None
        return m


def _hand_masks(hand, src, p: Params, T: int) -> _HandMasks | None:
    if hand is None:
        return None
    j, valid = hand.array("joints_cam"), hand.array("valid")
    if len(valid) != T:
        raise StageError(f"episode {src.name}: the hand input has {len(valid)} frames, the video {T}")
    K = src.sidecar.intrinsics.matrix().astype(np.float64)  # the left view's, at the frames' size
    return _HandMasks(j, valid, K, tuple(src.size), p)


@register
class Segment(Stage):
    name = "segment"
    # 5: a box prompt whose GrabCut collapses to nothing is cut again around the box's centre held as sure
    # foreground; 4: re-acquisition picks the nearest blob whose colours match, the background model keeps the prompt
    # frame's surroundings, the colour gate on GrabCut's result spares the object's edge pixels; 3: the
    # hand input; 2: the prompted tracker's drop guard, static shortcut and blob re-acquisition
    version = "5"
    Params = Params
    mode = "episode"
    doc = "Masks (T, K, H, W) of up to four task objects, target first, with per-frame validity."
    slots = {
        "source": Slot(default="ingest", doc="the episode's video and sidecar"),
        "hand": Slot(default="hand_track", optional=True,
                     doc="the tracked hand (joints_cam, valid): cut out of the masks (prompted)"),
    }

    def outputs(self, p: Params) -> dict[str, ArraySpec]:
        return {
            "masks": ArraySpec("uint8", ("T", "K", "H", "W"), compress=True, doc="1 inside the object; 0 where invalid"),
            "valid": ArraySpec("bool", ("T", "K"), doc="the object was found in that frame"),
            "interpolated": ArraySpec("bool", ("T", "K"), doc="the mask was filled across lost frames (fill_gaps)"),
            "score": ArraySpec("float32", ("T", "K"), doc="colour agreement (prompted) or detector score (sam3)"),
        }

    def backend(self, p: Params) -> Backend:
        name = p.backend if p.objects != "qwen-vl" else f"{p.backend}+qwen-vl"
        return Backend(name=name, digest=_digest(p))

    def run(self, ctx: Context) -> Outputs:
        from dppipe.io.video import open_source
        from dppipe.vision import segment as S

        p: Params = ctx.params
        src = open_source(ctx.inputs["source"])
        T = src.n_frames
        w, h = src.size
        prompts = list(p.prompts.get(ctx.episode or "", src.sidecar.prompts))
        first = src.frame(0) if p.objects == "qwen-vl" else None
        names = object_names(p, src, first, prompts)
        bad = set(src.bad_frames)
        skipped: list[str] = []
        hands = None

        if p.backend == "prompted":
            by_name = {pr.name: pr for pr in prompts}
            if names[0] not in by_name:
                raise StageError(
                    f"episode {ctx.episode}: backend 'prompted' needs a first-frame prompt for the target "
                    f"'{names[0]}' (prompts exist for {sorted(by_name) or 'nothing'}); add one to the sidecar's "
                    "`prompts` or this step's `prompts`, or use backend sam3"
                )
            skipped = [n for n in names if n not in by_name]  # no prompt: cannot be segmented by this backend
            names = [n for n in names if n in by_name]
            cfg = S.TrackerConfig(min_colour_score=p.min_colour_score, min_overlap=p.min_overlap,
                                  hand_margin_px=p.hand_margin_px, hand_cut=p.hand_cut)
            hands = _hand_masks(ctx.inputs.get("hand"), src, p, T) if p.use_hand else None
            res = S.segment_prompted(
                src.frames("left"), T, (w, h), [S.PromptSpec.from_prompt(by_name[n]) for n in names],
                bad_frames=bad, fill_gaps=p.fill_gaps, config=cfg, progress=ctx.progress, hands=hands,
            )
        else:
            frames: list[np.ndarray | None] = [None] * T
            for i, fr in src.frames("left"):
                if i not in bad:
                    frames[i] = fr
            res = S.Sam3VideoSegmenter(p.weights).segment(frames, names, progress=ctx.progress)
            if p.fill_gaps:
                corrupt = bad | {i for i, f in enumerate(frames) if f is None}
                S.fill_lost(res.masks, res.valid, res.interpolated, p.fill_gaps, corrupt)

        found = res.found()
        if p.require_target and not found[0]:
            raise StageError(
                f"episode {ctx.episode}: the target object '{names[0]}' was found in none of {T} frames "
                f"(backend {p.backend}); check its prompt or name, or set require_target: false"
            )
        metrics = {
            "hand_frames": int(getattr(hands, "used", 0)) if p.backend == "prompted" and hands is not None else 0,
            "found": {n: bool(f) for n, f in zip(names, found)},
            "valid_fraction": {n: float(res.valid[:, k].mean()) for k, n in enumerate(names)},
            "interpolated_frames": int(res.interpolated.sum()),
            "corrupt_frames": len(bad),
            "skipped_without_prompt": skipped,
        }
        return Outputs(
            arrays={"masks": res.masks, "valid": res.valid, "interpolated": res.interpolated, "score": res.score},
            attrs={"names": names, "backend": p.backend, "interpolated": bool(res.interpolated.any()),
                   "skipped": skipped},
            metrics=metrics,
        )
