"""Depth-lift: each object's mask becomes 128 points in the world frame, every frame.

Paper, "Observations": 128 points are sampled uniformly from each mask per frame and lifted to 3D with
depth (monocular metric depth for internet video, stereo depth for own recordings), then into the world
frame with the camera extrinsics. Depth here is one of:

- `stereo`: SGBM on the rectified pair, only inside the masks' boxes, with the disparity search range
  from the calibration (fx, baseline) and the working distance [z_min_m, z_max_m], and a left-right
  consistency check (`lr_check_px`): object pixels the right camera cannot see (typically beside the
  hand, which is nearer) have no true match and would otherwise take the hand's disparity;
- `depth-anything`: transformers' Depth Anything with a metric checkpoint (`weights`);
- `sensor`: the episode's own depth frames (layout rgbd);
- `geometry`: mono video, no learned weights: an object on the table is lifted by where its mask meets the
  table plane (the sidecar's `table_plane`, or the `table_plane` param), an object the hand carries (a
  touch during which the tracked wrist rises) moves between where it rested before and after
  (`dppipe.vision.depth.geometry_depth`, docs/mono_depth.md);
- `auto` (default): stereo for stereo episodes, sensor for rgbd, geometry for mono.

Pixels with no depth or outside the working distance are dropped, outliers removed (open3d statistical
outlier removal), then 128 points sampled (uniformly, or farthest-point sampling). An object with fewer
than `min_points` valid points in a frame is invalid there: NaN points, `valid` False. A stereo episode
whose calibration gives no baseline fails with a clear reason; nothing is guessed.
"""

from __future__ import annotations

from typing import Iterator, Literal

import numpy as np
from pydantic import Field, model_validator

from dppipe.errors import StageError
from dppipe.manifest import Backend, Frozen
from dppipe.stage import ArraySpec, Context, Outputs, Slot, Stage, register
from dppipe.vision.depth import GeometryConfig


class Params(Frozen):
    backend: Literal["auto", "stereo", "depth-anything", "sensor", "geometry"] = Field(
        "auto", description="stereo: SGBM on the pair; depth-anything: monocular metric depth; sensor: RGB-D; "
        "geometry: mono, from the table plane and the hand; auto: stereo, sensor or geometry by the episode's layout."
    )
    weights: str | None = Field(None, description="depth-anything: a folder name under $DPPIPE_MODELS (or a path).")
    table_plane: tuple[float, float, float, float] | None = Field(
        None, description="geometry: the table top (nx, ny, nz, d), n.x + d = 0 in the world frame, n up; "
        "none: the sidecar's table_plane."
    )
    geometry: GeometryConfig = Field(GeometryConfig(), description="geometry: when an object counts as carried.")

    # --- working distance (sets the stereo disparity range; depths outside it are rejected) ---
    z_min_m: float = Field(0.2, gt=0, description="Nearest expected object depth (m).")
    z_max_m: float = Field(1.5, gt=0, description="Farthest expected object depth (m).")

    # --- sampling ---
    sampling: Literal["uniform", "fps"] = Field(
        "uniform", description="uniform (paper) or farthest-point sampling of the 128 points."
    )
    min_points: int = Field(16, ge=4, description="Fewer valid points than this make the object invalid in a frame.")
    erode_px: int = Field(
        2, ge=0, description="Erode masks by up to this many pixels first (edges see the background); less where "
        "that would drop over half of a small mask."
    )
    outlier_neighbors: int = Field(16, ge=2, description="open3d statistical outlier removal: neighbours.")
    outlier_std: float = Field(2.0, gt=0, description="open3d statistical outlier removal: std ratio.")
    seed: int = Field(0, description="Seed of the point sampling (per frame and object).")

    # --- stereo matching ---
    block_size: int = Field(5, ge=3, le=11, description="stereo: SGBM block size (odd).")
    roi_margin_px: int = Field(8, ge=0, description="stereo: pixels added around each mask's box.")
    lr_check_px: float | None = Field(
        1.0, gt=0, description="stereo: left-right consistency check; a left pixel keeps its disparity only if "
        "matching the right view against the left gives the same within this many pixels (drops pixels the right "
        "camera cannot see, e.g. beside the hand, which otherwise take the hand's depth). None: off (faster)."
    )

    @model_validator(mode="after")
    def _check(self):
        if self.z_max_m <= self.z_min_m:
            raise ValueError(f"z_max_m ({self.z_max_m}) must exceed z_min_m ({self.z_min_m})")
        if self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd, got {self.block_size}")
        if self.backend == "depth-anything" and not self.weights:
            raise ValueError("backend 'depth-anything' needs 'weights' (a folder under $DPPIPE_MODELS or a path)")
        return self


