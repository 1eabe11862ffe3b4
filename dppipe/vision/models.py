"""The models folder: where embedded model files live, and `dppipe models fetch`, which builds them.

The current mediapipe wheels (1.x, which work with numpy 2) ship no hand model. The last wheel that
does is 0.10.21: it carries `mediapipe/modules/palm_detection/palm_detection_full.tflite` and
`mediapipe/modules/hand_landmark/hand_landmark_full.tflite`. A HandLandmarker `.task` file is a zip of
those two, named `hand_detector.tflite` and `hand_landmarks_detector.tflite`. `fetch_models` downloads
that wheel with pip (never installing it), takes the two files out and writes the `.task` with fixed
zip timestamps, so the same wheel always gives the same bytes and the same digest. The digest is
recorded in `models.json` next to it and enters the hand-track key. It also writes
`hand_landmarker_lite.task` (the wheel's lite landmark model with the same palm detector), which the
hand-track stage uses with `model: hand_landmarker_lite.task`.

The folder is `./models` unless `$DPPIPE_MODELS` names another.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Callable

from dppipe.errors import ConfigError, StageError

MEDIAPIPE_WHEEL_VERSION = "0.10.21"
HAND_TASK_NAME = "hand_landmarker.task"
INDEX_NAME = "models.json"

HAND_LITE_TASK_NAME = "hand_landmarker_lite.task"

# member of the wheel -> name inside the .task zip
_HAND_MEMBERS = {
    "mediapipe/modules/palm_detection/palm_detection_full.tflite": "hand_detector.tflite",
    "mediapipe/modules/hand_landmark/hand_landmark_full.tflite": "hand_landmarks_detector.tflite",
}
# the lite landmark model with the same (full) palm detector: the wheel's palm_detection_lite.tflite has
# no input normalisation metadata, which the Tasks API needs
_HAND_LITE_MEMBERS = {
    "mediapipe/modules/palm_detection/palm_detection_full.tflite": "hand_detector.tflite",
    "mediapipe/modules/hand_landmark/hand_landmark_lite.tflite": "hand_landmarks_detector.tflite",
}
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed, so the .task bytes depend only on the model bytes


def default_models_dir() -> Path:
    """`$DPPIPE_MODELS` if set, else `./models`."""
    return Path(os.environ.get("DPPIPE_MODELS") or "models")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def build_hand_task(wheel: str | Path, lite: bool = False) -> bytes:
    """The HandLandmarker `.task` bytes built from a mediapipe wheel file (a zip); `lite` takes the
    lite landmark model (about a third less CPU per frame, noisier landmarks)."""
    members_map = _HAND_LITE_MEMBERS if lite else _HAND_MEMBERS
    wheel = Path(wheel)
    try:
        zf = zipfile.ZipFile(wheel)
    except (OSError, zipfile.BadZipFile) as exc:
        raise ConfigError(f"{wheel}: not a readable wheel (zip): {exc}") from exc
    with zf:
        names = set(zf.namelist())
        missing = [m for m in members_map if m not in names]
        if missing:
            raise ConfigError(
                f"{wheel}: lacks {missing}; only mediapipe wheels up to {MEDIAPIPE_WHEEL_VERSION} ship the hand "
                "models"
            )
        out = io.BytesIO()
        with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_STORED) as task:
            for member, inner in members_map.items():
                info = zipfile.ZipInfo(inner, date_time=_ZIP_TIME)
                info.external_attr = 0o644 << 16
                task.writestr(info, zf.read(member))
    return out.getvalue()


def download_wheel(dest: str | Path, progress: Callable[[str], None] | None = None) -> Path:
    """`pip download` the mediapipe 0.10.21 wheel (no dependencies, binary only) into `dest`."""
    dest = Path(dest)
    cmd = [
        sys.executable, "-m", "pip", "download", f"mediapipe=={MEDIAPIPE_WHEEL_VERSION}",
        "--no-deps", "--only-binary=:all:", "--python-version", "3.11",
        "--platform", "manylinux_2_28_x86_64", "-d", str(dest), "--quiet",
    ]  # fmt: skip
    if progress:
        progress(f"downloading mediapipe=={MEDIAPIPE_WHEEL_VERSION} (wheel only, not installed)")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wheels = sorted(dest.glob(f"mediapipe-{MEDIAPIPE_WHEEL_VERSION}-*.whl"))
    if proc.returncode != 0 or not wheels:
        raise StageError(
            f"pip download mediapipe=={MEDIAPIPE_WHEEL_VERSION} failed (exit {proc.returncode}): "
            f"{(proc.stderr or proc.stdout).strip()[-500:]}; pass a wheel you have with --wheel"
        )
    return wheels[0]


def fetch_models(
    dest_dir: str | Path | None = None,
    wheel: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Build the embedded models into `dest_dir` (default: `default_models_dir()`).

    `wheel` is a mediapipe 0.10.21 wheel already on disk; without it one is downloaded with pip into a
    temporary folder and removed afterwards. Returns the index written to `models.json`:
    `{"hand_landmarker": {"file", "sha256", "source", "members": {name: sha256}}}`.
    """
    dest = Path(dest_dir) if dest_dir is not None else default_models_dir()
    dest.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="dppipe-wheel-") as tmp:
        whl = Path(wheel) if wheel is not None else download_wheel(tmp, progress)
        tasks = {"hand_landmarker": (HAND_TASK_NAME, build_hand_task(whl))}
        try:
            tasks["hand_landmarker_lite"] = (HAND_LITE_TASK_NAME, build_hand_task(whl, lite=True))
        except ConfigError:
            pass  # a wheel without the lite landmark model: only the full task
        source = f"{whl.name} (PyPI mediapipe=={MEDIAPIPE_WHEEL_VERSION})"
    index = read_index(dest, missing_ok=True)
    for key, (name, task) in tasks.items():
        with zipfile.ZipFile(io.BytesIO(task)) as zf:
            members = {n: _sha256(zf.read(n)) for n in zf.namelist()}
        target = dest / name
        tmp_path = target.with_suffix(".task.part")
        tmp_path.write_bytes(task)
        tmp_path.replace(target)
        index[key] = {"file": name, "sha256": _sha256(task), "source": source, "members": members}
        if progress:
            progress(f"wrote {target} (sha256 {index[key]['sha256'][:12]})")
    (dest / INDEX_NAME).write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
    return index


def read_index(models_dir: str | Path, missing_ok: bool = False) -> dict:
    path = Path(models_dir) / INDEX_NAME
    if not path.exists():
        if missing_ok:
            return {}
        raise ConfigError(f"{path}: no models index; run `dppipe models fetch` first")
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable models index: {exc}") from exc


def hand_landmarker_model(path: str | Path | None = None) -> tuple[Path, str]:
    """(path, sha256) of the HandLandmarker `.task`.

    `path` is a `.task` file or a models folder; none = the default folder. The digest is computed from
    the file's bytes (so a replaced file is noticed), not trusted from `models.json`.
    """
    p = Path(path) if path is not None else default_models_dir()
    if p.is_dir():
        p = p / HAND_TASK_NAME
    if not p.is_file():
        raise ConfigError(
            f"{p}: no HandLandmarker model; run `dppipe models fetch` (it builds {HAND_TASK_NAME} into "
            f"{default_models_dir()}, or $DPPIPE_MODELS) or give the path of a .task file"
        )
    return p, _sha256(p.read_bytes())
