"""Real `dppipe` processes: killed mid-write and resumed, two at once on one store, corrupt bytes."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dppipe.store import Store
from tests.engine_fixtures import make_videos, write_pipeline

ROOT = Path(__file__).resolve().parent.parent


def _env(tmp=None):
    """The child's environment; with `tmp`, its temporary files (a stage's scratch folder, which a killed
    process leaves behind) go there instead of the system's temporary folder."""
    env = dict(os.environ)
    env["DPPIPE_PLUGINS"] = "tests.stagelib"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    if tmp is not None:
        env["TMPDIR"] = str(tmp)
    return env


def _cmd(*args):
    return [sys.executable, "-m", "dppipe.cli", *map(str, args)]


def _events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture
def slow_world(tmp_path):
    videos = make_videos(tmp_path / "videos", n=6, n_frames=3)
    pipe = write_pipeline(tmp_path / "pipe.yaml", sources=videos, t_double={"sleep_s": 0.25})
    return tmp_path, videos, pipe


def test_sigkill_at_random_moments_then_resume(slow_world):
    tmp_path, videos, pipe = slow_world
    rng = random.Random(7)
    store_dir = tmp_path / "cache"
    committed_before: set[str] = set()
    for attempt in range(3):
        ev = tmp_path / f"events{attempt}.jsonl"
        proc = subprocess.Popen(_cmd("run", pipe, "--store", store_dir, "--events", ev), env=_env(tmp_path),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
        # wait until the slow stage is under way, then kill at a random moment inside it
        deadline = time.time() + 60
        while time.time() < deadline and not any(e["step"] == "t_double" for e in _events(ev)):
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.6))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        store = Store(store_dir)
        done = {k for s, k in store.iter_keys("t_double") if store.exists(s, k)} if (store_dir / "t_double").exists() else set()
        assert committed_before <= done
        committed_before = done
    # the rerun completes, runs only what had no committed artifact, and nothing is corrupt
    ev = tmp_path / "final.jsonl"
    res = subprocess.run(_cmd("run", pipe, "--store", store_dir, "--events", ev), env=_env(), cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    events = _events(ev)
    ran = {e["key"] for e in events if e["kind"] == "RUN" and e["step"] == "t_double"}
    hit = {e["key"] for e in events if e["kind"] == "HIT" and e["step"] == "t_double"}
    assert hit == committed_before
    assert len(ran) == 6 - len(committed_before) and not (ran & committed_before)
    v = subprocess.run(_cmd("verify", "--store", store_dir), env=_env(), capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stdout + v.stderr
    assert "0 problem(s)" in v.stdout


def test_two_processes_on_one_store(slow_world):
    tmp_path, videos, pipe = slow_world
    store_dir = tmp_path / "cache"
    evs = [tmp_path / "a.jsonl", tmp_path / "b.jsonl"]
    procs = [subprocess.Popen(_cmd("run", pipe, "--store", store_dir, "--events", e), env=_env(), cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for e in evs]
    for p in procs:
        _, err = p.communicate(timeout=180)
        assert p.returncode == 0, err
    events = _events(evs[0]) + _events(evs[1])
    written = [e["key"] for e in events if e["kind"] == "RUN" and e["reason"] != "written by another process"]
    # every key was computed and written exactly once, by one of the two
    assert len(written) == len(set(written)) == 6 + 6 + 1
    store = Store(store_dir)
    assert not list((store_dir / ".staging").iterdir())


def test_flipped_byte_is_found_and_recomputed(tmp_path):
    videos = make_videos(tmp_path / "videos", n=2, n_frames=3)
    pipe = write_pipeline(tmp_path / "pipe.yaml", sources=videos)
    store_dir = tmp_path / "cache"
    assert subprocess.run(_cmd("run", pipe, "--store", store_dir), env=_env(), cwd=tmp_path,
                          capture_output=True, timeout=120).returncode == 0
    store = Store(store_dir)
    key = next(k for s, k in store.iter_keys("t_double"))
    chunk = next(p for p in (Path(store.artifact_path("t_double", key)) / "big").rglob("*") if p.is_file() and p.name != "zarr.json")
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x01
    chunk.write_bytes(bytes(data))
    v = subprocess.run(_cmd("verify", "--store", store_dir), env=_env(), capture_output=True, text=True, timeout=60)
    assert v.returncode == 1
    assert key[:12] in v.stdout and "big" in v.stdout
    ev = tmp_path / "ev.jsonl"
    r = subprocess.run(_cmd("run", pipe, "--store", store_dir, "--events", ev), env=_env(), cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    runs = [e for e in _events(ev) if e["kind"] == "RUN"]
    assert [e["key"] for e in runs if e["step"] == "t_double"] == [key]
    assert store.open("t_double", key).array("big") is not None  # sound again
    v2 = subprocess.run(_cmd("verify", "--store", store_dir), env=_env(), capture_output=True, text=True, timeout=60)
    assert v2.returncode == 0


def test_help_imports_no_heavy_modules():
    code = (
        "import sys\n"
        "from typer.testing import CliRunner\n"
        "from dppipe.cli import app\n"
        "r = CliRunner().invoke(app, ['--help'])\n"
        "assert r.exit_code == 0, r.output\n"
        "heavy = [m for m in ('torch', 'mujoco', 'transformers', 'cv2', 'mediapipe', 'open3d', 'zarr') if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=_env())
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_cli_error_is_one_line_and_exit_1(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nsteps:\n  - stage: ingest\n    parms: {}\n")
    r = subprocess.run(_cmd("plan", bad), env=_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [
        f"error: {bad}: unknown key 'steps.0.parms'; valid keys: id, inputs, params, prefer_ref, ref, sources, stage"
    ]


def test_pool_workers_get_a_thread_budget_and_keep_user_settings(monkeypatch):
    from dppipe.run import ProcessExecutor
    from dppipe.runtime import limit_threads, threads_per_worker

    monkeypatch.delenv("OPENCV_FOR_THREADS_NUM", raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")  # the user's own choice wins
    ex = ProcessExecutor(2)
    try:
        got = {v: ex._pool.submit(os.getenv, v).result(timeout=60) for v in ("OPENCV_FOR_THREADS_NUM", "MKL_NUM_THREADS")}
    finally:
        ex.close()
    assert got == {"OPENCV_FOR_THREADS_NUM": str(threads_per_worker(2)), "MKL_NUM_THREADS": "3"}
    assert threads_per_worker(10_000) == 1
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    assert limit_threads(2)["OPENBLAS_NUM_THREADS"] == "2"


def test_importing_dppipe_sets_the_environment_defaults_a_user_has_not_set():
    """A script that uses dppipe without the CLI (e.g. `dppipe.demo.run_demo` from Python) renders
    offscreen too: without MUJOCO_GL=egl its deploy step failed with MuJoCo's 'gladLoadGL error'."""
    import os
    import subprocess
    import sys

    code = "import os, dppipe; print(os.environ['MUJOCO_GL'], os.environ['HF_HUB_OFFLINE'])"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "HF_HUB_OFFLINE")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["egl", "1"]
    env["MUJOCO_GL"] = "osmesa"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["osmesa", "1"]
