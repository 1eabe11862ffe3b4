"""The calibration sidecar: one JSON file per episode, next to its video(s).

An episode folder `videos/` holds one entry per episode:

- `NAME.mp4` + `NAME.json` (layouts `mono` and `stereo_sbs`), or
- a folder `NAME/` with `episode.json` and the files it names (any layout, incl. `stereo_pair`, `rgbd`).

`docs/sidecar.schema.json` is this model's JSON schema (`dppipe sidecar-schema` prints it).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from dppipe.manifest import Frozen

SIDECAR_FORMAT = "dppipe.sidecar/1"

Layout = Literal["mono", "stereo_sbs", "stereo_pair", "rgbd"]


class Intrinsics(Frozen):
    """Pinhole intrinsics of one (the left) view, in pixels at `image_size`."""

    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    distortion: list[float] | None = Field(
        default=None, description="OpenCV distortion coefficients (k1, k2, p1, p2[, k3]); none = rectified."
    )

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


class Stereo(Frozen):
    """The right camera relative to the left. Give the baseline for a rectified pair, or the full pose."""

    baseline_m: float | None = Field(default=None, gt=0, description="Rectified pair: right = left + (b, 0, 0).")
    T_right_from_left: list[list[float]] | None = Field(default=None, description="4x4, metres.")
    right_intrinsics: Intrinsics | None = Field(default=None, description="Defaults to the left's.")

    @model_validator(mode="after")
    def _one_of(self):
        if self.baseline_m is None and self.T_right_from_left is None:
            raise ValueError("stereo needs 'baseline_m' or 'T_right_from_left'")
        if self.T_right_from_left is not None and np.asarray(self.T_right_from_left).shape != (4, 4):
            raise ValueError("T_right_from_left must be 4x4")
        return self

    def T(self) -> np.ndarray:
        if self.T_right_from_left is not None:
            return np.asarray(self.T_right_from_left, dtype=np.float64)
        T = np.eye(4)
        T[0, 3] = -float(self.baseline_m)  # a point at x in the left frame is at x - b in the right frame
        return T

    def baseline(self) -> float:
        if self.baseline_m is not None:
            return float(self.baseline_m)
        return float(np.linalg.norm(self.T()[:3, 3]))


class Prompt(Frozen):
    """A first-frame prompt for one object, as a user would draw it (pixels of the left view)."""

    name: str
    box: tuple[float, float, float, float] | None = Field(default=None, description="x0, y0, x1, y1")
    points: list[tuple[float, float]] = Field(default_factory=list, description="positive clicks (x, y)")
    negative_points: list[tuple[float, float]] = Field(default_factory=list)
    frame: int = Field(default=0, ge=0)

    @model_validator(mode="after")
    def _some(self):
        if self.box is None and not self.points:
            raise ValueError(f"prompt for '{self.name}' needs a box or points")
        if self.box is not None and not (self.box[2] > self.box[0] and self.box[3] > self.box[1]):
            raise ValueError(f"prompt box for '{self.name}' must have x1 > x0 and y1 > y0, got {self.box}")
        return self


class Sidecar(Frozen):
    """Everything about an episode that is not pixels."""

    format: Literal["dppipe.sidecar/1"] = SIDECAR_FORMAT
    layout: Layout = Field(description="mono | stereo_sbs (left|right in one frame) | stereo_pair | rgbd")
    files: dict[str, str] = Field(
        description=(
            "Role -> file name relative to the sidecar. mono/stereo_sbs: {video}; stereo_pair: {left, right}; "
            "rgbd: {rgb, depth} (folders of numbered PNG frames; depth uint16)."
        )
    )
    instruction: str = Field(min_length=1, description="The task in words, e.g. 'pick the bottle ...'.")
    fps: float = Field(gt=0)
    image_size: tuple[int, int] = Field(description="(width, height) of one view in pixels.")
    intrinsics: Intrinsics
    stereo: Stereo | None = Field(default=None, description="Required for stereo layouts.")
    depth_scale_m: float = Field(default=0.001, gt=0, description="rgbd: metres per depth unit.")
    T_world_from_cam: list[list[float]] | list[list[list[float]]] | None = Field(
        default=None, description="A 4x4 (static camera) or one 4x4 per frame; none = identity."
    )
    objects: list[str] | None = Field(default=None, description="Object names, target first (optional).")
    prompts: list[Prompt] = Field(default_factory=list, description="First-frame prompts per object.")
    meta: dict[str, str | float | int | bool] = Field(default_factory=dict, description="Free-form notes.")

    @model_validator(mode="after")
    def _check(self):
        need = {
            "mono": {"video"},
            "stereo_sbs": {"video"},
            "stereo_pair": {"left", "right"},
            "rgbd": {"rgb", "depth"},
        }[self.layout]
        missing = need - set(self.files)
        extra = set(self.files) - need
        if missing or extra:
            raise ValueError(f"layout '{self.layout}' needs files {sorted(need)}; got {sorted(self.files)}")
        if self.layout.startswith("stereo") and self.stereo is None:
            raise ValueError(f"layout '{self.layout}' needs 'stereo' (baseline_m or T_right_from_left)")
        if self.T_world_from_cam is not None:
            T = np.asarray(self.T_world_from_cam, dtype=np.float64)
            if T.shape != (4, 4) and (T.ndim != 3 or T.shape[1:] != (4, 4)):
                raise ValueError(f"T_world_from_cam must be 4x4 or (T, 4, 4); got shape {T.shape}")
        return self

    def world_from_cam(self, n_frames: int) -> np.ndarray:
        """(T, 4, 4) float64."""
        if self.T_world_from_cam is None:
            return np.repeat(np.eye(4)[None], n_frames, axis=0)
        T = np.asarray(self.T_world_from_cam, dtype=np.float64)
        if T.ndim == 2:
            return np.repeat(T[None], n_frames, axis=0)
        if len(T) != n_frames:
            raise ValueError(f"T_world_from_cam has {len(T)} poses for {n_frames} frames")
        return T
