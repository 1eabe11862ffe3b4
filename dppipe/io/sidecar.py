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

# What a real camera can be; values outside these ranges are typing errors or unit mix-ups, refused at the door.
MAX_IMAGE_SIDE = 16384  # pixels
FPS_RANGE = (0.1, 1000.0)  # frames per second: a slow time-lapse to a high-speed camera
FOCAL_RANGE = (0.05, 50.0)  # focal length / image width: a ~170 degree to a ~1 degree field of view
BASELINE_RANGE_M = (0.001, 2.0)  # stereo baseline
MAX_TRANSLATION_M = 1000.0  # camera poses
RIGID_TOLERANCE = 2e-3  # |R^T R - I| and |det R - 1| of a pose's rotation


def check_rigid(T: np.ndarray, what: str) -> None:
    """Raise ValueError unless every 4x4 in T (4x4 or (N, 4, 4)) is a rigid transform in metres."""
    T = np.asarray(T, dtype=np.float64)
    T = T[None] if T.ndim == 2 else T
    if not np.isfinite(T).all():
        raise ValueError(f"{what} has non-finite entries")
    bottom = np.abs(T[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    R = T[:, :3, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((bottom > 1e-6) | (ortho > RIGID_TOLERANCE) | (np.abs(det - 1.0) > RIGID_TOLERANCE))
    if len(bad):
        i = int(bad[0])
        where = f"{what}[{i}]" if len(T) > 1 else what
        raise ValueError(f"{where} is not a rigid transform (rotation not orthonormal with det +1, or last row not "
                         f"0 0 0 1; det {det[i]:.3g}, max |R^T R - I| {ortho[i]:.3g})")
    far = np.linalg.norm(T[:, :3, 3], axis=1)
    if far.max() > MAX_TRANSLATION_M:
        raise ValueError(f"{what} moves the camera {far.max():.3g} m: translations are metres, at most {MAX_TRANSLATION_M:g}")


def check_file_name(role: str, rel: str) -> None:
    """Raise ValueError unless `rel` is a path inside the sidecar's folder (relative, no '..')."""
    from pathlib import PurePosixPath, PureWindowsPath

    parts = PurePosixPath(rel.replace("\\", "/")).parts
    if not rel or PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).is_absolute() or ".." in parts:
        raise ValueError(f"files: '{role}' is '{rel}': file names are relative to the sidecar and stay inside its folder")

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
    table_plane: tuple[float, float, float, float] | None = Field(
        default=None, description="The table top as (nx, ny, nz, d), n.x + d = 0 in the world frame, n pointing up "
        "out of it (optional; mono depth-lift by geometry needs it)."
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
        for role, rel in self.files.items():
            check_file_name(role, rel)
        if self.layout.startswith("stereo") and self.stereo is None:
            raise ValueError(f"layout '{self.layout}' needs 'stereo' (baseline_m or T_right_from_left)")
        w, h = self.image_size
        if not (2 <= w <= MAX_IMAGE_SIDE and 2 <= h <= MAX_IMAGE_SIDE):
            raise ValueError(f"image_size {w}x{h} is not a camera's: each side 2-{MAX_IMAGE_SIDE} pixels")
        if not FPS_RANGE[0] <= self.fps <= FPS_RANGE[1]:
            raise ValueError(f"fps {self.fps:g} is outside the plausible {FPS_RANGE[0]:g}-{FPS_RANGE[1]:g}")
        views = [("intrinsics", self.intrinsics)]
        if self.stereo is not None and self.stereo.right_intrinsics is not None:
            views.append(("stereo.right_intrinsics", self.stereo.right_intrinsics))
        lo, hi = FOCAL_RANGE
        for what, K in views:
            for name, f in (("fx", K.fx), ("fy", K.fy)):
                if not lo * w <= f <= hi * w:
                    raise ValueError(f"{what}.{name} {f:g} px is implausible for a {w}x{h} image: focal lengths "
                                     f"are {lo * w:g}-{hi * w:g} px ({lo:g}-{hi:g} image widths)")
            if not (-w <= K.cx <= 2 * w and -h <= K.cy <= 2 * h):
                raise ValueError(f"{what} principal point ({K.cx:g}, {K.cy:g}) lies far outside the {w}x{h} image")
        if self.stereo is not None:
            if self.stereo.T_right_from_left is not None:
                check_rigid(self.stereo.T_right_from_left, "stereo.T_right_from_left")
            b = self.stereo.baseline()
            if not BASELINE_RANGE_M[0] <= b <= BASELINE_RANGE_M[1]:
                raise ValueError(f"stereo baseline {b:g} m is outside the plausible {BASELINE_RANGE_M[0]:g}-"
                                 f"{BASELINE_RANGE_M[1]:g} m (metres, not millimetres)")
        if not self.depth_scale_m <= 1.0:
            raise ValueError(f"depth_scale_m {self.depth_scale_m:g} m per depth unit is implausible (1e-3: millimetres)")
        if self.T_world_from_cam is not None:
            T = np.asarray(self.T_world_from_cam, dtype=np.float64)
            if T.shape != (4, 4) and (T.ndim != 3 or T.shape[1:] != (4, 4)):
                raise ValueError(f"T_world_from_cam must be 4x4 or (T, 4, 4); got shape {T.shape}")
            check_rigid(T, "T_world_from_cam")
        if self.table_plane is not None:
            v = np.asarray(self.table_plane, dtype=np.float64)
            if not np.isfinite(v).all() or not 0.5 < np.linalg.norm(v[:3]) < 2.0:
                raise ValueError(f"table_plane {list(self.table_plane)} needs a finite unit normal (nx, ny, nz) and offset d")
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
