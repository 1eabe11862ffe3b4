"""Factories for tests: tiny synthetic episodes, a test stage that writes slowly, one-call ingest.

Everything here is deterministic and needs no file outside the test's own folder.
"""

from __future__ import annotations

import dataclasses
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


def e2e_pipeline(sources: str | Path, name: str = "e2e") -> dict:
    """A pipeline through every real stage at the smallest sizes that still do each stage's job: extraction,
    retargeting, contacts, tokenize, a few steps of training with resumable states, one short deploy trial.
    For synthesized pick-and-place episodes of the ball (`dppipe.sim.synth.synthesize`)."""
    return {
        "name": name,
        "sources": str(sources),
        "steps": [
            {"stage": "ingest"},
            {"stage": "hand_track"},
            {"stage": "segment"},  # reads the hand from the earlier hand_track
            {"stage": "depth_lift"},
            {"stage": "ik_retarget", "params": {"solver": "mujoco"}},
            {"stage": "contact_annotate", "params": {"mode": "auto"}},
            {"stage": "tokenize", "params": {"language": "hashed", "val_fraction": 0.0}},
            {"id": "finetune", "stage": "train", "ref": f"{name}/policy",
             "params": {"stage": "finetune", "steps": 4, "batch_size": 4, "n_layer": 1, "n_head": 2, "n_embd": 16,
                        "pointnet_width": 16, "warmup_steps": 1, "checkpoint_every": 2, "val_samples": 4}},
            {"stage": "deploy", "ref": f"{name}/deploy",
             "params": {"objects": ["ball"], "cells": [0], "trials_per_cell": 1, "timeout_s": 1.0,
                        "resolution": [160, 90], "videos": 1}},
        ],
    }


# --- the bad-input corpus -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BadCase:
    """One bad input beside good episodes, and what the CLI must answer.

    `command` runs with `sources` (None: the manifest's own) and `manifest`; it must exit `exit_code` with
    a line containing `expect` and every string in `names` (the file or step it is about); the episodes in
    `good` must complete anyway (each leaves its `ingest/<episode>` ref)."""

    name: str
    command: str
    sources: Path | None
    manifest: Path
    expect: str
    names: tuple[str, ...]
    exit_code: int = 1
    good: tuple[str, ...] = ("good",)

    def answered(self, exit_code: int, text: str) -> bool:
        """Whether the CLI's exit code and output (stdout and stderr) are what this case expects: the
        exit code, and one line saying `expect` and naming every one of `names`."""
        lines = [ln for ln in text.splitlines() if self.expect in ln]
        return exit_code == self.exit_code and any(all(n in ln for n in self.names) for ln in lines) \
            and "Traceback" not in text

    def argv(self, store: str | Path) -> list[str]:
        """The `dppipe` arguments of this case, into `store`."""
        if self.command == "run":
            return ["run", str(self.manifest), "--sources", str(self.sources), "--store", str(store)]
        return [self.command, str(self.sources), "--manifest", str(self.manifest), "--store", str(store)]


INGEST_ONLY = "name: bad-input\nsteps:\n  - stage: ingest\n"
_RIGID = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


DELETE = object()
"""A value for `edit_json` that removes the key."""


def edit_json(path: str | Path, changes: dict) -> None:
    """Rewrite a JSON file (a sidecar) with `changes`: dotted key ("intrinsics.fx") -> value, or DELETE."""
    import json

    path = Path(path)
    doc = json.loads(path.read_text())
    for dotted, value in changes.items():
        *head, last = dotted.split(".")
        node = doc
        for k in head:
            node = node.setdefault(k, {})
        if value is DELETE:
            node.pop(last, None)
        else:
            node[last] = value
    path.write_text(json.dumps(doc))


def truncated_mp4(path: Path, n_frames: int = 60, keep: float = 0.7, size: tuple[int, int] = (32, 24)) -> None:
    """An mp4 whose index (written first, as streaming files are) declares every frame, cut short."""
    import av

    out = av.open(str(path), "w", options={"movflags": "faststart"})
    st = out.add_stream("libx264", rate=30)
    st.width, st.height, st.pix_fmt = size[0], size[1], "yuv420p"
    for fr in synthetic_frames(n_frames, *size, 0):
        for p in st.encode(av.VideoFrame.from_ndarray(fr, format="rgb24")):
            out.mux(p)
    for p in st.encode():
        out.mux(p)
    out.close()
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def zero_frame_mp4(path: Path, size: tuple[int, int] = (32, 24)) -> None:
    import av

    with av.open(str(path), mode="w") as c:
        st = c.add_stream("libx264", rate=30)
        st.width, st.height, st.pix_fmt = size[0], size[1], "yuv420p"
        c.start_encoding()
        for packet in st.encode():
            c.mux(packet)


