"""Contact proposals, intervals and their files (dppipe.contacts), on tiny numpy fixtures."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dppipe import contacts as C
from dppipe.errors import ConfigError


def sphere_points(center, radius, n=128, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return np.asarray(center) + radius * v


def grasp_fixture(T=120, seed=0, noise=0.002):
    """A ball at the origin; the index and thumb tips touch it on frames [40, 90), the others stay away."""
    rng = np.random.default_rng(seed)
    pts = np.repeat(sphere_points([0, 0, 0.5], 0.03, seed=seed)[None], T, axis=0)
    pts = pts + rng.normal(scale=noise, size=pts.shape)
    truth = np.zeros((T, 5), np.uint8)
    truth[40:90, 0] = truth[40:90, 1] = 1
    kp = np.zeros((T, 6, 3))
    kp[:, 0] = [0.0, 0.1, 0.5]
    for f in range(5):
        direction = np.array([np.cos(f), np.sin(f), 0.0])
        gap = np.where(truth[:, f] == 1, 0.006, 0.08)  # 6 mm off the surface when touching
        gap = np.convolve(np.pad(gap, 4, mode="edge"), np.ones(9) / 9, mode="valid")  # approach smoothly
        kp[:, f + 1] = np.array([0, 0, 0.5]) + direction * (0.03 + gap)[:, None]
    kp = kp + rng.normal(scale=noise, size=kp.shape)
    return kp.astype(np.float32), pts.astype(np.float32), truth


# --- distances ---------------------------------------------------------------------------------------


def test_distance_is_mean_of_k_nearest():
    pts = np.zeros((1, 4, 3))
    pts[0, :, 0] = [0.01, 0.02, 0.03, 0.5]
    kp = np.zeros((1, 6, 3))
    d1 = C.fingertip_distances(kp, pts, k=1)
    d2 = C.fingertip_distances(kp, pts, k=2)
    assert d1.shape == (1, 5)
    np.testing.assert_allclose(d1, 0.01)
    np.testing.assert_allclose(d2, 0.015)


def test_one_stray_point_does_not_make_contact():
    kp, pts, _ = grasp_fixture(T=10)
    pts = pts.copy()
    pts[:, 0] = kp[:, 3]  # a noisy point right on the middle fingertip
    d = C.fingertip_distances(kp, pts, k=4)
    assert (d[:, 2] > 0.02).all()


def test_nan_points_are_ignored_and_too_few_give_nan():
    pts = np.full((2, 4, 3), np.nan)
    pts[0, :2] = [[0.01, 0, 0], [0.03, 0, 0]]
    pts[1, :1] = [[0.01, 0, 0]]
    kp = np.zeros((2, 6, 3))
    d = C.fingertip_distances(kp, pts, k=2)
    np.testing.assert_allclose(d[0], 0.02)
    assert np.isnan(d[1]).all()


def test_invalid_hand_or_object_frames_are_nan():
    kp, pts, _ = grasp_fixture(T=6)
    kp = kp.copy()
    kp[2, 3] = np.nan  # middle tip lost in frame 2
    hv = np.ones(6, bool)
    hv[4] = False
    pv = np.ones(6, bool)
    pv[5] = False
    d = C.fingertip_distances(kp, pts, pv, hv, k=3)
    assert np.isnan(d[2, 2]) and np.isfinite(d[2, [0, 1, 3, 4]]).all()
    assert np.isnan(d[4]).all() and np.isnan(d[5]).all()
    assert np.isfinite(d[[0, 1, 3]]).all()


def test_bad_shapes_and_k_are_refused():
    with pytest.raises(ValueError, match=r"keypoints must be \(T, 6, 3\)"):
        C.fingertip_distances(np.zeros((3, 21, 3)), np.zeros((3, 8, 3)))
    with pytest.raises(ValueError, match="k must be in 1..8"):
        C.fingertip_distances(np.zeros((3, 6, 3)), np.zeros((3, 8, 3)), k=9)


# --- hysteresis and durations ------------------------------------------------------------------------


def test_hysteresis_holds_between_thresholds():
    d = np.array([[0.05, 0.019, 0.025, 0.029, 0.025, 0.031, 0.025]]).T
    on = C.hysteresis(d, on_m=0.02, off_m=0.03)
    assert on[:, 0].tolist() == [False, True, True, True, True, False, False]


def test_hysteresis_short_gap_holds_long_gap_resets():
    d = np.array([[0.01, np.nan, np.nan, 0.025, 0.01, np.nan, np.nan, np.nan, 0.025]]).T
    on = C.hysteresis(d, 0.02, 0.03, max_gap_frames=2)
    assert on[:, 0].tolist() == [True, True, True, True, True, False, False, False, False]


def test_hysteresis_refuses_off_below_on():
    with pytest.raises(ValueError, match=r"off_m \(0.01\) must be >= on_m \(0.02\)"):
        C.hysteresis(np.zeros((3, 5)), 0.02, 0.01)


def test_durations_fill_short_gaps_and_drop_short_contacts():
    col = np.array([0, 1, 1, 1, 0, 1, 1, 1, 0, 0, 0, 1, 0, 0], bool)
    out = C.enforce_durations(col[:, None], min_on_frames=2, min_off_frames=2)
    assert out[:, 0].astype(int).tolist() == [0, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0]


def test_proposal_recovers_a_noisy_grasp():
    kp, pts, truth = grasp_fixture(T=120, noise=0.002)
    contacts, dist = C.propose_contacts(kp, pts, grasp=False, on_m=0.02, off_m=0.03, k=4)
    assert contacts.dtype == np.uint8 and contacts.shape == (120, 5)
    assert dist.shape == (120, 5)
    f1 = C.f1_scores(contacts, truth)
    assert f1["all"] >= 0.9, f1
    assert f1["thumb"] >= 0.9 and f1["index"] >= 0.9
    assert contacts[:, 2:].sum() == 0
    edges = C.edge_errors(contacts, truth)
    assert edges["missed"] == 0 and edges["onset_mean"] <= 4


def test_proposal_survives_a_dropout_inside_the_grasp():
    kp, pts, truth = grasp_fixture(T=120, noise=0.0)
    kp = kp.copy()
    kp[60:63] = np.nan
    contacts, _ = C.propose_contacts(kp, pts, grasp=False, max_gap_frames=5)
    assert contacts[45:85, :2].all()  # the gap at 60..62 is held


# --- intervals and files -------------------------------------------------------------------------------


def test_intervals_round_trip_and_normalise():
    c = np.zeros((20, 5), np.uint8)
    c[2:5, 1] = 1
    c[10:20, 1] = 1
    c[0:1, 4] = 1
    iv = C.to_intervals(c)
    assert iv == {"thumb": [], "index": [(2, 5), (10, 20)], "middle": [], "ring": [], "pinky": [(0, 1)]}
    np.testing.assert_array_equal(C.from_intervals(iv, 20), c)
    messy = {"index": [[10, 15], [3, 5], [2, 4], [15, 20]], "pinky": [[0, 1]]}
    assert C.normalize_intervals(messy) == iv
    assert C.labels_digest(messy) == C.labels_digest(iv)


def test_interval_errors_name_the_problem():
    with pytest.raises(ConfigError, match=r"unknown finger\(s\) \['toe'\]; fingers: thumb, index"):
        C.normalize_intervals({"toe": [[0, 1]]})
    with pytest.raises(ConfigError, match=r"index interval \[5, 5\) needs 0 <= start < stop"):
        C.normalize_intervals({"index": [[5, 5]]})
    with pytest.raises(ConfigError, match=r"index interval \[5, 30\) runs past the episode's 20 frames"):
        C.from_intervals({"index": [[5, 30]]}, 20)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.lists(st.booleans(), min_size=5, max_size=5), min_size=0, max_size=40))
def test_intervals_round_trip_property(rows):
    c = np.array(rows, dtype=np.uint8).reshape(len(rows), 5)
    np.testing.assert_array_equal(C.from_intervals(C.to_intervals(c), len(rows)), c)


def test_json_and_csv_files_round_trip(tmp_path):
    a = np.zeros((30, 5), np.uint8)
    a[3:9, 1] = 1
    a[20:25, 0] = 1
    b = np.zeros((12, 5), np.uint8)
    b[0:12, 4] = 1
    eps = {"ep_a": a, "ep_b": b}
    for name in ("labels.json", "labels.csv"):
        path = C.write_intervals(tmp_path / name, eps)
        back = C.read_intervals(path)
        assert sorted(back) == ["ep_a", "ep_b"]
        for ep, arr in eps.items():
            ivs, n = back[ep]
            np.testing.assert_array_equal(C.from_intervals(ivs, arr.shape[0]), arr)
            assert n == (arr.shape[0] if name.endswith(".json") else None)
    doc = json.loads((tmp_path / "labels.json").read_text())
    assert doc["format"] == "dppipe.contacts/1"
    assert doc["episodes"]["ep_a"]["intervals"]["index"] == [[3, 9]]
    assert (tmp_path / "labels.csv").read_text().splitlines()[:2] == ["episode,finger,start,stop", "ep_a,thumb,20,25"]


def test_file_errors_name_file_and_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("episode,finger,start,stop\nep0,index,3,9\nep0,index,x,9\n")
    with pytest.raises(ConfigError, match=r"bad.csv:3: start and stop must be integer frames"):
        C.read_intervals(bad)
    bad.write_text("ep,finger,a,b\n")
    with pytest.raises(ConfigError, match="first line must be the header 'episode,finger,start,stop'"):
        C.read_intervals(bad)
    js = tmp_path / "bad.json"
    js.write_text(json.dumps({"format": "dppipe.contacts/1", "episodes": {"e": {"n_frames": 5, "intervals": {"index": [[2, 9]]}}}}))
    with pytest.raises(ConfigError, match=r"bad.json: episode 'e' index interval \[2, 9\] runs past n_frames 5"):
        C.read_intervals(js)
    js.write_text("{}")
    with pytest.raises(ConfigError, match='expected a JSON object with "format": "dppipe.contacts/1"'):
        C.read_intervals(js)
    with pytest.raises(ConfigError, match=r"labels.txt: unknown label file type '.txt'; use .json or .csv"):
        C.read_intervals(tmp_path / "labels.txt")
    with pytest.raises(ConfigError, match="no such label file"):
        C.read_intervals(tmp_path / "none.csv")


def test_f1_and_edges():
    g = np.zeros((20, 5), np.uint8)
    g[5:15, 1] = 1
    p = np.zeros((20, 5), np.uint8)
    p[7:15, 1] = 1
    f = C.f1_scores(p, g)
    assert f["thumb"] == 1.0  # no contact in either
    assert f["index"] == pytest.approx(2 * 8 / 18)
    e = C.edge_errors(p, g)
    assert e["onset_mean"] == 2 and e["offset_mean"] == 0 and e["matched"] == 1 and e["missed"] == 0
    e2 = C.edge_errors(np.zeros_like(g), g)
    assert e2["missed"] == 1 and np.isnan(e2["onset_mean"])


def test_back_completion_finds_a_finger_behind_the_object():
    # only the camera-facing half of a 3 cm ball at 0.5 m is seen; the thumb touches its back
    ball = sphere_points([0, 0, 0.5], 0.03, n=600, seed=1)
    front = ball[ball[:, 2] < 0.5][:128][None]  # (1, 128, 3)
    kp = np.zeros((1, 6, 3))
    kp[0, :] = [0.2, 0.0, 0.5]  # everything far away ...
    kp[0, 1] = [0.0, 0.0, 0.5 + 0.03 + 0.006]  # ... but the thumb, 6 mm behind the ball
    without = C.fingertip_distances(kp, front, k=4)[0, 0]
    completed = C.complete_back(front)
    assert completed.shape == (1, 384, 3)
    with_back = C.fingertip_distances(kp, completed, k=4)[0, 0]
    assert without > 0.03 and with_back < 0.02
    # the mirrored side sits behind the object, not in front of it
    assert np.nanmax(completed[0, 128:256, 2]) > 0.52 and np.nanmin(completed[0, 128:256, 2]) > 0.49
    # and the camera may be elsewhere: the same scene seen from a moved camera gives the same answer
    shift = np.array([0.1, -0.05, 0.02])
    moved = C.complete_back(front + shift, camera=shift)
    np.testing.assert_allclose(moved - shift, completed, atol=1e-9)


def test_back_completion_keeps_nan_and_sparse_frames():
    pts = np.full((2, 8, 3), np.nan)
    pts[0, :2] = [[0, 0, 0.5], [0.01, 0, 0.5]]  # too few points to estimate a shape
    out = C.complete_back(pts)
    assert out.shape == (2, 24, 3)
    np.testing.assert_array_equal(out[0, :8][:2], pts[0, :2])
    assert np.isnan(out[0, 8:]).all() and np.isnan(out[1]).all()


def test_template_brings_back_the_part_the_hand_hides():
    # a box-ish object seen whole in frame 0, then carried 5 cm to the right and 1 cm up while its left
    # half is hidden (as under a hand); the template follows it and restores the hidden half
    rng = np.random.default_rng(3)
    obj = rng.uniform([-0.04, -0.02, -0.01], [0.04, 0.02, 0.01], size=(128, 3)) + [0, 0, 0.5]
    T = 12
    shift = np.linspace(0, 1, T)[:, None] * np.array([0.05, -0.01, 0.0])
    pts = np.repeat(obj[None], T, axis=0) + shift[:, None, :]
    hidden = np.zeros((T, 128), bool)
    hidden[4:] = obj[:, 0] < 0  # from frame 4 on, the left half is not seen
    pts[hidden] = np.nan
    tmpl, ok = C.track_template(pts)
    assert ok.all()
    full = np.repeat(obj[None], T, axis=0) + shift[:, None, :]
    assert np.nanmax(np.abs(np.nanmean(tmpl, axis=1) - full.mean(axis=1))) < 0.003
    # a fingertip on the hidden left end in the last frame: close to the template, far from what is seen
    kp = np.full((T, 6, 3), 1.0)
    kp[:, 1] = full[:, np.argmin(obj[:, 0])] + [-0.005, 0, 0]
    seen_only = C.fingertip_distances(kp, pts, k=4)[-1, 0]
    with_tmpl = C.fingertip_distances(kp, np.concatenate([pts, tmpl], axis=1), k=4)[-1, 0]
    assert seen_only > 0.03 and with_tmpl < 0.02


def test_template_refuses_what_does_not_fit():
    pts = np.repeat(sphere_points([0, 0, 0.5], 0.03, seed=2)[None], 6, axis=0)
    pts[3:] = sphere_points([0.2, 0.1, 0.6], 0.06, seed=9)  # another object entirely
    _, ok = C.track_template(pts)
    assert ok[:3].all() and not ok[3:].any()
    empty, ok2 = C.track_template(np.full((4, 8, 3), np.nan))
    assert empty.shape == (4, 0, 3) and not ok2.any()


# --- the object where it is not seen: at rest or carried ---------------------------------------------


def test_hand_reference_interpolates_lost_frames():
    kp = np.zeros((5, 6, 3))
    kp[:, :, 0] = np.arange(5)[:, None] * 0.01
    kp[2] = np.nan
    ref = C.hand_reference(kp)
    np.testing.assert_allclose(ref[:, 0], [0.0, 0.01, 0.02, 0.03, 0.04])
    assert np.isnan(C.hand_reference(np.full((3, 6, 3), np.nan))).all()


def carried_ball(T=60, grasp=20, lift=30, hide=(15, 45)):
    """A ball resting at the origin until the hand (reference point 4 cm above it) arrives at `grasp`,
    carried 10 cm to the right from `lift` on; the hand hides it over frames `hide`."""
    ball = sphere_points([0, 0, 0.5], 0.03, seed=4)
    move = np.clip((np.arange(T) - lift) / 10, 0, 1)[:, None] * np.array([0.1, 0.0, 0.0])
    centre = np.array([0, 0, 0.5]) + move
    hand = centre + [0, -0.04, 0]
    hand[:grasp] += np.linspace(0.1, 0, grasp)[:, None] * np.array([-1, 0, 0])  # approaching from the left
    pts = np.repeat(ball[None], T, axis=0) + move[:, None, :]
    seen = np.ones(T, bool)
    seen[hide[0] : hide[1]] = False
    return pts, seen, hand, centre


def test_follow_hand_puts_a_hidden_object_at_rest_then_in_the_hand():
    pts, seen, hand, centre = carried_ball()
    blind = np.where(seen[:, None, None], pts, np.nan)
    filled = C.follow_hand(blind, seen, hand)
    got = filled.mean(1)
    assert np.isfinite(got).all()
    # at rest until the hand arrives, then carried along: within 1 cm of the truth throughout
    assert np.abs(got - centre).max() < 0.01, np.abs(got - centre).max(1)
    np.testing.assert_array_equal(filled[seen], pts[seen])


def test_follow_hand_keeps_a_resting_object_and_the_episode_ends():
    pts, _, hand, _ = carried_ball(lift=100)  # never lifted
    seen = np.ones(len(pts), bool)
    seen[:5] = seen[20:30] = seen[-5:] = False
    filled = C.follow_hand(np.where(seen[:, None, None], pts, np.nan), seen, hand)
    np.testing.assert_allclose(filled, pts, atol=1e-12)


def test_carried_runs():
    _, _, _, centre = carried_ball(T=80, lift=30)
    runs = C.carried_runs(centre + np.random.default_rng(0).normal(scale=0.001, size=centre.shape))
    assert len(runs) == 1 and 22 <= runs[0][0] <= 30 and 40 <= runs[0][1] <= 48
    assert C.carried_runs(np.repeat(centre[:1], 80, axis=0)) == []
    # with the hand: carried when the hand moves along, not when it moves off the other way
    assert C.carried_runs(centre, hand_ref=centre + [0, -0.04, 0]) == C.carried_runs(centre)
    assert C.carried_runs(centre, hand_ref=-3 * centre) == []


def test_grasp_contacts_decide_once_per_grasp():
    T = 100
    d = np.full((T, 5), 0.12)
    d[30:70, :3] = 0.01  # thumb, index and middle close on the object
    d[30:70, 3] = 0.06  # the ring finger hovers near it
    rng = np.random.default_rng(1)
    d[30:70, 1] += rng.uniform(0, 0.06, 40)  # the index tip is tracked badly while it touches
    on = C.grasp_contacts(d, [], on_m=0.02, off_m=0.06, finger_m=0.05, fingers=2)
    assert on[30:70, :3].all() and not on[:, 3:].any() and not on[:30].any() and not on[70:].any()
    # one fingertip brushing past is no grasp; a carried object is one even when the fingertips are lost
    d2 = np.full((T, 5), 0.12)
    d2[10:20, 0] = 0.01
    d2[50:60, :2] = np.nan
    assert not C.grasp_contacts(d2, [], 0.02, 0.06, 0.05, fingers=2).any()
    d2[50:60, :2] = 0.03
    carried = C.grasp_contacts(d2, [(50, 60)], 0.02, 0.06, 0.05, fingers=2)
    assert carried[50:60, :2].all() and not carried[:50].any() and not carried[:, 2:].any()


def test_a_finger_folded_into_the_palm_takes_no_part_in_the_grasp():
    T = 100
    d = np.full((T, 5), 0.12)
    d[30:70] = [0.01, 0.03, 0.03, 0.04, 0.04]  # all five near the object; the pinky is folded in
    curl = np.ones((T, 5))
    curl[30:70] = [0.9, 0.85, 0.8, 0.85, 0.45]
    on = C.grasp_contacts(d, [], 0.035, 0.06, 0.1, fingers=3, curl=curl, curl_below=0.6)
    assert on[30:70, :4].all() and not on[:, 4].any()
    assert C.grasp_contacts(d, [], 0.035, 0.06, 0.1, fingers=3)[30:70].all()  # without the check it counts
    d[30:70, 4] = 0.01  # folded, but on the object (a small one, wrapped in a fist): it touches
    assert C.grasp_contacts(d, [], 0.035, 0.06, 0.1, fingers=3, curl=curl, curl_below=0.6)[30:70].all()
    # the curl: a fingertip's distance from the wrist over its extended one
    kp = np.zeros((T, 6, 3))
    kp[:, 1:, 2] = 0.18
    kp[50:, 5, 2] = 0.08
    c = C.finger_curl(kp)
    assert np.allclose(c[:50], 1.0) and np.isclose(c[60, 4], 0.08 / 0.18) and np.allclose(c[60, :4], 1.0)


def test_a_carry_with_the_hand_lost_throughout_judges_the_fingers_by_how_it_came_and_went():
    T = 100
    d = np.full((T, 5), 0.12)
    d[25:40, :3] = 0.02  # thumb, index, middle arrive at the object...
    d[40:70] = np.nan  # ...the tracker loses the hand while it carries the object...
    d[70:80, :3] = 0.02  # ...and finds it again as it lets go
    on = C.grasp_contacts(d, [(45, 65)], 0.01, 0.03, 0.05, fingers=3)  # too far for a proximity grasp
    assert on[45:65, :3].all() and not on[:, 3:].any() and not on[:45].any() and not on[65:].any()


def test_points_that_jump_away_and_back_are_dropped():
    T = 60
    t = np.arange(T)[:, None, None]
    rng = np.random.default_rng(2)
    pts = rng.normal(scale=0.01, size=(T, 32, 3)) + np.array([0.0, 0.0, 0.5]) + t * np.array([0.004, 0, 0])  # carried
    pts[20:24] += [0.0, 0.15, 0.0]  # the mask slipped to something else for four frames
    out = C.drop_jumps(pts, jump_m=0.05, window=10)
    gone = ~np.isfinite(out).all((1, 2))
    assert gone[20:24].all() and not gone[:20].any() and not gone[24:].any()
    assert np.array_equal(out[~gone], pts[~gone])


def test_proposal_finds_a_grasp_the_hand_hides():
    # thumb and index close on the ball while the hand hides it, then carry it: the hidden object is
    # put where it must be, so the contacts start at the grasp, not when the ball reappears
    T = 70
    pts, seen, hand, centre = carried_ball(T=T, grasp=20, lift=30, hide=(15, 45))
    truth = np.zeros((T, 5), np.uint8)
    truth[20:60, :2] = 1
    kp = np.repeat(hand[:, None, :], 6, axis=1)
    for f in range(5):
        d = np.array([np.cos(2 * f), 0.0, np.sin(2 * f)])
        gap = np.where(truth[:, f] == 1, 0.008, 0.06)
        kp[:, f + 1] = centre + d * (0.03 + gap)[:, None]
    kp[:, 0] = hand + [0, -0.05, 0]
    pv = seen.copy()
    for mode in (dict(grasp=False), dict(grasp=True, hold=False, grasp_fingers=2, finger_m=0.03)):
        without, _ = C.propose_contacts(kp, pts, pv, follow=False, max_hidden_frames=0, **mode)
        with_follow, _ = C.propose_contacts(kp, pts, pv, **mode)
        assert C.f1_scores(with_follow, truth)["all"] >= 0.95, mode
        assert C.f1_scores(with_follow, truth)["all"] > C.f1_scores(without, truth)["all"] + 0.1, mode


def test_grasp_proposal_outlasts_fingertips_tracked_badly_in_the_grasp():
    # thumb, index and middle touch a ball over [40, 90); while they do, their keypoints are 2-4 cm off
    # (a closing hand hides its fingertips): frame by frame the contacts break up, per grasp they hold
    kp, pts, truth = grasp_fixture(T=120, noise=0.001)
    truth[40:90, 2] = 1
    kp = kp.copy()
    kp[:, 3] = np.where(truth[:, 2:3] == 1, pts[:, :1].mean(1) + (kp[:, 1] - pts[:, :1].mean(1)) * [[1, -1, 1]], kp[:, 3])
    rng = np.random.default_rng(5)
    centre = pts[:1].mean(1)  # (1, 3)
    out = kp[40:90, 1:4] - centre[:, None]
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    kp[40:90, 1:4] += (out * rng.uniform(0.02, 0.04, (50, 3, 1))).astype(np.float32)  # pushed out of the ball
    per_frame, _ = C.propose_contacts(kp, pts, grasp=False, on_m=0.02, off_m=0.03)
    per_grasp, _ = C.propose_contacts(kp, pts, grasp_on_m=0.05, grasp_off_m=0.06, finger_m=0.05)
    assert C.f1_scores(per_grasp, truth)["all"] >= 0.9
    assert C.f1_scores(per_grasp, truth)["all"] > C.f1_scores(per_frame, truth)["all"] + 0.1
    assert not per_grasp[:, 3:].any()


def test_stage_params_cover_every_proposal_option_with_the_same_defaults():
    import inspect

    from dppipe.contacts import propose_contacts
    from stages.contact_annotate import PROPOSAL_PARAMS, Params

    options = {n: p.default for n, p in inspect.signature(propose_contacts).parameters.items()
               if p.kind is inspect.Parameter.KEYWORD_ONLY and n not in ("camera", "hand_confidence", "finger_visibility")}
    assert set(PROPOSAL_PARAMS) == set(options)
    defaults = Params()
    assert {n: getattr(defaults, n) for n in options} == options
