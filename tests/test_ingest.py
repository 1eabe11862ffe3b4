"""Ingest: every layout becomes a content-keyed source; a broken episode fails alone, naming the file."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dppipe.cli import app
from dppipe.io.sidecar import Sidecar
from dppipe.io.video import open_source
from dppipe.manifest import load_pipeline
from dppipe.run import Runner, plan
from dppipe.store import Store
from dppipe.testing import make_episode, synthetic_frames
from dppipe.io.write import write_mp4

ROOT = Path(__file__).resolve().parent.parent


def _ingest(tmp_path, videos):
    (tmp_path / "p.yaml").write_text("name: i\nsteps:\n  - stage: ingest\n")
    pipe, _ = load_pipeline(tmp_path / "p.yaml")
    store = Store(tmp_path / "cache")
    return store, Runner(store).run(plan(pipe, store, videos))


@pytest.mark.parametrize("layout", ["mono", "stereo_sbs", "stereo_pair", "rgbd"])
def test_each_layout_ingests_and_decodes(tmp_path, layout):
    make_episode(tmp_path / "v", "e", layout=layout, n_frames=5, size=(32, 24))
    store, s = _ingest(tmp_path, tmp_path / "v")
    assert s.ok, s.failed
    src = open_source(store.open("ingest", s.keys[("ingest", "e")]))
    assert src.n_frames == 5 and src.size == (32, 24) and src.layout == layout
    frames = list(src.frames("left"))
    assert [i for i, _ in frames] == list(range(5)) and frames[0][1].shape == (24, 32, 3)
    # the red disc is where it was drawn (lossy video, so compare loosely)
    want = synthetic_frames(5, 32, 24)[2]
    assert np.abs(frames[2][1].astype(int) - want.astype(int)).mean() < 12
    if layout.startswith("stereo"):
        pairs = list(src.stereo_frames())
        assert len(pairs) == 5 and src.stereo.baseline() == pytest.approx(0.12)
    if layout == "rgbd":
        depth = dict(src.depth_frames())
        assert depth[3][0, 0] == pytest.approx(0.503)
    assert src.T_world_from_cam.shape == (5, 4, 4)


def test_source_key_is_content_not_name_or_path(tmp_path):
    make_episode(tmp_path / "a", "x", n_frames=3, size=(32, 24))
    make_episode(tmp_path / "b", "x", n_frames=3, size=(32, 24))
    _, s1 = _ingest(tmp_path, tmp_path / "a")
    _, s2 = _ingest(tmp_path / "b", tmp_path / "b") if False else _ingest(tmp_path, tmp_path / "b")
    assert s1.keys[("ingest", "x")] == s2.keys[("ingest", "x")]


def _zero_frame_mp4(path: Path) -> None:
    import av

    with av.open(str(path), mode="w") as c:
        st = c.add_stream("libx264", rate=30)
        st.width, st.height, st.pix_fmt = 32, 24, "yuv420p"
        c.start_encoding()
        for packet in st.encode():
            c.mux(packet)


def _break(videos: Path):
    """One episode of each kind of breakage, beside a good one."""
    make_episode(videos, "good", n_frames=3, size=(32, 24))
    make_episode(videos, "corrupt", n_frames=3, size=(32, 24))
    (videos / "corrupt.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    make_episode(videos, "empty", n_frames=3, size=(32, 24))
    _zero_frame_mp4(videos / "empty.mp4")
    make_episode(videos, "nosidecar", n_frames=3, size=(32, 24))
    (videos / "nosidecar.json").unlink()
    make_episode(videos, "malformed", n_frames=3, size=(32, 24))
    doc = json.loads((videos / "malformed.json").read_text())
    del doc["intrinsics"]
    doc["fsp"] = 30
    (videos / "malformed.json").write_text(json.dumps(doc))
    make_episode(videos, "badjson", n_frames=3, size=(32, 24))
    (videos / "badjson.json").write_text("{not json")
    make_episode(videos, "mismatch", layout="stereo_pair", n_frames=3, size=(32, 24))
    write_mp4(videos / "mismatch" / "right.mp4", synthetic_frames(3, 48, 24), 30)
    make_episode(videos, "nonfinite", n_frames=3, size=(32, 24))  # NaN and an overflowing fps: JSON null otherwise
    text = (videos / "nonfinite.json").read_text()
    doc = json.loads(text)
    doc["intrinsics"]["cx"] = float("nan")
    (videos / "nonfinite.json").write_text(json.dumps(doc).replace('"fps": 30', '"fps": 1e999'))
    make_episode(videos, "nobaseline", layout="stereo_pair", n_frames=3, size=(32, 24))
    doc = json.loads((videos / "nobaseline" / "episode.json").read_text())
    del doc["stereo"]
    (videos / "nobaseline" / "episode.json").write_text(json.dumps(doc))


def test_broken_episodes_fail_alone_with_reasons_naming_the_file(tmp_path):
    videos = tmp_path / "v"
    _break(videos)
    store, s = _ingest(tmp_path, videos)
    reasons = {e.episode: e.reason for e in s.failed}
    assert set(reasons) == {"corrupt", "empty", "nosidecar", "malformed", "badjson", "mismatch", "nobaseline",
                            "nonfinite"}
    assert "nonfinite.json: malformed sidecar" in reasons["nonfinite"] and "finite" in reasons["nonfinite"]
    assert ("ingest", "good") in s.keys
    assert "corrupt.mp4" in reasons["corrupt"]
    assert "empty.mp4" in reasons["empty"]
    assert "nosidecar.json: missing sidecar for nosidecar.mp4" in reasons["nosidecar"]
    assert "malformed.json: malformed sidecar" in reasons["malformed"]
    assert "missing key 'intrinsics'" in reasons["malformed"] and "unknown key 'fsp'" in reasons["malformed"]
    assert "badjson.json: malformed sidecar" in reasons["badjson"]
    assert "left.mp4 is 32x24 but right.mp4 is 48x24" in reasons["mismatch"]
    assert "needs 'stereo'" in reasons["nobaseline"]
    assert len(store.failures()) == 8


def test_cli_exits_1_with_a_summary_and_a_rerun_retries(tmp_path):
    videos = tmp_path / "v"
    _break(videos)
    (tmp_path / "p.yaml").write_text(f"name: i\nsources: {videos}\nsteps:\n  - stage: ingest\n")
    store = str(tmp_path / "cache")
    r = CliRunner().invoke(app, ["run", str(tmp_path / "p.yaml"), "--store", store])
    assert r.exit_code == 1
    assert "8 failed" in r.output and "corrupt.mp4" in r.output
    # fix one episode: the rerun retries the failed ones; the fixed one now succeeds
    make_episode(videos, "corrupt", n_frames=3, size=(32, 24))
    r = CliRunner().invoke(app, ["run", str(tmp_path / "p.yaml"), "--store", store])
    assert r.exit_code == 1 and "7 failed" in r.output
    r = CliRunner().invoke(app, ["plan", str(tmp_path / "p.yaml"), "--store", store])
    assert "failed before: " in r.output


def test_sidecar_schema_in_docs_is_current():
    doc = json.loads((ROOT / "docs" / "sidecar.schema.json").read_text())
    assert doc == Sidecar.model_json_schema()


def test_readme_sidecar_example_validates():
    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- sidecar-example -->", 1)[1].split("```json", 1)[1].split("```", 1)[0]
    Sidecar.model_validate_json(block)
