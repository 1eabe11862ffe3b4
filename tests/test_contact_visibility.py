"""The hand tracker's per-finger visibility in the contact proposals (`finger_visible`)."""

import numpy as np
import pytest

from dppipe import contacts as C
from dppipe.errors import ConfigError, DppipeError
from tests.test_contact_hold import pick_place, store_with


def _pinky_far():
    """pick_place with the pinky tracked 20 cm from the ball inside the grasp, the hand fully confident."""
    kp, pts, pv, hv, truth = pick_place(lost=(0, 0))  # the hand seen throughout
    kp = kp.copy()
    kp[30:90, 5] += np.float32([0.0, -0.2, 0.0])  # through the grasp, which ends as the fingertips leave (86)
    return kp, pts, pv, hv, np.where(hv, 1.0, 0.0)


def test_trusted_frames_combine_confidence_and_visibility():
    T = 6
    conf = np.array([1.0, 1.0, 0.5, 1.0, np.nan, 1.0])
    vis = np.ones((T, 5))
    vis[3, 2] = 0.2  # the middle finger covered in frame 3
    vis[5] = np.nan
    assert C.trusted_frames(T) is None
    assert C.trusted_frames(T, conf, 0.0, vis, 0.0) is None  # both off
    by_conf = C.trusted_frames(T, conf, 0.9)
    assert by_conf.tolist() == [True, True, False, True, False, True]
    both = C.trusted_frames(T, conf, 0.9, vis, 0.5)
    assert both.shape == (T, 5)
    assert both[:, 0].tolist() == [True, True, False, True, False, False]  # NaN visibility = not seen
    assert not both[3, 2] and both[3, 1]
    only_vis = C.trusted_frames(T, None, 0.9, vis, 0.5)
    assert only_vis[2].all() and not only_vis[3, 2]
    with pytest.raises(ConfigError, match=r"finger visibility has shape \(6, 4\)"):
        C.trusted_frames(T, conf, 0.9, vis[:, :4], 0.5)
    with pytest.raises(ConfigError, match="hand confidence has shape"):
        C.trusted_frames(T, conf[:4], 0.9)


def test_a_covered_finger_is_no_evidence_against_touching():
    kp, pts, pv, hv, conf = _pinky_far()
    vis = np.ones((len(kp), 5), np.float32)
    kw = dict(finger_m=0.1, curl_below=0, hand_confidence=conf)
    seen, _ = C.propose_contacts(kp, pts, pv, hv, **kw, finger_visibility=vis, finger_visible=0.5)
    assert seen[35:65, :3].all() and not seen[:, 4].any()  # seen far from the ball: the pinky takes no part
    vis[30:90, 4] = 0.1  # ... but covered all through the grasp: its keypoint is a guess, no evidence
    covered, _ = C.propose_contacts(kp, pts, pv, hv, **kw, finger_visibility=vis, finger_visible=0.5)
    assert covered[35:65, :3].all() and covered[35:65, 4].all()
    # visibility off (the default), or not given: the keypoints decide as before
    off, _ = C.propose_contacts(kp, pts, pv, hv, **kw, finger_visibility=vis)
    none, _ = C.propose_contacts(kp, pts, pv, hv, **kw)
    assert np.array_equal(off, seen) and np.array_equal(none, seen)


def test_grasp_visibility_ignores_frames_without_a_hand():
    v = np.full((10, 5), 0.9)
    v[2:6, 1] = 0.2
    v[6:8] = 0.0  # no hand: the tracker writes zeros
    hv = np.ones(10, bool)
    hv[8] = False
    med = C.grasp_visibility(v, (2, 10), hv)
    assert med[0] == pytest.approx(0.9) and med[1] == pytest.approx(0.2)  # frames 2-5 and 9
    assert np.isnan(C.grasp_visibility(v, (6, 8), hv)).all()


def test_stage_reads_finger_visibility_and_works_without_it(tmp_path):
    from dppipe.run import run_stage

    kp, pts, pv, hv, conf = _pinky_far()
    vis = np.ones((len(kp), 5), np.float32)
    vis[30:90, 4] = 0.1
    params = {"finger_m": 0.1, "curl_below": 0, "finger_visible": 0.5}
    store, hand, obj = store_with(tmp_path, kp, pts, pv, hv, conf, vis)
    key = run_stage(store, "contact_annotate", params, inputs={"objects": obj, "hand": hand}, episode="ep")
    c = np.asarray(store.open("contact_annotate", key).array("contacts")).astype(bool)
    assert c[35:65, 4].all()  # the covered pinky: no evidence against it
    # an older hand artifact without finger_visibility: the keypoints decide
    old, hand_old, obj_old = store_with(tmp_path / "old", kp, pts, pv, hv, conf, None)
    key = run_stage(old, "contact_annotate", params, inputs={"objects": obj_old, "hand": hand_old}, episode="ep")
    c = np.asarray(old.open("contact_annotate", key).array("contacts")).astype(bool)
    assert c[35:65, :3].all() and not c[:, 4].any()


def test_stage_names_the_hand_artifact_with_a_wrong_visibility_shape(tmp_path):
    from dppipe.run import run_stage

    kp, pts, pv, hv, conf = _pinky_far()
    store, hand, obj = store_with(tmp_path, kp, pts, pv, hv, conf, np.ones((len(kp), 4), np.float32))
    with pytest.raises(DppipeError, match=f"episode ep: hand artifact {hand[:12]}.*finger visibility has shape"):
        run_stage(store, "contact_annotate", {"finger_visible": 0.5}, inputs={"objects": obj, "hand": hand}, episode="ep")


def _bench():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("bench_contacts", Path(__file__).resolve().parents[1] / "bench" / "contacts.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_bench_visibility_auc_tells_covered_touching_fingers():
    from stages.contact_annotate import Params

    b = _bench()
    assert b.auc([3, 2, 1, 0], [1, 1, 0, 0]) == 1.0 and b.auc([1, 1], [1, 0]) == 0.5
    assert np.isnan(b.auc([1, 2], [1, 1]))  # no negatives
    kp, pts, pv, hv, truth = pick_place(lost=(0, 0))
    vis = np.ones((len(kp), 5))
    vis[30:76, :3] = 0.2  # the three touching fingers covered by the ball
    kw = b.proposal_kwargs(Params())
    ev = b.visibility_evidence(kp, pts, pv, hv, vis, kp, truth, kw)
    assert ev["touching"].tolist() == [True, True, True, False, False]
    assert ev["median"][:3] == pytest.approx([0.2] * 3) and ev["median"][3:] == pytest.approx([1.0, 1.0])
    assert b.auc(-ev["median"], ev["touching"]) == 1.0
    assert (ev["err_in"] == 0).all() and len(ev["vis_out"])
