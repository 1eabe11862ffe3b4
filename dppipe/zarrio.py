"""A small, fast path for the zarr v3 arrays the store writes (regular chunks; bytes + optional blosc).

zarr-python's general machinery costs ~10 ms per array in metadata and event-loop round trips, which
dominates artifacts of a few MB. Writing the v3 layout directly (a `zarr.json` per node, one file per
chunk, v2-style keys `0.0.0`) costs what the bytes cost, and the result is an ordinary zarr v3 group that
zarr-python (or any v3 reader) opens. Reading takes the same fast path when an array uses only the
codecs written here and falls back to zarr-python otherwise.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from pathlib import Path
from typing import Callable

import numpy as np

GROUP_META = json.dumps({"attributes": {}, "zarr_format": 3, "node_type": "group"})
_DTYPES = {"bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64", "float32", "float64"}


def _fill(dtype: np.dtype):
    return False if dtype == np.bool_ else (0.0 if dtype.kind == "f" else 0)


def _blosc(dtype: np.dtype):
    from numcodecs import Blosc

    return Blosc(cname="lz4", clevel=1, shuffle=Blosc.BITSHUFFLE if dtype.itemsize == 1 else Blosc.SHUFFLE)


def array_meta(arr: np.ndarray, chunks: tuple[int, ...], compress: bool) -> dict:
    dt = arr.dtype
    codecs: list[dict] = [{"name": "bytes"} if dt.itemsize == 1 else {"name": "bytes", "configuration": {"endian": "little"}}]
    if compress:
        codecs.append({"name": "blosc", "configuration": {
            "typesize": dt.itemsize, "cname": "lz4", "clevel": 1,
            "shuffle": "bitshuffle" if dt.itemsize == 1 else "shuffle", "blocksize": 0}})
    return {
        "shape": list(arr.shape),
        "data_type": str(dt),
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": list(chunks)}},
        "chunk_key_encoding": {"name": "v2", "configuration": {"separator": "."}},
        "fill_value": _fill(dt),
        "codecs": codecs,
        "attributes": {},
        "zarr_format": 3,
        "node_type": "array",
        "storage_transformers": [],
    }


def _write(path, data: bytes | str) -> None:
    """Create and write one file (a new one: staging folders are private to their writer)."""
    view = memoryview(data.encode() if isinstance(data, str) else data).cast("B")
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        while view:
            view = view[os.write(fd, view):]
    finally:
        os.close(fd)


def write_group(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    _write(os.path.join(folder, "zarr.json"), GROUP_META)


def write_array(folder: Path, name: str, arr: np.ndarray, chunk_bytes: int, compress: bool) -> None:
    """Write `arr` as `<folder>/<name>`, chunked along axis 0 only."""
    arr = np.ascontiguousarray(arr)
    if str(arr.dtype) not in _DTYPES:
        raise TypeError(f"array '{name}': dtype {arr.dtype} is not stored (use one of {sorted(_DTYPES)})")
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    node = os.path.join(folder, name)
    os.mkdir(node)
    codec = None
    if arr.ndim == 0:
        raise TypeError(f"array '{name}' is 0-d; keep scalars in attrs")
    row = max(1, math.prod(arr.shape[1:]) * arr.dtype.itemsize)
    rows = max(1, min(arr.shape[0], chunk_bytes // row)) if arr.shape[0] else 1
    chunks = (rows, *[max(1, s) for s in arr.shape[1:]])
    _write(os.path.join(node, "zarr.json"), json.dumps(array_meta(arr, chunks, compress)))
    if arr.size == 0:
        return
    codec = _blosc(arr.dtype) if compress else None
    tail = "".join(".0" for _ in arr.shape[1:])
    for i, start in enumerate(range(0, arr.shape[0], rows)):
        block = arr[start : start + rows]
        if block.shape[0] < rows:  # zarr stores edge chunks at full chunk size
            pad = np.zeros((rows, *arr.shape[1:]), arr.dtype)
            pad[: block.shape[0]] = block
            block = pad
        data = codec.encode(block) if codec else memoryview(np.ascontiguousarray(block)).cast("B")
        _write(os.path.join(node, f"{i}{tail}"), data)


def read_array(get: Callable[[str], bytes | None], meta: dict) -> np.ndarray | None:
    """Read an array through `get(relative_path) -> bytes | None`; None if the codecs are not ours."""
    codecs = meta.get("codecs", [])
    names = [c["name"] for c in codecs]
    if names not in (["bytes"], ["bytes", "blosc"]) or meta["chunk_grid"]["name"] != "regular":
        return None
    enc = meta.get("chunk_key_encoding", {})
    sep = enc.get("configuration", {}).get("separator", "/" if enc.get("name") == "default" else ".")
    prefix = "c" + sep if enc.get("name") == "default" else ""
    if (codecs[0].get("configuration") or {}).get("endian", "little") != "little":
        return None
    dtype = np.dtype(meta["data_type"])
    shape = tuple(meta["shape"])
    chunks = tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
    out = np.full(shape, meta.get("fill_value") or 0, dtype=dtype)
    if out.size == 0:
        return out
    from numcodecs import Blosc

    blosc = Blosc() if "blosc" in names else None
    grid = [range(math.ceil(s / c)) for s, c in zip(shape, chunks)]
    for idx in itertools.product(*grid):
        raw = get(prefix + sep.join(map(str, idx)))
        if raw is None:
            continue
        data = blosc.decode(raw) if blosc else raw
        block = np.frombuffer(data, dtype=dtype).reshape(chunks)
        if not idx:
            return block.copy()
        sl = tuple(slice(i * c, min((i + 1) * c, s)) for i, c, s in zip(idx, chunks, shape))
        out[sl] = block[tuple(slice(0, x.stop - x.start) for x in sl)]
    return out


def local_getter(node: str) -> Callable[[str], bytes | None]:
    def get(rel: str) -> bytes | None:
        try:
            with open(os.path.join(node, rel), "rb") as f:
                return f.read()
        except FileNotFoundError:
            return None

    return get
