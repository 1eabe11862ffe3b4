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
from dppipe.testing import edit_json, make_episode, synthetic_frames, truncated_mp4, zero_frame_mp4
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


def _break(videos: Path):
    """One episode of each kind of breakage, beside a good one."""
    make_episode(videos, "good", n_frames=3, size=(32, 24))
    make_episode(videos, "corrupt", n_frames=3, size=(32, 24))
    (videos / "corrupt.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    make_episode(videos, "empty", n_frames=3, size=(32, 24))
    zero_frame_mp4(videos / "empty.mp4")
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


IMPLAUSIBLE = {  # episode -> (sidecar change, what the one-line reason must say)
    "tinyfx": ({"intrinsics.fx": 1e-9}, "intrinsics.fx 1e-09 px is implausible for a 32x24 image"),
    "hugefps": ({"fps": 1e12}, "fps 1e+12 is outside the plausible"),
    "bigimage": ({"image_size": [10**6, 24]}, "image_size 1000000x24 is not a camera's"),
    "farcentre": ({"intrinsics.cx": 5000.0}, "principal point (5000, 12) lies far outside"),
    "zeropose": ({"T_world_from_cam": [[0.0] * 4] * 4}, "T_world_from_cam is not a rigid transform"),
    "shear": ({"T_world_from_cam": [[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "not a rigid transform"),
    "faraway": ({"T_world_from_cam": [[1, 0, 0, 5e4], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "moves the camera 5e+04 m"),
    "depthunit": ({"depth_scale_m": 1000.0}, "depth_scale_m 1000 m per depth unit is implausible"),
    "upone": ({"files.video": "../up.mp4"}, "files: 'video' is '../up.mp4'"),
    "absolute": ({"files.video": "/etc/hostname"}, "files: 'video' is '/etc/hostname'"),
}


def test_implausible_calibration_escaping_files_and_truncated_videos_fail_alone(tmp_path):
    """Values no camera has, files outside the episode (by name or through a link) and a container cut
    short each fail their episode with one line naming the file and the problem; nothing outside the
    episode is read; the good episode ingests."""
    videos = tmp_path / "v"
    make_episode(videos, "good", n_frames=3, size=(32, 24))
    (tmp_path / "up.mp4").write_bytes((videos / "good.mp4").read_bytes())
    for name, (change, _) in IMPLAUSIBLE.items():
        make_episode(videos, name, n_frames=3, size=(32, 24))
        edit_json(videos / f"{name}.json", change)
    make_episode(videos, "wide", layout="stereo_pair", n_frames=3, size=(32, 24))
    edit_json(videos / "wide" / "episode.json", {"stereo.baseline_m": 120.0})
    make_episode(videos, "link", layout="stereo_pair", n_frames=3, size=(32, 24))
    (videos / "link" / "right.mp4").unlink()
    (videos / "link" / "right.mp4").symlink_to(tmp_path / "up.mp4")
    make_episode(videos, "cut", n_frames=3, size=(32, 24))
    truncated_mp4(videos / "cut.mp4")
    store, s = _ingest(tmp_path, videos)
    reasons = {e.episode: e.reason for e in s.failed}
    assert set(reasons) == set(IMPLAUSIBLE) | {"wide", "link", "cut"}, reasons
    assert ("ingest", "good") in s.keys
    for name, (_, says) in IMPLAUSIBLE.items():
        assert f"{name}.json" in reasons[name] and says in reasons[name], reasons[name]
    assert "baseline 120 m is outside the plausible" in reasons["wide"] and "episode.json" in reasons["wide"]
    assert "leads outside the sidecar's folder" in reasons["link"]
    assert "cut.mp4: the container declares 60 frames but holds" in reasons["cut"] and "truncated" in reasons["cut"]
    assert all("\n" not in r for r in reasons.values())


def test_sidecar_ranges_accept_real_cameras():
    """The plausibility ranges leave real calibrations alone: a ZED-like stereo pair at 2K, a phone at
    4K and 60 fps, a rectified wide-angle view, a per-frame trajectory rounded to four decimals."""
    from dppipe.io.sidecar import Intrinsics, Stereo

    c, s_ = np.cos(0.3), np.sin(0.3)
    poses = [[[round(c, 4), -round(s_, 4), 0, 0.1 * i], [round(s_, 4), round(c, 4), 0, 0], [0, 0, 1, 1.2], [0, 0, 0, 1]]
             for i in range(3)]
    Sidecar(layout="stereo_pair", files={"left": "l.mp4", "right": "sub/r.mp4"}, instruction="x", fps=15,
            image_size=(2208, 1242), intrinsics=Intrinsics(fx=1067, fy=1067, cx=1104, cy=621),
            stereo=Stereo(baseline_m=0.12), T_world_from_cam=poses)
    Sidecar(layout="mono", files={"video": "v.mp4"}, instruction="x", fps=59.94, image_size=(3840, 2160),
            intrinsics=Intrinsics(fx=2900, fy=2900, cx=1920, cy=1080))
    Sidecar(layout="mono", files={"video": "v.mp4"}, instruction="x", fps=30, image_size=(640, 480),
            intrinsics=Intrinsics(fx=180, fy=180, cx=320, cy=240))


def test_two_episodes_with_the_same_bytes_are_reported_by_name(tmp_path):
    """A copy of an episode under another name would share its source key and silently vanish from the
    set: the later one (by name) fails naming the first, which ingests."""
    videos = tmp_path / "v"
    make_episode(videos, "a", layout="stereo_pair", n_frames=3, size=(32, 24))
    shutil.copytree(videos / "a", videos / "b")
    make_episode(videos, "c", layout="stereo_pair", n_frames=3, size=(32, 24), seed=1)
    store, s = _ingest(tmp_path, videos)
    reasons = {e.episode: e.reason for e in s.failed}
    assert set(reasons) == {"b"} and "the same bytes as episode 'a'" in reasons["b"] and "episode.json" in reasons["b"]
    assert {("ingest", "a"), ("ingest", "c")} <= set(s.keys) and s.keys[("ingest", "a")] != s.keys[("ingest", "c")]
