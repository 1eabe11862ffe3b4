"""The whole path on one synthesized demonstration, through the real stages and the real store:
video bytes -> extraction -> retargeting -> contacts -> tokenize -> train -> deploy on the simulated robot. Then a
rerun is a cache hit from end to end, and lineage reaches the video's sha256."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def models_dir():
    d = Path(os.environ.get("DPPIPE_MODELS") or ROOT / "models")
    if not (d / "models.json").exists():
        pytest.skip(f"no hand tracker model in {d} (run `dppipe models fetch`; `make test` does)")
    return d


def test_video_to_policy_to_sim_and_back_again(tmp_path, models_dir, monkeypatch):
    from dppipe.cli import app
    from dppipe.sim.synth import synthesize
    from dppipe.testing import e2e_pipeline
    from dppipe.store import Store

    monkeypatch.setenv("DPPIPE_MODELS", str(models_dir))
    videos = tmp_path / "videos"
    synthesize(videos, task="pick-place", objects=["ball"], episodes=1, seed=3, resolution=(320, 180))
    pipe = e2e_pipeline(videos)
    manifest = tmp_path / "e2e.yaml"
    manifest.write_text(yaml.safe_dump(pipe))
    store = str(tmp_path / "cache")
    r = CliRunner().invoke(app, ["run", str(manifest), "--store", store])
    assert r.exit_code == 0, r.output
    st = Store(store)
    dep = st.open(*st.get_ref("e2e/deploy"))
    assert dep.array("success").shape == (1,)
    # why a trial failed: how close the grasp point came and how far the target rose
    assert 0 < dep.array("closest_mm")[0] < 1000 and dep.array("lift_mm")[0] > -5
    assert dep.manifest.metrics["closest_mm_median"] == float(dep.array("closest_mm")[0])
    assert "| Ball |" in dep.attrs["table_markdown"]
    hand = st.open("hand_track", dep_upstream(st, "hand_track"))
    assert hand.array("keypoints").shape[1:] == (6, 3)
    seg = st.open("segment", dep_upstream(st, "segment"))
    assert seg.manifest.spec.inputs["hand"] == hand.key  # segment saw the earlier hand_track
    # the same inputs again: nothing runs
    r = CliRunner().invoke(app, ["run", str(manifest), "--store", store])
    assert r.exit_code == 0, r.output
    assert "ran" in r.output and all(row.split()[2] == "0" for row in _summary_rows(r.output)), r.output
    # lineage from the deployed result reaches the video bytes
    r = CliRunner().invoke(app, ["lineage", "e2e/deploy", "--store", store])
    assert r.exit_code == 0 and "left: left.mp4 sha256" in r.output, r.output


def dep_upstream(st, stage):
    return next(k for s, k in st.iter_keys(stage) if st.exists(s, k))


def _summary_rows(output: str) -> list[str]:
    rows = []
    for line in output.splitlines():
        cells = [c.strip() for c in line.strip("│┃ ").split("│")]
        if len(cells) == 5 and cells[1].isdigit():
            rows.append(" ".join(cells))
    return rows
