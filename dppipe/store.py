"""The content-addressed store: a local folder or an fsspec URL.

Layout under the root:

    <stage>/<key[:2]>/<key>/        one artifact: a zarr v3 group, `files/`, and `manifest.json` (last)
    .staging/<uuid>/                 artifacts being written (local stores); renamed into place at once
    refs/<name>                      "<stage>/<key>": the roots of `gc`
    failures/<stage>/<key>.json      why a (stage, episode) failed; removed when it later succeeds
    index/<stage>/<episode>.json     the last key written for an episode (for `plan`'s reasons)
    .corrupt/                        artifacts `verify` found broken (moved aside, then recomputed)

Writing locally: everything into `.staging/<uuid>/`, then one atomic `rename` into place; the first
writer wins, a second one discards its copy. On an object store (no rename): arrays and files first,
`manifest.json` last. Reading is read-only; every array carries a crc32c checksum checked on read.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import json
import os
import shutil
import socket
import tempfile
import uuid
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from dppipe.errors import StoreError
from dppipe.manifest import ArrayInfo, ArtifactManifest, KeySpec, canonical_json, sha256_file

MANIFEST = "manifest.json"
CHUNK_BYTES = 16 << 20


def checksum(arr: np.ndarray) -> str:
    import google_crc32c

    data = np.ascontiguousarray(arr)
    return f"crc32c:{google_crc32c.value(data.view(np.uint8).reshape(-1).data) if data.size else 0:08x}"


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _packages() -> dict[str, str]:
    from importlib import metadata

    out = {}
    for name in ("dppipe", "numpy", "zarr", "torch", "mujoco", "opencv-contrib-python-headless", "mediapipe"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


_PACKAGES: dict[str, str] | None = None


def packages() -> dict[str, str]:
    global _PACKAGES
    if _PACKAGES is None:
        _PACKAGES = _packages()
    return _PACKAGES


_CPU: str | None = None


def cpu_signature() -> str:
    """The processor floating-point results can depend on: its model and the widest vector extension the
    math libraries may pick (a float reduction summed in another order gives other low bits)."""
    global _CPU
    if _CPU is None:
        import platform

        model, flags = platform.processor() or platform.machine(), set()
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name") and ":" in line:
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags") and ":" in line:
                    flags = set(line.split(":", 1)[1].split())
                if flags and model:
                    break
        except OSError:
            pass
        isa = next((f for f in ("avx512f", "avx2", "avx", "sse4_2", "neon", "asimd") if f in flags), "")
        _CPU = f"{model}; {isa}; {os.cpu_count()} cpus" if isa else f"{model}; {os.cpu_count()} cpus"
    return _CPU


def is_disk_full(exc: BaseException) -> bool:
    """A write that found no space (or no quota) left."""
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


class Store:
    """A store root. `Store("cache")`, `Store("/abs/path")`, `Store("file:///x")`, `Store("memory://x")`."""

    def __init__(self, url: str | os.PathLike):
        import fsspec.core

        url = str(url)
        self.url = url
        protocol = url.split("://", 1)[0] if "://" in url else "file"
        self.local = protocol in ("file", "local")
        if self.local:
            path = url.split("://", 1)[1] if "://" in url else url
            self.root = str(Path(path).expanduser().resolve())
            self.fs = None
        else:
            self.fs, self.root = fsspec.core.url_to_fs(url)
            self.root = self.root.rstrip("/")

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    # --- paths -------------------------------------------------------------------------------------
    def _join(self, *parts: str) -> str:
        return "/".join([self.root.rstrip("/"), *parts])

    def artifact_path(self, stage: str, key: str) -> str:
        return self._join(stage, key[:2], key)

    def _exists(self, path: str) -> bool:
        return os.path.exists(path) if self.local else self.fs.exists(path)

    def _read_text(self, path: str) -> str:
        if self.local:
            return Path(path).read_text()
        with self.fs.open(path, "r") as f:
            return f.read()

    def _write_text(self, path: str, text: str) -> None:
        """Small metadata files: write to a temp name and rename (local), or put (remote)."""
        if self.local:
            p = Path(path)
            tmp = p.with_name(f".{p.name}.{uuid.uuid4().hex}")
            try:
                p.parent.mkdir(parents=True, exist_ok=True)
                tmp.write_text(text)
                os.replace(tmp, p)
            except OSError as exc:
                tmp.unlink(missing_ok=True)
                if is_disk_full(exc):
                    raise StoreError(self.full_message(str(p))) from None
                raise
        else:
            self.fs.makedirs(path.rsplit("/", 1)[0], exist_ok=True)
            with self.fs.open(path, "w") as f:
                f.write(text)

    def full_message(self, where: str | None = None) -> str:
        """One line for a write that found no space: the store's disk, or the one holding `where` (a
        stage's scratch files elsewhere)."""
        where = str(where or "")
        roots = (self.root, os.path.realpath(self.root)) if self.local else (self.root,)
        if not where or where.startswith(roots):
            return f"the store at {self.root} is full (no space left on its disk): nothing half-written was kept; free space and rerun"
        return f"the disk holding {where} is full (no space left): nothing half-written was kept; free space and rerun"

    def _rm(self, path: str) -> None:
        if self.local:
            p = Path(path)
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            elif p.exists():
                p.unlink()
        elif self.fs.exists(path):
            self.fs.rm(path, recursive=True)

    def _listdir(self, path: str) -> list[str]:
        if self.local:
            try:
                return sorted(os.listdir(path))
            except FileNotFoundError:
                return []
        try:
            return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(path, detail=False))
        except FileNotFoundError:
            return []

    # --- artifacts ---------------------------------------------------------------------------------
    def exists(self, stage: str, key: str) -> bool:
        """An artifact exists when its manifest does. No array is read."""
        return self._exists(self.artifact_path(stage, key) + "/" + MANIFEST)

    def manifest(self, stage: str, key: str) -> ArtifactManifest:
        path = self.artifact_path(stage, key) + "/" + MANIFEST
        try:
            text = self._read_text(path)
        except FileNotFoundError:
            raise StoreError(f"no artifact {stage}/{key} in {self.url}") from None
        try:
            return ArtifactManifest.model_validate_json(text)
        except Exception as exc:
            raise StoreError(f"{path}: unreadable manifest: {exc}") from exc

    def open(self, stage: str, key: str) -> "Artifact":
        return Artifact(self, stage, key, self.manifest(stage, key))

    def stages(self) -> list[str]:
        """The stage folders of the root (a file there, such as the default store's README.md, is none)."""
        names = [d for d in self._listdir(self.root) if not d.startswith(".") and d not in ("refs", "failures", "index")]
        if self.local:
            return [d for d in names if os.path.isdir(os.path.join(self.root, d))]
        return [d for d in names if self.fs.isdir(self._join(d))]

    def iter_keys(self, stage: str | None = None) -> Iterator[tuple[str, str]]:
        """(stage, key) for every directory that looks like an artifact (with or without manifest)."""
        for st in [stage] if stage else self.stages():
            for pre in self._listdir(self._join(st)):
                if len(pre) != 2:
                    continue
                for key in self._listdir(self._join(st, pre)):
                    if key.startswith(pre) and len(key) == 64:
                        yield st, key

    def find(self, key: str) -> str:
        """The stage that holds `key`."""
        for st in self.stages():
            if self.exists(st, key):
                return st
        raise StoreError(f"no artifact with key {key} in {self.url}")

    def resolve(self, key_or_ref: str) -> tuple[str, str]:
        """(stage, key) from a full key, a unique key prefix, 'stage/key', or a ref name."""
        if "/" in key_or_ref and len(key_or_ref.rsplit("/", 1)[1]) == 64:
            st, key = key_or_ref.rsplit("/", 1)
            if self.exists(st, key):
                return st, key
        ref = self.get_ref(key_or_ref)
        if ref is not None:
            return ref
        if len(key_or_ref) == 64:
            return self.find(key_or_ref), key_or_ref
        if len(key_or_ref) >= 4:
            hits = [(s, k) for s, k in self.iter_keys() if k.startswith(key_or_ref) and self.exists(s, k)]
            if len(hits) == 1:
                return hits[0]
            if len(hits) > 1:
                raise StoreError(f"key prefix '{key_or_ref}' is ambiguous: {len(hits)} artifacts match")
        raise StoreError(f"'{key_or_ref}' is neither a key, a key prefix nor a ref in {self.url}")

    @contextlib.contextmanager
    def writer(self, spec: KeySpec, episode: str | None = None) -> Iterator["Writer"]:
        """Write one artifact; committed when the block exits without error, discarded otherwise."""
        w = Writer(self, spec, episode)
        try:
            yield w
        except BaseException:
            w.abort()
            raise
        w.commit()

    def remove(self, stage: str, key: str) -> None:
        self._rm(self.artifact_path(stage, key))

    def quarantine(self, stage: str, key: str) -> str:
        """Move a broken artifact aside so the next run recomputes it; returns where it went."""
        src = self.artifact_path(stage, key)
        dst = self._join(".corrupt", f"{stage}-{key}-{uuid.uuid4().hex[:8]}")
        if self.local:
            Path(dst).parent.mkdir(parents=True, exist_ok=True)
            try:
                os.rename(src, dst)
            except FileNotFoundError:
                pass
        else:
            if self.fs.exists(src):
                self.fs.mv(src, dst, recursive=True)
        return dst

    # --- refs --------------------------------------------------------------------------------------
    def set_ref(self, name: str, stage: str, key: str) -> None:
        if not name or name.startswith("/") or ".." in name.split("/"):
            raise StoreError(f"bad ref name '{name}'")
        self._write_text(self._join("refs", name), f"{stage}/{key}\n")

    def get_ref(self, name: str) -> tuple[str, str] | None:
        if not name or ".." in name.split("/"):
            return None
        path = self._join("refs", name)
        if not self._exists(path) or (self.local and os.path.isdir(path)):
            return None
        stage, key = self._read_text(path).strip().rsplit("/", 1)
        return stage, key

    def refs(self) -> dict[str, tuple[str, str]]:
        out = {}
        base = self._join("refs")
        if self.local:
            for p in sorted(Path(base).rglob("*")) if Path(base).exists() else []:
                if p.is_file() and not p.name.startswith("."):
                    name = p.relative_to(base).as_posix()
                    out[name] = self.get_ref(name)
        else:
            if self.fs.exists(base):
                for p in self.fs.find(base):
                    name = p[len(base.rstrip("/")) + 1 :] if p.startswith(base) else p.split("/refs/", 1)[1]
                    out[name] = self.get_ref(name)
        return out

    # --- failures and the episode index --------------------------------------------------------------
    def record_failure(self, stage: str, key: str, episode: str | None, reason: str) -> None:
        rec = {"stage": stage, "key": key, "episode": episode, "reason": reason, "time": now_iso()}
        self._write_text(self._join("failures", stage, f"{key}.json"), json.dumps(rec, indent=1))

    def clear_failure(self, stage: str, key: str) -> None:
        path = self._join("failures", stage, f"{key}.json")
        if self._exists(path):
            self._rm(path)

    def failure(self, stage: str, key: str) -> dict | None:
        path = self._join("failures", stage, f"{key}.json")
        if not self._exists(path):
            return None
        return json.loads(self._read_text(path))

    def failures(self) -> list[dict]:
        out = []
        for st in self._listdir(self._join("failures")):
            for name in self._listdir(self._join("failures", st)):
                if name.endswith(".json"):
                    with contextlib.suppress(Exception):
                        out.append(json.loads(self._read_text(self._join("failures", st, name))))
        return out

    def index_episode(self, step: str, episode: str, spec: KeySpec) -> None:
        self._write_text(self._join("index", step, f"{_safe(episode)}.json"), canonical_json(spec))

    def last_spec(self, step: str, episode: str) -> KeySpec | None:
        path = self._join("index", step, f"{_safe(episode)}.json")
        if not self._exists(path):
            return None
        try:
            return KeySpec.model_validate_json(self._read_text(path))
        except Exception:
            return None


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.=" else "_" for c in name)


