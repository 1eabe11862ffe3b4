"""The hand while it holds an object: one-view palm solves, the fused palm track, the rigid-grasp carry."""

from types import SimpleNamespace

import numpy as np

from dppipe.policy.language import hashed_embed
from dppipe.policy.tokenize import EpisodeData, tokenize
from dppipe.vision import grasp as G

K = np.array([[262.5, 0.0, 319.5], [0.0, 262.5, 179.5], [0.0, 0.0, 1.0]])
# a right palm about its centre (m): wrist, index, middle, ring, pinky MCPs, slightly cupped
PALM = np.array([[0.0, 0.045, 0.0], [0.035, -0.04, 0.004], [0.012, -0.045, 0.0], [-0.01, -0.042, 0.0],
                 [-0.03, -0.033, 0.004]])
PALM = PALM - PALM.mean(0)


def _rot(rx, ry, rz):
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _pixels(P):
    p = P @ K.T
    return p[:, :2] / p[:, 2:]


def test_palm_template_is_the_rigid_palm_whatever_the_pose():
    T = 6
    J = np.full((T, 21, 3), np.nan)
    for t in range(T):
        R = _rot(0.3 * t, -0.2 * t, 0.1 * t)
        J[t, list(G.PALM_JOINTS)] = PALM @ R.T + [0.05 * t, 0.0, 0.4]
    valid = np.ones(T, bool)
    valid[2] = False
    J[2] = 5.0  # an invalid frame's joints never count
    tm = G.palm_template(J, valid)
    d = lambda X: np.linalg.norm(X[:, None] - X[None], axis=-1)
    np.testing.assert_allclose(d(tm), d(PALM), atol=1e-9)
    assert G.palm_template(J, np.zeros(T, bool)) is None


def test_palm_pnp_finds_the_palm_centre_from_one_view_also_mirrored():
    centres = np.array([[0.05, 0.08, 0.42], [-0.1, 0.0, 0.55], [0.0, -0.05, 0.35]])
    uv = np.full((4, 21, 2), np.nan)
    for t, c in enumerate(centres):
        P = PALM @ _rot(0.4 + 0.2 * t, 0.3, -0.5 * t).T + c
        uv[t, list(G.PALM_JOINTS)] = _pixels(P)
    # frame 1 as a detection of the other hand: the palm's landmarks swap sides (index <-> pinky MCP)
    uv[1, [5, 17]] = uv[1, [17, 5]]
    uv[1, [9, 13]] = uv[1, [13, 9]]
    out = G.palm_pnp(uv, PALM, K)
    np.testing.assert_allclose(out[[0, 2]], centres[[0, 2]], atol=1e-3)
    # the mirrored layout explains the swapped pixels: right in direction, centimetres off in depth
    ray = centres[1] / np.linalg.norm(centres[1])
    assert np.linalg.norm(np.cross(out[1], ray)) < 0.004 and abs(out[1, 2] - centres[1, 2]) < 0.1
    assert np.isnan(out[3]).all()  # no detection
    garbage = uv.copy()
    garbage[0, list(G.PALM_JOINTS)] = [[10, 10], [600, 20], [300, 340], [20, 300], [320, 180]]
    assert np.isnan(G.palm_pnp(garbage, PALM, K)[0]).all()  # pixels that are no palm of this layout


def _curve(n):
    s = np.linspace(0, 1, n)
    return np.stack([0.25 * s, -0.12 * np.sin(np.pi * s) - 0.05 * s, 0.45 - 0.08 * np.sin(np.pi * s)], 1)


def test_fuse_track_takes_position_from_anchors_and_motion_from_the_rest():
    n = 60
    truth = _curve(n)
    anchors = np.full((n, 3), np.nan)
    anchors[[0, n - 1]] = truth[[0, n - 1]]
    motion = truth + [0.0, 0.0, 0.06]  # one-view depth off by 6 cm, the same over the run
    motion[[0, n - 1]] = np.nan
    motion[30] += [0.0, 0.0, 0.15]  # one solve gone wrong
    motion[41:44] = np.nan  # and a short gap
    out = G.fuse_track(anchors, motion)
    assert np.abs(out - truth).max() < 0.012
    # a straight line between the anchors would be far off mid-carry
    line = truth[0] + np.linspace(0, 1, n)[:, None] * (truth[-1] - truth[0])
    assert np.abs(line - truth).max() > 0.1
    # without motion the track is that line
    np.testing.assert_allclose(G.fuse_track(anchors, np.full((n, 3), np.nan)), line, atol=1e-4)