@register
class DepthLift(Stage):
    name = "depth_lift"
    version = "3"  # 2: left-right consistency check (lr_check_px); 3: auto and geometry backends, hand slot
    Params = Params
    mode = "episode"
    doc = "Object points (T, K, 128, 3) in the world frame from masks and depth, with validity."
    slots = {
        "source": Slot(default="ingest", doc="the episode's frames and calibration"),
        "masks": Slot(default="segment", doc="object masks (T, K, H, W), validity and names"),
        "hand": Slot(default="hand_track", optional=True,
                     doc="geometry: the tracked hand (joints_cam, valid), which tells when an object is carried"),
    }

    def outputs(self, p: Params) -> dict[str, ArraySpec]:
        return {
            "points": ArraySpec("float32", ("T", "K", 128, 3), doc="world frame, metres; NaN where invalid"),
            "valid": ArraySpec("bool", ("T", "K"), doc="enough valid depth for the object in that frame"),
            "interpolated": ArraySpec(
                "bool", ("T", "K"), doc="the mask behind these points was filled across lost frames (segment fill_gaps)"
            ),
        }

    def backend(self, p: Params) -> Backend:
        digest = None
        if p.backend == "depth-anything":
            from dppipe.vision.backends import check_weights, weights_digest

            digest = weights_digest(check_weights("depth-anything", p.weights))
        return Backend(name=p.backend, digest=digest)

    def run(self, ctx: Context) -> Outputs:
        from dppipe.io.video import open_source
        from dppipe.vision import depth as D

        p: Params = ctx.params
        src = open_source(ctx.inputs["source"])
        seg = ctx.inputs["masks"]
        masks = seg.array("masks")
        valid = seg.array("valid")
        names = list(seg.attrs.get("names") or [])
        T = src.n_frames
        w, h = src.size
        if masks.shape[0] != T or masks.shape[2:] != (h, w):
            raise StageError(
                f"episode {ctx.episode}: masks are {masks.shape} but the source has {T} frames of {w}x{h}"
            )
        cfg = D.LiftConfig(
            sampling=p.sampling, min_points=p.min_points, erode_px=p.erode_px,
            outlier_neighbors=p.outlier_neighbors, outlier_std=p.outlier_std,
        )
        backend = self.resolve(p.backend, src.layout)
        if backend == "geometry":
            frames, carried = self._geometry_frames(p, src, masks, valid, ctx)
        else:
            frames, carried = self._depth_frames(p, backend, src, valid, ctx.episode), None
        points, ok, stats = D.lift_episode(
            masks, valid, frames, src.T_world_from_cam, cfg, seed=p.seed, progress=ctx.progress
        )
        if carried is not None:
            stats["carried_object_frames"] = int((carried & ok).sum())
        stats["valid_fraction_per_object"] = {n: float(ok[:, k].mean()) for k, n in enumerate(names)}
        interp = seg.array("interpolated") if seg.has("interpolated") else np.zeros_like(valid)
        interp = interp & ok
        stats["interpolated_object_frames"] = int(interp.sum())
        return Outputs(
            arrays={"points": points, "valid": ok, "interpolated": interp},
            attrs={"names": names, "backend": backend, "interpolated": bool(interp.any())},
            metrics=stats,
        )

    @staticmethod
    def resolve(backend: str, layout: str | None) -> str:
        """The backend `auto` stands for on an episode of this layout."""
        if backend != "auto":
            return backend
        return "stereo" if layout in ("stereo_sbs", "stereo_pair") else "sensor" if layout == "rgbd" else "geometry"

    def refuses(self, params, layout: str, fields: frozenset[str] = frozenset()) -> str | None:
        stereo = layout in ("stereo_sbs", "stereo_pair")
        backend = self.resolve(params.backend, layout)
        mono = ("'geometry' (the table plane and the hand) or 'depth-anything' (monocular metric depth, weights "
                "from a local path)")
        if backend == "stereo" and not stereo:
            use = "'sensor' (its own depth frames) or " + mono if layout == "rgbd" else mono
            return f"backend 'stereo' needs a stereo episode; use backend {use}"
        if backend == "sensor" and layout != "rgbd":
            return f"backend 'sensor' needs an rgbd episode; use backend {'stereo' if stereo else mono}"
        if backend == "geometry" and params.table_plane is None and "table_plane" not in fields:
            return ("backend 'geometry' needs the table plane: add 'table_plane' (nx, ny, nz, d in the world frame) "
                    "to the sidecar or to depth_lift's params, or use backend 'depth-anything' (weights from a local path)"
                    + (" or 'stereo'" if stereo else " or 'sensor'" if layout == "rgbd" else ""))
        return None

    def _geometry_frames(self, p: Params, src, masks: np.ndarray, valid: np.ndarray, ctx: Context):
        from dppipe.vision import depth as D

        plane = p.table_plane if p.table_plane is not None else src.sidecar.table_plane
        if plane is None:
            raise StageError(f"episode {ctx.episode}: backend 'geometry' needs the table plane; the sidecar has no "
                             "'table_plane' and depth_lift's params give none")
        T = src.n_frames
        Tw = src.T_world_from_cam
        planes = [D.plane_in_camera(plane, Tw[t]) for t in range(T)]
        hand = ctx.inputs.get("hand")
        joints = hv = None
        if hand is not None and hand.has("joints_cam"):
            joints = hand.array("joints_cam").astype(np.float64)
            hv = hand.array("valid").astype(bool)
            if joints.shape[0] != T:
                raise StageError(f"episode {ctx.episode}: the hand has {joints.shape[0]} frames, the source {T}")
        depth_of, carried = D.geometry_depth(masks, valid, src.K, planes, joints, hv, p.geometry)
        zr = (p.z_min_m, p.z_max_m)
        K = src.K

        def gen():
            for t in range(T):
                if t in src.bad_frames or not valid[t].any():
                    continue
                ks = [k for k in range(valid.shape[1]) if valid[t, k]]
                yield t, (lambda pix, t=t, ks=ks: [D.points_from_depth(depth_of(t, k), q, K, zr) for k, q in zip(ks, pix)])

        return gen(), carried

    def _depth_frames(self, p: Params, backend: str, src, valid: np.ndarray, episode) -> Iterator:
        from dppipe.vision import depth as D

        K = src.K
        zr = (p.z_min_m, p.z_max_m)
        want = valid.any(axis=1)
        if backend == "stereo":
            st = src.stereo
            if st is None or src.layout not in ("stereo_sbs", "stereo_pair"):
                raise StageError(
                    f"episode {episode}: backend 'stereo' needs a stereo episode with a calibrated baseline; "
                    f"layout is '{src.layout}'" + ("" if st is not None else " and the sidecar has no 'stereo'")
                    + "; use backend depth-anything or sensor"
                )
            try:
                T_rl = st.T()
            except (TypeError, ValueError) as exc:
                raise StageError(f"episode {episode}: stereo calibration unusable: {exc}") from exc
            right = st.right_intrinsics
            geo = D.StereoDepth(
                K, T_rl, src.size, zr, K_right=src.K_right,
                dist_left=src.sidecar.intrinsics.distortion,
                dist_right=(right.distortion if right is not None else src.sidecar.intrinsics.distortion),
                roi_margin_px=p.roi_margin_px, sgbm=D.SGBMConfig(block_size=p.block_size, lr_check_px=p.lr_check_px),
            )

            def gen():
                for t, left, rgt in src.stereo_frames():
                    if t in src.bad_frames or not want[t]:
                        continue
                    yield t, (lambda pix, L=left, R=rgt: geo.points_for_pixels(L, R, pix))

            return gen()
        if backend == "sensor":
            if src.layout != "rgbd":
                raise StageError(f"episode {episode}: backend 'sensor' needs an rgbd episode; layout is '{src.layout}'")

            def gen():
                for t, depth in src.depth_frames():
                    if t in src.bad_frames or not want[t]:
                        continue
                    yield t, (lambda pix, d=depth: [D.points_from_depth(d, q, K, zr) for q in pix])

            return gen()
        model = D.DepthAnythingMetric(p.weights)

        def gen():
            for t, rgb in src.frames("left"):
                if t in src.bad_frames or not want[t]:
                    continue
                depth = model.predict(rgb)
                yield t, (lambda pix, d=depth: [D.points_from_depth(d, q, K, zr) for q in pix])

        return gen()
