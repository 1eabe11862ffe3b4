"""Hand-track: the six hand keypoints (T, 6, 3) in the world frame, from a fixed-shape hand model.

Paper, "Hand tracking with a fixed shape": a tracker's per-frame shape makes the hand's scale, and so
its depth, jitter (over 10% scale change within one video). Fix one shape per sequence and estimate
only pose and wrist transform per frame.

Backends:
- `mediapipe` (default): MediaPipe's HandLandmarker in VIDEO mode on every view (the model file that
  `dppipe models fetch` builds; `hand_landmarker_lite.task` is its lite variant). With hand 'auto' it
  tracks one hand (num_hands 1), so that its palm detector runs only until the hand is found and
  again when it is lost, not on every frame. With stereo each fingertip is moved along its finger to
  where the skin ends in the image (`tip_refine`: MediaPipe's tip sits inside the fingertip, the
  keypoint is on the skin, as MANO's fingertip vertices). One hand is followed through the video;
  with stereo the matching detection in the right view is found on the epipolar lines and the 21
  joints are triangulated, with RGB-D they are lifted with the sensor's depth. Handedness is decided from the 3D geometry (the
  fingers curl towards the palm; see `dppipe.vision.hands`), not from MediaPipe's label. Then the hand
  model is fitted (`dppipe.vision.handmodel`): one shape per sequence — bone lengths as the median of
  the per-frame metric estimates (the thumb metacarpal no shorter than anatomy says: see
  `estimate_shape`) — and per frame the wrist transform and joint angles, minimising the reprojection
  error in every view plus depth, bone-direction, smoothness and joint-limit terms.
  A refined fingertip landmark is the end of the finger's outline, not the tip keypoint: the fit compares it
  with where the model's rounded fingertip (`tip_radius_m`) ends in that view, which for a finger pointing
  away from the camera lies up to that radius nearer the camera than the keypoint.
  With stereo, where the line of sight meets the back of the hand (the palm hides the thumb, and MediaPipe
  draws it along the palm's thumb-side edge), the thumb's angles are also pulled towards a relaxed hand's
  (`w_thumb_rest_stereo`, `thumb_rest_deg`: from anatomy, see `handmodel.THUMB_REST_POSE`).
  Mono video without depth takes its metric scale from MediaPipe's world landmarks, a learned prior of
  hand size (attrs `scale_source: "prior"`): the 3D is then right only as far as the hand matches it. There
  the shape's proportions come from the landmarks' pixels lifted to MediaPipe's relative depths
  (`dppipe.vision.hands.prior_shape`), and the fit has no bone-direction term (`w_bone_dir_mono`): both kept
  the fitted hand off MediaPipe's own pixels.
- `vitra-import`: a VITRA-1M episode annotation's joints as given (camera frame, mapped into this
  episode's world with the source's T_world_from_cam); a left hand is mirrored into a right-hand frame
  (camera x -> -x) as VITRA does.

Hand models: `skeleton` (the default kinematic skeleton: 20 bone lengths, 22 joint angles) or `mano`
(the MANO_RIGHT.pkl you downloaded from mano.is.tue.mpg.de, betas fitted to the measured bone lengths).

`palm` (T, 3), mediapipe only: the palm's centre also where the fit is invalid but the left view found the hand
(a one-view perspective-n-point solve against the sequence's palm layout, `dppipe.vision.grasp`): the track the
tokenizer carries a grasping hand along while the object hides it (see `dppipe.vision.grasp.carry_hold`).

`finger_visibility` (T, 5), mediapipe only: how much of each digit's distal part has the hand's skin colour in
the view that sees it best (a digit covered by the grasped object scores low; one hidden behind the hand itself,
such as a thumb under the palm seen from above, does not), 0 in invalid frames; for whoever weighs a fingertip's
keypoint (e.g. contact annotation). With interpolated frames (fill_gaps) it is 0 there.

A frame with no hand, whose detection has the other hand's geometry (`mirrored_margin`), or whose fit
disagrees with the landmarks, is invalid: NaN joints, valid False, confidence 0. Interpolation across short gaps happens only with `fill_gaps > 0`, and every filled frame
is flagged in `interpolated` (and has confidence 0). A detection the fit disagrees with (its RMS reprojection
error above `max_norm_error` palm lengths) is never dropped silently: the metrics count such frames
(`rejected_frames`, `rejected_norm_error_median`), and the run writes one warning line on stderr naming the
episode's file, the count, the median error and what to check (kept in the attrs' `warnings`).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from dppipe.errors import ConfigError, StageError
from dppipe.manifest import Backend, Frozen
from dppipe.stage import ArraySpec, Context, Outputs, Slot, Stage, register

_DIGESTS: dict[tuple, str] = {}


def _resolve(name: str) -> Path:
    """A model name is a file under the models folder ($DPPIPE_MODELS, default ./models); an absolute
    path, or a relative one that exists, is used as it is."""
    from dppipe.vision.models import default_models_dir

    p = Path(name).expanduser()
    if p.is_absolute() or p.exists():
        return p
    return default_models_dir() / p


def _file_digest(path: Path) -> str:
    from dppipe.manifest import sha256_file

    st = path.stat()
    stamp = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if stamp not in _DIGESTS:
        _DIGESTS[stamp] = sha256_file(path)
    return _DIGESTS[stamp]


class Params(Frozen):
    backend: Literal["mediapipe", "vitra-import"] = Field(
        "mediapipe", description="mediapipe: detect and fit; vitra-import: a VITRA-1M annotation's joints as given."
    )
    hand_model: Literal["skeleton", "mano"] = Field(
        "skeleton", description="The fixed-shape hand model: the kinematic skeleton, or MANO (needs 'mano')."
    )
    model: str = Field(
        "hand_landmarker.task",
        description="mediapipe: the HandLandmarker .task, a name under $DPPIPE_MODELS (or a path); `dppipe models fetch` builds it.",
    )
    mano: str | None = Field(None, description="hand_model mano: MANO_RIGHT.pkl, a name under $DPPIPE_MODELS (or a path).")
    vitra: str | None = Field(
        None,
        description=(
            "vitra-import: a VITRA-1M episode .npy, or a folder of them (the file is `<episode>.npy`, or the "
            "one the sidecar's meta 'vitra_annotation' names, or the folder's only .npy)."
        ),
    )
    hand: Literal["auto", "right", "left"] = Field(
        "auto", description="Which hand to follow: auto (the most prominent; handedness from geometry), or only detections of that hand."
    )
    num_hands: int | None = Field(
        None, ge=1, le=4,
        description="mediapipe: hands detected per frame (one of them is followed). Default: 1 with hand 'auto' "
        "(MediaPipe then tracks the hand without running its palm detector on every frame: half the cost), "
        "2 with hand 'left'/'right' (both hands are needed to choose one).",
    )
    tip_refine: bool | None = Field(
        None,
        description="mediapipe: move each fingertip landmark along its finger to where the skin ends in the image "
        "(MediaPipe's tip sits inside the fingertip; the keypoint convention, as MANO's fingertip vertices, is on the skin). "
        "Default: on with stereo (synthesized demos: fingertip errors 3-6 mm lower), off otherwise (on the one labelled "
        "real clip, mono VITRA, 14 frames, it was neutral to slightly worse: 10.3 -> 10.7 px).",
    )
    both_views: bool = Field(
        True, description="Stereo: fit only frames where both views found the hand (one view cannot fix the depth)."
    )
    mirrored_margin: float | None = Field(
        0.3,
        description="A detection whose 3D geometry (triangulated, depth-lifted or the detector's own) is that of the "
        "other hand by more than this chirality score (see dppipe.vision.handmodel.chirality_score; a curled hand "
        "scores 1-2) is MediaPipe's mirror confusion (the back of a curled hand taken for the other hand's palm: "
        "thumb and pinky change sides) and stays invalid. None: such frames are fitted as they are. On synthesized "
        "demos a quarter of the frames were such, at 37 mm median six-keypoint error against 15; on the real clips none.",
    )
    mirror_left: bool = Field(True, description="vitra-import: mirror a left hand into a right-hand frame (camera x -> -x).")

    # --- the fit (residual / sigma for each term; see dppipe.vision.handmodel.FitWeights) ---
    w_reproj: float = Field(1.0, ge=0, description="Weight of the 2D reprojection term (all views).")
    sigma_px: float = Field(3.0, gt=0, description="Reprojection scale in pixels (Cauchy loss), mono and RGB-D.")
    sigma_px_stereo: float = Field(
        1.5, gt=0,
        description="The same with stereo, where two views' landmarks fix each joint (synthesized demos, seed 100: "
        "six-keypoint median 10.4 mm at 1.5 against 10.6 at 3; mono keeps 3, its depth comes from the shape alone).",
    )
    w_depth: float = Field(1.0, ge=0, description="Weight of the joint-depth term (triangulated or sensor depth).")
    sigma_depth_m: float = Field(0.015, gt=0, description="Depth scale in metres.")
    w_bone_dir: float = Field(1.0, ge=0, description="Weight of the bone-direction term (detector's 3D landmarks), RGB-D.")
    w_bone_dir_mono: float = Field(
        0.0, ge=0,
        description="The same on mono video without depth. MediaPipe's 3D landmarks disagree with its own pixels, and "
        "the term pulls the fitted hand off them: on 15 public labelled images (single frames) the fitted hand's 2D "
        "error was 1.20 times MediaPipe's at 1 and 1.06 at 0 (median over images of the per-image ratio, fx = 0.9 "
        "widths), and at a short focal length (0.41 widths) the norm check rejected 2 of the 15 at 1, none at 0; "
        "VITRA clip: six-keypoint 2D error 8.8 px at 1, 7.5 at 0 (MediaPipe's own: 9.0); left views of 4 synthesized "
        "demos fitted mono: fingertips relative to the wrist 59 mm at 0 against 77, 2D 4.7 px against 5.6, the 3D six "
        "keypoints 58.1 mm against 58.5 (the scale prior's depth dominates them).",
    )
    w_bone_dir_stereo: float = Field(
        0.0, ge=0,
        description="The same with stereo, where triangulation fixes the 3D better than the detector's own landmarks "
        "(synthesized demos, seed 100, 4 episodes: six-keypoint median 10.4 mm at 0 against 10.6 at 0.2; at 1.0 it was "
        "worse still in an earlier session, 19.6 against 16.4 at 0.2).",
    )
    sigma_dir: float = Field(0.15, gt=0, description="Bone-direction scale (unit-vector difference).")
    w_thumb_stereo: float = Field(
        0.5, ge=0, le=1,
        description="Stereo: weight of the thumb's MCP, IP and tip landmarks against the others' 1 (the thumb is often hidden "
        "under the palm in egocentric views and the detector guesses it; synthesized demos, seed 100, 10 episodes: "
        "six-keypoint median 9.8 mm at 0.5 against 10.1 at 1). Mono keeps 1: there the landmarks are all there is "
        "(VITRA clip: 2D error 10.3 -> 11.0 px at 0.3).",
    )
    w_thumb_rest_stereo: float = Field(
        1.0, ge=0,
        description="Stereo, skeleton model: where the line of sight meets the back of the hand (the palm hides a thumb "
        "hanging under it, and the detector draws it along the palm's edge), the thumb's angles are pulled towards a "
        "relaxed hand's (dppipe.vision.handmodel.THUMB_REST_POSE, from anatomy) with this weight, ramped in with the "
        "view (thumb_hidden: none 70 degrees or more off the dorsal normal, full within 45); such frames also start the "
        "fit from that pose. 0: off. Mono and MANO keep 0 (not measured there). Synthesized demos, 10 episodes each, "
        "thumb tip error in the 30 frames before the grasp (median) against 0: seed 100 45.7 mm against 53.0, seed 0 "
        "31.5 against 48.0; over all frames it rises (21.5 -> 27.7, 15.9 -> 18.2: a grasping thumb is not at rest); "
        "six-keypoint median 10.2 against 9.8 (seed 100) and 9.2 against 8.9 (seed 0).",
    )
    thumb_hidden_drop: float = Field(
        0.0, ge=0, le=1,
        description="With w_thumb_rest_stereo: how much less a hidden thumb's MCP, IP and tip landmarks weigh (their "
        "weight w_thumb_stereo times 1 - thumb_hidden_drop * h, h the palm's hiding of the thumb, 0..1). Synthesized "
        "demos, seed 100: at 1 (the rest pose alone) the thumb tip's median error over all frames was 36.7 mm, at 0 "
        "27.7 (no prior: 21.5), in the 30 frames before the grasp 41.8 and 45.7 (no prior: 53.0).",
    )
    thumb_rest_deg: tuple[float, float, float, float, float, float] = Field(
        (0.0, 20.0, -40.0, 0.0, 20.0, 20.0),
        description="The relaxed thumb's angles in degrees (CMC abduction, flexion, twist, MCP abduction, flexion, IP "
        "flexion: dppipe.vision.handmodel.ANGLE_NAMES[:6]) that w_thumb_rest_stereo pulls towards; the default is "
        "handmodel.THUMB_REST_POSE, from anatomy (palmar abduction ~40 degrees, flexion plane turned 45-60 degrees to "
        "the palm, MCP and IP slightly flexed; sources there).",
    )
    tip_radius_m: float | None = Field(
        None, ge=0, le=0.02,
        description="Radius of the rounded fingertip in the fit's model of a refined tip landmark (the outline's end, "
        "nearer the camera than the tip keypoint when the finger points away; see dppipe.vision.handmodel._silhouette_tips). "
        "Default: 0.008 (half an adult distal finger breadth, ~16 mm) where tip_refine is on, else 0 (MediaPipe's own tip "
        "is no outline end).",
    )
    w_smooth: float = Field(1.0, ge=0, description="Weight of the temporal-smoothness term (joint accelerations).")
    sigma_accel_m: float = Field(
        0.0025, gt=0,
        description="Acceleration scale in metres per frame squared (0.0025: hand_video wrist-depth jitter 3.1x lower than raw; 0.004: 2.7x).",
    )
    w_prior: float = Field(1.0, ge=0, description="Weight of the soft joint limits.")
    iterations: int | None = Field(
        None, ge=1, le=200,
        description="Levenberg-Marquardt iterations at most. Default: 8 with stereo (the same six-keypoint error as 25 on "
        "synthesized demos, a third of the cost), 25 otherwise (mono depth converges more slowly: hand_video wrist-depth "
        "jitter 4.5 mm after 8, 3.3 mm after 25).",
    )
    max_norm_error: float = Field(
        0.35, gt=0, description="A frame whose RMS reprojection error exceeds this fraction of its palm length is invalid."
    )
    fill_gaps: int = Field(
        0, ge=0, description="Interpolate runs of at most this many invalid frames (0 = never); filled frames are flagged."
    )

    def refine_tips(self, stereo: bool) -> bool:
        return self.tip_refine if self.tip_refine is not None else stereo

    def hands_per_frame(self) -> int:
        return self.num_hands if self.num_hands is not None else (1 if self.hand == "auto" else 2)

    @model_validator(mode="after")
    def _check(self):
        if self.backend == "vitra-import" and not self.vitra:
            raise ValueError("backend 'vitra-import' needs 'vitra': a VITRA-1M episode .npy or a folder of them")
        if self.hand_model == "mano" and not self.mano:
            raise ValueError("hand_model 'mano' needs 'mano': the MANO_RIGHT.pkl (a name under $DPPIPE_MODELS or a path)")
        return self

    def weights(self, stereo: bool = False, depth: bool = False):
        """The fit's weights for a stereo episode, an RGB-D one (`depth`) or mono video without depth."""
        from dppipe.vision.handmodel import FitWeights

        bone_dir = self.w_bone_dir_stereo if stereo else self.w_bone_dir if depth else self.w_bone_dir_mono
        return FitWeights(
            reproj=self.w_reproj, sigma_px=self.sigma_px_stereo if stereo else self.sigma_px, depth=self.w_depth, sigma_depth_m=self.sigma_depth_m,
            bone_dir=bone_dir, sigma_dir=self.sigma_dir, smooth=self.w_smooth,
            sigma_accel_m=self.sigma_accel_m, prior=self.w_prior,
            iterations=self.iterations if self.iterations is not None else (8 if stereo else 25),
            max_norm_error=self.max_norm_error,
            thumb=self.w_thumb_stereo if stereo else 1.0,
            thumb_rest=self.w_thumb_rest_stereo if stereo and self.hand_model == "skeleton" else 0.0,
            thumb_hidden_drop=self.thumb_hidden_drop,
            thumb_rest_pose=tuple(float(np.radians(a)) for a in self.thumb_rest_deg),
            tip_radius_m=self.tip_radius_m if self.tip_radius_m is not None else (0.008 if self.refine_tips(stereo) else 0.0),
        )  # fmt: skip


