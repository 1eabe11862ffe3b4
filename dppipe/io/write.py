"""Write videos (H.264 mp4 through PyAV) and sidecars."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

import numpy as np


def write_mp4(path: str | Path, frames: Iterable[np.ndarray], fps: float, crf: int = 18, preset: str = "veryfast") -> int:
    """Write RGB uint8 frames (H, W, 3) as H.264 (yuv420p). Deterministic for the same frames.
    Returns the number of frames written."""
    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with av.open(str(path), mode="w") as container:
        stream = None
        for frame in frames:
            frame = np.ascontiguousarray(frame, dtype=np.uint8)
            if stream is None:
                h, w = frame.shape[:2]
                if w % 2 or h % 2:
                    raise ValueError(f"{path.name}: H.264 needs even frame sizes, got {w}x{h}")
                from fractions import Fraction

                stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
                stream.width, stream.height = w, h
                stream.pix_fmt = "yuv420p"
                stream.options = {"crf": str(crf), "preset": preset, "threads": "1"}
                stream.thread_count = 1
            vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
            vf.pts = n
            for packet in stream.encode(vf):
                container.mux(packet)
            n += 1
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
    return n


def write_sidecar(path: str | Path, sidecar) -> None:
    """Write a Sidecar model (or dict) as indented JSON."""
    data = sidecar.model_dump(mode="json", exclude_none=True) if hasattr(sidecar, "model_dump") else sidecar
    Path(path).write_text(json.dumps(data, indent=1) + "\n")
