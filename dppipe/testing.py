"""Factories for tests: tiny synthetic episodes, a test stage that writes slowly, one-call ingest.

Everything here is deterministic and needs no file outside the test's own folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np

from dppipe.io.sidecar import Intrinsics, Prompt, Sidecar, Stereo
from dppipe.io.write import write_mp4, write_sidecar


def synthetic_frames(n: int, w: int, h: int, seed: int = 0, disparity: float = 0.0) -> list[np.ndarray]:
    """A textured background with a red disc moving left to right; `disparity` shifts it (right view)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = (rng.integers(60, 120, size=(h // 8 + 1, w // 8 + 1, 3), dtype=np.uint8)
            .repeat(8, 0).repeat(8, 1)[:h, :w])
    out = []
    r = max(3, min(w, h) // 8)
    for t in range(n):
        img = base.copy()
        cx = w * (0.25 + 0.5 * t / max(1, n - 1)) - disparity
        cy = h * 0.5
        disc = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
        img[disc] = (220, 30, 30)
        out.append(img)
    return out


def make_episode(
    folder: str | Path,
    name: str = "ep0",
    layout: Literal["mono", "stereo_sbs", "stereo_pair", "rgbd"] = "mono",
    n_frames: int = 8,
    size: tuple[int, int] = (64, 48),
    fps: float = 30.0,
    instruction: str = "pick the ball and place it in the bowl",
    seed: int = 0,
    baseline_m: float | None = 0.12,
    flat: bool | None = None,
) -> Path:
    """Write one episode in `folder` and return its sidecar path.

    mono and stereo_sbs are written flat (`NAME.mp4` + `NAME.json`) unless `flat=False`; the other
    layouts as a folder `NAME/` with `episode.json`.
    """
    folder = Path(folder)
    w, h = size
    fx = 0.8 * w
    intr = Intrinsics(fx=fx, fy=fx, cx=w / 2, cy=h / 2)
    flat = layout in ("mono", "stereo_sbs") if flat is None else flat
    ep_dir = folder if flat else folder / name
    ep_dir.mkdir(parents=True, exist_ok=True)
    left = synthetic_frames(n_frames, w, h, seed)
    stereo = Stereo(baseline_m=baseline_m) if baseline_m else None
    r = max(3, min(w, h) // 8)
    prompts = [Prompt(name="ball", box=(w * 0.25 - r - 2, h * 0.5 - r - 2, w * 0.25 + r + 2, h * 0.5 + r + 2))]
    if layout == "mono":
        files = {"video": f"{name}.mp4" if flat else "video.mp4"}
        write_mp4(ep_dir / files["video"], left, fps)
    elif layout == "stereo_sbs":
        d = fx * 0.12 / 0.5
        right = synthetic_frames(n_frames, w, h, seed, disparity=d)
        files = {"video": f"{name}.mp4" if flat else "video.mp4"}
        write_mp4(ep_dir / files["video"], [np.concatenate([a, b], axis=1) for a, b in zip(left, right)], fps)
    elif layout == "stereo_pair":
        d = fx * 0.12 / 0.5
        right = synthetic_frames(n_frames, w, h, seed, disparity=d)
        files = {"left": "left.mp4", "right": "right.mp4"}
        write_mp4(ep_dir / "left.mp4", left, fps)
        write_mp4(ep_dir / "right.mp4", right, fps)
    else:
        import cv2

        files = {"rgb": "rgb", "depth": "depth"}
        (ep_dir / "rgb").mkdir(exist_ok=True)
        (ep_dir / "depth").mkdir(exist_ok=True)
        for t, img in enumerate(left):
            cv2.imwrite(str(ep_dir / "rgb" / f"{t:06d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(ep_dir / "depth" / f"{t:06d}.png"), np.full((h, w), 500 + t, np.uint16))
    sc = Sidecar(
        layout=layout,
        files=files,
        instruction=instruction,
        fps=fps,
        image_size=(w, h),
        intrinsics=intr,
        stereo=stereo if layout.startswith("stereo") else None,
        objects=["ball", "bowl"],
        prompts=prompts,
    )
    path = ep_dir / (f"{name}.json" if flat else "episode.json")
    write_sidecar(path, sc)
    return path


def ingest_folder(store, folder: str | Path) -> dict[str, str]:
    """Ingest every episode in `folder`; returns {episode: source key}. Raises on the first failure."""
    from dppipe.run import run_stage
    from stages.ingest import discover

    return {ep.name: run_stage(store, "ingest", {}, source=ep) for ep in discover(folder)}
