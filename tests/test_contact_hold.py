"""The pick-and-place grasp from the resting object (`hold_interval`) and the proposals built on it."""

import numpy as np

from dppipe import contacts as C


def _front(centre, r=0.03, n=128, seed=0):
    """Points on the camera-facing half of a sphere (the camera at the origin looks along +z)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v[:, 2] = -np.abs(v[:, 2])
    return np.asarray(centre) + r * v


def pick_place(T=110, arrive=30, lift=40, place=70, reappear=76, leave=86, lost=(34, 76), hidden=(34, 74)):
    """A ball picked at A and put down at B. The hand comes in over `arrive` frames, lifts at `lift`, sets
    the ball down at `place`, is lost over `lost` (it hides its own fingers) and leaves at `leave`;
    the ball is hidden over `hidden`. Thumb, index and middle touch from `arrive` to `reappear`
    (when the open hand is seen again); the ring and pinky are curled 5 cm clear of the ball."""
    A, B = np.array([0.0, 0.05, 0.6]), np.array([0.2, 0.05, 0.6])
    t = np.arange(T)
    s = np.clip((t - lift) / (place - lift), 0, 1)[:, None]
    centre = A + s * (B - A)
    pts = np.stack([_front(c, seed=i) for i, c in enumerate(centre)]).astype(np.float32)
    pv = np.ones(T, bool)
    pv[hidden[0]:hidden[1]] = False
    pts[~pv] = np.nan
    # fingertips round the ball: three on its surface (+5 mm), two clear of it
    dirs = np.array([[-1, 0, 0], [1, 0, 0], [0.7, -0.7, 0], [0, 1, 0], [0, 0.7, 0.7]], float)
    gap = np.array([0.005, 0.005, 0.005, 0.05, 0.05])
    away = np.zeros(T)
    away[:arrive] = (arrive - t[:arrive]) * 0.01  # coming in at 1 cm per frame
    away[leave:] = (t[leave:] - leave) * 0.01
    kp = np.empty((T, 6, 3), np.float32)
    up = np.array([0.0, -1.0, 0.0])
    for f in range(5):
        kp[:, f + 1] = centre + dirs[f] / np.linalg.norm(dirs[f]) * (0.03 + gap[f]) + away[:, None] * up
    kp[:, 0] = centre + [0, -0.12, 0] + away[:, None] * up
    hv = np.ones(T, bool)
    hv[lost[0]:lost[1]] = False
    kp[~hv] = np.nan
    truth = np.zeros((T, 5), np.uint8)
    truth[arrive:reappear, :3] = 1
    return kp, pts, pv, hv, truth


def test_hold_runs_from_the_hands_arrival_to_its_arrival_at_the_place():
    kp, pts, pv, hv, _ = pick_place()
    held = C.hold_interval(kp, pts, hv)
    assert held is not None
    start, stop = held
    assert abs(start - 30) <= 2 and abs(stop - 76) <= 2


def test_hold_needs_a_move_and_a_hand_that_reaches_the_object():
    kp, pts, pv, hv, _ = pick_place()
    still = np.repeat(pts[:1], len(pts), axis=0)  # the ball never moves
    assert C.hold_interval(kp, still, hv) is None
    far = kp + np.float32([0.0, -0.3, 0.0])  # the hand stays 30 cm above it
    assert C.hold_interval(far, pts, hv) is None


def test_proposal_holds_through_the_lost_hand_and_judges_fingers_on_confident_frames():
    kp, pts, pv, hv, truth = pick_place()
    # no confidence given: every tracked frame is evidence, the curled ring and pinky do not touch
    pred, _ = C.propose_contacts(kp, pts, pv, hv, finger_m=0.03, curl_below=0)
    f1_hold = C.f1_scores(pred, truth)["all"]
    assert f1_hold >= 0.95
    assert pred[40:70, :3].all() and not pred[:, 3:].any()  # the lost-hand frames take the grasp's labels
    # with the frames in the grasp all unconfident, no finger has evidence against it: all five touch
    conf = np.where(hv, 0.5, 0.0)
    pred, _ = C.propose_contacts(kp, pts, pv, hv, finger_m=0.03, curl_below=0, hand_confidence=conf)
    assert pred[40:70].all()
    # the per-grasp detection without the resting object (hold off) does worse on the same inputs
    old, _ = C.propose_contacts(kp, pts, pv, hv, hold=False, finger_m=0.03, curl_below=0)
    assert C.f1_scores(old, truth)["all"] < f1_hold


def store_with(tmp_path, kp, pts, pv, hv, conf=None, vis=None):
    """A store holding a hand_track artifact (keypoints, valid, and the confidence and finger visibility
    where given) and a depth_lift artifact of one object, 'ball', for episode 'ep': (store, hand key,
    objects key)."""
    from dppipe.manifest import KeySpec
    from dppipe.store import Store

    store = Store(tmp_path / "store")
    spec = KeySpec(stage="hand_track", version="t", params={"conf": conf is not None, "vis": vis is not None}, inputs={})
    with store.writer(spec, "ep") as w:
        w.write_array("keypoints", kp)
        w.write_array("valid", hv)
        if conf is not None:
            w.write_array("confidence", np.asarray(conf, np.float32))
        if vis is not None:
            w.write_array("finger_visibility", vis)
        hand = w.key
    with store.writer(KeySpec(stage="depth_lift", version="t", inputs={}), "ep") as w:
        w.write_array("points", pts[:, None])
        w.write_array("valid", pv[:, None])
        w.attrs["names"] = ["ball"]
        obj = w.key
    return store, hand, obj


def test_stage_flags_contact_frames_without_a_hand(tmp_path):
    from dppipe.run import run_stage

    kp, pts, pv, hv, truth = pick_place()
    store, hand, obj = store_with(tmp_path, kp, pts, pv, hv)
    key = run_stage(store, "contact_annotate", {"finger_m": 0.03, "curl_below": 0}, inputs={"objects": obj, "hand": hand},
                    episode="ep")
    art = store.open("contact_annotate", key)
    inferred = np.asarray(art.array("inferred")).astype(bool)
    contacts = np.asarray(art.array("contacts")).astype(bool)
    assert inferred[40:70].all() and not inferred[:30].any()
    assert np.array_equal(inferred, contacts.any(1) & ~hv)


def test_finger_decisions_count_only_trusted_frames():
    T = 40
    d = np.full((T, 5), 0.01)
    d[:, 4] = 0.2  # the pinky far from the object ...
    d[:20, 4] = 0.01  # ... except on the first half of the grasp
    grasp = [(5, 35)]
    every = C.finger_decisions(d, grasp, finger_m=0.05, on_m=0.02)
    assert every[5:35, :4].all() and not every[:, 4].any()  # median over the grasp: far
    per_finger = np.ones((T, 5), bool)
    per_finger[20:, 4] = False  # only the pinky's first-half frames are trusted
    assert C.finger_decisions(d, grasp, 0.05, 0.02, trusted=per_finger)[5:35].all()
    none = np.zeros(T, bool)  # no frame trusted: no evidence against any finger, all touch
    assert C.finger_decisions(d, grasp, 0.05, 0.02, trusted=none)[5:35].all()
    assert not C.finger_decisions(d, grasp, 0.05, 0.02, trusted=none)[:5].any()


def test_hold_starts_where_the_hand_was_lost_closing_in():
    # lost for 5 frames as it closes in (last seen 5.5 cm from the ball), seen again on it at 31
    kp, pts, pv, hv, _ = pick_place()
    hv2 = hv.copy()
    hv2[26:31] = False
    kp2 = np.where(hv2[:, None, None], kp, np.nan).astype(np.float32)
    assert C.hold_interval(kp2, pts, hv2)[0] == 26  # it arrived while it was lost
    assert C.hold_interval(kp2, pts, hv2, lost_frames=6)[0] == 31  # a shorter gap is no loss: seen arrived
    far = kp.copy()
    far[:26] += np.float32([0.0, -0.1, 0.0])  # last seen 15 cm away: it arrived when seen again
    far = np.where(hv2[:, None, None], far, np.nan).astype(np.float32)
    assert C.hold_interval(far, pts, hv2)[0] == 31


def test_hold_ends_where_the_fingertips_leave_the_placed_object():
    # the hand seen again at 60, before it sets the ball down (70); its fingertips leave the ball at 86
    kp, pts, pv, hv, _ = pick_place(lost=(34, 60))
    start, stop = C.hold_interval(kp, pts, hv)
    assert abs(start - 30) <= 2 and 86 <= stop <= 89
    # unconfident frames are no evidence of when the fingertips left: the release cues decide (the hand
    # seen again at 60, its arrival and the ball settled at about 70)
    conf = np.where(hv, 0.5, 0.0)
    _, stop = C.hold_interval(kp, pts, hv, confidence=conf, min_confidence=0.9)
    assert 58 <= stop <= 72
    _, stop = C.hold_interval(kp, pts, hv, confidence=np.where(hv, 1.0, 0.0), min_confidence=0.9)
    assert 86 <= stop <= 89


def test_fingers_are_judged_only_where_the_object_is_seen():
    # the ball hidden all through the grasp: where it is then comes from the hand (follow), which is no
    # evidence of which fingers touch it, and nor are the approach and retreat around the grasp; seen,
    # the curled ring and pinky are 5 cm clear
    kp, pts, pv, hv, truth = pick_place(lost=(40, 76), hidden=(28, 90))
    kw = dict(finger_m=0.03, curl_below=0)
    seen_only, _ = C.propose_contacts(kp, pts, pv, hv, **kw)
    assert seen_only[45:70].all()  # no evidence against any finger: all five
    visible, _ = C.propose_contacts(*pick_place(lost=(40, 76))[:4], **kw)  # the ball seen: judged on it
    assert visible[45:70, :3].all() and not visible[:, 3:].any()