def test_hold_runs_join_short_gaps_and_drop_short_grasps():
    c = np.zeros((40, 5), np.uint8)
    c[5:15, :2] = 1
    c[17:25, :3] = 1  # 2 frames apart: one grasp
    c[30:33, :2] = 1  # too short
    c[35:40, 0] = 1  # one finger is no grasp
    assert G.hold_runs(c) == [(5, 25)]


def _episode(T=80, s=20, e=60):
    """A rigid hand carried along a curve in [s, e); the tracker loses it in [s+3, e+3) but for three
    frames whose fingertips the object hides."""
    shape = np.array([[0.0, 0.04, 0.0], [0.03, -0.05, 0.01], [0.01, -0.09, 0.0], [0.0, -0.095, 0.0],
                      [-0.01, -0.09, 0.0], [-0.02, -0.08, 0.0]])
    palm = np.zeros((T, 3))
    palm[:s] = np.linspace([-0.1, 0.0, 0.45], [0.0, 0.0, 0.45], s)
    palm[s:e] = _curve(e - s) + [0.0, 0.0, 0.0]
    palm[e:] = palm[e - 1] + np.linspace(0, 1, T - e)[:, None] * [0.05, 0.05, 0.0]
    truth = palm[:, None] + shape
    contacts = np.zeros((T, 5), np.uint8)
    contacts[s:e, :3] = 1
    valid = np.ones(T, bool)
    valid[s + 3:e + 3] = False
    kp = truth.copy()
    valid[s + 10:s + 13] = True
    kp[~valid] = np.nan
    kp[s + 10:s + 13, 1:] += 0.05  # the object hides the fingertips while the hand counts as seen
    seen = palm + np.where(valid[:, None], 0.0, [0.0, 0.01, 0.07])  # one-view solves: deep
    seen[40:44] = np.nan  # the left view lost it too
    return truth, kp, valid, contacts, seen


def test_carry_hold_moves_the_onset_hand_along_the_palm_track():
    truth, kp, valid, contacts, palm = _episode()
    out, carried = G.carry_hold(kp, valid, contacts, palm, valid)
    # after the reference (the last valid frame up to 3 after the onset: 22) to the release
    assert carried.tolist() == [False] * 23 + [True] * 37 + [False] * 20
    assert np.abs(out[carried] - truth[carried]).max() < 0.015  # the hidden fingertips too
    np.testing.assert_array_equal(out[:23], kp[:23].astype(np.float32))  # before: untouched
    assert np.isnan(out[60:63]).all()  # after the release: left to the tokenizer's fill
    # without a palm track the wrist's straight line carries the hand: the shape is kept, the curve not
    out2, carried2 = G.carry_hold(kp, valid, contacts)
    assert carried2.sum() == carried.sum()
    rel = out2[carried2] - out2[carried2][:, :1]
    np.testing.assert_allclose(rel, np.broadcast_to(kp[22] - kp[22, :1], rel.shape), atol=1e-6)
    e1, e2 = (np.linalg.norm(o[carried] - truth[carried], axis=-1).mean() for o in (out, out2))
    assert e2 > 2 * e1


def test_carry_hold_turns_the_hand_with_the_palm_about_the_line_of_sight():
    T, s, e = 60, 10, 50
    shape = np.array([[0.0, 0.05, 0.0], [0.03, -0.05, 0.01], [0.01, -0.09, 0.0], [0.0, -0.095, 0.0],
                      [-0.01, -0.09, 0.0], [-0.02, -0.08, 0.0]])
    ang = np.clip((np.arange(T) - s) / (e - s), 0, 1) * np.deg2rad(80)  # the hand turns 80 degrees carrying
    z = np.array([0.0, 0.0, 1.0])
    palm = np.stack([np.linspace(0, 0.2, T), np.zeros(T), np.full(T, 0.45)], 1)
    truth = np.stack([palm[t] + G._rotate(shape, z, ang[t]) for t in range(T)])
    d = truth[:, :1] - palm[:, None]
    pdir = -d[:, 0] / np.linalg.norm(d[:, 0], axis=1, keepdims=True)  # wrist -> palm centre
    valid = np.ones(T, bool)
    valid[s + 2:e + 2] = False
    kp = np.where(valid[:, None, None], truth, np.nan)
    contacts = np.zeros((T, 5), np.uint8)
    contacts[s:e, :2] = 1
    seen = palm + np.where(valid[:, None], 0.0, [0.0, 0.0, 0.04])
    axis = np.tile(z, (T, 1))
    still, _ = G.carry_hold(kp, valid, contacts, seen, valid)
    turned, carried = G.carry_hold(kp, valid, contacts, seen, valid, pdir, axis, turn_window=0)
    err = lambda a: np.linalg.norm(a[carried] - truth[carried], axis=-1).max()
    assert err(turned) < 0.005 < 0.05 < err(still)


