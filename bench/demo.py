"""`make demo` end to end: minutes from nothing (synthesis included) to the success table, then the
rerun, which must be a cache hit from end to end."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from common import ROOT, figure, note, parser


def main():
    args = parser(__doc__).parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="dppipe-bench-demo-"))
    try:
        doc = yaml.safe_load((ROOT / "manifests" / "smoke" / "demo.yaml").read_text())
        doc["sources"] = {k: str(tmp / f"videos_{k}") for k in doc["sources"]}  # synthesized afresh
        if args.quick:  # fewer pretraining episodes; the task set and everything after stay the same
            doc["synth"]["pretrain"]["episodes"] = 3
        manifest = tmp / "demo.yaml"
        manifest.write_text(yaml.safe_dump(doc))
        cmd = [sys.executable, "-c", "import sys; from dppipe.demo import run_demo; "
               f"sys.exit(0 if run_demo({str(tmp / 'cache')!r}, 2, {str(manifest)!r}) else 1)"]
        note("first run (synthesis, extraction, training, deploy) ...")
        t0 = time.perf_counter()
        first = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        minutes = (time.perf_counter() - t0) / 60
        if first.returncode != 0:
            note(first.stdout[-3000:] + first.stderr[-3000:])
        t0 = time.perf_counter()
        second = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        rerun = time.perf_counter() - t0
        import json

        last = [ln for ln in second.stdout.splitlines() if ln.startswith('{"demo_minutes"')]
        counts = json.loads(last[-1])["counts"] if last else {}
        hit = bool(counts) and set(counts) == {"HIT"}
        settings = dict(manifest="manifests/smoke/demo.yaml", quick=args.quick, workers=2,
                        pretrain_episodes=doc["synth"]["pretrain"]["episodes"],
                        task_episodes=doc["synth"]["task"]["episodes"], ok=first.returncode == 0)
        figure("demo_minutes", round(minutes, 2), "min", "< 30 min on this 2-core machine", **settings)
        figure("demo_rerun_s", round(rerun, 2), "s", "seconds, all cache hits", all_hits=hit, counts=counts, **settings)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
