"""Engine figures: a no-op rerun over 1,000 cached episodes, and store throughput against np.save/np.load."""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import ROOT, figure, note, parser


def noop_rerun(n: int, tmp: Path) -> None:
    import yaml

    import tests.stagelib  # noqa: F401  (the small test stage t_double)
    from dppipe.manifest import load_pipeline
    from dppipe.run import Runner, make_executor, plan
    from dppipe.store import Store
    from dppipe.testing import make_episode

    videos = tmp / "videos"
    note(f"writing {n} tiny episodes ...")
    for i in range(n):
        make_episode(videos, name=f"ep{i:04d}", n_frames=2, size=(16, 16), seed=i)
    pipe_path = tmp / "pipe.yaml"
    pipe_path.write_text(yaml.safe_dump({"name": "noop", "sources": str(videos),
                                         "steps": [{"stage": "ingest"}, {"stage": "t_double"}]}))
    pipe, _ = load_pipeline(pipe_path)
    store = Store(tmp / "cache")
    note(f"first run: ingest + t_double over {n} episodes (2 workers) ...")
    ex = make_executor(2)
    first = Runner(store, ex).run(plan(pipe, store, videos))
    ex.close()
    assert first.ok, first.failed[:3]
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        s = Runner(store).run(plan(pipe, store, videos))
        times.append(time.perf_counter() - t0)
        assert s.counts() == {"HIT": 2 * n}, s.counts()
    figure("noop_rerun_1000_s", round(min(times), 4), "s", "<= 1 s (keys and existence checks only)",
           episodes=n, artifacts=2 * n, what="plan + run in-process, best of 3")
    env = dict(os.environ, DPPIPE_PLUGINS="tests.stagelib", PYTHONPATH=str(ROOT))
    cli = []
    for _ in range(2):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "dppipe.cli", "run", str(pipe_path), "--store", str(tmp / "cache")],
                           env=env, capture_output=True, text=True)
        cli.append(time.perf_counter() - t0)
        assert r.returncode == 0, r.stderr
    figure("noop_rerun_1000_cli_s", round(min(cli), 4), "s", "(context: includes interpreter start and imports)",
           episodes=n, artifacts=2 * n, what="`dppipe run` subprocess, best of 2")


def throughput(tmp: Path, reps: int) -> None:
    from dppipe.manifest import KeySpec
    from dppipe.store import Store

    rng = np.random.default_rng(0)
    points = rng.normal(size=(300, 4, 128, 3)).astype(np.float32)
    kp = rng.normal(size=(300, 6, 3)).astype(np.float32)
    store = Store(tmp / "tp")
    w_store, w_np, r_store, r_np = [], [], [], []
    keys = []
    for i in range(reps):
        spec = KeySpec(stage="bench", version="1", params={"i": i})
        t0 = time.perf_counter()
        with store.writer(spec) as w:
            w.write_array("points", points, compress=False)
            w.write_array("keypoints", kp, compress=False)
        w_store.append(time.perf_counter() - t0)
        keys.append(spec.key)
        d = tmp / f"np{i}"
        d.mkdir()
        t0 = time.perf_counter()
        np.save(d / "points.npy", points)
        np.save(d / "keypoints.npy", kp)
        w_np.append(time.perf_counter() - t0)
    for i, key in enumerate(keys):
        t0 = time.perf_counter()
        art = store.open("bench", key)
        a, b = art.array("points"), art.array("keypoints")
        r_store.append(time.perf_counter() - t0)
        assert a.shape == points.shape and b.shape == kp.shape
        d = tmp / f"np{i}"
        t0 = time.perf_counter()
        np.load(d / "points.npy")
        np.load(d / "keypoints.npy")
        r_np.append(time.perf_counter() - t0)
    mb = (points.nbytes + kp.nbytes) / 1e6
    ws, wn = statistics.median(w_store), statistics.median(w_np)
    rs, rn = statistics.median(r_store), statistics.median(r_np)
    settings = dict(mb=round(mb, 3), reps=reps, store_write_ms=round(ws * 1e3, 2), npsave_ms=round(wn * 1e3, 2),
                    store_read_ms=round(rs * 1e3, 2), npload_ms=round(rn * 1e3, 2),
                    what="whole artifact (staging, checksums, manifest, rename) vs two .npy files")
    figure("store_write_vs_npsave", round(wn / ws, 3), "ratio", ">= 0.5 (store throughput / np.save's)", **settings)
    figure("store_read_vs_npload", round(rn / rs, 3), "ratio", ">= 0.5 (store throughput / np.load's)", **settings)


def main():
    args = parser(__doc__).parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="dppipe-bench-engine-"))
    try:
        throughput(tmp, 5 if args.quick else 20)
        noop_rerun(200 if args.quick else 1000, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
