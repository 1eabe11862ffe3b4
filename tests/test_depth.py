"""Stereo depth in regions of interest, lifting masks to 128 world points, and the depth_lift stage."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dppipe.errors import ConfigError, DppipeError, StageError
from dppipe.vision import depth as D

W, H, F = 320, 240, 300.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


def render(R_cam_from_world=np.eye(3), C=np.zeros(3), z_fg=0.5, z_bg=1.0, r=0.06, centre=(0.0, 0.0), seed=0):
    """A textured disc (radius r, at depth z_fg) in front of a textured wall (z_bg), seen by a pinhole
    camera at centre C (world = left camera frame). Returns the image and the disc's pixel mask."""
    import cv2

    rng = np.random.default_rng(seed)
    tex = [cv2.GaussianBlur(rng.integers(0, 255, (700, 700)).astype(np.float32), (0, 0), 1.5) for _ in range(2)]
    u, v = np.meshgrid(np.arange(W) + 0.0, np.arange(H) + 0.0)
    rays = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], -1) @ R_cam_from_world  # world dirs

    def hit(z):
        s = (z - C[2]) / rays[..., 2]
        return C[0] + s * rays[..., 0], C[1] + s * rays[..., 1]

    def look(t, X, Y):
        return cv2.remap(t, (X * 1000 + 350).astype(np.float32), (Y * 1000 + 350).astype(np.float32), cv2.INTER_LINEAR)

    Xf, Yf = hit(z_fg)
    disc = (Xf - centre[0]) ** 2 + (Yf - centre[1]) ** 2 < r * r
    Xb, Yb = hit(z_bg)
    img = np.where(disc, look(tex[0], Xf, Yf), look(tex[1], Xb, Yb))
    return np.clip(img, 0, 255).astype(np.uint8), disc


