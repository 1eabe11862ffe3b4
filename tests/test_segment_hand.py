"""The prompted segmenter with the tracked hand: a skin-coloured object (a brown box) that a hand of
nearly its colour grips. The hand mask comes from 21 joints (dppipe.vision.segment.hand_mask), as the
segment stage draws it from the hand_track step's joints_cam."""

import numpy as np
import pytest

from dppipe.vision.segment import PromptSpec, TrackerConfig, hand_mask, mask_iou, segment_prompted, skin_mask

CUT = TrackerConfig(hand_cut=True)

W, H = 160, 120
K = np.array([[150.0, 0, 80], [0, 150.0, 60], [0, 0, 1]])
Z = 0.5


def _joints(offset=(0.0, 0.0)) -> np.ndarray:
    """A right hand seen from above, fingers pointing up-left, as 21 joints in the camera frame (metres)."""
    px = {0: (120, 108), 1: (113, 101), 2: (105, 96), 3: (98, 93), 4: (92, 91)}
    d = np.array([-0.45, -0.9]) / np.linalg.norm([-0.45, -0.9])
    for f, base in enumerate(((90, 82), (101, 78), (112, 79), (122, 84))):
        for s in range(4):
            px[5 + 4 * f + s] = tuple(np.array(base) + d * 7 * s)
    uv = np.array([px[i] for i in range(21)], float) + np.asarray(offset)
    return np.stack([(uv[:, 0] - K[0, 2]) * Z / K[0, 0], (uv[:, 1] - K[1, 2]) * Z / K[1, 1], np.full(21, Z)], 1)


BOX_COLOUR, HAND_COLOUR = (165, 110, 75), (200, 140, 110)


