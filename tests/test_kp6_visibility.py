"""Per-finger visibility: how much of each digit's distal part has the hand's skin colour in the image
(`hands.finger_skin_share`), and the hand_track stage's `finger_visibility` (T, 5) output."""

import numpy as np

from dppipe.vision import hands as H

from tests.test_hand_track_stage import TASK, hand_clip, needs_model, write_episode

SKIN = (205, 150, 125)


def drawn_hand():
    """A flat skin-coloured right hand seen from the back on a blue table, and its 21 landmarks."""
    import cv2

    img = np.zeros((240, 320, 3), np.uint8)
    img[:] = (40, 60, 160)
    uv = np.zeros((21, 2))
    uv[0] = (160, 210)
    knuckles = {5: 130, 9: 150, 13: 170, 17: 190}
    for base, x in knuckles.items():
        uv[base] = (x, 130)
        for k in (1, 2, 3):
            uv[base + k] = (x + 2 * k, 130 - 22 * k)
    uv[1:5] = [(130, 190), (112, 170), (100, 152), (92, 136)]
    cv2.fillConvexPoly(img, np.array([uv[0], uv[1], uv[5], uv[17], (195, 200)], np.int32), SKIN)
    for chain in ((1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20)):
        for a, b in zip(chain[:-1], chain[1:]):
            cv2.line(img, tuple(int(v) for v in uv[a]), tuple(int(v) for v in uv[b]), SKIN, 9)
    return img, uv


def test_a_finger_behind_the_object_is_not_seen_the_others_are():
    img, uv = drawn_hand()
    share = H.finger_skin_share(img, uv)
    assert (share >= 0.9).all(), share
    covered = img.copy()
    covered[40:112, 140:168] = (230, 40, 40)  # a red object over the middle finger's distal part
    share = H.finger_skin_share(covered, uv)
    assert share[2] < 0.2, share
    assert (np.delete(share, 2) >= 0.9).all(), share


def test_landmarks_outside_the_image_or_missing_count_as_not_seen():
    img, uv = drawn_hand()
    off = uv.copy()
    off[18:21] += (0, -400)  # the pinky's distal landmarks far above the image
    assert H.finger_skin_share(img, off)[4] <= 0.5
    assert (H.finger_skin_share(img, np.full((21, 2), np.nan)) == 0).all()


@needs_model
def test_the_stage_writes_finger_visibility(tmp_path, shared_data):
    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.testing import ingest_folder

    store = Store(tmp_path / "store")
    write_episode(tmp_path / "eps", "hand", hand_clip(shared_data, n=5))
    src = ingest_folder(store, tmp_path / "eps")["hand"]
    key = run_stage(store, "hand_track", {"model": str(TASK)}, inputs={"source": src}, episode="hand")
    art = store.open("hand_track", key)
    vis, valid = art.array("finger_visibility"), art.array("valid")
    assert vis.shape == (5, 5) and vis.dtype == np.float32
    assert ((vis >= 0) & (vis <= 1)).all() and (vis[~valid] == 0).all()
    assert valid.any() and np.median(vis[valid]) > 0.5  # a bare hand in the open: its fingers are seen
