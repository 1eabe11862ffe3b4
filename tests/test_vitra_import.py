"""vitra-import: a real VITRA-1M episode's joints as the hand-track artifact."""

import shutil

import numpy as np
import pytest

from dppipe.vision import vitra as V

NPY = "Ego4D_03cc49c3-a7d1-445b-9a2a-545c4fae6843_ep_example.npy"
MP4 = "03cc49c3-a7d1-445b-9a2a-545c4fae6843.mp4"


@pytest.fixture
def example(shared_data):
    folder = shared_data / "vitra_example"
    if not (folder / NPY).exists():
        pytest.skip(f"{folder / NPY} is absent")
    return folder


def test_right_hand_as_given(example):
    vh = V.import_hand(example / NPY)
    assert vh.hand == "right" and not vh.mirrored
    assert vh.joints.shape == (25, 21, 3) and vh.valid.all()
    raw = V.load_annotation(example / NPY)["right"]
    np.testing.assert_allclose(vh.joints_cam, raw["joints_camspace"], atol=1e-6)
    np.testing.assert_allclose(vh.joints, raw["joints_worldspace"], atol=1e-5)
    # world = T_world_from_cam @ cam, with T_world_from_cam = inverse of the world->camera extrinsics
    back = np.einsum("tij,tkj->tki", vh.T_world_from_cam[:, :3, :3], vh.joints_cam) + vh.T_world_from_cam[:, None, :3, 3]
    np.testing.assert_allclose(back, vh.joints, atol=1e-4)
    # projected with the intrinsics scaled by 1/3 the wrist lands in the lower right of the 480x368 clip
    uv = V.project(vh.joints_cam[:, 0].astype(np.float64), V.scaled_intrinsics(vh.intrinsics, 1 / 3))
    assert (uv[:, 0] > 240).all() and (uv[:, 1] > 184).all() and (uv[:, 0] < 480).all()
    assert np.isfinite(vh.shape).all() and (vh.shape > 0.005).all() and (vh.shape < 0.12).all()


def test_absent_left_hand_is_all_invalid_and_mirrored(example):
    vh = V.import_hand(example / NPY, hand="left")
    assert vh.mirrored and not vh.valid.any()
    assert np.isnan(vh.joints).all() and np.isnan(vh.shape).all()


def test_mirroring_a_left_hand_flips_camera_x_and_keeps_the_world_consistent(example, tmp_path):
    import pickle

    from dppipe.vision.handmodel import chirality_score

    d = V.load_annotation(example / NPY)
    d["left"], d["right"] = d["right"], d["left"]  # pretend the hand was a left one
    # its camera-frame joints are the right hand's mirrored; the world joints follow from the extrinsics
    jc = d["left"]["joints_camspace"].astype(np.float64) * np.array([-1, 1, 1])
    Twc = np.linalg.inv(d["extrinsics"])
    d["left"]["joints_camspace"] = jc
    d["left"]["joints_worldspace"] = np.einsum("tij,tkj->tki", Twc[:, :3, :3], jc) + Twc[:, None, :3, 3]
    p = tmp_path / "left.npy"
    np.save(p, np.array(d, dtype=object), allow_pickle=True)
    vh = V.import_hand(p, hand="left")
    assert vh.mirrored and vh.valid.all()
    orig = V.load_annotation(example / NPY)["right"]["joints_camspace"]
    np.testing.assert_allclose(vh.joints_cam, orig, atol=1e-6)  # mirrored back into a right hand
    assert np.median(chirality_score(vh.joints_cam.astype(np.float64))) * np.median(chirality_score(orig.astype(np.float64))) > 0
    back = np.einsum("tij,tkj->tki", vh.T_world_from_cam[:, :3, :3], vh.joints_cam) + vh.T_world_from_cam[:, None, :3, 3]
    np.testing.assert_allclose(back[vh.valid], vh.joints[vh.valid], atol=1e-4)


def test_stage_imports_the_example_into_the_source_frames(example, tmp_path):
    from dppipe.io.sidecar import Intrinsics, Sidecar
    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.testing import ingest_folder

    eps = tmp_path / "eps"
    eps.mkdir()
    shutil.copy(example / MP4, eps / "vitra.mp4")
    K = V.scaled_intrinsics(V.load_annotation(example / NPY)["intrinsics"], 1 / 3)
    sc = Sidecar(layout="mono", files={"video": "vitra.mp4"}, instruction="Pick up the spray bottle.", fps=30,
                 image_size=(480, 368), intrinsics=Intrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2]))  # fmt: skip
    (eps / "vitra.json").write_text(sc.model_dump_json())
    store = Store(tmp_path / "store")
    src = ingest_folder(store, eps)["vitra"]
    key = run_stage(store, "hand_track", {"backend": "vitra-import", "vitra": str(example / NPY)},
                    inputs={"source": src}, episode="vitra")  # fmt: skip
    art = store.open("hand_track", key)
    assert art.array("valid").all() and art.array("keypoints").shape == (25, 6, 3)
    assert art.attrs["handedness"] == "right" and art.attrs["backend"] == "vitra-import"
    np.testing.assert_allclose(art.array("joints_cam"), V.import_hand(example / NPY).joints_cam, atol=1e-6)