def test_tokenize_carries_and_supervises_grasp_frames():
    truth, kp, valid, contacts, palm = _episode()
    ep = EpisodeData("e", kp.astype(np.float32), "pick it up", hand_valid=valid, contacts=contacts, palm=palm)
    plain, _ = tokenize([ep], embed=hashed_embed, val_fraction=0.0)
    arrays, attrs = tokenize([ep], embed=hashed_embed, val_fraction=0.0, carry=True)
    assert not plain["hand_carried"].any() and plain["hand_valid"].sum() == valid.sum()
    assert attrs["n_carried_frames"] == 37 and arrays["hand_carried"][23:60].all()
    assert arrays["hand_valid"][23:60].all() and not arrays["hand_valid"][60:63].any()
    hold = slice(23, 60)
    err = lambda a: np.linalg.norm(a["keypoints"][hold] - truth[hold], axis=-1).mean()
    assert err(arrays) < 0.01 < 0.03 < err(plain)
    kept, _ = tokenize([ep], embed=hashed_embed, val_fraction=0.0, carry=True, carry_supervise=False)
    assert kept["hand_valid"].sum() == valid.sum() and kept["hand_carried"].sum() == 37


def test_hand_track_palm_is_the_fit_where_valid_and_a_one_view_solve_elsewhere():
    from stages.hand_track import HandTrack

    T = 4
    J = np.full((T, 21, 3), np.nan)
    uv = np.full((T, 21, 2), np.nan)
    c = np.array([[0.0, 0.0, 0.4], [0.02, 0.0, 0.41], [0.04, 0.01, 0.42], [0.05, 0.02, 0.43]])
    for t in range(T):
        P = PALM @ _rot(0.3, 0.2 * t, 0.0).T + c[t]
        J[t, list(G.PALM_JOINTS)] = P
        uv[t, list(G.PALM_JOINTS)] = _pixels(P)
    valid = np.array([True, True, False, False])
    J[~valid] = np.nan
    uv[3] = np.nan
    fit = SimpleNamespace(valid=valid, interpolated=np.zeros(T, bool), joints=J)
    Tw = np.broadcast_to(np.eye(4), (T, 4, 4)).copy()
    Tw[:, 0, 3] = 1.0  # world = camera shifted by 1 m in x
    out, d = HandTrack._palm(fit, SimpleNamespace(uv_left=uv), K, Tw)
    np.testing.assert_allclose(out[:3], c[:3] + [1.0, 0.0, 0.0], atol=1e-3)
    assert np.isnan(out[3]).all() and np.isnan(d[3]).all()
    np.testing.assert_allclose(np.linalg.norm(d[:3], axis=1), 1.0, atol=1e-6)


def test_palm_direction_tells_the_hand_turn_in_the_image():
    uv = np.full((3, 21, 2), np.nan)
    centres = np.array([[0.0, 0.0, 0.45], [0.05, 0.02, 0.5], [0.0, 0.0, 0.45]])
    angles = (0.0, 1.0, 2.5)
    for t, (c, a) in enumerate(zip(centres, angles)):
        R = _rot(0.4, 0.0, a)
        uv[t, list(G.PALM_JOINTS)] = _pixels(PALM @ R.T + c)
    uv[2] = np.nan
    d = G.palm_direction(uv, centres, K)
    for t in (0, 1):  # in the image: from the wrist's pixel towards the centre's
        want = _pixels(centres[t:t + 1])[0] - uv[t, 0]
        got = _pixels((centres[t] + 0.01 * d[t])[None])[0] - _pixels(centres[t:t + 1])[0]
        assert got @ want / np.linalg.norm(got) / np.linalg.norm(want) > np.cos(np.deg2rad(3))
        assert abs(d[t] @ centres[t] / np.linalg.norm(centres[t])) < 0.2  # across the line of sight
    assert np.isnan(d[2]).all()
