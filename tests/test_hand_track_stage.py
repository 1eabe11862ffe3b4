"""The hand_track stage with the mediapipe backend (skipped without the model `dppipe models fetch` builds)."""

import os
from pathlib import Path

import numpy as np
import pytest

from dppipe.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
TASK = Path(os.environ.get("DPPIPE_MODELS") or ROOT / "models") / "hand_landmarker.task"
needs_model = pytest.mark.skipif(not TASK.is_file(), reason=f"{TASK} absent: run `dppipe models fetch` to build it")


@pytest.fixture
def store(tmp_path):
    from dppipe.store import Store

    return Store(tmp_path / "store")


def hand_clip(shared_data, n=10, step=3, scale=0.5):
    """The first frames of the real hand video, half size."""
    import cv2

    from dppipe.io.video import iter_video

    path = shared_data / "hand_video" / "human_hand_video.mp4"
    if not path.exists():
        pytest.skip(f"{path} is absent")
    out = []
    for i, fr in iter_video(path, 0, n * step):
        if i % step == 0:
            out.append(cv2.resize(fr, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA))
    return out


def write_episode(folder, name, frames, layout="mono", baseline=None, fps=10.0):
    from dppipe.io.sidecar import Intrinsics, Sidecar, Stereo
    from dppipe.io.write import write_mp4

    folder.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    if layout == "stereo_sbs":
        w //= 2
    write_mp4(folder / f"{name}.mp4", frames, fps)
    sc = Sidecar(layout=layout, files={"video": f"{name}.mp4"}, instruction="move the fingers", fps=fps,
                 image_size=(w, h), intrinsics=Intrinsics(fx=0.9 * w, fy=0.9 * w, cx=w / 2, cy=h / 2),
                 stereo=Stereo(baseline_m=baseline) if baseline else None)  # fmt: skip
    (folder / f"{name}.json").write_text(sc.model_dump_json())


def test_params_are_checked_before_anything_runs():
    from dppipe.stage import get_stage

    st = get_stage("hand_track")
    with pytest.raises(ConfigError, match="vitra"):
        st.parse_params({"backend": "vitra-import"})
    with pytest.raises(ConfigError, match="mano"):
        st.parse_params({"hand_model": "mano"})
    with pytest.raises(ConfigError, match="valid keys"):
        st.parse_params({"smoothness": 3})


def test_defaults_follow_one_hand_and_fit_stereo_with_fewer_iterations():
    from dppipe.stage import get_stage

    st = get_stage("hand_track")
    p = st.parse_params({})
    # one tracked hand lets MediaPipe skip its palm detector while tracking; choosing a side needs both
    assert p.hands_per_frame() == 1 and st.parse_params({"hand": "left"}).hands_per_frame() == 2
    assert st.parse_params({"num_hands": 3}).hands_per_frame() == 3
    assert p.refine_tips(stereo=True) and not p.refine_tips(stereo=False)
    assert st.parse_params({"tip_refine": True}).refine_tips(stereo=False)
    assert p.weights(stereo=True).iterations == 8 and p.weights(stereo=False).iterations == 25
    assert st.parse_params({"iterations": 4}).weights(stereo=False).iterations == 4


def test_missing_model_is_a_clear_per_episode_failure(tmp_path):
    from dppipe.errors import DppipeError
    from dppipe.run import run_stage
    from dppipe.stage import get_stage
    from dppipe.store import Store
    from dppipe.testing import ingest_folder, make_episode

    st = get_stage("hand_track")
    params = {"model": str(tmp_path / "none.task")}
    assert st.backend(st.parse_params(params)).digest is None  # planning works without the model
    store = Store(tmp_path / "store")
    make_episode(tmp_path / "eps", n_frames=2, size=(32, 24))
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    with pytest.raises(DppipeError, match="models fetch"):
        run_stage(store, "hand_track", params, inputs={"source": src}, episode="ep0")


@needs_model
def test_no_hand_anywhere_is_invalid_not_made_up(store, tmp_path):
    from dppipe.run import run_stage
    from dppipe.testing import ingest_folder, make_episode

    make_episode(tmp_path / "eps", n_frames=6, size=(96, 64))
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    key = run_stage(store, "hand_track", {"model": str(TASK)}, inputs={"source": src}, episode="ep0")
    art = store.open("hand_track", key)
    assert not art.array("valid").any()
    assert np.isnan(art.array("keypoints")).all() and np.isnan(art.array("joints_cam")).all()
    assert (art.array("confidence") == 0).all() and np.isnan(art.array("shape")).all()
    assert art.manifest.metrics["detection_rate"] == 0.0
    # no hand seen: no handedness is reported (not a default "right")
    assert art.attrs["handedness"] is None and art.attrs["handedness_source"] == "none"


@needs_model
def test_real_hand_mono_fixed_shape(store, tmp_path, shared_data):
    from dppipe.run import run_stage
    from dppipe.testing import ingest_folder
    from dppipe.vision.handmodel import bone_lengths

    write_episode(tmp_path / "eps", "hand", hand_clip(shared_data))
    src = ingest_folder(store, tmp_path / "eps")["hand"]
    key = run_stage(store, "hand_track", {"model": str(TASK)}, inputs={"source": src}, episode="hand")
    art = store.open("hand_track", key)
    valid = art.array("valid")
    assert valid.mean() >= 0.8
    bl = bone_lengths(art.array("joints")[valid].astype(np.float64))
    np.testing.assert_allclose(bl, np.broadcast_to(art.array("shape"), bl.shape), rtol=1e-4)
    assert art.attrs["handedness"] == "right" and art.attrs["handedness_source"] == "geometry"
    assert art.attrs["scale_source"] == "prior"  # mono without depth: the detector's hand-size prior
    assert 0.1 < np.nanmedian(art.array("keypoints")[valid][:, 0, 2]) < 3.0


@needs_model
def test_stereo_detects_in_both_views_and_triangulates(store, tmp_path, shared_data):
    from dppipe.run import run_stage
    from dppipe.testing import ingest_folder

    left = hand_clip(shared_data, n=6)
    d = 24  # the right view: the left shifted by 24 px, i.e. everything at z = fx * b / d
    frames = [np.concatenate([f, np.roll(f, -d, axis=1)], axis=1) for f in left]
    write_episode(tmp_path / "eps", "st", frames, layout="stereo_sbs", baseline=0.06)
    src = ingest_folder(store, tmp_path / "eps")["st"]
    key = run_stage(store, "hand_track", {"model": str(TASK)}, inputs={"source": src}, episode="st")
    art = store.open("hand_track", key)
    assert art.manifest.metrics["detection_rate_right"] >= 0.8
    assert art.attrs["scale_source"] == "triangulated"
    valid = art.array("valid")
    w = left[0].shape[1]
    z = np.nanmedian(art.array("joints_cam")[valid][:, :, 2])
    assert abs(z - 0.9 * w * 0.06 / d) < 0.05 * 0.9 * w * 0.06 / d


def test_native_logs_are_held_unless_the_block_fails(capfd):
    import os

    from dppipe.vision.hands import native_logs_held

    with native_logs_held():
        os.write(2, b"INFO: chatter from native code\n")
    assert "chatter" not in capfd.readouterr().err
    with pytest.raises(RuntimeError):
        with native_logs_held():
            os.write(2, b"E: the reason it failed\n")
            raise RuntimeError("boom")
    assert "the reason it failed" in capfd.readouterr().err
