"""Ingest: a folder of episodes becomes source artifacts keyed by the sha256 of their bytes.

An episodes folder holds one entry per episode:

- `NAME.mp4` with `NAME.json` beside it (layouts `mono`, `stereo_sbs`), or
- a folder `NAME/` with `episode.json` and the files it names (any layout: `mono`, `stereo_sbs`,
  `stereo_pair` with left/right mp4s, `rgbd` with folders of RGB and 16-bit depth PNGs).

`episode.json` / `NAME.json` is the calibration sidecar (`dppipe.io.sidecar.Sidecar`): intrinsics, the
stereo baseline or the right camera's pose, optional per-frame `T_world_from_cam`, fps, image size, the
task instruction and optional first-frame prompts. The episode's files are copied into the artifact once;
later stages decode frames from there on demand. A broken episode (corrupt or empty video, a missing or
malformed sidecar, left and right of different sizes) fails alone, with a reason naming the file.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from pydantic import Field, ValidationError

from dppipe.errors import StageError
from dppipe.io.hashcache import HashCache
from dppipe.io.sidecar import Sidecar, check_file_name
from dppipe.manifest import Frozen, canonical_json, format_validation_error, sha256_hex
from dppipe.stage import ArraySpec, Context, Outputs, Stage, register

SIDECAR_IN_FOLDER = "episode.json"
STORED_NAMES = {"video": "video.mp4", "left": "left.mp4", "right": "right.mp4", "rgb": "rgb", "depth": "depth"}


@dataclasses.dataclass(frozen=True)
class EpisodeFiles:
    """What discovery found for one episode (before anything is decoded)."""

    name: str
    sidecar: Path | None
    files: dict[str, Path]  # role -> path, as the sidecar names them
    content: str  # sha256 over the roles' bytes: the source key's only input
    problem: str | None = None  # found already at discovery; the run fails with it
    digests: dict[str, str] = dataclasses.field(default_factory=dict)  # role -> sha256 of its bytes
    layout: str | None = None  # the sidecar's layout as written (validated by the run), for Stage.refuses
    fields: frozenset[str] = frozenset()  # the sidecar's top-level fields that are set, for Stage.refuses


class Params(Frozen):
    min_frames: int = Field(default=1, ge=1, description="Fewer decodable frames than this fails the episode.")


def _digest_files(files: dict[str, Path], cache: HashCache) -> tuple[str, dict[str, str]]:
    parts = {}
    for role, path in sorted(files.items()):
        if path.is_dir():
            inner = {q.relative_to(path).as_posix(): cache.digest(q) for q in sorted(path.rglob("*")) if q.is_file()}
            parts[role] = sha256_hex(canonical_json(inner))
        elif path.exists():
            parts[role] = cache.digest(path)
        else:
            parts[role] = "missing:" + path.name
    return sha256_hex(canonical_json(parts)), parts


def _episode(name, sidecar, files, cache, problem=None, layout=None, fields=frozenset()) -> EpisodeFiles:
    content, parts = _digest_files(files, cache)
    return EpisodeFiles(name, sidecar, files, content, problem, parts, layout, fields)


def _episode_from_sidecar(name: str, sidecar: Path, cache: HashCache) -> EpisodeFiles:
    files: dict[str, Path] = {"sidecar": sidecar}
    problem = layout = None
    fields: frozenset[str] = frozenset()
    try:
        raw = json.loads(sidecar.read_text())
        layout = raw.get("layout") if isinstance(raw.get("layout"), str) else None
        fields = frozenset(k for k, v in raw.items() if v is not None)
        home = sidecar.parent.resolve()
        for role, rel in dict(raw.get("files") or {}).items():
            check_file_name(str(role), str(rel))
            path = sidecar.parent / str(rel)
            if not path.resolve().is_relative_to(home):  # a link that leads out of the episode
                raise ValueError(f"files: '{role}' ('{rel}') leads outside the sidecar's folder to {path.resolve()}")
            files[role] = path
    except (OSError, ValueError, AttributeError, TypeError) as exc:
        problem = f"{sidecar}: malformed sidecar: {exc}"
        files = {"sidecar": sidecar}  # nothing outside the episode is read, not even to hash it
    return _episode(name, sidecar, files, cache, problem, layout, fields)


def discover(folder: str | Path, cache: HashCache | None = None) -> list[EpisodeFiles]:
    """The episodes in `folder`, sorted by name. Problems found here fail those episodes at run time."""
    folder = Path(folder)
    if not folder.is_dir():
        raise StageError(f"{folder}: not a folder of episodes")
    cache = cache or HashCache(None)
    out: list[EpisodeFiles] = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.is_dir():
            sc = entry / SIDECAR_IN_FOLDER
            if sc.exists():
                out.append(_episode_from_sidecar(entry.name, sc, cache))
            elif any(p.suffix.lower() == ".mp4" for p in entry.iterdir()):
                files = {p.name: p for p in entry.iterdir() if p.is_file()}
                out.append(_episode(entry.name, None, files, cache,
                                    f"{sc}: missing sidecar (each episode folder needs {SIDECAR_IN_FOLDER})"))
        elif entry.suffix.lower() == ".mp4":
            sc = entry.with_suffix(".json")
            if sc.exists():
                ep = _episode_from_sidecar(entry.stem, sc, cache)
                if "video" not in ep.files and ep.problem is None:
                    ep = dataclasses.replace(ep, problem=f"{sc}: sidecar for {entry.name} names no 'video' file")
                out.append(ep)
            else:
                files = {"video": entry}
                out.append(_episode(entry.stem, None, files, cache, f"{sc}: missing sidecar for {entry.name}"))
    return _flag_duplicates(out)


def _flag_duplicates(episodes: list[EpisodeFiles]) -> list[EpisodeFiles]:
    """An episode whose bytes equal an earlier one's (by name) would share its source key and vanish from the
    set: it fails instead, naming both, under a key of its own."""
    first: dict[str, str] = {}
    out = []
    for ep in episodes:
        if ep.problem is None and ep.content in first:
            ep = dataclasses.replace(
                ep, content=sha256_hex(canonical_json({"duplicate": ep.content, "name": ep.name})),
                problem=f"{ep.sidecar or ep.name}: the same bytes as episode '{first[ep.content]}' (a copy; "
                        "remove one, or change what differs)")
        else:
            first.setdefault(ep.content, ep.name)
        out.append(ep)
    return out


def _check_size(what: str, got: tuple[int, int], want: tuple[int, int]) -> None:
    if got != want:
        raise StageError(f"{what}: frames are {got[0]}x{got[1]}, the sidecar says {want[0]}x{want[1]}")


FPS_TOLERANCE = 0.02  # sidecar against container: 29.97 for 30 passes, 25 for 30 does not


def _check_fps(what: str, container_fps: float, sidecar_fps: float) -> None:
    """The sidecar's fps is what timestamps come from; a container that plays at another rate means one
    of them is wrong (0: the container does not say)."""
    if container_fps > 0 and abs(container_fps - sidecar_fps) > FPS_TOLERANCE * sidecar_fps:
        raise StageError(f"{what}: the container plays at {container_fps:.6g} fps, the sidecar says {sidecar_fps:g}")


@register
class Ingest(Stage):
    name = "ingest"
    version = "1"
    Params = Params
    mode = "source"
    doc = "A folder of videos with calibration sidecars -> content-keyed source artifacts."

    def discover(self, folder, cache: HashCache | None = None) -> list[EpisodeFiles]:
        return discover(folder, cache)

    def outputs(self, params):
        return {
            "T_world_from_cam": ArraySpec("float64", ("T", 4, 4), compress=False, doc="per frame, metres"),
            "timestamps": ArraySpec("float64", ("T",), compress=False, doc="seconds from the first frame"),
        }

    def run(self, ctx: Context) -> Outputs:
        from dppipe.io.video import probe_video

        ep: EpisodeFiles = ctx.source
        if ep.problem:
            raise StageError(ep.problem)
        try:
            sidecar = Sidecar.model_validate_json(ep.sidecar.read_text())
        except ValidationError as exc:
            raise StageError(format_validation_error(Sidecar, exc, f"{ep.sidecar}: malformed sidecar")) from None
        except OSError as exc:
            raise StageError(f"{ep.sidecar}: cannot read: {exc}") from exc
        for role in sidecar.files:
            p = ep.files[role]
            if not p.exists():
                raise StageError(f"{ep.sidecar}: names {role} file '{sidecar.files[role]}', which does not exist")
        w, h = sidecar.image_size
        bad: tuple[int, ...] = ()
        if sidecar.layout in ("mono", "stereo_sbs"):
            info = probe_video(ep.files["video"])
            _check_size(ep.files["video"].name, (info.width, info.height), (2 * w if sidecar.layout == "stereo_sbs" else w, h))
            _check_fps(ep.files["video"].name, info.fps, sidecar.fps)
            n, bad = info.n_frames, info.bad_frames
        elif sidecar.layout == "stereo_pair":
            left, right = probe_video(ep.files["left"]), probe_video(ep.files["right"])
            if (left.width, left.height) != (right.width, right.height):
                raise StageError(
                    f"{ep.files['left'].name} is {left.width}x{left.height} but {ep.files['right'].name} is "
                    f"{right.width}x{right.height}: left and right must be the same size"
                )
            if left.n_frames != right.n_frames:
                raise StageError(
                    f"{ep.files['left'].name} has {left.n_frames} frames but {ep.files['right'].name} has {right.n_frames}"
                )
            _check_size(ep.files["left"].name, (left.width, left.height), (w, h))
            _check_fps(ep.files["left"].name, left.fps, sidecar.fps)
            n, bad = left.n_frames, tuple(sorted(set(left.bad_frames) | set(right.bad_frames)))
        else:
            import cv2

            from dppipe.io.video import _frame_files

            rgb, depth = _frame_files(ep.files["rgb"]), _frame_files(ep.files["depth"])
            if not rgb:
                raise StageError(f"{ep.files['rgb']}: zero frames")
            if len(rgb) != len(depth):
                raise StageError(f"{ep.files['rgb']} has {len(rgb)} frames but {ep.files['depth']} has {len(depth)}")
            first = cv2.imread(str(rgb[0]), cv2.IMREAD_UNCHANGED)
            d0 = cv2.imread(str(depth[0]), cv2.IMREAD_UNCHANGED)
            if first is None or d0 is None:
                raise StageError(f"{rgb[0] if first is None else depth[0]}: unreadable image")
            _check_size(rgb[0].name, (first.shape[1], first.shape[0]), (w, h))
            _check_size(depth[0].name, (d0.shape[1], d0.shape[0]), (w, h))
            if d0.dtype != np.uint16:
                raise StageError(f"{depth[0]}: depth frames must be 16-bit PNGs, got {d0.dtype}")
            n = len(rgb)
        if n - len(bad) < ctx.params.min_frames:
            raise StageError(f"{ep.name}: {n - len(bad)} decodable frames, need at least {ctx.params.min_frames}")
        try:
            T = sidecar.world_from_cam(n)
        except ValueError as exc:
            raise StageError(f"{ep.sidecar}: {exc}") from None
        stored = sidecar.model_copy(update={"files": {r: STORED_NAMES[r] for r in sidecar.files}})
        ctx.progress(1.0, ep.name)
        return Outputs(
            arrays={"T_world_from_cam": T, "timestamps": np.arange(n, dtype=np.float64) / sidecar.fps},
            attrs={
                "sidecar": stored.model_dump(mode="json"),
                "n_frames": int(n),
                "layout": sidecar.layout,
                "bad_frames": list(bad),
                "instruction": sidecar.instruction,
                "source_files": {r: {"name": ep.files[r].name, "sha256": ep.digests.get(r)} for r in ep.files},
            },
            files={STORED_NAMES[r]: str(ep.files[r]) for r in sidecar.files},
        )
