"""`dppipe models fetch`: the HandLandmarker .task built from a mediapipe wheel, with its digest."""

import io
import json
import zipfile

import pytest

from dppipe.errors import ConfigError
from dppipe.vision import models as M


def fake_wheel(path, members):
    with zipfile.ZipFile(path, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


WHEEL_MEMBERS = {
    "mediapipe/modules/palm_detection/palm_detection_full.tflite": b"palm-model-bytes",
    "mediapipe/modules/hand_landmark/hand_landmark_full.tflite": b"landmark-model-bytes",
    "mediapipe/modules/hand_landmark/hand_landmark_lite.tflite": b"lite-landmark-bytes",
}


def test_task_is_a_zip_of_the_two_models_and_deterministic(tmp_path):
    whl = fake_wheel(tmp_path / "mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl", WHEEL_MEMBERS)
    a = M.build_hand_task(whl)
    assert a == M.build_hand_task(whl)  # fixed timestamps: same wheel, same bytes, same digest
    with zipfile.ZipFile(io.BytesIO(a)) as z:
        assert sorted(z.namelist()) == ["hand_detector.tflite", "hand_landmarks_detector.tflite"]
        assert z.read("hand_detector.tflite") == b"palm-model-bytes"
        assert z.read("hand_landmarks_detector.tflite") == b"landmark-model-bytes"


def test_fetch_writes_the_task_and_records_its_digest(tmp_path):
    whl = fake_wheel(tmp_path / "mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl", WHEEL_MEMBERS)
    info = M.fetch_models(tmp_path / "models", wheel=whl)
    task = tmp_path / "models" / "hand_landmarker.task"
    assert task.is_file()
    index = json.loads((tmp_path / "models" / "models.json").read_text())
    assert index == info
    path, digest = M.hand_landmarker_model(tmp_path / "models")
    assert path == task and digest == index["hand_landmarker"]["sha256"]
    # the lite variant: the same palm detector, the lite landmark model
    lite = tmp_path / "models" / "hand_landmarker_lite.task"
    with zipfile.ZipFile(lite) as z:
        assert z.read("hand_detector.tflite") == b"palm-model-bytes"
        assert z.read("hand_landmarks_detector.tflite") == b"lite-landmark-bytes"
    assert M.hand_landmarker_model(lite)[1] == index["hand_landmarker_lite"]["sha256"]


def test_a_wheel_without_the_models_is_refused_by_name(tmp_path):
    whl = fake_wheel(tmp_path / "mediapipe-1.2.3-py3-none-any.whl", {"mediapipe/__init__.py": b""})
    with pytest.raises(ConfigError, match="palm_detection_full.tflite"):
        M.build_hand_task(whl)


def test_missing_model_says_how_to_get_it(tmp_path):
    with pytest.raises(ConfigError, match="dppipe models fetch"):
        M.hand_landmarker_model(tmp_path / "nothing-here")
