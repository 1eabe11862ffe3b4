"""The overlay video: masks, object points and the hand skeleton drawn over the frames."""

import numpy as np
import pytest

from dppipe.vision import overlay as O

K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])


def test_project_inverts_lifting_and_drops_points_behind():
    uv = np.array([[10.0, 20.0], [40.0, 5.0]])
    z = np.array([0.5, 1.2])
    pts = np.stack([(uv[:, 0] - 32) * z / 50, (uv[:, 1] - 24) * z / 50, z], 1)
    assert np.allclose(O.project(pts, K), uv)
    assert np.isnan(O.project(np.array([[0, 0, -1.0], [np.nan, 0, 1]]), K)).all()


def test_draw_overlay_marks_mask_points_and_skeleton_and_leaves_input_alone():
    rgb = np.zeros((48, 64, 3), np.uint8)
    masks = np.zeros((2, 48, 64), np.uint8)
    masks[0, 30:40, 40:50] = 1
    masks[1, 0:5, 0:5] = 1
    pts = np.full((2, 4, 3), np.nan)
    pts[0] = [[(45 - 32) * 0.5 / 50, (35 - 24) * 0.5 / 50, 0.5]] * 4
    joints = np.stack([np.linspace(-0.1, 0.1, 21), np.zeros(21), np.full(21, 0.5)], 1)
    out = O.draw_overlay(rgb, K, masks=masks, mask_valid=np.array([True, False]), points_cam=pts,
                         points_valid=np.array([True, False]), joints_cam=joints, hand_valid=True, names=["cup", "bowl"])
    assert rgb.max() == 0  # untouched
    assert out[32, 42].any()  # mask tinted
    assert (out[35, 45] > 200).all()  # the point, drawn white
    assert out[24, 32].any()  # the skeleton crosses the centre


def test_render_artifact_video_from_a_depth_lift_key(tmp_path):
    from dppipe.io.video import probe_video
    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.testing import ingest_folder, make_episode

    store = Store(tmp_path / "store")
    make_episode(tmp_path / "eps", layout="stereo_sbs", n_frames=5, size=(96, 64))
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    seg = run_stage(store, "segment", {}, inputs={"source": src}, episode="ep0")
    dl = run_stage(store, "depth_lift", {}, inputs={"source": src, "masks": seg}, episode="ep0")
    out = O.render_artifact_video(store, store.open("depth_lift", dl), tmp_path / "look.mp4")
    info = probe_video(out)
    assert info.n_frames == 5 and (info.width, info.height) == (96, 64)


def test_an_artifact_without_a_source_is_refused(tmp_path):
    from dppipe.errors import StageError

    class Fake:
        stage, key = "tokenize", "ab" * 32

        def input_keys(self):
            return {}

    with pytest.raises(StageError, match="has no source video upstream"):
        O.render_artifact_video(None, Fake(), tmp_path / "x.mp4")


def test_dppipe_show_video_writes_the_overlay(tmp_path):
    from typer.testing import CliRunner

    from dppipe.cli import app
    from dppipe.io.video import probe_video
    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.testing import ingest_folder, make_episode

    store = Store(tmp_path / "store")
    make_episode(tmp_path / "eps", n_frames=4, size=(64, 48))
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    seg = run_stage(store, "segment", {}, inputs={"source": src}, episode="ep0")
    out = tmp_path / "look.mp4"
    r = CliRunner().invoke(app, ["show", seg[:16], "--store", str(tmp_path / "store"), "--video", str(out)])
    assert r.exit_code == 0, r.output
    assert probe_video(out).n_frames == 4