def gripped_box(T=12, seed=0):
    """A brown box moving right 1 px a frame on a grey textured table; a hand of nearly its colour comes
    in from the lower right and grips it (covering its lower right part) from frame 4 on. Returns the
    frames, the visible ground truth and the hand's joints per frame (None before it is in view)."""
    rng = np.random.default_rng(seed)
    bg = rng.integers(100, 150, (H // 6 + 1, W // 6 + 1, 1)).repeat(3, 2).astype(np.uint8)
    bg = bg.repeat(6, 0).repeat(6, 1)[:H, :W]
    frames, gts, joints = [], [], []
    for t in range(T):
        img = bg.copy()
        box = np.zeros((H, W), bool)
        box[40:80, 48 + t : 98 + t] = True
        img[box] = BOX_COLOUR
        img[40:80, 72 + t : 74 + t] = (120, 80, 50)  # a seam: some texture to follow
        j = _joints((t + max(0, 6 - t) * 6, max(0, 6 - t) * 5)) if t >= 2 else None
        gt = box
        if j is not None:
            hm = hand_mask(j, K, (W, H))
            img[hm] = HAND_COLOUR
            gt = box & ~hm
        frames.append(img)
        gts.append(gt)
        joints.append(j)
    return frames, np.stack(gts), joints


PROMPT = PromptSpec("box", box=(44, 36, 102, 84))


def test_hand_mask_covers_the_joints_with_finger_wide_capsules():
    j = _joints()
    m = hand_mask(j, K, (W, H))
    uv = (K @ (j / j[:, 2:]).T).T[:, :2]
    assert all(m[int(round(v)), int(round(u))] for u, v in uv)
    palm_px = np.linalg.norm(uv[9] - uv[0])
    # a finger (middle: joints 9..12) is about 2 x 0.1 x palm length wide: count pixels across it
    u, v = (uv[10] + uv[11]) / 2
    n = np.array([0.9, -0.45]) / np.linalg.norm([0.9, -0.45])  # across the finger
    across = [m[int(round(v + n[1] * s)), int(round(u + n[0] * s))] for s in np.arange(-5.5, 6.0, 0.5)]
    width = 0.5 * sum(across)
    assert 0.15 * palm_px <= width <= 0.3 * palm_px < 11
    assert not m[5:30, 5:40].any()  # nowhere near the hand: nothing
    grown = hand_mask(j, K, (W, H), margin_px=3)
    assert grown.sum() > m.sum() and (grown | m).sum() == grown.sum()
    bad = j.copy()
    bad[4] = np.nan
    assert hand_mask(bad, K, (W, H)) is None  # an invalid hand draws nothing
    assert hand_mask(j * np.array([1, 1, -1]), K, (W, H)) is None  # behind the camera


def test_the_object_is_skin_coloured_so_skin_colour_cannot_separate_it():
    frames, gt, _ = gripped_box()
    assert skin_mask(frames[0])[gt[0]].mean() > 0.9


def test_the_hand_is_cut_out_of_the_object_it_grips():
    frames, gt, joints = gripped_box()
    hands = lambda t: hand_mask(joints[t], K, (W, H)) if joints[t] is not None else None  # noqa: E731
    with_hand = segment_prompted(enumerate(frames), len(frames), (W, H), [PROMPT], hands=hands, config=CUT)
    without = segment_prompted(enumerate(frames), len(frames), (W, H), [PROMPT])
    assert with_hand.valid.all()
    iou_with = [mask_iou(with_hand.masks[t, 0], gt[t]) for t in range(len(frames))]
    iou_without = [mask_iou(without.masks[t, 0], gt[t]) if without.valid[t, 0] else 0.0 for t in range(len(frames))]
    assert min(iou_with) > 0.85, iou_with
    for t in range(4, len(frames)):  # the hand's pixels never count as the box
        assert not (with_hand.masks[t, 0].astype(bool) & hands(t)).any()
    # without the hand the gripped frames are worse (the hand, of the box's colours, joins the box or
    # the box's colours are learnt as background)
    assert min(iou_with[6:]) > 0.97 > 0.92 > min(iou_without[6:]), (iou_with, iou_without)
    assert np.mean(iou_with[6:]) > np.mean(iou_without[6:]) + 0.03


def test_no_hand_in_a_frame_changes_nothing_there():
    frames, _, _ = gripped_box(T=6)
    a = segment_prompted(enumerate(frames[:2]), 2, (W, H), [PROMPT], hands=lambda t: None)
    b = segment_prompted(enumerate(frames[:2]), 2, (W, H), [PROMPT])
    assert np.array_equal(a.masks, b.masks) and np.array_equal(a.valid, b.valid)


def test_a_hand_mask_of_the_wrong_size_is_an_error():
    from dppipe.errors import StageError

    frames, _, _ = gripped_box(T=2)
    with pytest.raises(StageError, match="hand mask is 10x10, expected 160x120"):
        segment_prompted(enumerate(frames), 2, (W, H), [PROMPT], hands=lambda t: np.zeros((10, 10), bool))


# --- the stage: the optional `hand` slot ------------------------------------------------------------


def _register_fake_hand():
    """A stage shaped like hand_track's output (joints_cam, valid): a hand over the right half of the
    test episode's disc in every frame but the first."""
    from dppipe.stage import ArraySpec, Outputs, Slot, Stage, get_stage, register

    try:
        return get_stage("t_seg_hand")
    except Exception:
        pass
    from dppipe.manifest import Frozen

    class P(Frozen):
        pass

    @register
    class FakeHand(Stage):
        name = "t_seg_hand"
        version = "1"
        Params = P
        slots = {"source": Slot(default="ingest")}

        def outputs(self, p):
            return {"joints_cam": ArraySpec("float32", ("T", 21, 3), doc="NaN where invalid"),
                    "valid": ArraySpec("bool", ("T",))}

        def run(self, ctx):
            from dppipe.io.video import open_source

            src = open_source(ctx.inputs["source"])
            T, (w, h) = src.n_frames, src.size
            Km = src.sidecar.intrinsics.matrix()
            j = np.full((T, 21, 3), np.nan, np.float32)
            valid = np.zeros(T, bool)
            r = max(3, min(w, h) // 8)
            for t in range(1, T):
                cx = w * (0.25 + 0.5 * t / max(1, T - 1))
                # all 21 joints on a vertical line through the disc's right half
                uv = np.stack([np.full(21, cx + r * 0.5), np.linspace(h * 0.5 + 2 * r, h * 0.5 - 2 * r, 21)], 1)
                z = 0.5
                j[t] = np.stack([(uv[:, 0] - Km[0, 2]) * z / Km[0, 0], (uv[:, 1] - Km[1, 2]) * z / Km[1, 1],
                                 np.full(21, z)], 1)
                valid[t] = True
            return Outputs(arrays={"joints_cam": j, "valid": valid})

    return FakeHand


@pytest.fixture
def store(tmp_path):
    from dppipe.store import Store

    return Store(tmp_path / "store")


def test_stage_runs_with_and_without_the_hand_slot(store, tmp_path):
    from dppipe.run import run_stage
    from dppipe.testing import ingest_folder, make_episode

    _register_fake_hand()
    make_episode(tmp_path / "eps", n_frames=6, size=(96, 64))
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    plain = store.open("segment", run_stage(store, "segment", {}, inputs={"source": src}, episode="ep0"))
    hk = run_stage(store, "t_seg_hand", {}, inputs={"source": src}, episode="ep0")
    default = run_stage(store, "segment", {}, inputs={"source": src, "hand": hk}, episode="ep0")
    assert store.open("segment", default).array("valid").all()
    key = run_stage(store, "segment", {"hand_cut": True}, inputs={"source": src, "hand": hk}, episode="ep0")
    art = store.open("segment", key)
    assert art.spec.inputs["hand"] == hk and "hand" not in plain.spec.inputs
    hand = store.open("t_seg_hand", hk)
    Km = np.array([[0.8 * 96, 0, 48], [0, 0.8 * 96, 32], [0, 0, 1.0]])
    m, m0 = art.array("masks"), plain.array("masks")
    assert art.array("valid").all() and plain.array("valid").all()
    assert np.array_equal(m[0], m0[0])  # no valid hand in frame 0: the same mask
    for t in range(1, 6):
        hm = hand_mask(hand.array("joints_cam")[t], Km, (96, 64))
        assert (m0[t, 0].astype(bool) & hm).sum() > 20  # the disc is where the hand is said to be
        assert not (m[t, 0].astype(bool) & hm).any()  # with the hand, those pixels are not the object's
    assert art.manifest.metrics["hand_frames"] == 5
    off = run_stage(store, "segment", {"use_hand": False, "hand_cut": True}, inputs={"source": src, "hand": hk}, episode="ep0")
    assert np.array_equal(store.open("segment", off).array("masks"), m0)


def test_the_planner_binds_the_hand_when_hand_track_comes_first(tmp_path):
    import yaml

    from dppipe.manifest import load_pipeline
    from dppipe.run import plan
    from dppipe.store import Store
    from dppipe.testing import make_episode

    make_episode(tmp_path / "eps", n_frames=4, size=(32, 24))
    store = Store(tmp_path / "store")
    ing, seg, hand = ({"id": s, "stage": s} for s in ("ingest", "segment", "hand_track"))
    for steps, bound in (([ing, hand, seg], True), ([ing, seg, hand], False)):
        (tmp_path / "p.yaml").write_text(yaml.safe_dump({"name": "p", "steps": steps}))
        pipe, _ = load_pipeline(tmp_path / "p.yaml")
        items = [it for it in plan(pipe, store, tmp_path / "eps").items if it.step.step_id == "segment"]
        assert len(items) == 1
        assert ("hand" in items[0].spec.inputs) is bound
        assert (("hand_track", "ep0") in items[0].deps) is bound


def test_the_flow_ignores_corners_on_the_hand():
    """A still box with a few marks; a checkered 'hand' over part of it moves 5 px right. Its many corners
    would carry the box's warp along unless the hand's pixels are left out of the flow."""
    import cv2

    from dppipe.vision.segment import _Track

    rng = np.random.default_rng(1)
    bg = rng.integers(100, 150, (H // 6 + 1, W // 6 + 1, 1)).repeat(3, 2).astype(np.uint8).repeat(6, 0).repeat(6, 1)[:H, :W]
    check = (np.kron(np.indices((4, 6)).sum(0) % 2, np.ones((4, 4))) * 200 + 30).astype(np.uint8)[..., None].repeat(3, 2)

    def frame(dx):
        img = bg.copy()
        img[40:80, 40:110] = BOX_COLOUR
        img[50:52, 50:60] = img[66:68, 90:100] = (90, 60, 40)
        img[52:68, 60 + dx : 84 + dx] = check
        hm = np.zeros((H, W), bool)
        hm[52:68, 60 + dx : 84 + dx] = True
        return img, hm

    (f0, h0), (f1, h1) = frame(0), frame(5)
    shifts = {}
    for use in (True, False):
        tr = _Track(TrackerConfig(hand_flow=use))
        g0, g1 = (cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in (f0, f1))
        assert tr.init(f0, g0, PromptSpec("box", box=(36, 36, 114, 84))) is not None
        tr.mask = np.zeros((H, W), bool)
        tr.mask[40:80, 40:110] = True
        tr._prev_hand = h0
        assert tr._warp(g1) is not None
        shifts[use] = float(tr._M[0, 2])
    assert abs(shifts[True]) < 1.0 < shifts[False], shifts
