"""Decode an episode's frames on demand from a source artifact (frames are never stored twice).

`probe_video(path)` counts frames and finds undecodable ones (used by ingest); `open_source(artifact)`
gives later stages the calibration and an iterator over RGB frames of either view.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Iterator

import numpy as np

from dppipe.errors import StageError
from dppipe.io.sidecar import Sidecar


@dataclasses.dataclass(frozen=True)
class VideoInfo:
    n_frames: int
    width: int
    height: int
    fps: float
    bad_frames: tuple[int, ...]


def _open(path: Path):
    import av

    try:
        return av.open(str(path))
    except Exception as exc:  # av raises many error types for broken files
        raise StageError(f"{path.name}: cannot open video: {exc}") from exc


def probe_video(path: str | Path) -> VideoInfo:
    """Demux and decode every packet; frames whose packet fails to decode are listed as bad."""
    import av

    path = Path(path)
    container = _open(path)
    try:
        if not container.streams.video:
            raise StageError(f"{path.name}: holds no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        pts_all: list[int] = []
        decoded: set[int] = set()
        failed_packets: list[int] = []
        width = height = 0
        try:
            for packet in container.demux(stream):
                if packet.pts is None and packet.size == 0:
                    # flush packet
                    try:
                        for fr in packet.decode():
                            decoded.add(fr.pts)
                            width, height = fr.width, fr.height
                    except av.error.FFmpegError:
                        pass
                    continue
                if packet.pts is not None:
                    pts_all.append(packet.pts)
                try:
                    for fr in packet.decode():
                        decoded.add(fr.pts)
                        width, height = fr.width, fr.height
                except av.error.FFmpegError:
                    if packet.pts is not None:
                        failed_packets.append(packet.pts)
        except av.error.FFmpegError as exc:
            if not pts_all:
                raise StageError(f"{path.name}: corrupt video, nothing decodes: {exc}") from exc
        rate = stream.average_rate or stream.guessed_rate
        fps = float(rate) if rate else 0.0
        declared = int(stream.frames or 0)  # the container's index (0: it does not say)
    finally:
        container.close()
    if not pts_all or not decoded:
        raise StageError(f"{path.name}: zero decodable frames")
    order = sorted(set(pts_all))
    if declared and len(order) < declared:
        raise StageError(f"{path.name}: the container declares {declared} frames but holds {len(order)}: "
                         "the file is truncated")
    bad = tuple(i for i, p in enumerate(order) if p not in decoded)
    if len(bad) == len(order):
        raise StageError(f"{path.name}: zero decodable frames")
    return VideoInfo(n_frames=len(order), width=width, height=height, fps=fps, bad_frames=bad)


def iter_video(path: str | Path, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """(index, HxWx3 uint8 RGB) for frames that decode; undecodable frames are skipped."""
    import av

    path = Path(path)
    container = _open(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        # frame index = rank of the frame's pts among all packet pts
        pts_sorted = sorted(p.pts for p in container.demux(stream) if p.pts is not None)
        rank = {p: i for i, p in enumerate(pts_sorted)}
        container.seek(0, stream=stream)
        for packet in container.demux(stream):
            try:
                frames = packet.decode()
            except av.error.FFmpegError:
                continue
            for fr in frames:
                i = rank.get(fr.pts)
                if i is None or i < start:
                    continue
                if stop is not None and i >= stop:
                    return
                yield i, fr.to_ndarray(format="rgb24")
    finally:
        container.close()


class Source:
    """An ingested episode: calibration plus frames decoded on demand."""

    def __init__(self, artifact):
        self.artifact = artifact
        self.sidecar: Sidecar = Sidecar.model_validate(artifact.attrs["sidecar"])
        self.n_frames: int = int(artifact.attrs["n_frames"])
        self.bad_frames: tuple[int, ...] = tuple(artifact.attrs.get("bad_frames", ()))
        self.layout = self.sidecar.layout
        self._T = None

    @property
    def name(self) -> str | None:
        return self.artifact.episode

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.sidecar.image_size)

    @property
    def K(self) -> np.ndarray:
        return self.sidecar.intrinsics.matrix()

    @property
    def K_right(self) -> np.ndarray:
        st = self.sidecar.stereo
        if st is not None and st.right_intrinsics is not None:
            return st.right_intrinsics.matrix()
        return self.K

    @property
    def stereo(self):
        return self.sidecar.stereo

    @property
    def fps(self) -> float:
        return float(self.sidecar.fps)

    @property
    def instruction(self) -> str:
        return self.sidecar.instruction

    @property
    def T_world_from_cam(self) -> np.ndarray:
        if self._T is None:
            self._T = self.artifact.array("T_world_from_cam")
        return self._T

    @property
    def views(self) -> tuple[str, ...]:
        return ("left", "right") if self.layout in ("stereo_sbs", "stereo_pair") else ("left",)

    def frames(self, view: str = "left", start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        if view not in self.views:
            raise StageError(f"episode {self.name}: layout '{self.layout}' has no '{view}' view; views: {self.views}")
        w, _h = self.size
        if self.layout == "mono":
            yield from iter_video(self.artifact.file_path("video.mp4"), start, stop)
        elif self.layout == "stereo_sbs":
            for i, fr in iter_video(self.artifact.file_path("video.mp4"), start, stop):
                yield i, np.ascontiguousarray(fr[:, :w] if view == "left" else fr[:, w : 2 * w])
        elif self.layout == "stereo_pair":
            yield from iter_video(self.artifact.file_path(f"{view}.mp4"), start, stop)
        else:  # rgbd
            for i, p in enumerate(_frame_files(self.artifact.file_path("rgb"))):
                if i < start or (stop is not None and i >= stop):
                    continue
                img = _read_image(p)
                if img is not None:
                    yield i, img

    def stereo_frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        """(index, left, right) for frames where both views decode."""
        if self.layout == "stereo_sbs":
            w, _ = self.size
            for i, fr in iter_video(self.artifact.file_path("video.mp4"), start, stop):
                yield i, np.ascontiguousarray(fr[:, :w]), np.ascontiguousarray(fr[:, w : 2 * w])
            return
        if self.layout != "stereo_pair":
            raise StageError(f"episode {self.name}: layout '{self.layout}' is not stereo")
        right = self.frames("right", start, stop)
        pending: dict[int, np.ndarray] = {}
        for i, left in self.frames("left", start, stop):
            while i not in pending:
                try:
                    j, r = next(right)
                except StopIteration:
                    return
                if j >= i:
                    pending[j] = r
                if j > i:
                    break
            if i in pending:
                yield i, left, pending.pop(i)

    def frame(self, i: int, view: str = "left") -> np.ndarray | None:
        for j, fr in self.frames(view, start=i, stop=i + 1):
            if j == i:
                return fr
        return None

    def depth_frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """rgbd only: (index, HxW float32 metres; 0 where the sensor gave nothing)."""
        if self.layout != "rgbd":
            raise StageError(f"episode {self.name}: layout '{self.layout}' has no depth frames")
        scale = float(self.sidecar.depth_scale_m)
        for i, p in enumerate(_frame_files(self.artifact.file_path("depth"))):
            if i < start or (stop is not None and i >= stop):
                continue
            import cv2

            d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if d is not None:
                yield i, d.astype(np.float32) * scale


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _frame_files(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def _read_image(path: Path) -> np.ndarray | None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def open_source(artifact) -> Source:
    if artifact.stage != "ingest":
        raise StageError(f"{artifact} is not a source artifact (stage '{artifact.stage}', expected 'ingest')")
    return Source(artifact)
