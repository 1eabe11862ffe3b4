"""Loading foundation-model backends (Qwen3-VL, SAM3 video, Depth Anything) from a local folder.

A backend's weights are a folder written by transformers' `save_pretrained` (config.json, the weight
files, the processor's files). Its digest, which enters the cache key, is the sha256 over every file in
the folder (relative name and content hash, in sorted order), so new weights or a new processor config
give a new key. transformers and torch are imported only when a backend is loaded.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

from dppipe.errors import ConfigError, StageError, require_package

_DIGESTS: dict[tuple, str] = {}


def _weight_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and ".git" not in p.relative_to(folder).parts)


def models_dir() -> Path:
    """`$DPPIPE_MODELS` if set, else `./models` (the folder `dppipe models fetch` fills)."""
    return Path(os.environ.get("DPPIPE_MODELS") or "models")


def resolve_weights(weights: str | Path) -> Path:
    """A weights name is a folder under the models folder (keys stay portable: the name, not a path,
    enters the params); an absolute path, or a relative one that exists, is used as it is."""
    p = Path(weights).expanduser()
    if p.is_absolute() or p.exists():
        return p
    return models_dir() / p


def check_weights(backend: str, weights: str | Path | None) -> Path:
    """The weights folder, or a ConfigError saying what is missing and what is there."""
    if weights is None or str(weights) == "":
        raise ConfigError(
            f"backend '{backend}' needs 'weights': the name of a folder under {models_dir()} ($DPPIPE_MODELS) "
            "or a path, written by transformers' save_pretrained (see the README, 'Foundation-model backends')"
        )
    folder = resolve_weights(weights)
    if not folder.is_dir():
        have = sorted(p.name for p in models_dir().iterdir()) if models_dir().is_dir() else []
        raise ConfigError(
            f"backend '{backend}': weights folder {folder} does not exist"
            + (f"; {models_dir()} holds: {', '.join(have)}" if have else "")
        )
    if not (folder / "config.json").is_file():
        present = ", ".join(p.name for p in sorted(folder.iterdir())[:12]) or "nothing"
        raise ConfigError(f"backend '{backend}': {folder} has no config.json (it holds: {present})")
    return folder


def weights_digest(folder: str | Path) -> str:
    """sha256 over (relative path, sha256 of bytes) of every file in `folder`; memoised per process on
    (path, sizes, mtimes) so a planner asking for every episode hashes gigabytes once."""
    folder = Path(folder).resolve()
    files = _weight_files(folder)
    stamp = (str(folder), tuple((str(p.relative_to(folder)), p.stat().st_size, p.stat().st_mtime_ns) for p in files))
    if stamp in _DIGESTS:
        return _DIGESTS[stamp]
    outer = hashlib.sha256()
    for p in files:
        h = hashlib.sha256()
        with open(p, "rb") as f:
            while block := f.read(1 << 20):
                h.update(block)
        outer.update(f"{p.relative_to(folder).as_posix()}\0{h.hexdigest()}\n".encode())
    digest = outer.hexdigest()
    _DIGESTS[stamp] = digest
    return digest


def pick_device(device: str | None = None) -> str:
    """`device`, else `$DPPIPE_DEVICE`, else cuda when torch sees one, else cpu. The device is not a
    param (it would enter the key); results agree across devices to floating-point tolerance."""
    import torch

    device = device or os.environ.get("DPPIPE_DEVICE") or "auto"
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device '{device}' asked for, but torch sees no CUDA device")
    return device


def load_pretrained(
    backend: str,
    weights: str | Path | None,
    model_class: str,
    processor_class: str | None,
    device: str | None = None,
) -> tuple[Any, Any, str]:
    """(model in eval mode on `device`, processor or None, device) from a local folder, offline."""
    folder = check_weights(backend, weights)
    transformers = require_package("transformers", f"the '{backend}' backend")
    require_package("torch", f"the '{backend}' backend")
    import torch

    dev = pick_device(device)
    dtype = torch.bfloat16 if dev.startswith("cuda") else torch.float32
    try:
        cls = getattr(transformers, model_class)
        model = cls.from_pretrained(folder, local_files_only=True, dtype=dtype).to(dev).eval()
        processor = None
        if processor_class is not None:
            processor = getattr(transformers, processor_class).from_pretrained(folder, local_files_only=True)
    except (OSError, ValueError, KeyError) as exc:
        raise StageError(f"backend '{backend}': could not load {model_class} from {folder}: {exc}") from exc
    return model, processor, dev
