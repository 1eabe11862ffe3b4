"""bench/contacts.py helpers: proposals from a store's existing extraction (--stored), the loss split."""

import numpy as np

from tests.test_contact_hold import pick_place


def test_stored_proposals_reuse_the_indexed_extraction(tmp_path):
    from bench.contacts import stored_and_propose
    from dppipe.manifest import KeySpec
    from dppipe.store import Store

    kp, pts, pv, hv, truth = pick_place()
    store = Store(tmp_path / "store")
    specs = {
        "ingest": KeySpec(stage="ingest", version="t", params={"ep": "ep"}, inputs={}),
        "hand_track": KeySpec(stage="hand_track", version="t", inputs={}),
        "depth_lift": KeySpec(stage="depth_lift", version="t", inputs={}),
    }
    with store.writer(specs["ingest"], "ep") as w:
        w.attrs["note"] = "no extrinsics: world = camera"
    with store.writer(specs["hand_track"], "ep") as w:
        w.write_array("keypoints", kp)
        w.write_array("valid", hv)
    with store.writer(specs["depth_lift"], "ep") as w:
        w.write_array("points", pts[:, None])
        w.write_array("valid", pv[:, None])
        w.attrs["names"] = ["ball"]
    demos = tmp_path / "demos"
    for ep in ("ep", "other"):
        (demos / ep / "ground_truth.zarr").mkdir(parents=True)
    for step, spec in specs.items():
        store.index_episode(step, "ep", spec)  # "other" was never extracted
    _, keys = stored_and_propose(demos, tmp_path / "store")
    assert list(keys) == ["ep"]
    assert keys["ep"]["hand_track"] == specs["hand_track"].key
    art = store.open("contact_annotate", keys["ep"]["contact_annotate"])
    assert art.spec.inputs["hand"] == specs["hand_track"].key
    assert np.asarray(art.array("contacts"))[40:70, :3].all()


def test_finger_split_keeps_the_grasp_frames_and_swaps_the_fingers():
    from bench.contacts import finger_split

    truth = np.zeros((20, 5), np.uint8)
    truth[5:15, [0, 2]] = 1
    pred = np.zeros((20, 5), np.uint8)
    pred[4:14, 1] = 1  # the grasp a frame early, the wrong finger
    every, right = finger_split(pred, truth)
    assert every[4:14].all() and not every[:4].any() and not every[14:].any()
    assert right[4:14, [0, 2]].all() and not right[:, [1, 3, 4]].any()
    assert finger_split(np.zeros_like(pred), truth)[1].sum() == 0