class Writer:
    """Collects one artifact in a staging folder; `commit` puts it in place atomically."""

    def __init__(self, store: Store, spec: KeySpec, episode: str | None):
        from dppipe import zarrio

        self.store = store
        self.spec = spec
        self.key = spec.key
        self.episode = episode
        self.started = now_iso()
        if store.local:
            self.staging = Path(store.root) / ".staging" / uuid.uuid4().hex
        else:
            self.staging = Path(tempfile.mkdtemp(prefix="dppipe-staging-"))
        self.staging.mkdir(parents=True, exist_ok=True)
        try:
            zarrio.write_group(self.staging)
        except BaseException:
            shutil.rmtree(self.staging, ignore_errors=True)
            raise
        self.arrays: dict[str, ArrayInfo] = {}
        self.files: dict[str, str] = {}
        self.attrs: dict[str, Any] = {}
        self.metrics: dict[str, Any] = {}
        self.derived: dict[str, Any] = {}
        self.code_fingerprint: str | None = None
        self.committed = False

    def write_array(self, name: str, arr: np.ndarray, compress: bool = True) -> None:
        from dppipe import zarrio

        arr = np.ascontiguousarray(arr)
        if arr.dtype == object:
            raise StoreError(f"array '{name}' has dtype object; store JSON in attrs instead")
        if name in self.arrays or "/" in name or name.startswith(".") or name in ("files", MANIFEST, "zarr.json"):
            raise StoreError(f"bad or duplicate array name '{name}'")
        try:
            zarrio.write_array(self.staging, name, arr, CHUNK_BYTES, compress)
        except TypeError as exc:
            raise StoreError(str(exc)) from None
        self.arrays[name] = ArrayInfo(shape=tuple(int(s) for s in arr.shape), dtype=str(arr.dtype), checksum=checksum(arr))

    def write_file(self, name: str, data: bytes | str | os.PathLike) -> None:
        if "/" in name or name.startswith("."):
            raise StoreError(f"bad artifact file name '{name}'")
        dst = self.staging / "files" / name
        dst.parent.mkdir(exist_ok=True)
        if isinstance(data, bytes):
            dst.write_bytes(data)
        else:
            src = Path(data)
            if src.is_dir():
                shutil.copytree(src, dst)
            else:
                shutil.copyfile(src, dst)
        self.files[name] = _digest_path(dst)

    def manifest(self) -> ArtifactManifest:
        return ArtifactManifest(
            key=self.key,
            spec=self.spec,
            episode=self.episode,
            arrays=self.arrays,
            files=self.files,
            attrs=self.attrs,
            metrics=self.metrics,
            derived=self.derived,
            started=self.started,
            ended=now_iso(),
            host=socket.gethostname(),
            cpu=cpu_signature(),
            packages=packages(),
            code_fingerprint=self.code_fingerprint,
        ).sealed()

    def commit(self) -> bool:
        """Put the artifact in place. Returns False if another writer got there first."""
        text = self.manifest().model_dump_json(indent=1)
        store = self.store
        final = store.artifact_path(self.spec.stage, self.key)
        try:
            if store.local:
                (self.staging / MANIFEST).write_text(text)
                parent = os.path.dirname(final)
                if not os.path.isdir(parent):
                    os.makedirs(parent, exist_ok=True)
                try:
                    os.rename(self.staging, final)
                except OSError:
                    if store.exists(self.spec.stage, self.key):
                        return False  # the first writer won; ours is discarded below
                    # a leftover folder without a manifest (never produced by rename): replace it
                    store.quarantine(self.spec.stage, self.key)
                    os.rename(self.staging, final)
                self.committed = True
                return True
            if store.exists(self.spec.stage, self.key):
                return False
            fs = store.fs
            for path in sorted(self.staging.rglob("*")):
                if path.is_file():
                    rel = path.relative_to(self.staging).as_posix()
                    fs.makedirs(f"{final}/{rel}".rsplit("/", 1)[0], exist_ok=True)
                    fs.put_file(str(path), f"{final}/{rel}")
            with fs.open(f"{final}/{MANIFEST}", "w") as f:
                f.write(text)
            self.committed = True
            return True
        finally:
            if not self.committed or not store.local:
                self.abort()

    def abort(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)