# mono sidecar edits: (case, dotted key, value, what the message says)
_SIDECAR_EDITS = [
    ("fps-nan", "fps", float("nan"), "finite"),
    ("fps-inf", "fps", float("inf"), "finite"),
    ("fps-negative", "fps", -5.0, "greater than 0"),
    ("fps-huge", "fps", 1e12, "outside the plausible"),
    ("fps-tiny", "fps", 1e-3, "outside the plausible"),
    ("fps-text", "fps", "thirty", "fps"),
    ("fx-tiny", "intrinsics.fx", 1e-9, "intrinsics.fx 1e-09 px is implausible"),
    ("fx-huge", "intrinsics.fx", 1e9, "intrinsics.fx 1e+09 px is implausible"),
    ("fy-nan", "intrinsics.fy", float("nan"), "finite"),
    ("fx-zero", "intrinsics.fx", 0.0, "greater than 0"),
    ("cx-far", "intrinsics.cx", 5000.0, "lies far outside"),
    ("cy-far", "intrinsics.cy", -1e6, "lies far outside"),
    ("size-zero", "image_size", [0, 24], "not a camera's"),
    ("size-huge", "image_size", [10**6, 24], "not a camera's"),
    ("size-one-number", "image_size", [32], "image_size"),
    ("no-intrinsics", "intrinsics", DELETE, "missing key 'intrinsics'"),
    ("no-fps", "fps", DELETE, "missing key 'fps'"),
    ("typo-key", "fsp", 30, "unknown key 'fsp'"),
    ("layout-unknown", "layout", "fisheye", "layout"),
    ("format-future", "format", "dppipe.sidecar/9", "format"),
    ("instruction-empty", "instruction", "", "instruction"),
    ("files-none", "files", {}, "names no 'video' file"),
    ("files-up", "files", {"video": "../outside.mp4"}, "stay inside its folder"),
    ("files-absolute", "files", {"video": "/etc/hostname"}, "stay inside its folder"),
    ("pose-zero", "T_world_from_cam", [[0.0] * 4] * 4, "not a rigid transform"),
    ("pose-shear", "T_world_from_cam", [[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not a rigid transform"),
    ("pose-mirror", "T_world_from_cam", [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not a rigid transform"),
    ("pose-far", "T_world_from_cam", [[1, 0, 0, 5e4], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "moves the camera"),
    ("pose-3x3", "T_world_from_cam", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "must be 4x4"),
    ("pose-nan", "T_world_from_cam", [[float("nan")] * 4] * 4, "finite"),
    ("poses-count", "T_world_from_cam", [_RIGID] * 5, "has 5 poses for 3 frames"),
    ("depth-unit", "depth_scale_m", 1000.0, "depth_scale_m 1000 m per depth unit is implausible"),
    ("distortion-text", "intrinsics.distortion", "barrel", "distortion"),
    ("prompt-inverted", "prompts", [{"name": "ball", "box": [20, 20, 10, 10]}], "must have x1 > x0"),
    ("prompt-empty", "prompts", [{"name": "ball"}], "needs a box or points"),
    ("objects-text", "objects", "ball", "objects"),
]

# stereo_pair sidecar edits (folder episodes)
_STEREO_EDITS = [
    ("baseline-huge", "stereo.baseline_m", 120.0, "baseline 120 m is outside the plausible"),
    ("baseline-tiny", "stereo.baseline_m", 1e-5, "is outside the plausible"),
    ("baseline-negative", "stereo.baseline_m", -0.12, "greater than 0"),
    ("no-stereo", "stereo", DELETE, "needs 'stereo'"),
    ("right-pose-shear", "stereo", {"T_right_from_left": [[1, 0.5, 0, -0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
     "stereo.T_right_from_left is not a rigid transform"),
    ("right-pose-3x3", "stereo", {"T_right_from_left": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "must be 4x4"),
    ("right-pose-no-baseline", "stereo", {"T_right_from_left": _RIGID}, "baseline 0 m is outside the plausible"),
    ("right-fx-tiny", "stereo.right_intrinsics", {"fx": 1e-9, "fy": 1e-9, "cx": 16, "cy": 12},
     "stereo.right_intrinsics.fx 1e-09 px is implausible"),
]


def bad_input_corpus(folder: str | Path) -> list[BadCase]:
    """Write the bad-input corpus under `folder` (one sub-folder per case, each with a good episode beside
    the bad one, and its manifest) and return the cases. Everything is generated: tiny synthetic videos."""
    import shutil

    folder = Path(folder)
    size = (32, 24)
    cases: list[BadCase] = []

    def case_dir(name: str) -> tuple[Path, Path]:
        d = folder / name
        videos = d / "videos"
        make_episode(videos, "good", n_frames=3, size=size)
        man = d / "pipeline.yaml"
        man.write_text(INGEST_ONLY)
        return videos, man

    def add(name, videos, man, expect, names, **kw):
        cases.append(BadCase(name, "ingest", videos, man, expect, tuple(names), **kw))

    for name, key, value, expect in _SIDECAR_EDITS:
        videos, man = case_dir(name)
        make_episode(videos, "bad", n_frames=3, size=size, seed=1)
        edit_json(videos / "bad.json", {key: value})
        if name == "files-up":
            shutil.copy(videos / "bad.mp4", folder / name / "outside.mp4")
        add(name, videos, man, expect, ["bad.json"])
    for name, key, value, expect in _STEREO_EDITS:
        videos, man = case_dir(name)
        make_episode(videos, "bad", layout="stereo_pair", n_frames=3, size=size, seed=1)
        edit_json(videos / "bad" / "episode.json", {key: value})
        add(name, videos, man, expect, ["episode.json"])

    # broken files
    videos, man = case_dir("video-corrupt")
    make_episode(videos, "bad", n_frames=3, size=size, seed=1)
    (videos / "bad.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    add("video-corrupt", videos, man, "bad.mp4", ["bad.mp4"])
    videos, man = case_dir("video-zero-frames")
    make_episode(videos, "bad", n_frames=3, size=size, seed=1)
    zero_frame_mp4(videos / "bad.mp4", size)
    add("video-zero-frames", videos, man, "holds no video stream", ["bad.mp4"])
    videos, man = case_dir("video-zero-bytes")
    make_episode(videos, "bad", n_frames=3, size=size, seed=1)
    (videos / "bad.mp4").write_bytes(b"")
    add("video-zero-bytes", videos, man, "bad.mp4", ["bad.mp4"])
    videos, man = case_dir("video-truncated")
    make_episode(videos, "bad", n_frames=3, size=size, seed=1)
    truncated_mp4(videos / "bad.mp4", size=size)
    add("video-truncated", videos, man, "the file is truncated", ["bad.mp4", "declares 60 frames"])
    videos, man = case_dir("video-wrong-size")
    make_episode(videos, "bad", n_frames=3, size=(48, 24), seed=1)
    edit_json(videos / "bad.json", {"image_size": [32, 24]})
    add("video-wrong-size", videos, man, "the sidecar says 32x24", ["bad.mp4"])
    videos, man = case_dir("fps-not-the-containers")
    make_episode(videos, "bad", n_frames=3, size=size, seed=1)
    edit_json(videos / "bad.json", {"fps": 25.0})
    add("fps-not-the-containers", videos, man, "the container plays at 30 fps, the sidecar says 25", ["bad.mp4"])
    videos, man = case_dir("sidecar-missing")
    make_episode(videos, "bad", n_frames=3, size=size, seed=1)
    (videos / "bad.json").unlink()
    add("sidecar-missing", videos, man, "missing sidecar", ["bad.json"])
    videos, man = case_dir("sidecar-not-json")
    make_episode(videos, "bad", n_frames=3, size=size, seed=1)
    (videos / "bad.json").write_text("{not json")
    add("sidecar-not-json", videos, man, "malformed sidecar", ["bad.json"])
    videos, man = case_dir("sidecar-a-list")
    make_episode(videos, "bad", n_frames=3, size=size, seed=1)
    (videos / "bad.json").write_text("[1, 2, 3]")
    add("sidecar-a-list", videos, man, "malformed sidecar", ["bad.json"])
    videos, man = case_dir("folder-without-sidecar")
    make_episode(videos, "bad", layout="stereo_pair", n_frames=3, size=size, seed=1)
    (videos / "bad" / "episode.json").unlink()
    add("folder-without-sidecar", videos, man, "missing sidecar", ["episode.json"])
    videos, man = case_dir("copy-of-another")
    make_episode(videos, "bad", layout="stereo_pair", n_frames=3, size=size, seed=1)
    shutil.copytree(videos / "bad", videos / "bad_copy")
    add("copy-of-another", videos, man, "the same bytes as episode 'bad'", ["bad_copy"], good=("good", "bad"))
    videos, man = case_dir("right-missing")
    make_episode(videos, "bad", layout="stereo_pair", n_frames=3, size=size, seed=1)
    (videos / "bad" / "right.mp4").unlink()
    add("right-missing", videos, man, "which does not exist", ["episode.json", "right.mp4"])
    videos, man = case_dir("right-other-size")
    make_episode(videos, "bad", layout="stereo_pair", n_frames=3, size=size, seed=1)
    write_mp4(videos / "bad" / "right.mp4", synthetic_frames(3, 48, 24, 1), 30)
    add("right-other-size", videos, man, "left and right must be the same size", ["right.mp4"])
    videos, man = case_dir("right-fewer-frames")
    make_episode(videos, "bad", layout="stereo_pair", n_frames=3, size=size, seed=1)
    write_mp4(videos / "bad" / "right.mp4", synthetic_frames(2, 32, 24, 1), 30)
    add("right-fewer-frames", videos, man, "has 3 frames but right.mp4 has 2", ["left.mp4"])
    videos, man = case_dir("right-links-out")
    make_episode(videos, "bad", layout="stereo_pair", n_frames=3, size=size, seed=1)
    shutil.copy(videos / "bad" / "right.mp4", folder / "right-links-out" / "elsewhere.mp4")
    (videos / "bad" / "right.mp4").unlink()
    (videos / "bad" / "right.mp4").symlink_to(folder / "right-links-out" / "elsewhere.mp4")
    add("right-links-out", videos, man, "leads outside the sidecar's folder", ["episode.json"])
    videos, man = case_dir("rgbd-count")
    make_episode(videos, "bad", layout="rgbd", n_frames=3, size=size, seed=1)
    (videos / "bad" / "depth" / "000002.png").unlink()
    add("rgbd-count", videos, man, "has 3 frames but", ["rgb"])
    videos, man = case_dir("rgbd-8bit-depth")
    make_episode(videos, "bad", layout="rgbd", n_frames=3, size=size, seed=1)
    import cv2

    for p in sorted((videos / "bad" / "depth").iterdir()):
        cv2.imwrite(str(p), np.full((size[1], size[0]), 50, np.uint8))
    add("rgbd-8bit-depth", videos, man, "must be 16-bit PNGs", ["000000.png"])

    # manifests
    def manifest_case(name: str, text: str, expect: str, names=(), command: str = "ingest", file: bool = True):
        d = folder / name
        videos = d / "videos"
        make_episode(videos, "good", n_frames=3, size=size)
        man = d / "pipeline.yaml"
        man.write_text(text)
        cases.append(BadCase(name, command, videos, man, expect, (*(["pipeline.yaml"] if file else []), *names), good=()))

    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [{', '.join(['*' + p] * 9)}]\n" for p, c in zip("abcdefgh", "bcdefghi"))
    manifest_case("yaml-alias-bomb", bomb + INGEST_ONLY, "its aliases expand to")
    manifest_case("yaml-syntax", "name: x\nsteps: [\n", "not valid YAML")
    manifest_case("unknown-stage", "name: x\nsteps:\n  - stage: ingst\n", "no stage named 'ingst'", names=("step 'ingst'",),
                  command="run", file=False)
    manifest_case("unknown-step-key", "name: x\nsteps:\n  - stage: ingest\n    parms: {}\n", "unknown key 'steps.0.parms'")
    manifest_case("unknown-param", "name: x\nsteps:\n  - stage: ingest\n    params: {min_frame: 2}\n",
                  "unknown key 'min_frame'", names=("step 'ingest'",), file=False)
    manifest_case("typo-in-an-input", INGEST_ONLY + "  - stage: segment\n    inputs: {source: ingest, hand: hand_trak}\n",
                  "from step 'hand_trak', which is not earlier", names=("step 'segment'",), command="run", file=False)
    return cases
