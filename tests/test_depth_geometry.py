"""Mono depth from geometry: objects on the table plane, carried objects following the wrist, and a mono
synthesized episode through `dppipe extract` to object points, offline."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dppipe.vision import depth as D

W, H = 320, 180
K = np.array([[260.0, 0, (W - 1) / 2], [0, 260.0, (H - 1) / 2], [0, 0, 1]])


def camera(pitch_deg: float, height_m: float):
    """(R_cam_from_table, t_cam_from_table): a camera `height_m` above the table looking down by `pitch_deg`;
    table frame x right, y away from the camera, z up, origin under the camera."""
    a = np.radians(pitch_deg)
    # camera axes (OpenCV: x right, y down, z forward) in the table frame
    z = np.array([0, np.cos(a), -np.sin(a)])
    x = np.array([1.0, 0, 0])
    y = np.cross(z, x)
    R_tc = np.stack([x, y, z], axis=1)  # table_from_cam rotation
    c = np.array([0, 0, height_m])
    return R_tc.T, -R_tc.T @ c


def plane_cam(R, t):
    n = R @ np.array([0, 0, 1.0])
    return n, float(-n @ t)


def render_rect(corners_table: np.ndarray, R, t) -> tuple[np.ndarray, np.ndarray]:
    """Mask and true depth (H, W) of a planar quad (4, 3) in the table frame."""
    import cv2

    P = corners_table @ R.T + t
    uv = np.stack([K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2], K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]], axis=1)
    mask = np.zeros((H, W), np.uint8)
    cv2.fillPoly(mask, [np.round(uv * 16).astype(np.int32)], 1, shift=4)
    n = np.cross(P[1] - P[0], P[3] - P[0])
    ys, xs = np.nonzero(mask)
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones(len(xs))], axis=1)
    z = np.full((H, W), np.nan)
    z[ys, xs] = (n @ P[0]) / (rays @ n)
    return mask.astype(bool), z


def standing_rect(x: float, y: float, width: float, height: float, lift: float = 0.0) -> np.ndarray:
    """A vertical rectangle facing the camera (in the plane y = const), its bottom `lift` above the table."""
    return np.array([[x - width / 2, y, lift], [x + width / 2, y, lift], [x + width / 2, y, lift + height],
                     [x - width / 2, y, lift + height]])


@settings(max_examples=25, deadline=None, derandomize=True)
@given(pitch=st.floats(25, 70), height=st.floats(0.3, 0.7), x=st.floats(-0.08, 0.08), y=st.floats(0.35, 0.6))
def test_an_upright_face_on_the_table_is_lifted_to_its_true_depth(pitch, height, x, y):
    R, t = camera(pitch, height)
    n, d = plane_cam(R, t)
    mask, z = render_rect(standing_rect(x, y, 0.06, 0.08), R, t)
    got = D.table_depth(mask, K, n, d)
    if mask[-3:].any() or mask[:3].any() or mask[:, :3].any() or mask[:, -3:].any():
        # cut by the border: where its base is out of view there is no depth, never a wrong one
        assert np.isnan(got[mask]).all() or np.nanmedian(np.abs(got - z)[mask]) < 0.004
        return
    if mask.sum() < 50:
        return
    err = np.abs(got - z)[mask]
    # the lowest pixel of each line sees the face a fraction of a pixel above the table
    assert np.nanmedian(err) < 0.004 and np.isfinite(got[mask]).mean() > 0.95
    assert np.isnan(got[~mask]).all()


def test_plane_in_camera_turns_the_normal_to_the_camera_and_moves_with_the_pose():
    R, t = camera(45, 0.5)
    n, d = plane_cam(R, t)
    T = np.eye(4)  # world = camera
    n1, d1 = D.plane_in_camera((*(-n), -d), T)  # the same plane, normal pointing down
    assert np.allclose(n1, n) and d1 == pytest.approx(d) and d1 > 0
    T_wc = np.eye(4)
    T_wc[:3, 3] = [0.0, 0.0, 0.1]  # camera 0.1 m further along its own z in the world
    n2, d2 = D.plane_in_camera((*n, d), T_wc)
    assert np.allclose(n2, n) and d2 == pytest.approx(d + 0.1 * n[2])
    with pytest.raises(Exception, match="normal"):
        D.plane_in_camera((0, 0, 0, 1), T)


def _carry_sequence(bias_m: float):
    """An upright card rests, is lifted 10 cm by a hand, carried 8 cm right and put down, and the hand leaves.
    Returns masks (T,1,H,W), true depth (T,H,W), joints (T,21,3) camera frame with a constant depth bias,
    the frames the card is off the table, and the plane."""
    R, t = camera(50, 0.5)
    T = 60
    lift = np.zeros(T)
    xs = np.full(T, -0.04)
    up = np.arange(20, 40)
    lift[up] = 0.10 * np.sin(np.pi * (up - 19) / 21)
    xs[20:] = -0.04 + 0.08 * np.clip((np.arange(20, T) - 20) / 20, 0, 1)
    masks = np.zeros((T, 1, H, W), bool)
    depth = np.full((T, H, W), np.nan)
    joints = np.full((T, 21, 3), np.nan)
    y = 0.45
    for f in range(T):
        masks[f, 0], depth[f] = render_rect(standing_rect(xs[f], y, 0.06, 0.08, lift[f]), R, t)
        # the hand grips the card's top from frame 12 to 47, else it is far to the right
        grip = np.array([xs[f], y - 0.01, lift[f] + 0.09])
        away = np.array([0.25, 0.35, 0.15])
        wrist = grip if 12 <= f <= 47 else away
        pts = wrist + np.random.default_rng(f).normal(0, 0.01, (21, 3))
        pts[0] = wrist
        cam = pts @ R.T + t
        cam *= (cam[:, 2:] + bias_m) / cam[:, 2:]  # a monocular tracker's depth bias: along the ray
        joints[f] = cam
    return masks, depth, joints, plane_cam(R, t), lift > 0.002


def _errors(depth_of, masks, depth, frames):
    return np.array([np.nanmedian(np.abs(depth_of(f, 0) - depth[f])[masks[f, 0]]) for f in frames])


def test_a_carried_object_moves_between_its_rests_whatever_the_wrists_depth_bias():
    masks, depth, joints, (n, d), off = _carry_sequence(bias_m=0.03)
    T = len(masks)
    valid = masks.reshape(T, 1, -1).any(-1)
    planes = [(n, d)] * T
    depth_of, carried = D.geometry_depth(masks, valid, K, planes, joints, np.ones(T, bool))
    lifted = np.nonzero(off)[0]
    # the frames the card is off the table are called carried, and none before the touch or after the hand left
    assert carried[lifted[2:-2], 0].all() and not carried[48:, 0].any() and not carried[:12, 0].any()
    assert np.median(_errors(depth_of, masks, depth, lifted)) < 0.012
    assert np.median(_errors(depth_of, masks, depth, range(0, 10))) < 0.004  # resting: the table plane
    # never put down in view (the clip ends in the air): the card follows the wrist, whose bias cancels
    cut = 30
    depth_of, carried = D.geometry_depth(masks[:cut], valid[:cut], K, planes[:cut], joints[:cut], np.ones(cut, bool))
    held = [f for f in lifted if f < cut - 1]
    assert carried[held[2:], 0].all() and np.median(_errors(depth_of, masks, depth, held)) < 0.012
    # without the hand, the lifted card's mask is read as touching the table: far too deep
    alone, none = D.geometry_depth(masks, valid, K, planes)
    assert not none.any() and np.median(_errors(alone, masks, depth, lifted[5:-5])) > 0.05


def test_a_touch_without_a_lift_leaves_the_object_on_the_table():
    """Pushing, or a grasp that never lifts, keeps the table-plane depth."""
    masks, depth, joints, (n, d), _ = _carry_sequence(bias_m=0.0)
    T = len(masks)
    R, t = camera(50, 0.5)
    flat = np.zeros_like(masks)
    true = np.full_like(depth, np.nan)
    for f in range(T):
        flat[f, 0], true[f] = render_rect(standing_rect(-0.04 + 0.001 * f, 0.45, 0.06, 0.08), R, t)
        joints[f] = (np.array([-0.04 + 0.001 * f, 0.44, 0.09]) + np.zeros((21, 3))) @ R.T + t
    valid = flat.reshape(T, 1, -1).any(-1)
    depth_of, carried = D.geometry_depth(flat, valid, K, [(n, d)] * T, joints, np.ones(T, bool))
    assert not carried.any() and np.median(_errors(depth_of, flat, true, range(T))) < 0.004


ROOT = Path(__file__).resolve().parent.parent


def test_a_mono_episode_extracts_to_object_points_offline(tmp_path, monkeypatch):
    """`dppipe synth --mono` films the left view alone with the table plane in the sidecar; `dppipe extract`
    on it (default backends, no downloads) gives object points by geometry near the ground truth."""
    import json

    import zarr
    from typer.testing import CliRunner

    from dppipe.cli import app
    from dppipe.store import Store

    models = Path(os.environ.get("DPPIPE_MODELS") or ROOT / "models")
    if not (models / "models.json").exists():
        pytest.skip(f"no hand tracker model in {models} (run `dppipe models fetch`; `make test` does)")
    monkeypatch.setenv("DPPIPE_MODELS", str(models))
    videos = tmp_path / "videos"
    r = CliRunner().invoke(app, ["synth", "--out", str(videos), "--objects", "box", "--episodes", "1", "--seed", "1",
                                 "--resolution", "320x180", "--mono"])
    assert r.exit_code == 0, r.output
    ep = next(videos.iterdir())
    sc = json.loads((ep / "episode.json").read_text())
    assert sc["layout"] == "mono" and sc["files"] == {"video": "video.mp4"} and sc.get("stereo") is None
    g = zarr.open_group(str(ep / "ground_truth.zarr"), mode="r")
    n, d = np.asarray(sc["table_plane"][:3]), sc["table_plane"][3]
    Kc = np.array([[sc["intrinsics"]["fx"], 0, sc["intrinsics"]["cx"]], [0, sc["intrinsics"]["fy"], sc["intrinsics"]["cy"]],
                   [0, 0, 1]])
    # the sidecar's plane is the table: a large share of the pixels outside the objects (the table top; the
    # rest is the backdrop and the hand) lie on it, to the millimetre
    dm0 = g["depth_mm"][0].astype(np.float64) / 1000
    bare = (g["masks"][0].sum(axis=0) == 0) & (dm0 > 0)
    ys, xs = np.nonzero(bare)
    P = D.points_from_depth(dm0, np.stack([xs, ys], 1).astype(float), Kc, (0.05, 5.0))
    on = np.abs(P @ n + d)
    assert (on < 0.002).mean() > 0.15
    assert (np.abs(P @ n + d - 0.01) < 0.002).mean() < 0.05  # which a plane 1 cm off would not pass
    store = tmp_path / "store"
    r = CliRunner().invoke(app, ["extract", str(videos), "--store", str(store)])
    assert r.exit_code == 0, r.output
    st = Store(store)
    key = next(k for s, k in st.iter_keys("depth_lift") if st.exists(s, k))
    art = st.open("depth_lift", key)
    assert art.attrs["backend"] == "geometry"
    pts, ok = art.array("points"), art.array("valid")
    gt_masks, gt_depth = g["masks"][:], g["depth_mm"][:].astype(np.float64) / 1000
    area = gt_masks[:, 0].reshape(len(gt_masks), -1).sum(1)
    seen = area >= 0.25 * np.median(area[area > 0])
    errs = []
    for f in np.nonzero(seen & ok[:, 0])[0][::3]:
        ys, xs = np.nonzero(gt_masks[f, 0])
        gt = D.points_from_depth(gt_depth[f], np.stack([xs, ys], 1).astype(float), Kc, (0.05, 5.0))
        errs.append(D.chamfer_mm(pts[f, 0], gt))
    assert ok[seen, 0].mean() > 0.7 and len(errs) > 10
    assert np.median(errs) < 30.0  # synthesized mono at 320x180: about 11 mm
