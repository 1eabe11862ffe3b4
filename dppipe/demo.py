"""`dppipe demo` (what `make demo` runs) and the synthesized sources of a pipeline.

The demo is `manifests/smoke/demo.yaml`: synthesize a small pretraining corpus and small task
demonstrations in the simulated world, extract, annotate contacts automatically, tokenize, pretrain,
fine-tune, deploy on the simulated robot, and print the success table. Everything is cached: a second
run is a cache hit from end to end.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
import uuid
from pathlib import Path

from dppipe.manifest import Pipeline, canonical_json, resolve_sources

REPO = Path(__file__).resolve().parent.parent
DEMO_MANIFEST = REPO / "manifests" / "smoke" / "demo.yaml"
STAMP = ".dppipe-synth.json"


# What synthesis reads: its module, the world, the human hand and its model, the task registry, the
# wrist-rotation helper, and the writers of the episode files (not the robot, the oracle or deploy).
SYNTH_FILES = ("dppipe/sim/synth.py", "dppipe/sim/world.py", "dppipe/sim/human.py", "dppipe/sim/tasks.py",
               "dppipe/sim/control.py", "dppipe/robot/assets/human_hand.xml", "dppipe/io/write.py",
               "dppipe/io/sidecar.py")


def synthesizer_fingerprint() -> str:
    """sha256 over the synthesizer's code and hand model: "same seed, same bytes" holds for one version
    of them, so a source synthesized by older code is made again rather than reused."""
    import hashlib

    files = [REPO / f for f in SYNTH_FILES]
    h = hashlib.sha256()
    for p in files:
        h.update(p.name.encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def ensure_synth(pipe: Pipeline, base: Path, progress: bool = True) -> dict[str, Path]:
    """Synthesize every source the manifest describes and that is not there yet (same spec = skip)."""
    folders = resolve_sources(pipe, base)
    for name, spec in pipe.synth.items():
        folder = folders.get(name)
        if folder is None:
            from dppipe.errors import ConfigError

            raise ConfigError(f"pipeline '{pipe.name}': synth names source '{name}', which `sources` lacks")
        want = canonical_json({"spec": spec.model_dump(mode="json"), "synthesizer": synthesizer_fingerprint()})
        stamp = folder / STAMP
        if stamp.exists() and stamp.read_text() == want:
            continue
        from dppipe.sim.synth import synthesize

        tmp = folder.with_name(f".{folder.name}.{uuid.uuid4().hex[:8]}")
        t0 = time.perf_counter()
        kind = "diverse" if spec.diverse else spec.task
        print(f"synthesizing '{name}': {spec.episodes} {kind} episodes of {', '.join(spec.objects)} -> {folder}",
              file=sys.stderr, flush=True)
        synthesize(tmp, task=spec.task, objects=list(spec.objects), episodes=spec.episodes, seed=spec.seed,
                   diverse=spec.diverse, resolution=tuple(spec.resolution))
        (tmp / STAMP).write_text(want)
        if folder.exists():
            shutil.rmtree(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp.rename(folder)
        print(f"  done in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return folders


def run_demo(store: str | None = None, workers: int = 2, manifest: Path | None = None) -> bool:
    from dppipe.cli import _print_deploy_tables, _run_pipeline
    from dppipe.manifest import load_pipeline

    t0 = time.perf_counter()
    pipe, base = load_pipeline(manifest or DEMO_MANIFEST)
    summary = _run_pipeline(pipe, base, store, None, workers)
    _print_deploy_tables(summary)
    minutes = (time.perf_counter() - t0) / 60
    print(json.dumps({"demo_minutes": round(minutes, 2), "ok": summary.ok, "counts": summary.counts()}))
    return summary.ok
