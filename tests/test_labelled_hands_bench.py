"""bench/labelled_hands.py on synthetic fixtures: the normalised 2D error, the loader's keypoint order and
intrinsics, the crop, and which labelled hand a detection belongs to."""

import json
from pathlib import Path

import numpy as np

from bench import labelled_hands as LH


def grid_hand(x0=100.0, y0=80.0, step=10.0):
    """21 distinct labelled points on a 5 x 5 grid (a stand-in for a hand's keypoints)."""
    return np.array([[x0 + step * (k % 5), y0 + step * (k // 5)] for k in range(21)], np.float64)


def test_2d_error_of_a_known_offset_is_its_length_over_the_hand_size():
    labels = grid_hand()
    vis = np.ones(21, bool)
    diag = float(np.linalg.norm(labels.max(0) - labels.min(0)))
    uv = labels + np.array([3.0, 4.0])  # 5 px off everywhere
    assert np.isclose(LH.error_2d(uv, labels, vis, diag), 5.0 / diag)
    # unlabelled keypoints do not count, and the median ignores a few wild ones
    uv[0] += 100.0
    vis[0] = False
    uv[[1, 2]] += 50.0
    assert np.isclose(LH.error_2d(uv, labels, vis, diag), 5.0 / diag)
    # the same hand at twice the resolution scores the same
    assert np.isclose(LH.error_2d(2 * uv, 2 * labels, vis, 2 * diag), 5.0 / diag)
    # nothing to compare: NaN, not 0
    assert np.isnan(LH.error_2d(np.full((21, 2), np.nan), labels, vis, diag))


def write_rhd(folder, hand_uv, size=(640, 480), K=(500.0, 500.0, 320.0, 240.0)):
    """A one-image rhd-style folder: keypoints in rhd's order (each digit from tip to knuckle)."""
    import cv2

    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "00001.png"), np.full((size[1], size[0], 3), 120, np.uint8))
    rhd = [0] + [b + k for b in (1, 5, 9, 13, 17) for k in (3, 2, 1, 0)]  # ours -> theirs, an involution
    kp = [[*hand_uv[j], 1] for j in rhd]
    doc = {"images": [{"id": 1, "file_name": "00001.png", "width": size[0], "height": size[1],
                       "cam_param": {"focal": list(K[:2]), "princpt": list(K[2:])}}],
           "annotations": [{"id": 1, "image_id": 1, "keypoints": kp, "hand_type": "left"}]}  # fmt: skip
    (folder / "test_rhd.json").write_text(json.dumps(doc))


def test_loader_reorders_rhd_and_the_crop_moves_the_intrinsics(tmp_path):
    hand = grid_hand(400.0, 300.0, 4.0)  # 16 x 16 px in a 640 x 480 image: cropped
    write_rhd(tmp_path / "data" / "rhd", hand)
    (h,) = LH.load(tmp_path / "data")
    assert h.dataset == "rhd" and h.side == "left" and h.visible.all()
    np.testing.assert_allclose(h.uv, hand)  # back in MediaPipe's order
    pr = LH.prepare(h)
    assert pr.cropped and pr.rgb.shape[:2] == (32, 32)
    np.testing.assert_allclose(pr.uv + pr.offset, hand)
    # a 3D point projects to the same image pixel through the whole image's and the crop's intrinsics
    X = np.array([0.05, 0.03, 0.6])
    whole = (h.K @ X)[:2] / X[2]
    crop = (pr.K_data @ X)[:2] / X[2]
    np.testing.assert_allclose(crop + pr.offset, whole)
    assert np.isclose(pr.K_guess[0, 0], 0.9 * 32) and np.allclose(pr.K_guess[:2, 2], 16)


def test_a_detection_of_the_other_labelled_hand_is_not_this_one():
    a = LH.LabelledHand("x", Path("img.png"), grid_hand(100.0, 100.0), np.ones(21, bool))
    b = LH.LabelledHand("x", Path("img.png"), grid_hand(130.0, 100.0), np.ones(21, bool))
    both = [a, b]
    assert LH.is_this_hand(a.uv + 1.0, a, both) and not LH.is_this_hand(a.uv + 1.0, b, both)
    assert not LH.is_this_hand(a.uv + 500.0, a, [a])  # far from every label: some unlabelled hand
