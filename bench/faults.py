"""Faults and bad input: what the engine does with them, and whether a result is the same everywhere.

Figures (one JSON line each):
- bad_inputs_handled_fraction: the bad-input corpus (`dppipe.testing.bad_input_corpus`: broken videos,
  sidecars with missing, unknown, non-finite or implausible values, files outside the episode, copies,
  manifests with typos and alias bombs) through the real CLI beside good episodes; a case is handled when
  the command exits 1 (or 2 for a manifest), its message is one line naming the file or step and saying
  what the corpus expects, every good episode completes, and `dppipe verify` finds the store clean.
- faults_survived_fraction: `dppipe run` processes killed (SIGKILL) at random moments then resumed, two
  runs at once on one store, a flipped byte in a committed chunk, and a store whose disk fills mid-run
  (a small tmpfs where this runs as root, else skipped); survived when the final store holds exactly the
  results of an undisturbed run and `verify` is clean. The pipeline is the engine's test stages over real
  ingested episodes (`tests/stagelib.py`), so every fault meets the engine's own write path; without
  `--quick`, also a SIGKILL inside each real stage in turn (`dppipe.testing.e2e_pipeline`: extraction,
  retargeting, contacts, tokenize, train mid-checkpoints, deploy) then resumed, byte-identical to the
  undisturbed run.
- demo_bytes_identical_across_threads (`--repro`): the demo's pipeline (`manifests/smoke/demo.yaml`) run
  twice in separate processes, once with one worker and one thread per library, once with two workers
  and two threads; true when every artifact's arrays and files have the same bytes; otherwise the
  settings name the first stage (in pipeline order) that differs and how many artifacts do.

    python bench/faults.py [--quick] [--work DIR] [--repro] [--no-faults] [--no-bad-inputs] [--kills N]
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import figure, note, parser  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _env(threads: int | None = None, plugins: bool = False) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    if plugins:
        env["DPPIPE_PLUGINS"] = "tests.stagelib"
    if threads:
        # the libraries' thread pools; not DPPIPE_TRAIN_THREADS, the train stage's explicit choice of
        # threads, which its results depend on (a float sum split over more threads adds in another order)
        for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env[k] = str(threads)
    return env


def _dppipe(*args, env=None, timeout=1800) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dppipe.cli", *map(str, args)], capture_output=True, text=True,
                          env=env or _env(), timeout=timeout)


# --- bad input -------------------------------------------------------------------------------------------


def bad_inputs(work: Path) -> tuple[int, int, list[str]]:
    from dppipe.store import Store
    from dppipe.testing import bad_input_corpus

    corpus = bad_input_corpus(work / "corpus")
    handled, misses = 0, []
    for case in corpus:
        store = work / "stores" / case.name
        r = _dppipe(*case.argv(store), timeout=600)
        text = r.stdout + r.stderr
        why = "" if case.answered(r.returncode, text) else f"exit {r.returncode}: {text.strip().splitlines()[-1:]}"
        if not why and case.good:
            lacking = [g for g in case.good if not store.exists() or Store(store).get_ref(f"ingest/{g}") is None]
            why = f"good episodes without results: {lacking}" if lacking else ""
        if not why and store.exists():
            v = _dppipe("verify", "--store", store)
            why = "" if v.returncode == 0 else f"verify: {v.stdout.strip().splitlines()[-1:]}"
        handled += not why
        if why:
            misses.append(f"{case.name}: {why}")
        shutil.rmtree(store, ignore_errors=True)
    return handled, len(corpus), misses


# --- faults ----------------------------------------------------------------------------------------------


def _world(work: Path) -> tuple[Path, Path]:
    sys.path.insert(0, str(ROOT))
    from tests.engine_fixtures import make_videos, write_pipeline

    videos = make_videos(work / "videos", n=6, n_frames=3)
    pipe = write_pipeline(work / "pipe.yaml", t_double={"sleep_s": 0.25})
    return videos, pipe


def _arrays_of(store: Path) -> dict:
    from dppipe.store import Store

    st = Store(store)
    return {(s, k): {n: a.checksum for n, a in st.manifest(s, k).arrays.items()} for s, k in st.iter_keys()}


def _kill_during(run_args: list, store: Path, ev: Path, marker: str, delay_s: float, env: dict,
                 wait_s: float = 120) -> bool:
    """Start `dppipe run *run_args` on `store`, wait until its events name `marker`, SIGKILL it `delay_s`
    later; True when it was still running (killed), False when it had already finished."""
    p = subprocess.Popen([sys.executable, "-m", "dppipe.cli", "run", *map(str, run_args), "--store", str(store),
                          "--events", str(ev)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + wait_s
    while time.time() < deadline and p.poll() is None and marker not in (ev.read_text() if ev.exists() else ""):
        time.sleep(0.02)
    time.sleep(delay_s)
    killed = p.poll() is None
    p.send_signal(signal.SIGKILL)
    p.wait()
    return killed


def _resumes_to(run_args: list, store: Path, want: dict, env: dict) -> bool:
    """Run again on `store`: it completes, `verify` is clean and the arrays are `want`'s; the store is removed."""
    r = _dppipe("run", *run_args, "--store", store, env=env)
    v = _dppipe("verify", "--store", store)
    ok = r.returncode == 0 and v.returncode == 0 and _arrays_of(store) == want
    shutil.rmtree(store, ignore_errors=True)
    return ok


