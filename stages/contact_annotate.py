"""Contact annotation: which fingertips touch the target object, frame by frame.

Fine-tuning adds a 5-bit contact channel [thumb, index, middle, ring, pinky] to the hand token and a
contact head to the policy (paper, "Policy"). The paper has a person label it, about 10 s per
demonstration, and notes it can be inferred from fingertip-object proximity. This stage does both:

- `mode: auto` proposes labels from the hand keypoints and the target's object points
  (`dppipe.contacts.propose_contacts`: frames whose points jump away and back dropped, the object as
  first seen carried along by ICP, put where it must be while the hand hides it (at rest, or carried
  with the hand), its unseen back side mirrored from the visible points; mean distance from each
  fingertip to the k nearest points; by default one decision per finger and grasp, the grasp of a
  pick-and-place running from the hand's arrival at the resting object (or where it was lost closing in
  on it) until its fingertips leave the object where it ends up (where the hand is seen letting go; else
  the median of release cues: its arrival there, the hand seen again, the object settled), robust to the
  hand lost while it holds; elsewhere a grasp is where three fingertips are near the object or the
  object moves; a finger touches through it if it is near and not folded into the palm on the grasp's
  frames that the tracker is confident of and the object itself is seen in (and, with `finger_visible`,
  the tracker sees that finger), or where there are none; or frame by frame with
  an on and a larger off threshold). Contact frames without a tracked hand are flagged in `inferred`:
  their labels come from the grasp around them, not from what was seen. The target is the object to be
  grasped: the first of the objects artifact's `names` (they come target-first from the instruction).
- `mode: manual` stores labels a person made in the annotator (`dppipe annotate-contacts --serve`), and
  `mode: import` labels made elsewhere (`--import FILE`, CSV or JSON intervals). The labels live in the
  params as per-finger half-open frame intervals, so the artifact's key is its content and the labels can
  be rebuilt from its manifest alone; `proposal` names the auto artifact they correct, recorded in
  `derived` so `lineage` shows which labels a person made.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from dppipe import contacts as C
from dppipe.errors import ConfigError, StageError
from dppipe.manifest import Frozen
from dppipe.stage import ArraySpec, Context, Outputs, Slot, Stage, register

Finger = Literal["thumb", "index", "middle", "ring", "pinky"]

PROPOSAL_PARAMS = (
    "grasp", "grasp_on_m", "grasp_off_m", "grasp_fingers", "finger_m", "grasp_gap_frames", "grasp_min_frames",
    "carry_moved_m", "carry_hand_tol", "curl_below", "jump_m", "on_m", "off_m", "k", "min_on_frames", "min_off_frames", "max_gap_frames", "max_hidden_frames",
    "occluded_below", "occluded_hold", "template", "follow", "moved_m", "back",
    "hold", "hold_arrive_m", "hold_reach_m", "hold_moved_m", "onset_lag_frames", "release_lag_frames", "finger_confidence",
    "finger_visible", "hold_lost_frames", "finger_object_seen",
)
"""The Params that `dppipe.contacts.propose_contacts` takes (mode auto)."""


class Params(Frozen):
    mode: Literal["auto", "manual", "import"] = Field(
        "auto", description="auto: propose from proximity; manual: a person's labels; import: labels from a file."
    )

    # --- proposals (mode auto); defaults chosen on synthesized pick-and-place, seed 100 (bench/contacts.py) ---
    grasp: bool = Field(
        True, description="Contacts per grasp (a finger touches through a grasp if its median distance is below finger_m); "
        "false: frame by frame with on_m / off_m (for well-tracked hands)."
    )
    grasp_on_m: float = Field(
        0.02, gt=0, description="grasp: starts when grasp_fingers fingertips are within this distance (m) of the target."
    )
    grasp_off_m: float = Field(
        0.035, gt=0, description="grasp: ends when they have stayed beyond this distance (m) for grasp_gap_frames; >= grasp_on_m."
    )
    grasp_fingers: int = Field(3, ge=1, le=5, description="grasp: how many fingertips must be near (one brushing past is none).")
    finger_m: float = Field(
        0.1, gt=0, description="grasp: a finger touches through the grasp if its median distance over it is below this (m); "
        "large, because fingertips hidden in a grasp are tracked centimetres off."
    )
    grasp_gap_frames: int = Field(
        6, ge=0, description="grasp: it ends only after this many frames beyond grasp_off_m; shorter breaks are closed."
    )
    grasp_min_frames: int = Field(10, ge=1, description="grasp: grasps shorter than this many frames are dropped.")
    carry_moved_m: float = Field(
        0.015, gt=0, description="grasp: the target is carried where its centre 5 frames on is this far (m) from 5 frames back."
    )
    carry_hand_tol: float | None = Field(
        1.5, ge=0, description="grasp: ... and the hand's move then differs from the target's by at most this times the "
        "target's move (a hand moving away does not carry it); null: any move of the target counts."
    )
    curl_below: float = Field(
        0.6, ge=0, lt=1, description="grasp: a finger whose tip stays nearer the wrist than this fraction of its extended "
        "reach (folded into the palm) does not touch, unless it is within grasp_on_m of the target (0 = no such check)."
    )
    jump_m: float = Field(
        0.08, ge=0, description="Frames whose target points jump more than this (m) from the running median of their "
        "centre over 10 frames either side are dropped (a mask that slipped to something else); 0 = off."
    )
    # The fingertip keypoint is the finger's end; a touch by the pad of the distal phalanx puts it
    # 1-3 cm from the surface.
    on_m: float = Field(0.03, gt=0, description="Frame by frame: contact starts when the k-nearest distance falls below this (m).")
    off_m: float = Field(0.04, gt=0, description="Frame by frame: contact ends when the k-nearest distance rises above this (m); >= on_m.")
    k: int = Field(4, ge=1, le=128, description="Nearest object points averaged per fingertip (robust to stray points).")
    min_on_frames: int = Field(3, ge=1, description="Frame by frame: contacts shorter than this many frames are dropped.")
    min_off_frames: int = Field(3, ge=0, description="Frame by frame: breaks shorter than this many frames between two contacts are filled.")
    max_gap_frames: int = Field(5, ge=0, description="Frames without the hand hold the previous state for at most this many.")
    max_hidden_frames: int = Field(
        90, ge=0, description="Frames with the hand but no estimate of the target hold the state for at most this many "
        "(3 s at 30 fps: a carry)."
    )
    occluded_below: float = Field(
        0.5, ge=0, le=1, description="Visible target size below this fraction of its usual size = occluded: not trusted to "
        "place the object (follow), and frame by frame contacts then end only an object diameter further out (0 = off)."
    )
    occluded_hold: bool = Field(
        True, description="Frame by frame: in occluded frames a contact ends only an object diameter further out than off_m."
    )
    template: bool = Field(
        True, description="Register the target as first seen to every frame, so parts the hand hides still count."
    )
    follow: bool = Field(
        True, description="Where the target is neither tracked nor well seen, put it where it must be: at rest, or carried "
        "by the hand (moving with the mean of the hand's keypoints)."
    )
    moved_m: float = Field(
        0.02, gt=0, description="follow: an unseen stretch after which the target is this much further (m) was a carry."
    )
    back: bool = Field(
        True, description="Mirror the visible object points to the unseen back side first (depth-lifted points cover one side)."
    )
    hold: bool = Field(
        True, description="grasp: find the pick-and-place grasp from the resting object instead (dppipe.contacts.hold_interval): "
        "from the hand's arrival at the object as first seen to its arrival where the object ends up; the hand may be lost "
        "in between (those frames take the grasp's labels and are flagged in `inferred`). Falls back to the per-grasp "
        "detection where the object did not move or the hand never reached it."
    )
    hold_arrive_m: float = Field(
        0.01, gt=0, description="hold: the hand has arrived where its 2nd-nearest fingertip is within this (m) of its closest "
        "approach to the resting object."
    )
    hold_reach_m: float = Field(
        0.06, gt=0, description="hold: the hand must come this close (m) to the object as first seen (twice this to where it ends up)."
    )
    hold_moved_m: float = Field(
        0.03, gt=0, description="hold: the object's first and last resting views must be this far apart (m), else no pick-and-place."
    )
    onset_lag_frames: int = Field(0, description="hold: frames added to the hand's arrival at the object (contact onset).")
    release_lag_frames: int = Field(0, description="hold: frames added to the hand's arrival at the place (contact end).")
    finger_confidence: float = Field(
        0.9, ge=0, le=1, description="hold: frames whose hand confidence (the hand artifact's `confidence`) is below this are "
        "no evidence of which fingers take part; a finger without such evidence in the grasp is taken to touch (0 = every "
        "tracked frame counts). On synthesized pick-and-place the tracked hand seldom reaches 0.9 inside a grasp, so every "
        "finger of a found grasp is proposed (0.813 on seed 100 against 0.781 with every frame as evidence: the fingertips "
        "hidden in a grasp are tracked centimetres off); with well-tracked hands the evidence decides."
    )
    finger_visible: float = Field(
        0.0, ge=0, le=1, description="hold: per finger, frames whose `finger_visibility` (the hand artifact's share of the "
        "digit that looks like skin; absent in older artifacts and other backends, then unused) is below this are no "
        "evidence of whether it takes part (a covered fingertip's keypoint is a guess); 0 = unused. Off: on synthesized "
        "pick-and-place the share inside a grasp does not tell touching from non-touching fingers (bench/contacts.py "
        "contact_visibility_auc: 0.44-0.56 on seed 100) and is highest where the detector drew a hidden finger over the "
        "hand's own skin, its fingertip furthest off."
    )
    hold_lost_frames: int = Field(
        5, ge=1, description="hold: this many frames or more without the hand are the hand lost. Lost as it closes in on the "
        "object (within hold_reach_m when last seen) and seen again there, it arrived when it was lost (the grasp starts "
        "there); the grasp ends where the fingertips leave the object at its place (hold_arrive_m beyond their closest "
        "approach) when the hand is seen (with hand confidence >= finger_confidence) from its arrival there until then, "
        "without such a gap; else at the median of the release cues."
    )
    finger_object_seen: bool = Field(
        True, description="hold: a fingertip's distance is evidence of which fingers take part only in frames where the "
        "target itself was seen (tracked by its template or well seen), not where it was put from the hand's motion "
        "(follow); a finger with no such frame in the grasp is taken to touch."
    )
    target: str | None = Field(None, description="Object name to test contact against; default the first of `names`.")

    # --- labels (modes manual and import) ---
    labels: dict[Finger, list[tuple[int, int]]] | None = Field(
        None, description="Per finger, half-open [start, stop) frame intervals in contact (normalised: sorted, merged)."
    )
    proposal: str | None = Field(
        None, pattern=r"^[0-9a-f]{64}$", description="Key of the auto artifact these labels correct (recorded in `derived`)."
    )

    @field_validator("labels", mode="after")
    @classmethod
    def _normalise(cls, v):
        if v is None:
            return None
        try:
            return C.normalize_intervals(v)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None

    @model_validator(mode="after")
    def _check(self):
        if self.off_m < self.on_m:
            raise ValueError(f"off_m ({self.off_m}) must be >= on_m ({self.on_m})")
        if self.grasp_off_m < self.grasp_on_m:
            raise ValueError(f"grasp_off_m ({self.grasp_off_m}) must be >= grasp_on_m ({self.grasp_on_m})")
        if self.mode == "auto" and (self.labels is not None or self.proposal is not None):
            raise ValueError("mode 'auto' takes no 'labels' or 'proposal'; use mode 'manual' or 'import'")
        if self.mode != "auto" and self.labels is None:
            raise ValueError(f"mode '{self.mode}' needs 'labels' (per-finger [start, stop) intervals)")
        return self


@register
class ContactAnnotate(Stage):
    name = "contact_annotate"
    version = "7"
    Params = Params
    mode = "episode"
    doc = "Per-frame fingertip contact with the target object: proposed from proximity, or labelled by a person."
    slots = {
        "objects": Slot(default="depth_lift", doc="object points (T, K, 128, 3), validity, names (target first)"),
        "hand": Slot(default="hand_track", doc="hand keypoints (T, 6, 3), validity, confidence and finger_visibility where present"),
        "source": Slot(default="ingest", optional=True, doc="the episode's video, shown by the annotator"),
    }

    def outputs(self, p: Params) -> dict[str, ArraySpec]:
        return {
            "contacts": ArraySpec("uint8", ("T", 5), doc="1 where the fingertip touches the target"),
            "distance": ArraySpec(
                "float32", ("T", 5), optional=True, doc="auto: k-nearest fingertip-target distance (m), NaN where unseen"
            ),
            "inferred": ArraySpec(
                "uint8", ("T",), optional=True, doc="auto: 1 on contact frames without a tracked hand (labels inferred from the grasp)"
            ),
        }

    @staticmethod
    def _camera_centres(source, T: int) -> np.ndarray | None:
        """(T, 3) camera centres in the world frame from the source's extrinsics; None = world is camera."""
        if source is None or not source.has("T_world_from_cam"):
            return None
        T_wc = np.asarray(source.array("T_world_from_cam"), dtype=np.float64)
        if T_wc.shape[0] != T:
            raise StageError(f"source has {T_wc.shape[0]} camera poses but the hand has {T} frames")
        return T_wc[:, :3, 3]

    def run(self, ctx: Context) -> Outputs:
        p: Params = ctx.params
        hand, objects = ctx.inputs["hand"], ctx.inputs["objects"]
        names = list(objects.attrs.get("names") or [])
        if not names:
            raise StageError(f"episode {ctx.episode}: objects artifact {objects.key[:12]} has no 'names'")
        target = p.target or names[0]
        if target not in names:
            raise StageError(f"episode {ctx.episode}: target '{target}' is not an object here; objects: {', '.join(names)}")
        keypoints = hand.array("keypoints")  # (T, 6, 3)
        T = keypoints.shape[0]
        points = objects.array("points")  # (T, K, 128, 3)
        if points.shape[0] != T:
            raise StageError(f"episode {ctx.episode}: hand has {T} frames but object points have {points.shape[0]}")

        attrs = {"origin": p.mode, "target": target, "fingers": list(C.FINGERS)}
        derived: dict = {}
        arrays: dict[str, np.ndarray] = {}
        if p.mode == "auto":
            j = names.index(target)
            hand_valid = hand.array("valid") if hand.has("valid") else None
            pts_valid = objects.array("valid")[:, j] if objects.has("valid") else None
            try:
                contacts, dist = C.propose_contacts(
                    keypoints,
                    points[:, j],
                    pts_valid,
                    hand_valid,
                    **{name: getattr(p, name) for name in PROPOSAL_PARAMS},
                    camera=self._camera_centres(ctx.inputs.get("source"), T),
                    hand_confidence=hand.array("confidence") if hand.has("confidence") else None,
                    finger_visibility=hand.array("finger_visibility") if hand.has("finger_visibility") else None,
                )
            except ConfigError as exc:
                raise StageError(f"episode {ctx.episode}: hand artifact {hand.key[:12]}: {exc}") from None
            arrays["distance"] = dist.astype(np.float32)
            # contact frames without a tracked hand: their labels come from the grasp around them
            tracked = np.isfinite(np.asarray(keypoints, np.float64)).all((1, 2))
            if hand_valid is not None:
                tracked &= np.asarray(hand_valid, bool)
            arrays["inferred"] = (contacts.any(1) & ~tracked).astype(np.uint8)
        else:
            try:
                contacts = C.from_intervals(p.labels, T, where=f"episode {ctx.episode} labels")
            except ConfigError as exc:
                raise StageError(str(exc)) from None
            derived = {"origin": p.mode, "labels_digest": C.labels_digest(p.labels)}
            if p.proposal is not None:
                derived["proposal"] = p.proposal
                attrs["proposal"] = p.proposal
        arrays["contacts"] = contacts
        metrics = {f"contact_fraction_{f}": float(contacts[:, i].mean()) if T else 0.0 for i, f in enumerate(C.FINGERS)}
        metrics["contacts"] = int(sum(len(v) for v in C.to_intervals(contacts).values()))
        if "inferred" in arrays:
            on = contacts.any(1)
            metrics["inferred_fraction"] = float(arrays["inferred"].sum() / on.sum()) if on.any() else 0.0
        return Outputs(arrays=arrays, attrs=attrs, metrics=metrics, derived=derived)