def _source_file(src, episode: str | None) -> str:
    """The episode's video as the user named it (the left view's with stereo; inside its folder for a folder
    episode), else the episode's name."""
    from stages.ingest import SIDECAR_IN_FOLDER

    files = src.artifact.attrs.get("source_files") or {}
    folder = (files.get("sidecar") or {}).get("name") == SIDECAR_IN_FOLDER
    for role in ("video", "left", "rgb"):
        if isinstance(files.get(role), dict) and files[role].get("name"):
            return f"{episode}/{files[role]['name']}" if folder and episode else str(files[role]["name"])
    return str(episode or "episode")


def rejection_note(fit, where: str, K: np.ndarray, size: tuple[int, int], stereo: bool, depth: bool,
                   max_norm_error: float) -> str | None:
    """One line saying how many detected frames the fit's norm check (`max_norm_error`) made invalid and why,
    or None when it rejected none (mirrored detections are counted apart, in `mirrored_fraction`). Such frames
    had a hand the detector found; they are dropped because the fitted hand does not reproject onto its
    landmarks. With mono video a wrong focal length can do that (it bends the hand's perspective out of the
    fixed shape's reach: on labelled images a guess of 0.41 image widths did, before the mono shape came from
    the lifted landmarks); with stereo, views that disagree."""
    rej = np.asarray(fit.rejected, bool) if fit.rejected is not None else np.zeros(len(fit.valid), bool)
    if not rej.any():
        return None
    fitted = int(np.isfinite(fit.norm_error).sum())
    med = float(np.median(fit.norm_error[rej]))
    fx, w = float(K[0, 0]), float(size[0])
    if stereo:
        hint = ("the views' landmarks do not meet in one hand (a hand hidden or misdetected in a view, or a wrong "
                "stereo calibration)")
    else:
        hint = (f"the sidecar's focal length is fx = {fx:.0f} px ({fx / w:.2f} image widths): if it is a guess, "
                "give the camera's calibrated intrinsics")  # fmt: skip
        if depth:
            hint += " (and check the depth images' registration)"
    return (f"{where}: {int(rej.sum())} of {fitted} detected frames rejected: reprojection error above "
            f"{max_norm_error:g} palm lengths (median {med:.2f}); {hint}")


