"""Factories for the engine's tests: tiny episode folders and pipeline manifests."""

from __future__ import annotations

from pathlib import Path

import yaml

from dppipe.testing import make_episode

PIPELINE = {
    "name": "t",
    "steps": [
        {"stage": "ingest"},
        {"stage": "t_double", "params": {"factor": 2.0}},
        {"stage": "t_sum", "ref": "t/sum"},
    ],
}


def make_videos(folder: Path, n: int = 3, n_frames: int = 4, seed0: int = 0) -> Path:
    for i in range(n):
        make_episode(folder, name=f"ep{i}", layout="mono", n_frames=n_frames, size=(32, 24), seed=seed0 + i)
    return folder


def write_pipeline(path: Path, sources: Path | None = None, **step_params) -> Path:
    pipe = {"name": PIPELINE["name"], "steps": [dict(s) for s in PIPELINE["steps"]]}
    if sources is not None:
        pipe["sources"] = str(sources)
    for s in pipe["steps"]:
        if s["stage"] in step_params:
            s["params"] = {**s.get("params", {}), **step_params[s["stage"]]}
    path.write_text(yaml.safe_dump(pipe))
    return path