def faults(work: Path, kills: int) -> list[tuple[str, bool]]:
    videos, pipe = _world(work)
    env = _env(plugins=True)
    ref = work / "reference"
    r = _dppipe("run", pipe, "--store", ref, "--sources", videos, env=env)
    if r.returncode != 0:
        raise SystemExit(f"bench/faults.py: the undisturbed run failed: {r.stderr.strip().splitlines()[-1:]}")
    want = _arrays_of(ref)
    results: list[tuple[str, bool]] = []

    args = [pipe, "--sources", videos]

    def check(name: str, store: Path) -> None:
        results.append((name, _resumes_to(args, store, want, env)))

    rng = random.Random(0)
    for i in range(kills):  # SIGKILL at a random moment while the slow stage writes, then resume
        store = work / f"kill{i}"
        killed = _kill_during(args, store, work / f"kill{i}.jsonl", '"t_double"', rng.uniform(0.0, 1.2), env)
        check(f"kill{i}" + ("" if killed else " (had finished)"), store)
    store = work / "concurrent"  # two runs at once on one store
    ps = [subprocess.Popen([sys.executable, "-m", "dppipe.cli", "run", str(pipe), "--store", str(store),
                            "--sources", str(videos)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
          for _ in range(2)]
    codes = [p.wait() for p in ps]
    ok_both = codes == [0, 0]
    check("concurrent", store)
    results[-1] = ("concurrent", results[-1][1] and ok_both)
    store = work / "flip"  # a flipped byte in a committed chunk: verify quarantines, the rerun recomputes
    shutil.copytree(ref, store)
    chunks = sorted(p for p in (store / "t_double").rglob("*")
                    if p.is_file() and p.name not in ("zarr.json", "manifest.json"))
    chunk = rng.choice(chunks)
    data = bytearray(chunk.read_bytes())
    data[rng.randrange(len(data))] ^= 0xFF
    chunk.write_bytes(bytes(data))
    v = _dppipe("verify", "--store", store)
    flagged = v.returncode != 0 or "quarantined" in v.stdout + v.stderr
    check("flip", store)
    results[-1] = ("flip", results[-1][1] and flagged)
    full = _full_disk(work, pipe, videos, env, ref)
    if full is not None:
        results.append(("full-disk", full))
    return results


def _full_disk(work: Path, pipe: Path, videos: Path, env: dict, ref: Path) -> bool | None:
    """A run into a tmpfs half the size of the undisturbed run's store: a one-line 'is full' error and
    nothing half-written; then the same store moved to a roomy disk resumes to the reference result."""
    need = sum(p.stat().st_size for p in ref.rglob("*") if p.is_file())
    size_k = max(64, need // 2 // 1024)
    if os.geteuid() != 0 or not shutil.which("mount"):
        note("bench/faults.py: full disk skipped (needs root to mount a small tmpfs)")
        return None
    mnt = work / "tiny"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_k}k", "tmpfs", str(mnt)], capture_output=True).returncode:
        note("bench/faults.py: full disk skipped (mount -t tmpfs failed here)")
        return None
    try:
        r = _dppipe("run", pipe, "--store", mnt / "s", "--sources", videos, env=env)
        msg = (r.stdout + r.stderr).strip()
        said = r.returncode == 1 and "is full" in msg
        staging = mnt / "s" / ".staging"
        leftovers = [p for p in staging.rglob("*")] if staging.exists() else []
        moved = work / "after-full"
        if (mnt / "s").exists():
            shutil.copytree(mnt / "s", moved)
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
    if not moved.exists():
        return said and not leftovers
    resumed = _resumes_to([pipe, "--sources", videos], moved, _arrays_of(ref), env)
    return said and not leftovers and resumed


def real_stage_kills(work: Path, seed: int = 0) -> list[tuple[str, bool]]:
    """SIGKILL inside each real stage in turn (`dppipe.testing.e2e_pipeline` on one synthesized episode: the
    extraction, retargeting, contacts, tokenize, train with its resumable states, deploy), at a random
    moment within that stage's undisturbed duration, then resume; survived when the resumed store holds
    the undisturbed run's arrays, byte for byte, and `verify` is clean."""
    import json

    import yaml

    from dppipe.sim.synth import synthesize
    from dppipe.testing import e2e_pipeline

    videos = work / "videos"
    synthesize(videos, task="pick-place", objects=["ball"], episodes=1, seed=3, resolution=(320, 180))
    pipe = work / "e2e.yaml"
    pipe.write_text(yaml.safe_dump(e2e_pipeline(videos)))
    env = _env()
    ref, ref_ev = work / "reference", work / "reference.jsonl"
    r = _dppipe("run", pipe, "--store", ref, "--events", ref_ev, env=env)
    if r.returncode != 0:
        raise SystemExit(f"bench/faults.py: the undisturbed e2e run failed: {r.stderr.strip().splitlines()[-1:]}")
    want = _arrays_of(ref)
    events = [json.loads(line) for line in ref_ev.read_text().splitlines() if line.strip()]
    took = {e["step"]: e["seconds"] for e in events if e["kind"] == "RUN"}
    rng = random.Random(seed)
    results = []
    for step in [s["id"] if "id" in s else s["stage"] for s in e2e_pipeline(videos)["steps"]]:
        store = work / f"kill_{step}"
        killed = _kill_during([pipe], store, work / f"kill_{step}.jsonl", f'"MISS", "step": "{step}"',
                              rng.uniform(0.0, max(took.get(step, 0.5), 0.05)), env, wait_s=600)
        ok = _resumes_to([pipe], store, want, env)
        results.append((f"kill in {step}" + ("" if killed else " (had finished)"), ok))
        note(f"kill in {step}: killed={killed}, resumed to the undisturbed arrays with verify clean: {ok}")
    shutil.rmtree(ref, ignore_errors=True)
    return results


# --- reproducibility -------------------------------------------------------------------------------------


def repro(work: Path) -> None:
    import yaml

    from dppipe.store import Store

    work.mkdir(parents=True, exist_ok=True)
    src = ROOT / "manifests" / "smoke" / "demo.yaml"
    doc = yaml.safe_load(src.read_text())
    doc["sources"] = {k: str(work / f"videos_{k}") for k in doc["sources"]}
    man = work / "demo.yaml"
    man.write_text(yaml.safe_dump(doc, sort_keys=False))
    runs = {"1 worker, 1 thread": (1, 1), "2 workers, 2 threads": (2, 2)}
    stores = {}
    t0 = time.perf_counter()
    for label, (workers, threads) in runs.items():
        store = work / f"store_w{workers}_t{threads}"
        note(f"bench/faults.py: the demo's pipeline with {label}")
        r = _dppipe("run", man, "--store", store, "--workers", workers, env=_env(threads), timeout=7200)
        if r.returncode != 0:
            raise SystemExit(f"bench/faults.py: the demo's pipeline failed with {label}: "
                             f"{(r.stdout + r.stderr).strip().splitlines()[-3:]}")
        stores[label] = Store(store)
    from dppipe.verify import compare_stores

    a, b = stores.values()
    n, diffs, only = compare_stores(a, b, [s["stage"] for s in doc["steps"]])
    differing: dict[str, int] = {}
    for d in diffs:
        differing[d.stage] = differing.get(d.stage, 0) + 1
    first = diffs[0] if diffs else None
    figure("demo_bytes_identical_across_threads", not diffs and not only, "bool", "true", artifacts=n,
           differing=differing, first_differing_stage=first.stage if first else None,
           first_differing=f"{first.episode or '(set)'}: {first.what}" if first else None,
           keys_in_one_run_only=len(only), runs=list(runs), wall_s=round(time.perf_counter() - t0))


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--work", help="scratch folder (default: a temp folder, removed after)")
    ap.add_argument("--repro", action="store_true", help="also run the demo's pipeline twice (tens of minutes)")
    ap.add_argument("--no-faults", action="store_true", help="skip the faults")
    ap.add_argument("--no-bad-inputs", action="store_true", help="skip the bad-input corpus")
    ap.add_argument("--kills", type=int, help="SIGKILL-and-resume trials (default 5, quick 2)")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    tmp = None
    if args.work:
        work = Path(args.work)
        work.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.mkdtemp(prefix="dppipe-faults-")
        work = Path(tmp)
    try:
        if not args.no_bad_inputs:
            t0 = time.perf_counter()
            ok, n, misses = bad_inputs(work / "bad")
            figure("bad_inputs_handled_fraction", round(ok / n, 4), "fraction", "1.0 over >= 50 cases", cases=n,
                   handled=ok, not_handled=misses, wall_s=round(time.perf_counter() - t0))
        if not args.no_faults:
            t0 = time.perf_counter()
            res = faults(work / "faults", args.kills or (2 if args.quick else 5))
            if not args.quick:
                res += real_stage_kills(work / "real")
            ok = sum(good for _, good in res)
            figure("faults_survived_fraction", round(ok / len(res), 4), "fraction", "1.0", cases=len(res), survived=ok,
                   trials=[n for n, _ in res], not_survived=[n for n, good in res if not good],
                   wall_s=round(time.perf_counter() - t0))
        if args.repro:
            repro(work / "repro")
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