def T_right(b=0.06, R=np.eye(3), t_extra=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([-b, 0, 0]) + np.asarray(t_extra)
    return T


def test_disparity_range_covers_the_working_distance():
    lo, num = D.disparity_range(F, 0.06, 0.3, 1.5)
    assert num % 16 == 0
    assert lo <= F * 0.06 / 1.5 and lo + num >= F * 0.06 / 0.3
    with pytest.raises(StageError, match="positive baseline"):
        D.disparity_range(F, 0.0, 0.3, 1.5)
    with pytest.raises(ConfigError, match="0 < z_min < z_max"):
        D.disparity_range(F, 0.06, 1.0, 0.5)


def test_roi_disparity_equals_full_frame_sgbm_inside_the_box():
    import cv2

    left, _ = render()
    right, _ = render(C=np.array([0.06, 0, 0]))
    lo, num = D.disparity_range(F, 0.06, 0.3, 1.5)
    box = (120, 80, 200, 160)
    roi = D.disparity_in_box(left, right, box, lo, num)
    sg = cv2.StereoSGBM_create(minDisparity=lo, numDisparities=num, blockSize=5, P1=200, P2=800, disp12MaxDiff=1,
                               uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                               mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    full = sg.compute(left, right)[80:160, 120:200].astype(np.float32) / 16
    have = full >= lo
    both = np.isfinite(roi) & have
    assert both.sum() > 0.95 * have.sum() and have.mean() > 0.8
    assert np.median(np.abs(roi[both] - full[both])) < 0.1


def test_stereo_depth_of_a_disc_in_its_roi():
    left, disc = render()
    right, _ = render(C=np.array([0.06, 0, 0]))
    geo = D.StereoDepth(K, T_right(), (W, H), (0.3, 1.5))
    assert geo.rectified
    uv = D.mask_pixels(disc, 2)
    (pts,) = geo.points_for_pixels(left, right, [uv])
    ok = np.isfinite(pts).all(axis=1)
    assert ok.mean() > 0.95
    assert np.median(np.abs(pts[ok, 2] - 0.5)) < 0.002  # mm-level on a textured surface
    # x, y follow the intrinsics: the disc is centred on the optical axis
    assert abs(np.median(pts[ok, 0])) < 0.003 and abs(np.median(pts[ok, 1])) < 0.003


def test_a_pair_that_is_not_rectified_is_rectified_first():
    import cv2

    R = cv2.Rodrigues(np.array([0.0, math.radians(1.0), 0.0]))[0]  # right camera yawed by 1 degree
    C_right = np.array([0.06, 0.002, 0.0])
    left, disc = render()
    right, _ = render(R_cam_from_world=R, C=C_right)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ C_right
    geo = D.StereoDepth(K, T, (W, H), (0.3, 1.5))
    assert not geo.rectified
    (pts,) = geo.points_for_pixels(left, right, [D.mask_pixels(disc, 3)])
    ok = np.isfinite(pts).all(axis=1)
    assert ok.mean() > 0.8
    assert np.median(np.abs(pts[ok, 2] - 0.5)) < 0.005


def occlusion_scene(cx, z_near=0.4, z_far=0.8, plain_object=True, seed=0):
    """A textured square (the hand, at z_near, x in [0, 0.1] m) in front of a textured wall (z_far) that
    carries an object patch (x in [-0.16, 0.06] m on the wall; plain grey, or the wall's texture), seen
    from a camera at (cx, 0, 0) with a small 160x120 image. The square hides the object's right part, and
    a strip left of the square's edge is hidden from the right camera (at cx = 0.06) only. Returns the
    image, the object's visible mask and the intrinsics."""
    import cv2

    w, h, f = 160, 120, 150.0
    Km = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    rng = np.random.default_rng(seed)
    tex = [cv2.GaussianBlur(rng.integers(0, 255, (800, 800)).astype(np.float32), (0, 0), 1.5) for _ in range(2)]
    u, v = np.meshgrid(np.arange(w) + 0.0, np.arange(h) + 0.0)
    rx, ry = (u - w / 2) / f, (v - h / 2) / f

    def look(t, X, Y):
        return cv2.remap(t, (X * 1000 + 400).astype(np.float32), (Y * 1000 + 400).astype(np.float32), cv2.INTER_LINEAR)

    Xn, Yn, Xf, Yf = cx + z_near * rx, z_near * ry, cx + z_far * rx, z_far * ry
    near = (np.abs(Xn - 0.05) < 0.05) & (np.abs(Yn) < 0.05)
    obj = (Xf > -0.16) & (Xf < 0.06) & (np.abs(Yf) < 0.04)
    wall = look(tex[1], Xf, Yf)
    img = np.where(obj, 170.0, wall) if plain_object else wall
    img = np.where(near, look(tex[0], Xn, Yn), img)
    return np.clip(img, 0, 255).astype(np.uint8), obj & ~near, Km


def _occlusion_points(lr_check_px, plain_object=True):
    left, mask, Km = occlusion_scene(0.0, plain_object=plain_object)
    right, _, _ = occlusion_scene(0.06, plain_object=plain_object)
    T = np.eye(4)
    T[0, 3] = -0.06
    geo = D.StereoDepth(Km, T, (160, 120), (0.3, 1.5), sgbm=D.SGBMConfig(lr_check_px=lr_check_px))
    return geo, left, right, mask


def test_a_plain_object_beside_a_nearer_hand_never_takes_the_hands_depth():
    # without the left-right check SGBM gives the hidden strip (and the plain patch beside it) the
    # square's disparity: the defect this check exists for
    geo, left, right, mask = _occlusion_points(None)
    (z,) = [p[:, 2] for p in geo.points_for_pixels(left, right, [D.mask_pixels(mask, 2)])]
    assert np.count_nonzero(z < 0.5) >= 10
    geo, left, right, mask = _occlusion_points(1.0)
    uv = D.mask_pixels(mask, 2)
    (pts,) = geo.points_for_pixels(left, right, [uv])
    z = pts[:, 2]
    assert np.count_nonzero(z >= 0.6) > 40  # the plain patch's left edge, seen by both views, keeps its depth
    # what the check cannot catch: pixels whose 5x5 block straddles the square's edge (u = 80) look the same
    # from both views; only those keep the square's depth, and the lifting's outlier removal drops them
    assert np.all(uv[z < 0.6, 0] >= 80 - 3)
    # lifted over a few frames: no point at the square's depth
    masks = np.repeat(mask[None, None], 3, axis=0)
    frames = [(t, lambda pix: geo.points_for_pixels(left, right, pix)) for t in range(3)]
    out, ok, _ = D.lift_episode(masks, np.ones((3, 1), bool), frames, np.tile(np.eye(4), (3, 1, 1)))
    assert ok.all() and np.all(out[..., 2] > 0.7)


def test_a_textured_object_beside_a_nearer_hand_keeps_the_part_both_views_see():
    for lr in (None, 1.0):
        geo, left, right, mask = _occlusion_points(lr, plain_object=False)
        (pts,) = geo.points_for_pixels(left, right, [D.mask_pixels(mask, 0)])
        z = pts[:, 2]
        ok = np.isfinite(z)
        # 11 px (= f b (1/z_near - 1/z_far)) of the 30 px wide visible part are hidden from the right view
        assert ok.mean() > 0.45
        # 0.8 m is only 11 px of disparity here: 0.03 m is 0.4 px
        assert np.median(np.abs(z[ok] - 0.8)) < 0.03 and np.mean(z[ok] < 0.6) < 0.02


def test_no_baseline_is_a_clear_failure():
    with pytest.raises(StageError, match="no baseline"):
        D.StereoDepth(K, np.eye(4), (W, H))


@settings(max_examples=40, deadline=None)
@given(u=st.floats(0, W - 1), v=st.floats(0, H - 1), z=st.floats(0.25, 1.4))
def test_project_of_lift_is_the_pixel(u, v, z):
    depth = np.full((H, W), z, np.float32)
    uv = np.array([[round(u), round(v)]], float)
    p = D.points_from_depth(depth, uv, K, (0.2, 1.5))[0]
    proj = K @ p / p[2]
    assert np.allclose(proj[:2], uv[0], atol=1e-3)


def _disc_mask(r=20, cx=W // 2, cy=H // 2):
    yy, xx = np.mgrid[0:H, 0:W]
    return ((xx - cx) ** 2 + (yy - cy) ** 2 <= r * r).astype(np.uint8)


def _depth_fn(depth):
    return lambda pix: [D.points_from_depth(depth, q, K, (0.2, 1.5)) for q in pix]


def test_lift_samples_128_world_points_and_rejects_outliers():
    depth = np.full((H, W), 0.6, np.float32)
    ys, xs = np.nonzero(_disc_mask(16))
    depth[ys[::37], xs[::37]] = 1.4  # sparse spikes inside the mask: outliers
    masks = _disc_mask()[None, None]
    T_wc = np.eye(4)[None].copy()
    T_wc[0, :3, 3] = (1.0, 2.0, 3.0)
    pts, ok, stats = D.lift_episode(masks, np.ones((1, 1), bool), [(0, _depth_fn(depth))], T_wc)
    assert pts.shape == (1, 1, 128, 3) and pts.dtype == np.float32 and ok.all()
    assert np.allclose(pts[0, 0, :, 2], 3.6, atol=1e-5)  # no outlier survived; world = cam + (1, 2, 3)
    assert stats["object_frames_lifted"] == 1


def test_too_few_valid_points_make_the_object_invalid_with_nan_points():
    depth = np.full((H, W), np.nan, np.float32)
    depth[H // 2, W // 2 - 5 : W // 2 + 5] = 0.5  # 10 pixels of depth only
    masks = np.stack([_disc_mask(), _disc_mask()])[:, None]  # two frames
    valid = np.array([[True], [False]])
    pts, ok, _ = D.lift_episode(masks, valid, [(0, _depth_fn(depth)), (1, _depth_fn(depth))], np.eye(4)[None].repeat(2, 0))
    assert not ok.any()
    assert np.isnan(pts).all()


def test_frames_without_depth_stay_invalid():
    depth = np.full((H, W), 0.5, np.float32)
    masks = np.stack([_disc_mask()] * 3)[:, None]
    pts, ok, stats = D.lift_episode(masks, np.ones((3, 1), bool), [(0, _depth_fn(depth)), (2, _depth_fn(depth))],
                                    np.eye(4)[None].repeat(3, 0))
    assert ok[:, 0].tolist() == [True, False, True]
    assert np.isnan(pts[1]).all() and stats["object_frames_without_depth"] == 1


def test_farthest_point_sampling_spreads_points():
    rng = np.random.default_rng(0)
    cloud = np.concatenate([rng.normal(0, 0.001, (900, 3)), rng.normal(0.1, 0.001, (100, 3))])
    idx = D.farthest_point_sampling(cloud, 16, np.random.default_rng(1))
    far = (cloud[idx, 0] > 0.05).sum()
    assert 4 <= far <= 12  # uniform sampling would give about 1.6 of 16 from the small cluster
    assert len(set(idx.tolist())) == 16


def test_sampling_is_deterministic():
    depth = np.random.default_rng(0).uniform(0.5, 0.52, (H, W)).astype(np.float32)
    run = lambda: D.lift_episode(_disc_mask()[None, None], np.ones((1, 1), bool), [(0, _depth_fn(depth))],  # noqa: E731
                                 np.eye(4)[None])[0]
    assert np.array_equal(run(), run())


# --- the stage ----------------------------------------------------------------------------------------


@pytest.fixture
def store(tmp_path):
    from dppipe.store import Store

    return Store(tmp_path / "store")


def _segmented(store, tmp_path, **kw):
    from dppipe.run import run_stage
    from dppipe.testing import ingest_folder, make_episode

    make_episode(tmp_path / "eps", **kw)
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    seg = run_stage(store, "segment", {}, inputs={"source": src}, episode="ep0")
    return src, seg


def test_stage_stereo_lifts_the_ball(store, tmp_path):
    from dppipe.run import run_stage

    src, seg = _segmented(store, tmp_path, layout="stereo_sbs", n_frames=4, size=(128, 96))
    key = run_stage(store, "depth_lift", {}, inputs={"source": src, "masks": seg}, episode="ep0")
    art = store.open("depth_lift", key)
    pts, ok = art.array("points"), art.array("valid")
    assert pts.shape == (4, 1, 128, 3) and ok.all()
    assert art.attrs["names"] == ["ball"]
    assert abs(float(np.median(pts[..., 2])) - 0.5) < 0.03  # make_episode puts the disc at 0.5 m


def test_stage_sensor_depth(store, tmp_path):
    from dppipe.run import run_stage

    src, seg = _segmented(store, tmp_path, layout="rgbd", n_frames=3, size=(96, 64))
    key = run_stage(store, "depth_lift", {"backend": "sensor"}, inputs={"source": src, "masks": seg}, episode="ep0")
    pts = store.open("depth_lift", key).array("points")
    for t in range(3):  # make_episode writes depth 500 + t mm
        assert np.allclose(pts[t, 0, :, 2], 0.5 + t / 1000, atol=1e-6)


def test_stage_stereo_on_a_mono_episode_fails_clearly(store, tmp_path):
    from dppipe.run import run_stage

    src, seg = _segmented(store, tmp_path, layout="mono", n_frames=3, size=(64, 48))
    with pytest.raises(DppipeError, match="backend 'stereo' needs a stereo episode with a calibrated baseline"):
        run_stage(store, "depth_lift", {"backend": "stereo"}, inputs={"source": src, "masks": seg}, episode="ep0")


def test_stage_stereo_without_baseline_fails_clearly(store, tmp_path):
    import json

    from dppipe.testing import ingest_folder, make_episode

    path = make_episode(tmp_path / "eps", layout="stereo_sbs", n_frames=3, size=(64, 48))
    sc = json.loads(path.read_text())
    sc["stereo"] = {"T_right_from_left": np.eye(4).tolist()}  # a pose, but no translation: no baseline
    path.write_text(json.dumps(sc))
    with pytest.raises(DppipeError, match="ep0.json: malformed sidecar.*stereo baseline 0 m is outside the plausible"):
        ingest_folder(store, tmp_path / "eps")  # refused at the door, before any stage decodes a frame


def test_params_are_checked():
    from dppipe.stage import get_stage

    stage = get_stage("depth_lift")
    with pytest.raises(ConfigError, match="must exceed z_min_m"):
        stage.parse_params({"z_min_m": 1.0, "z_max_m": 0.5})
    with pytest.raises(ConfigError, match="needs 'weights'"):
        stage.parse_params({"backend": "depth-anything"})
    assert stage.parse_params({}).lr_check_px == 1.0 and stage.parse_params({"lr_check_px": None}).lr_check_px is None
    with pytest.raises(ConfigError):
        stage.parse_params({"lr_check_px": 0})


def test_filled_masks_stay_flagged_through_depth_lift(store, tmp_path):
    import cv2

    from dppipe.run import run_stage
    from dppipe.testing import ingest_folder, make_episode

    path = make_episode(tmp_path / "eps", layout="rgbd", n_frames=5, size=(96, 64))
    f2 = path.parent / "rgb" / "000002.png"  # paint the ball over in frame 2: lost there
    img = cv2.imread(str(f2))
    img[(img[..., 2] > 180) & (img[..., 1] < 80)] = (128, 128, 128)
    cv2.imwrite(str(f2), img)
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    plain = run_stage(store, "segment", {}, inputs={"source": src}, episode="ep0")
    assert store.open("segment", plain).array("valid")[:, 0].tolist() == [True, True, False, True, True]
    seg = run_stage(store, "segment", {"fill_gaps": 1}, inputs={"source": src}, episode="ep0")
    key = run_stage(store, "depth_lift", {"backend": "sensor"}, inputs={"source": src, "masks": seg}, episode="ep0")
    art = store.open("depth_lift", key)
    assert art.array("valid")[:, 0].all()
    assert art.array("interpolated")[:, 0].tolist() == [False, False, True, False, False]
    assert art.attrs["interpolated"] is True


def test_a_corrupt_frame_mid_episode_is_invalid_in_masks_and_points(store, tmp_path):
    from dppipe.run import run_stage
    from dppipe.testing import ingest_folder, make_episode

    path = make_episode(tmp_path / "eps", layout="rgbd", n_frames=5, size=(96, 64))
    (path.parent / "rgb" / "000002.png").write_bytes(b"\x89PNG not really")
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    seg = run_stage(store, "segment", {}, inputs={"source": src}, episode="ep0")
    s = store.open("segment", seg)
    assert s.array("valid")[:, 0].tolist() == [True, True, False, True, True]
    assert s.array("masks")[2].sum() == 0
    key = run_stage(store, "depth_lift", {"backend": "sensor"}, inputs={"source": src, "masks": seg}, episode="ep0")
    d = store.open("depth_lift", key)
    assert d.array("valid")[:, 0].tolist() == [True, True, False, True, True]
    assert np.isnan(d.array("points")[2]).all()


def test_a_backend_that_cannot_serve_an_episode_fails_the_plan_before_anything_runs(tmp_path):
    """`dppipe extract` on a folder with a mono episode whose sidecar gives no table plane: the default
    (auto: geometry for mono) is refused when the plan is made, naming the episode, its layout, what is
    missing and the backend to use instead; nothing is run or stored."""
    from typer.testing import CliRunner

    from dppipe.cli import app
    from dppipe.errors import ConfigError
    from dppipe.testing import make_episode

    make_episode(tmp_path / "v", "phone_clip", n_frames=3, size=(32, 24))
    make_episode(tmp_path / "v", "zed_clip", layout="stereo_pair", n_frames=3, size=(32, 24), seed=1)
    r = CliRunner().invoke(app, ["extract", str(tmp_path / "v"), "--store", str(tmp_path / "s")])
    assert r.exit_code == 1 and isinstance(r.exception, ConfigError)
    msg = str(r.exception)
    assert "episode 'phone_clip' (layout mono)" in msg and "backend 'geometry' needs the table plane" in msg
    assert "depth-anything" in msg
    assert not (tmp_path / "s").exists()
    from dppipe.stage import get_stage

    st = get_stage("depth_lift")
    assert st.refuses(st.parse_params({}), "stereo_pair") is None
    assert st.refuses(st.parse_params({}), "mono", frozenset({"table_plane"})) is None
    assert st.refuses(st.parse_params({"table_plane": [0, -1, 0, 0.3]}), "mono") is None
    assert "needs a stereo episode" in st.refuses(st.parse_params({"backend": "stereo"}), "mono")
    assert "rgbd" in st.refuses(st.parse_params({"backend": "sensor"}), "mono")
