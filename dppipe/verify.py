"""`verify` (re-check every artifact) and `gc` (keep what refs reach, sweep the rest)."""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path

from dppipe.errors import DppipeError
from dppipe.store import Store, checksum


@dataclasses.dataclass(frozen=True)
class Problem:
    stage: str
    key: str
    what: str


def check_artifact(store: Store, stage: str, key: str) -> str | None:
    """None if the artifact is sound, else what is wrong (first problem found)."""
    if not store.exists(stage, key):
        return "missing manifest.json (an unfinished write)"
    try:
        m = store.manifest(stage, key)
    except DppipeError as exc:
        return str(exc)
    if m.key != key:
        return f"manifest names key {m.key[:12]}, folder is {key[:12]}"
    if m.spec.key != key:
        return f"the manifest's spec hashes to {m.spec.key[:12]}, not to its key {key[:12]}"
    if m.spec.stage != stage:
        return f"the manifest says stage '{m.spec.stage}', stored under '{stage}'"
    if m.checksum is not None and m.content_checksum() != m.checksum:
        return "manifest.json was edited after it was written (its checksum no longer matches its contents: attrs, metrics, files)"
    art = store.open(stage, key)
    for name, info in m.arrays.items():
        try:
            data = art.array(name, verify=False)
        except DppipeError as exc:
            return f"array '{name}': {exc}"
        if checksum(data) != info.checksum:
            return f"array '{name}': checksum mismatch (stored bytes changed)"
    if store.local:
        from dppipe.store import _digest_path

        for name, digest in m.files.items():
            p = Path(art.path) / "files" / name
            if not p.exists():
                return f"file '{name}' is missing"
            if _digest_path(p) != digest:
                return f"file '{name}': sha256 mismatch"
    return None


def verify_store(store: Store, fix: bool = True) -> tuple[list[Problem], int]:
    problems = []
    n = 0
    for stage, key in list(store.iter_keys()):
        n += 1
        what = check_artifact(store, stage, key)
        if what is not None:
            problems.append(Problem(stage, key, what))
            if fix:
                store.quarantine(stage, key)
    return problems, n


def reachable(store: Store) -> set[tuple[str, str]]:
    """Every artifact a ref reaches, following inputs (and `derived` keys) upstream."""
    keep: set[tuple[str, str]] = set()
    todo = [v for v in store.refs().values() if v is not None]
    while todo:
        stage, key = todo.pop()
        if (stage, key) in keep or not store.exists(stage, key):
            continue
        keep.add((stage, key))
        m = store.manifest(stage, key)
        if stage == "ingest":
            continue
        ups = []
        for ref in m.spec.inputs.values():
            ups.extend(ref if isinstance(ref, list) else [ref])
        ups.extend(v for v in m.derived.values() if isinstance(v, str) and len(v) == 64)
        for k in ups:
            try:
                todo.append((store.find(k), k))
            except DppipeError:
                pass
    return keep


def gc_store(store: Store, dry_run: bool = False, staging_age_s: float = 3600.0):
    """Remove artifacts no ref reaches, old staging folders and quarantined artifacts."""
    keep = reachable(store)
    removed = []
    for stage, key in list(store.iter_keys()):
        if (stage, key) not in keep:
            removed.append((stage, key))
            if not dry_run:
                store.remove(stage, key)
    if store.local and not dry_run:
        staging = Path(store.root) / ".staging"
        now = time.time()
        for d in staging.iterdir() if staging.exists() else []:
            if now - d.stat().st_mtime > staging_age_s:
                shutil.rmtree(d, ignore_errors=True)
        shutil.rmtree(Path(store.root) / ".corrupt", ignore_errors=True)
        # resumable training states of keys that are now committed, or abandoned long ago
        resume = Path(store.root) / ".resume"
        for stage_dir in resume.iterdir() if resume.exists() else []:
            for d in stage_dir.iterdir():
                if store.exists(stage_dir.name, d.name) or now - d.stat().st_mtime > 7 * 24 * 3600:
                    shutil.rmtree(d, ignore_errors=True)
        locks = Path(store.root) / ".locks"
        for f in locks.iterdir() if locks.exists() else []:
            try:
                os.unlink(f)
            except OSError:
                pass
    return removed, keep


@dataclasses.dataclass(frozen=True)
class Difference:
    stage: str
    key: str
    episode: str | None
    what: str  # the arrays and files whose bytes differ


def _is_event_log(name: str) -> bool:
    """TensorBoard event logs record wall-clock times by design: two runs never have the same bytes."""
    return ".tfevents" in name or name.startswith("events.out.")


def compare_stores(a: Store, b: Store, order: list[str] | None = None) -> tuple[int, list[Difference], list[tuple[str, str]]]:
    """Artifacts under the same key in two stores (two runs of one pipeline: other threads, workers,
    machines) compared by the checksums of their arrays and the digests of their files. Returns (how
    many keys both have, the differences in `order` of stages (then by episode), the keys only one has).
    TensorBoard event logs are left out (they hold wall-clock times).
    The same key means the same inputs, so a difference is the computation's own: the first stage in
    pipeline order that differs is where a result stopped being reproducible."""
    ka, kb = set(a.iter_keys()), set(b.iter_keys())
    rank = {s: i for i, s in enumerate(order or [])}
    diffs = []
    for stage, key in sorted(ka & kb):
        ma, mb = a.manifest(stage, key), b.manifest(stage, key)
        what = sorted(n for n in set(ma.arrays) | set(mb.arrays)
                      if (ma.arrays.get(n) and ma.arrays[n].checksum) != (mb.arrays.get(n) and mb.arrays[n].checksum))
        what += sorted(f"files/{n}" for n in set(ma.files) | set(mb.files)
                       if ma.files.get(n) != mb.files.get(n) and not _is_event_log(n))
        if what:
            diffs.append(Difference(stage, key, ma.episode, ", ".join(what)))
    diffs.sort(key=lambda d: (rank.get(d.stage, len(rank)), d.stage, d.episode or ""))
    return len(ka & kb), diffs, sorted(ka ^ kb)