def _vitra_files(p: Params) -> list[Path]:
    root = _resolve(p.vitra)
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise ConfigError(f"vitra: {root} is neither a VITRA .npy nor a folder")
    files = sorted(root.glob("*.npy"))
    if not files:
        raise ConfigError(f"vitra: {root} holds no .npy annotation")
    return files


@register
class HandTrack(Stage):
    name = "hand_track"
    version = "8"  # 2: mirrored detections invalid, fist-safe initial angles; 3: stereo fit models refined tips as outline ends (tip_radius_m), sigma_px_stereo 1.5, no stereo bone-direction term, thumb metacarpal lower bound, w_thumb_stereo, output finger_visibility; 4: output palm (one-view palm solves where the fit is invalid); 5: output palm_dir; 6: stereo thumb rest-pose prior where the palm hides the thumb (w_thumb_rest_stereo); 7: no handedness when no hand is seen; 8: mono shape proportions from the lifted landmarks, no mono bone-direction term (w_bone_dir_mono), frames the norm check rejects counted, named in a warning
    Params = Params
    mode = "episode"
    doc = "Six hand keypoints (T, 6, 3) and 21 joints in the world frame from a fixed-shape hand model."
    slots = {"source": Slot(default="ingest", doc="the episode's frames and calibration")}

    def outputs(self, p: Params) -> dict[str, ArraySpec]:
        out = {
            "joints": ArraySpec("float32", ("T", 21, 3), doc="world frame, metres, OpenPose order; NaN where invalid"),
            "keypoints": ArraySpec("float32", ("T", 6, 3), doc="wrist + 5 fingertips, world frame; NaN where invalid"),
            "valid": ArraySpec("bool", ("T",), doc="a hand was found and the model fits it"),
            "confidence": ArraySpec("float32", ("T",), doc="0..1: detector score times fit agreement; 0 where invalid"),
            "joints_cam": ArraySpec("float32", ("T", 21, 3), doc="camera (left) frame; NaN where invalid"),
            "shape": ArraySpec("float32", (20,), doc="the sequence's bone lengths (m); NaN if no hand was ever seen"),
        }
        if p.fill_gaps > 0:
            out["interpolated"] = ArraySpec("bool", ("T",), doc="frames filled by interpolation (fill_gaps)")
        if p.backend == "mediapipe":
            out["finger_visibility"] = ArraySpec(
                "float32", ("T", 5),
                doc="[thumb, index, middle, ring, pinky] 0..1: share of the digit's distal part whose colour is the "
                "hand's skin, best view (dppipe.vision.hands.finger_skin_share); low: covered, mostly by the grasped "
                "object; blind to a digit hidden behind the hand itself; 0 where invalid",
            )  # fmt: skip
            out["palm"] = ArraySpec(
                "float32", ("T", 3),
                doc="the palm's centre (mean of wrist and finger MCPs), world frame: the fit's where valid, elsewhere "
                "from any left-view detection (mirrored or unseen by the right view) by a perspective-n-point solve "
                "against the sequence's palm layout (dppipe.vision.grasp.palm_pnp: right in direction, centimetres "
                "off in depth); NaN where none",
            )  # fmt: skip
            out["palm_dir"] = ArraySpec(
                "float32", ("T", 3),
                doc="unit vector from the wrist to the palm's centre, world frame: the fit's where valid, elsewhere "
                "across the line of sight from the left view's wrist pixel (dppipe.vision.grasp.palm_direction: "
                "the hand's turn in the image); NaN where none",
            )  # fmt: skip
        return out

    def backend(self, p: Params) -> Backend:
        if p.backend == "vitra-import":
            from dppipe.manifest import sha256_hex

            files = "".join(f"{f.name}:{_file_digest(f)};" for f in _vitra_files(p))
            return Backend(name="vitra-import", digest=sha256_hex(files))
        from dppipe.vision.models import hand_landmarker_model

        path = _resolve(p.model)
        if path.is_dir():
            path, _ = hand_landmarker_model(path)
        if not path.is_file():
            # not fetched yet: planning still works; running fails per episode, saying to fetch it, and
            # once fetched the model's digest makes a new key
            return Backend(name="mediapipe", digest=None)
        digest = _file_digest(path)
        if p.hand_model == "mano":
            from dppipe.manifest import sha256_hex

            mp = _resolve(p.mano)
            if not mp.is_file():
                raise ConfigError(f"mano: {mp} does not exist (download MANO_RIGHT.pkl from mano.is.tue.mpg.de)")
            digest = sha256_hex(f"{digest}|mano:{_file_digest(mp)}")
        return Backend(name="mediapipe", digest=digest)

    def run(self, ctx: Context) -> Outputs:
        p: Params = ctx.params
        from dppipe.io.video import open_source

        src = open_source(ctx.inputs["source"])
        if p.backend == "vitra-import":
            return self._vitra(p, src, ctx)
        return self._mediapipe(p, src, ctx)

    # --- mediapipe + the fixed-shape fit ----------------------------------------------------------------
    def _mediapipe(self, p: Params, src, ctx: Context) -> Outputs:
        from dppipe.vision import handmodel as hm
        from dppipe.vision import hands as H

        T = src.n_frames
        model_path = _resolve(p.model)
        if model_path.is_dir():
            model_path = model_path / "hand_landmarker.task"
        if not model_path.is_file():
            raise StageError(
                f"episode {ctx.episode}: no HandLandmarker model at {model_path}; run `dppipe models fetch` "
                "(it builds one into $DPPIPE_MODELS, default ./models) or set params.model to a .task file"
            )
        bad = set(src.bad_frames)
        dist = src.sidecar.intrinsics.distortion
        stereo = src.layout in ("stereo_sbs", "stereo_pair")
        n_views = 2 if stereo else 1

        def prog(view_i):
            return lambda f, msg: ctx.progress(0.6 * (view_i + f) / n_views, msg)

        def frames(view):
            return ((i, fr) for i, fr in src.frames(view) if i not in bad)

        nh = p.hands_per_frame()
        left = H.detect_video(frames("left"), T, src.fps, model_path, nh, prog(0), "left", p.refine_tips(stereo))
        for cs in left:
            for c in cs:
                c.uv = H.undistort_px(c.uv, src.K, dist)
                if c.uv_detector is not None:
                    c.uv_detector = H.undistort_px(c.uv_detector, src.K, dist)
        right = K_r = T_rl = None
        depth_xyz = None
        if stereo:
            st = src.stereo
            if st is None:
                raise StageError(f"episode {ctx.episode}: layout '{src.layout}' but the sidecar has no stereo calibration")
            try:
                T_rl = st.T()
            except (TypeError, ValueError) as exc:
                raise StageError(f"episode {ctx.episode}: stereo calibration unusable (baseline?): {exc}") from exc
            K_r = src.K_right
            right = H.detect_video(frames("right"), T, src.fps, model_path, nh, prog(1), "right", p.refine_tips(stereo))
            rdist = st.right_intrinsics.distortion if st.right_intrinsics is not None else dist
            for cs in right:
                for c in cs:
                    c.uv = H.undistort_px(c.uv, K_r, rdist)
        elif src.layout == "rgbd":
            track = H.select_track(left, p.hand)
            depth_xyz = np.full((T, 21, 3), np.nan)
            for i, d in src.depth_frames():
                if i < T and track[i] is not None and i not in bad:
                    c = track[i]  # depth at the detector's tips, inside the fingers, not at the skin's edge
                    depth_xyz[i] = H.lift_depth(c.uv if c.uv_detector is None else c.uv_detector, d, src.K)

        res = H.track_from_candidates(
            left, src.K, right, K_r, T_rl, depth_xyz=depth_xyz, side=p.hand, model=p.hand_model,
            mano_path=_resolve(p.mano) if p.mano else None, weights=p.weights(stereo, depth_xyz is not None),
            both_views=p.both_views,
            mirror_margin=p.mirrored_margin,
            progress=lambda f, m: ctx.progress(0.6 + 0.4 * f, m),
        )  # fmt: skip
        fit = res.fit
        if p.fill_gaps > 0:
            fit = hm.interpolate_gaps(fit, p.fill_gaps)
        joints_cam = fit.joints
        Tw = src.T_world_from_cam  # (T, 4, 4)
        joints = np.einsum("tij,tkj->tki", Tw[:, :3, :3], joints_cam) + Tw[:, None, :3, 3]
        arrays = {
            "joints": joints.astype(np.float32),
            "keypoints": joints[:, list(hm.KP6)].astype(np.float32),
            "valid": fit.valid.copy(),
            "confidence": np.where(fit.valid, fit.confidence, 0).astype(np.float32),
            "joints_cam": joints_cam.astype(np.float32),
            "shape": (fit.shape if res.detected.any() else np.full(20, np.nan)).astype(np.float32),
            "finger_visibility": np.where((fit.valid & ~fit.interpolated)[:, None], np.nan_to_num(res.finger_skin), 0).astype(np.float32),
        }
        if p.fill_gaps > 0:
            arrays["interpolated"] = fit.interpolated.copy()
        arrays["palm"], arrays["palm_dir"] = self._palm(fit, res, src.K, Tw)
        raw_bones = hm.bone_lengths(res.raw_world)
        with np.errstate(invalid="ignore"):
            raw_cv = float(np.nanmean(np.nanstd(raw_bones, 0) / np.nanmean(raw_bones, 0))) if res.detected.any() else None
        metrics = {
            "detection_rate": float(res.detected.mean()) if T else 0.0,
            "detection_rate_right": float(res.detected_right.mean()) if res.detected_right is not None else None,
            "valid_fraction": float(fit.valid.mean()) if T else 0.0,
            "reproj_px_median": float(np.nanmedian(fit.reproj_px)) if np.isfinite(fit.reproj_px).any() else None,
            "bone_cv_raw": raw_cv,
            "mirrored_fraction": float(res.mirrored.mean()) if T and res.mirrored is not None else 0.0,
            "interpolated_frames": int(fit.interpolated.sum()),
            "rejected_frames": int(fit.rejected.sum()),
            "rejected_norm_error_median": float(np.median(fit.norm_error[fit.rejected])) if fit.rejected.any() else None,
        }
        note = rejection_note(fit, _source_file(src, ctx.episode), src.K, src.size, stereo, depth_xyz is not None,
                              p.max_norm_error)
        if note:
            sys.stderr.write(f"hand_track: warning: {note}\n")
            sys.stderr.flush()
        attrs = {
            "hand_model": p.hand_model,
            "handedness": fit.handedness if res.handedness_source != "none" else None,  # none: no hand was seen
            "handedness_source": res.handedness_source,
            "handedness_info": res.handedness_info,
            "scale_source": res.shape.scale_source,
            "backend": "mediapipe",
            "palm_dirs": np.asarray(res.shape.palm_dirs).round(6).tolist(),
            "interpolated": bool(fit.interpolated.any()),
            "warnings": [note] if note else [],
        }
        return Outputs(arrays=arrays, attrs=attrs, metrics=metrics)

    @staticmethod
    def _palm(fit, res, K, Tw) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) world each: the palm's centre and the wrist-to-centre direction, the fit's where valid, a
        one-view palm solve from the left view's detection elsewhere (see the `palm` and `palm_dir` outputs)."""
        from dppipe.vision import grasp

        pal = list(grasp.PALM_JOINTS)
        trusted = fit.valid & ~fit.interpolated
        with np.errstate(invalid="ignore"):
            cam = np.where(fit.valid[:, None], fit.joints[:, pal].mean(1), np.nan)
            d = cam - fit.joints[:, 0]
            d = d / np.linalg.norm(d, axis=1, keepdims=True)
        tmpl = grasp.palm_template(fit.joints, trusted)
        if tmpl is not None and res.uv_left is not None:
            pnp = grasp.palm_pnp(res.uv_left, tmpl, K)
            cam = np.where(fit.valid[:, None], cam, pnp)
            d = np.where(fit.valid[:, None], d, grasp.palm_direction(res.uv_left, pnp, K))
        world = np.einsum("tij,tj->ti", Tw[:, :3, :3], cam) + Tw[:, :3, 3]
        dworld = np.einsum("tij,tj->ti", Tw[:, :3, :3], d)
        return world.astype(np.float32), dworld.astype(np.float32)

    # --- VITRA-1M annotations -----------------------------------------------------------------------------
    def _vitra(self, p: Params, src, ctx: Context) -> Outputs:
        from dppipe.vision import vitra as V
        from dppipe.vision.handmodel import KP6

        files = _vitra_files(p)
        want = src.sidecar.meta.get("vitra_annotation")
        if len(files) == 1:
            path = files[0]
        else:
            names = {f.name: f for f in files}
            pick = str(want) if want else f"{ctx.episode}.npy"
            if pick not in names:
                raise StageError(f"episode {ctx.episode}: no VITRA annotation '{pick}' in {files[0].parent}; it has {sorted(names)[:8]}")
            path = names[pick]
        vh = V.import_hand(path, p.hand, p.mirror_left)
        T = src.n_frames
        cam = np.full((T, 21, 3), np.nan, np.float32)
        valid = np.zeros(T, bool)
        for t, f in enumerate(vh.frames):
            if 0 <= f < T and vh.valid[t]:
                cam[f] = vh.joints_cam[t]
                valid[f] = True
        if not valid.any():
            raise StageError(f"episode {ctx.episode}: {path.name} has no kept frame of the {vh.hand} hand inside the video's {T} frames")
        Tw = src.T_world_from_cam.copy()
        if vh.mirrored:
            Tw = V.MIRROR4 @ Tw @ V.MIRROR4
        joints = np.einsum("tij,tkj->tki", Tw[:, :3, :3], cam) + Tw[:, None, :3, 3]
        arrays = {
            "joints": joints.astype(np.float32),
            "keypoints": joints[:, list(KP6)].astype(np.float32),
            "valid": valid,
            "confidence": valid.astype(np.float32),
            "joints_cam": cam,
            "shape": vh.shape.astype(np.float32),
        }
        if p.fill_gaps > 0:
            arrays["interpolated"] = np.zeros(T, bool)  # imported labels are never filled in
        attrs = {
            "hand_model": "vitra",
            "handedness": "right" if vh.mirrored else vh.hand,
            "handedness_source": "vitra",
            "vitra_hand": vh.hand,
            "mirrored": vh.mirrored,
            "backend": "vitra-import",
            "annotation": path.name,
            "interpolated": False,
        }
        return Outputs(arrays=arrays, attrs=attrs, metrics={"valid_fraction": float(valid.mean())})