def _digest_path(path: Path) -> str:
    if path.is_dir():
        parts = [f"{p.relative_to(path).as_posix()}:{sha256_file(p)}" for p in sorted(path.rglob("*")) if p.is_file()]
        from dppipe.manifest import sha256_hex

        return sha256_hex("\n".join(parts))
    return sha256_file(path)


_DOWNLOADS: list[Path] = []


def _remove_at_exit(folder: Path) -> None:
    """Remote artifacts' files are downloaded to temp folders: removed when the process exits (not when
    the Artifact goes, since a caller may hold a returned path longer than the Artifact)."""
    if not _DOWNLOADS:
        import atexit

        atexit.register(lambda: [shutil.rmtree(d, ignore_errors=True) for d in _DOWNLOADS])
    _DOWNLOADS.append(folder)


class Artifact:
    """A committed artifact, read-only."""

    def __init__(self, store: Store, stage: str, key: str, manifest: ArtifactManifest):
        self.store = store
        self.stage = stage
        self.key = key
        self.manifest = manifest
        self.path = store.artifact_path(stage, key)
        self._local_files: Path | None = None

    def __repr__(self) -> str:
        return f"Artifact({self.stage}/{self.key[:12]}, episode={self.episode!r})"

    @property
    def episode(self) -> str | None:
        return self.manifest.episode

    @property
    def attrs(self) -> dict[str, Any]:
        return self.manifest.attrs

    @property
    def spec(self) -> KeySpec:
        return self.manifest.spec

    def has(self, name: str) -> bool:
        return name in self.manifest.arrays

    def _get(self, rel: str) -> bytes | None:
        path = f"{self.path}/{rel}"
        try:
            if self.store.local:
                with open(path, "rb") as f:
                    return f.read()
            return self.store.fs.cat_file(path)
        except FileNotFoundError:
            return None

    def _zarr_read(self, name: str) -> np.ndarray:
        """Fallback for arrays written by another zarr writer (other codecs)."""
        import zarr

        if self.store.local:
            group = zarr.open_group(self.path, mode="r", zarr_format=3)
        else:
            from zarr.storage import FsspecStore

            zs = FsspecStore.from_url(f"{self.store.url.split('://', 1)[0]}://{self.path}", read_only=True)
            group = zarr.open_group(zs, mode="r", zarr_format=3)
        return np.asarray(group[name][...])

    def array(self, name: str, verify: bool = True) -> np.ndarray:
        """The array, read-only; its checksum is checked unless `verify=False`."""
        from dppipe import zarrio

        info = self.manifest.arrays.get(name)
        if info is None:
            raise StoreError(
                f"artifact {self.stage}/{self.key[:12]} has no array '{name}'; arrays: {', '.join(self.manifest.arrays)}"
            )
        try:
            raw_meta = self._get(f"{name}/zarr.json")
            if raw_meta is None:
                raise StoreError(f"{self.path}/{name}: missing zarr.json")
            data = zarrio.read_array(lambda rel: self._get(f"{name}/{rel}"), json.loads(raw_meta))
            if data is None:
                data = self._zarr_read(name)
        except StoreError:
            raise
        except Exception as exc:
            raise StoreError(f"{self.path}/{name}: unreadable array: {exc}") from exc
        if data.shape != tuple(info.shape) or str(data.dtype) != info.dtype:
            raise StoreError(f"{self.path}/{name}: stored {data.shape} {data.dtype}, manifest says {info.shape} {info.dtype}")
        if verify and checksum(data) != info.checksum:
            raise StoreError(f"{self.path}/{name}: checksum mismatch (corrupt array); run `dppipe verify`")
        data.setflags(write=False)
        return data

    def file_path(self, name: str) -> Path:
        """A local path to a stored file (downloaded to a temp folder for remote stores)."""
        if name not in self.manifest.files:
            raise StoreError(
                f"artifact {self.stage}/{self.key[:12]} has no file '{name}'; files: {', '.join(self.manifest.files) or 'none'}"
            )
        if self.store.local:
            return Path(self.path) / "files" / name
        if self._local_files is None:
            self._local_files = Path(tempfile.mkdtemp(prefix="dppipe-files-"))
            _remove_at_exit(self._local_files)
        dst = self._local_files / name
        if not dst.exists():
            src = f"{self.path}/files/{name}"
            if self.store.fs.isdir(src):
                self.store.fs.get(src, str(dst), recursive=True)
            else:
                self.store.fs.get_file(src, str(dst))
        return dst

    def read_file(self, name: str) -> bytes:
        return self.file_path(name).read_bytes()

    def input_keys(self) -> dict[str, list[str]]:
        out = {}
        for slot, ref in self.spec.inputs.items():
            out[slot] = list(ref) if isinstance(ref, list) else [ref]
        return out
