"""Which fingers take part in a grasp: the summed-flexion signal and its bench diagnostic, and
bench/contacts.py --stored scoring the extraction the current manifest makes."""

import numpy as np
import pytest

from dppipe import contacts as C


def _hand(bend: np.ndarray) -> np.ndarray:
    """(21, 3) a hand whose digits fan out from the wrist at the origin: each digit's base 8 cm out, its
    three joints (base, and the next two) each bent by `bend[f]` radians towards -z (the palm side) in
    the plane of the wrist -> base line."""
    J = np.zeros((21, 3))
    for f, chain in enumerate(C.DIGIT_CHAINS):
        u = np.array([np.cos(0.25 * (f - 2)), np.sin(0.25 * (f - 2)), 0.0])
        J[chain[0]] = p = 0.08 * u
        for k, j in enumerate(chain[1:], start=1):
            p = p + 0.03 * (np.cos(k * bend[f]) * u + np.sin(k * bend[f]) * np.array([0.0, 0.0, -1.0]))
            J[j] = p
    return J


def test_finger_flexion_sums_the_bends_along_each_digit():
    bend = np.array([0.0, 0.3, 0.5, 1.0, 1.5])
    J = np.stack([_hand(bend), _hand(np.zeros(5))])
    fl = C.finger_flexion(J)
    assert fl.shape == (2, 5)
    assert np.allclose(fl[0], 3 * bend, atol=1e-6)  # three joints bent by bend[f] each
    assert np.allclose(fl[1], 0.0, atol=1e-6)  # straight digits
    J[0, 8] = np.nan  # the index tip unknown: the index is unknown, the rest are not
    fl = C.finger_flexion(J)
    assert np.isnan(fl[0, 1]) and np.isfinite(fl[0, [0, 2, 3, 4]]).all()
    with pytest.raises(ValueError, match=r"\(T, 21, 3\)"):
        C.finger_flexion(np.zeros((3, 6, 3)))


def test_flexion_evidence_separates_a_finger_folded_to_its_limits():
    from bench.contacts import _flexion_auc, flexion_evidence

    T = 30
    grasp = np.zeros(T, bool)
    grasp[10:25] = True
    ev = []
    for miss in (1, 4):  # the index misses in one grasp, the pinky in the other
        bend = np.full(5, 0.4)
        bend[miss] = 1.6  # folded on to its limits: it found nothing
        J = np.repeat(_hand(bend)[None], T, axis=0)
        truth = np.zeros((T, 5), np.uint8)
        truth[10:25] = 1
        truth[:, miss] = 0
        x = J.copy()
        x[:15] = np.nan  # the tracker lost the hand for the first part of the grasp
        ev.append(flexion_evidence(grasp, truth, J, x, np.isfinite(x).all((1, 2))))
    assert ev[0]["frames"] == 10 and ev[0]["grasp_frames"] == 15
    assert list(ev[0]["touching"]) == [True, False, True, True, True]
    pooled, per = _flexion_auc(ev, "gt")
    assert pooled == 1.0 and per["index"] == 1.0 and per["middle"] is None  # the middle touches in both
    assert _flexion_auc(ev, "extracted")[0] == 1.0
    assert flexion_evidence(np.zeros(T, bool), truth, J, x, None) is None


def test_stored_proposals_prefer_the_manifests_extraction(tmp_path, monkeypatch):
    """The index records the extraction that ran last (perhaps an experiment with other parameters);
    --stored scores the one the current manifest makes where the store has it, else the index's."""
    import bench.contacts as B
    from dppipe.manifest import KeySpec
    from dppipe.store import Store
    from tests.test_contact_hold import pick_place

    kp, pts, pv, hv, _ = pick_place()
    store = Store(tmp_path / "store")

    def put(stage, version, ep, arrays, attrs=None):
        spec = KeySpec(stage=stage, version=version, params={"ep": ep}, inputs={})
        with store.writer(spec, ep) as w:
            for k, v in arrays.items():
                w.write_array(k, v)
            w.attrs.update(attrs or {})
        store.index_episode(stage, ep, spec)
        return spec.key

    demos = tmp_path / "demos"
    planned = {}
    for ep in ("a", "b"):
        (demos / ep / "ground_truth.zarr").mkdir(parents=True)
        put("ingest", "t", ep, {})
        put("depth_lift", "t", ep, {"points": pts[:, None], "valid": pv[:, None]}, {"names": ["ball"]})
        far = kp.copy()
        far[:, 1:] += np.float32(0.3)  # the fingertips nowhere near the ball: no contact
        manifest_key = put("hand_track", "manifest", ep, {"keypoints": kp, "valid": hv})
        planned[ep] = {"hand_track": manifest_key}
        put("hand_track", "experiment", ep, {"keypoints": far, "valid": hv})  # ran last: the index's
    planned.pop("b")  # episode b: the manifest's artifact is not in the store
    monkeypatch.setattr(B, "manifest_keys", lambda folder, st: planned)
    counts: dict = {}
    _, keys = B.stored_and_propose(demos, tmp_path / "store", counts)
    assert keys["a"]["hand_track"] == planned["a"]["hand_track"]
    assert keys["b"]["hand_track"] == store.last_spec("hand_track", "b").key != keys["a"]["hand_track"]
    assert counts == {"ingest": 2, "depth_lift": 2, "hand_track": 1}
    on = {ep: np.asarray(store.open("contact_annotate", k["contact_annotate"]).array("contacts")) for ep, k in keys.items()}
    assert on["a"][40:70, :3].all() and not on["b"].any()
