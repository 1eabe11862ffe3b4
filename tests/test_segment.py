"""Prompted segmentation: tracking, lost objects, corrupt frames, explicit gap filling, and the stage."""

import numpy as np
import pytest

from dppipe.errors import DppipeError
from dppipe.vision.segment import PromptSpec, mask_iou, segment_prompted

W, H = 160, 120


def scene(T=16, hide=(), occlude=(), seed=0, r=14):
    """A textured background and a red, cross-marked disc moving right and down; `hide`: frames without
    it; `occlude`: frames where a skin-coloured bar covers its left part. Returns frames, true masks."""
    import cv2

    rng = np.random.default_rng(seed)
    bg = rng.integers(60, 200, size=(H // 8 + 1, W // 8 + 1, 3)).astype(np.uint8)
    bg = cv2.resize(bg, (W, H), interpolation=cv2.INTER_NEAREST)
    bg = np.clip(bg.astype(int) + rng.integers(-15, 15, size=(H, W, 3)), 0, 255).astype(np.uint8)
    frames, gts = [], []
    for t in range(T):
        img = bg.copy()
        cx, cy = int(40 + 3 * t), int(50 + 1.5 * t)
        gt = np.zeros((H, W), np.uint8)
        if t not in hide:
            cv2.circle(gt, (cx, cy), r, 1, -1)
            img[gt.astype(bool)] = (200, 40, 40)
            cv2.line(img, (cx - r + 3, cy), (cx + r - 3, cy), (250, 220, 60), 2)
            cv2.line(img, (cx, cy - r + 3), (cx, cy + r - 3), (250, 220, 60), 2)
            gt = gt.astype(bool) & ~np.zeros_like(gt, bool)
        if t in occlude:
            bar = np.zeros((H, W), bool)
            bar[:, cx - r - 4 : cx - 2] = True
            img[bar] = (225, 180, 150)
            gt = gt & ~bar
        frames.append(img)
        gts.append(gt.astype(bool))
    return frames, np.stack(gts)


BOX = PromptSpec("ball", box=(40 - 17, 50 - 17, 40 + 17, 50 + 17))


def test_tracks_a_moving_disc():
    frames, gt = scene()
    res = segment_prompted(enumerate(frames), len(frames), (W, H), [BOX])
    assert res.masks.shape == (16, 1, H, W) and res.masks.dtype == np.uint8
    assert res.valid.all()
    ious = [mask_iou(res.masks[t, 0], gt[t]) for t in range(16)]
    assert min(ious) > 0.85, ious


def test_click_prompt_works_too():
    frames, gt = scene(T=6)
    res = segment_prompted(enumerate(frames), 6, (W, H), [PromptSpec("ball", points=[(40, 50)])])
    assert res.valid.all()
    assert min(mask_iou(res.masks[t, 0], gt[t]) for t in range(6)) > 0.8


def test_lost_object_is_invalid_not_guessed_and_is_found_again():
    frames, gt = scene(hide=range(6, 9))
    res = segment_prompted(enumerate(frames), 16, (W, H), [BOX])
    assert not res.valid[6:9, 0].any()
    assert res.masks[6:9].sum() == 0  # nothing drawn where the object is not seen
    assert res.valid[9:, 0].all()  # picked up again
    assert min(mask_iou(res.masks[t, 0], gt[t]) for t in range(9, 16)) > 0.85
    assert not res.interpolated.any()


def test_occluder_is_cut_out_of_the_mask():
    frames, gt = scene(T=10, occlude=range(4, 7))
    res = segment_prompted(enumerate(frames), 10, (W, H), [BOX])
    assert res.valid.all()
    for t in range(4, 7):
        assert mask_iou(res.masks[t, 0], gt[t]) > 0.75


def test_corrupt_frames_are_invalid_and_tracking_resumes():
    frames, gt = scene()
    # frame 4 is listed as bad; frame 5 never arrives from the decoder; frame 6 arrives as None
    stream = [(t, (None if t == 6 else f)) for t, f in enumerate(frames) if t != 5]
    res = segment_prompted(stream, 16, (W, H), [BOX], bad_frames=[4])
    assert not res.valid[4:7, 0].any() and res.masks[4:7].sum() == 0
    assert res.valid[7:, 0].all()
    assert min(mask_iou(res.masks[t, 0], gt[t]) for t in range(7, 16)) > 0.85


def test_fill_gaps_is_explicit_and_flagged():
    frames, _ = scene(hide=range(6, 9))
    res = segment_prompted(enumerate(frames), 16, (W, H), [BOX], fill_gaps=3)
    assert res.valid.all()
    assert res.interpolated[6:9, 0].all() and res.interpolated.sum() == 3
    short = segment_prompted(enumerate(frames), 16, (W, H), [BOX], fill_gaps=2)  # gap too long: left invalid
    assert not short.valid[6:9, 0].any() and not short.interpolated.any()


def test_object_never_found_stays_invalid():
    frames, _ = scene(T=5)
    outside = PromptSpec("ghost", box=(W + 10, H + 10, W + 40, H + 40))
    res = segment_prompted(enumerate(frames), 5, (W, H), [BOX, outside])
    assert res.found() == [True, False]
    assert not res.valid[:, 1].any() and res.masks[:, 1].sum() == 0


def test_prompt_on_a_later_frame_starts_there():
    frames, _ = scene(T=8)
    late = PromptSpec("ball", box=(40 + 9 - 17, 50 + 4.5 - 17, 40 + 9 + 17, 50 + 4.5 + 17), frame=3)
    res = segment_prompted(enumerate(frames), 8, (W, H), [late])
    assert not res.valid[:3, 0].any() and res.valid[3:, 0].all()


# --- the stage ----------------------------------------------------------------------------------------


@pytest.fixture
def store(tmp_path):
    from dppipe.store import Store

    return Store(tmp_path / "store")


def _ingest(store, tmp_path, **kw):
    from dppipe.testing import ingest_folder, make_episode

    make_episode(tmp_path / "eps", **kw)
    return ingest_folder(store, tmp_path / "eps")["ep0"]


def test_stage_writes_compressed_masks_target_first(store, tmp_path):
    from dppipe.run import run_stage

    src = _ingest(store, tmp_path, n_frames=6, size=(96, 64))
    key = run_stage(store, "segment", {}, inputs={"source": src}, episode="ep0")
    art = store.open("segment", key)
    assert art.attrs["names"] == ["ball"]  # the sidecar lists ball, bowl; only the ball has a prompt
    assert art.attrs["skipped"] == ["bowl"]
    masks, valid = art.array("masks"), art.array("valid")
    assert masks.shape == (6, 1, 64, 96) and masks.dtype == np.uint8 and valid.all()
    assert art.array("interpolated").sum() == 0
    # same inputs, same key: a hit
    assert run_stage(store, "segment", {}, inputs={"source": src}, episode="ep0") == key


def test_stage_fails_clearly_without_a_target_prompt(store, tmp_path):
    from dppipe.run import run_stage

    src = _ingest(store, tmp_path, n_frames=4, size=(64, 48))
    params = {"prompts": {"ep0": [{"name": "bowl", "box": [1, 1, 10, 10]}]}}
    with pytest.raises(DppipeError, match=r"prompt for the target 'ball' \(prompts exist for \['bowl'\]\)"):
        run_stage(store, "segment", params, inputs={"source": src}, episode="ep0")


def test_stage_fails_when_the_target_is_never_found(store, tmp_path):
    from dppipe.run import run_stage

    src = _ingest(store, tmp_path, n_frames=4, size=(64, 48))
    params = {"prompts": {"ep0": [{"name": "ball", "box": [200, 200, 220, 220]}]}}
    with pytest.raises(DppipeError, match="target object 'ball' was found in none of 4 frames"):
        run_stage(store, "segment", params, inputs={"source": src}, episode="ep0")
    ok = run_stage(store, "segment", {**params, "require_target": False}, inputs={"source": src}, episode="ep0")
    assert not store.open("segment", ok).array("valid").any()


def test_params_are_checked_before_running():
    from dppipe.errors import ConfigError
    from dppipe.stage import get_stage

    stage = get_stage("segment")
    with pytest.raises(ConfigError, match="backend 'sam3' needs 'weights'"):
        stage.parse_params({"backend": "sam3"})
    with pytest.raises(ConfigError, match="unknown key 'prompt'"):
        stage.parse_params({"prompt": []})


def test_same_input_same_masks_within_one_process():
    import cv2

    frames, _ = scene(T=8)
    a = segment_prompted(enumerate(frames), 8, (W, H), [BOX])
    cv2.randu(np.zeros((4, 4), np.uint8), 0, 255)  # advance OpenCV's global RNG, which GrabCut draws from
    b = segment_prompted(enumerate(frames), 8, (W, H), [BOX])
    assert np.array_equal(a.masks, b.masks) and np.array_equal(a.valid, b.valid)


def test_a_lost_textured_object_is_found_again_by_its_appearance():
    import cv2

    from dppipe.vision.segment import TrackerConfig, _Track

    rng = np.random.default_rng(3)
    bg = rng.integers(0, 255, (H, W, 3)).astype(np.uint8)
    patch = np.kron((np.indices((4, 4)).sum(0) % 2) * 180 + 40, np.ones((6, 6)))[..., None].repeat(3, 2).astype(np.uint8)

    def frame(x, y):
        img = bg.copy()
        img[y : y + 24, x : x + 24] = patch
        return img

    f0, f1 = frame(40, 40), frame(52, 47)
    tr = _Track(TrackerConfig())
    assert tr.init(f0, cv2.cvtColor(f0, cv2.COLOR_RGB2GRAY), PromptSpec("board", box=(38, 38, 66, 66))) is not None
    guess = tr._template_match(cv2.cvtColor(f1, cv2.COLOR_RGB2GRAY), (0, 0, W, H))
    truth = np.zeros((H, W), bool)
    truth[47:71, 52:76] = True
    assert guess is not None and mask_iou(guess, truth) > 0.8
    assert tr._template_match(cv2.cvtColor(bg, cv2.COLOR_RGB2GRAY), (0, 0, W, H)) is None  # not there: nothing


def _two_face_scene(occlude_from=None):
    """A static object with a red and a blue face on a grey textured table; from `occlude_from` on, a bar
    of another blue (a similar colour, other grey levels) covers the blue face. Returns frames, object box."""
    rng = np.random.default_rng(5)
    bg = rng.integers(90, 140, (H, W, 1)).repeat(3, 2).astype(np.uint8)
    frames = []
    for t in range(8):
        img = bg.copy()
        img[40:58, 60:90] = (200, 40, 40)
        img[58:76, 60:90] = (40, 40, 200)
        if occlude_from is not None and t >= occlude_from:
            img[58:76, 56:94] = (70, 70, 235)
        frames.append(img)
    return frames


def _track_with_a_cut_that_drops_the_lower_half(frames, monkeypatch):
    import cv2

    from dppipe.vision import segment as S

    tr = S._Track(S.TrackerConfig())
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    assert tr.init(frames[0], gray[0], PromptSpec("box", box=(56, 36, 94, 80))) is not None
    real = S._grabcut

    def drops_lower_half(rgb, gc, iters, max_px=0):  # GrabCut's mistake: a whole face lost at once
        fg = real(rgb, gc, iters, max_px)
        rows = np.nonzero(fg.any(axis=1))[0]
        if len(rows):
            fg[(rows[0] + rows[-1]) // 2 + 1 :] = False
        return fg

    monkeypatch.setattr(S, "_grabcut", drops_lower_half)
    return [tr.step(f, g) for f, g in zip(frames[1:], gray[1:])]


def test_a_face_the_cut_drops_at_once_stays_when_nothing_covered_it(monkeypatch):
    truth = np.zeros((H, W), bool)
    truth[40:76, 60:90] = True
    outs = _track_with_a_cut_that_drops_the_lower_half(_two_face_scene(), monkeypatch)
    assert all(o is not None for o in outs)
    assert min(mask_iou(o[0], truth) for o in outs) > 0.85


def test_a_face_that_something_came_over_is_let_go(monkeypatch):
    top = np.zeros((H, W), bool)
    top[40:58, 60:90] = True
    outs = _track_with_a_cut_that_drops_the_lower_half(_two_face_scene(occlude_from=3), monkeypatch)
    assert outs[2] is not None  # frame 3: the bar arrives; the cut drops the covered face and it stays dropped
    assert mask_iou(outs[2][0], top) > 0.8


def test_a_static_object_keeps_its_mask_without_a_new_cut_and_is_refined_again_when_touched(monkeypatch):
    from dppipe.vision import segment as S

    frames = _two_face_scene(occlude_from=5)  # static until a bar comes over it at frame 5
    calls = []
    real = S._grabcut
    monkeypatch.setattr(S, "_grabcut", lambda *a, **k: calls.append(1) or real(*a, **k))
    res = segment_prompted(enumerate(frames), len(frames), (W, H), [PromptSpec("box", box=(56, 36, 94, 80))])
    assert res.valid.all()
    assert len(calls) == 1 + 1  # the prompt's cut, then none while static, one when the bar arrives
    assert all(np.array_equal(res.masks[t], res.masks[0]) for t in range(5))
    assert not np.array_equal(res.masks[5], res.masks[0])  # the bar changed the picture: cut again


def test_the_background_model_keeps_the_prompt_frames_surroundings():
    from dppipe.vision.segment import ColourModel

    obj, table, skin = 40, 900, 1500  # colour bins: the object's, the table's (a few of the object's too), the hand's
    idx = np.array([obj] * 90 + [table] * 10 + [table] * 3000)
    fg = np.arange(len(idx)) < 100
    for keep, table_is_background in ((0.3, True), (0.0, False)):
        model = ColourModel(idx, fg, ~fg, keep=keep)
        assert model.posterior(np.array([table]))[0] < 0.5
        for _ in range(30):  # the hand fills the object's surroundings for a second
            model.update_background(np.full(3000, skin), 0.3)
        assert (model.posterior(np.array([table]))[0] < 0.5) == table_is_background
        assert model.posterior(np.array([skin]))[0] < 0.5 and model.posterior(np.array([obj]))[0] > 0.5


def _carried_away_scene():
    """A four-coloured disc seen for 4 frames, hidden for 3 (carried off), then seen again far to the right,
    turned by 45 degrees; from frame 4 on a red patch (one of its four colours) lies nearer its last place."""
    import cv2

    Wc, Hc = 200, 120
    rng = np.random.default_rng(2)
    bg = rng.integers(100, 150, (Hc, Wc, 1)).repeat(3, 2).astype(np.uint8)
    colours = ((210, 40, 40), (40, 190, 40), (40, 60, 210), (230, 210, 40))
    frames, gts = [], []
    for t in range(14):
        img = bg.copy()
        gt = np.zeros((Hc, Wc), bool)
        if t >= 4:
            cv2.circle(img, (92, 62), 9, colours[0], -1)
        if t < 4 or t >= 7:
            cx, cy, turn = (40, 60, 0) if t < 4 else (165, 58, 45)
            for q, c in enumerate(colours):
                cv2.ellipse(img, (cx, cy), (13, 13), turn + 90 * q, 0, 90, c, -1)
            cv2.circle(gt.view(np.uint8), (cx, cy), 13, 1, -1)
        frames.append(img)
        gts.append(gt)
    return frames, np.stack(gts), (Wc, Hc)


def test_a_lost_object_carried_away_is_found_by_its_colours_not_at_the_nearest_lookalike():
    frames, gt, size = _carried_away_scene()
    res = segment_prompted(enumerate(frames), len(frames), size, [PromptSpec("toy", box=(24, 44, 56, 76))])
    assert res.valid[:4, 0].all() and not res.valid[4:7, 0].any()
    found = [t for t in range(7, 14) if res.valid[t, 0]]
    assert found and found[0] <= 10, res.valid[:, 0]
    assert all(mask_iou(res.masks[t, 0], gt[t]) > 0.8 for t in found)


def test_the_colour_gate_drops_background_grabcut_kept_but_spares_the_objects_edge_pixels():
    from dppipe.vision.segment import gate_by_colour

    obj = np.zeros((40, 60), bool)
    obj[10:30, 10:30] = True
    inner = np.zeros_like(obj)
    inner[11:29, 11:29] = True
    table = np.zeros_like(obj)
    table[12:28, 30:50] = True  # background GrabCut kept, attached to the object's right side
    post = np.where(inner, 0.9, 0.05).astype(np.float32)
    post[obj & ~inner] = 0.15  # the object's outer pixels mix its colour with the table's
    out = gate_by_colour(obj | table, post, 0.2, 1)
    assert not (out & table).any()
    assert out[obj & ~inner].mean() > 0.9 and not (out & ~obj).any()  # the edge stays (but for corners)
    bare = gate_by_colour(obj | table, post, 0.2, 0)
    assert np.array_equal(bare, inner)
    post[obj] = 0.9  # a crisp edge: only the table's pixels next to the object stay
    assert np.array_equal(gate_by_colour(obj | table, post, 0.2, 1) & table, table & (np.arange(60) == 30)[None, :])


def test_box_prompt_on_an_object_coloured_like_the_table_still_starts():
    """A brown teddy on a brown table, cut from a synthesized demonstration (320x180, its first frame and
    ground-truth mask): GrabCut from the box alone lets the background model take every pixel, so the
    tracker used to find the target in no frame and the episode failed. Holding the box's centre as sure
    foreground gives it a mask."""
    from pathlib import Path

    import cv2

    assets = Path(__file__).parent / "assets"
    rgb = cv2.cvtColor(cv2.imread(str(assets / "teddy_on_brown_table.png")), cv2.COLOR_BGR2RGB)
    truth = cv2.imread(str(assets / "teddy_on_brown_table_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    prompt = PromptSpec(name="teddy", box=(36.5, 30.3, 61.6, 68.0))
    frames = [(i, rgb) for i in range(3)]
    res = segment_prompted(frames, len(frames), (rgb.shape[1], rgb.shape[0]), [prompt])
    assert res.valid[:, 0].all()
    assert mask_iou(res.masks[0, 0], truth) > 0.6
