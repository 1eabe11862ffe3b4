"""The fixed-shape hand model: forward kinematics, shape estimation, the fit on synthetic projections of a
known skeleton, geometric handedness, and frames without a hand."""

import numpy as np

from dppipe.vision import handmodel as hm
from dppipe.vision import hands as H

W, HH = 640, 360
K = np.array([[500.0, 0, 320], [0, 500.0, 180], [0, 0, 1]])
BASELINE = 0.06
T_RL = np.eye(4)
T_RL[0, 3] = -BASELINE


def true_sequence(T=24, scale=1.07, side="right", seed=0):
    """A known hand (scaled default shape) opening and closing while it moves at ~0.45 m."""
    import torch
    from scipy.spatial.transform import Rotation

    shape = hm.SkeletonShape(hm.DEFAULT_BONE_LENGTHS * scale, hm.DEFAULT_PALM_DIRS)
    model = hm.SkeletonModel(shape)
    t = np.arange(T) / 48.0  # one open-close cycle in 48 frames (1.6 s at 30 fps)
    pose = np.zeros((T, hm.N_ANGLES))
    for f in range(4):
        a = 6 + 4 * f
        pose[:, a] = 0.05 * (f - 1.5)
        pose[:, a + 1] = 0.5 + 0.4 * np.sin(2 * np.pi * t + f * 0.3)
        pose[:, a + 2] = 0.7 + 0.3 * np.sin(2 * np.pi * t + 1)
        pose[:, a + 3] = 0.4
    pose[:, 1], pose[:, 4], pose[:, 5] = 0.3, 0.3, 0.4
    loc = model.local_joints(torch.tensor(pose)).numpy()
    if side == "left":
        loc = loc @ hm.MIRROR
    R = Rotation.from_euler("xyz", np.stack([2.6 + 0.2 * np.sin(3 * t), 0.3 + 0 * t, 0.2 + 0.5 * t], 1)).as_matrix()
    tr = np.stack([0.04 * np.sin(2 * t), 0.03 + 0 * t, 0.42 + 0.08 * t], 1)
    J = np.einsum("tij,tkj->tki", R, loc) + tr[:, None]
    return shape, pose, J


def project(J, K, T=np.eye(4)):
    Jc = J @ T[:3, :3].T + T[:3, 3]
    p = Jc @ K.T
    return p[..., :2] / p[..., 2:3]


def test_forward_kinematics_has_the_shapes_bone_lengths():
    import torch

    shape = hm.SkeletonShape(hm.DEFAULT_BONE_LENGTHS * 1.1)
    model = hm.SkeletonModel(shape)
    pose = torch.tensor(np.random.default_rng(0).uniform(-0.3, 1.0, (5, hm.N_ANGLES)))
    J = model.local_joints(pose).numpy()
    np.testing.assert_allclose(hm.bone_lengths(J), np.broadcast_to(shape.bone_lengths, (5, 20)), atol=1e-9)
    # the initial guess of the angles inverts the kinematics of the long fingers
    back = model.init_pose(J)
    np.testing.assert_allclose(back[:, 6:], np.clip(pose.numpy()[:, 6:], hm._LO[6:], hm._HI[6:]), atol=1e-6)


def test_initial_angles_of_a_fist_flexed_past_90_degrees_at_the_knuckles():
    """A knuckle flexed past 90 degrees points the finger back under the palm: the initial guess keeps it
    flexed (1.7 rad), not abducted by 180 degrees and flexed 1.44 rad the other way round."""
    import torch

    model = hm.SkeletonModel(hm.SkeletonShape(hm.DEFAULT_BONE_LENGTHS))
    pose = np.zeros((3, hm.N_ANGLES))
    for f in range(4):
        a = 6 + 4 * f
        pose[:, a] = [-0.1, 0.0, 0.1]
        pose[:, a + 1], pose[:, a + 2], pose[:, a + 3] = [1.2, 1.7, 1.75], 1.5, 1.2
    pose[:, 1] = [0.3, 1.0, 1.15]  # the thumb's base flexed across the palm
    back = model.init_pose(model.local_joints(torch.tensor(pose)).numpy())
    np.testing.assert_allclose(back[:, 6:], pose[:, 6:], atol=1e-6)
    np.testing.assert_allclose(back[:, :2], pose[:, :2], atol=1e-6)


def test_stereo_fit_recovers_shape_and_pose():
    rng = np.random.default_rng(1)
    shape, pose, J = true_sequence()
    uv_l = project(J, K) + rng.normal(0, 0.5, J.shape[:2] + (2,))
    uv_r = project(J, K, T_RL) + rng.normal(0, 0.5, J.shape[:2] + (2,))
    xyz = H.triangulate(uv_l, uv_r, K, K, T_RL)
    est = hm.estimate_shape(xyz, "right", "triangulated")
    # the median over frames of triangulated bone lengths is within a few percent of the truth
    assert np.median(np.abs(est.bone_lengths / shape.bone_lengths - 1)) < 0.04
    obs = hm.HandObservations([uv_l, uv_r], xyz=xyz, rel=None, score=np.ones(len(J)))
    views = [hm.View(K), hm.View(K, T_RL)]
    fit = hm.fit_sequence(obs, views, hm.SkeletonModel(est), "right", init_xyz=xyz)
    assert fit.valid.all()
    err = np.linalg.norm(fit.joints - J, axis=-1)  # (T, 21)
    assert np.median(err[:, list(hm.KP6)]) < 0.006, np.median(err[:, list(hm.KP6)])
    assert np.nanmedian(fit.reproj_px) < 2.0
    # with the true shape the joint angles come back too
    fit2 = hm.fit_sequence(obs, views, hm.SkeletonModel(shape), "right", init_xyz=xyz)
    long_fingers = [6 + 4 * f + k for f in range(4) for k in (1, 2)]  # MCP and PIP flexion
    assert np.degrees(np.median(np.abs(fit2.pose[:, long_fingers] - pose[:, long_fingers]))) < 4.0
    assert np.median(np.linalg.norm(fit2.joints - J, axis=-1)) < 0.003


def test_bone_lengths_constant_after_the_fit_while_raw_estimates_vary():
    rng = np.random.default_rng(2)
    shape, _, J = true_sequence(T=20)
    uv = project(J, K) + rng.normal(0, 1.0, J.shape[:2] + (2,))
    # the detector's own 3D: right shape up to a per-frame scale that wobbles by ±8 %, like MediaPipe's
    s = 1 + 0.08 * np.sin(np.arange(20) * 1.7)
    rel = (J - J[:, :1]) * s[:, None, None]
    init = np.stack([hm.place_relative(rel[t], uv[t], K) for t in range(20)])
    est = hm.estimate_shape(rel, "right", "prior")
    fit = hm.fit_sequence(hm.HandObservations([uv], rel=rel, score=np.ones(20)), [hm.View(K)],
                          hm.SkeletonModel(est), "right", init_xyz=init)  # fmt: skip
    bl = hm.bone_lengths(fit.joints[fit.valid])
    raw = hm.bone_lengths(rel)
    assert (bl.std(0) / bl.mean(0)).max() < 1e-6
    assert (raw.std(0) / raw.mean(0)).mean() > 0.04
    # and the fixed shape steadies the depth: far less wrist-depth jitter than the per-frame placement
    jit_raw = np.std(np.diff(init[:, 0, 2]))
    jit_fit = np.std(np.diff(fit.joints[:, 0, 2]))
    assert jit_fit < jit_raw / 3


def test_frames_without_a_hand_stay_invalid_unless_interpolation_is_asked_for():
    shape, _, J = true_sequence(T=16)
    uv = project(J, K)
    uv[5:8] = np.nan  # the hand is lost for three frames
    obs = hm.HandObservations([uv], rel=J - J[:, :1], score=np.ones(16))
    fit = hm.fit_sequence(obs, [hm.View(K)], hm.SkeletonModel(shape), "right", init_xyz=np.where(np.isnan(uv[..., :1]), np.nan, J))
    assert not fit.valid[5:8].any() and fit.valid[:5].all() and fit.valid[8:].all()
    assert np.isnan(fit.joints[5:8]).all() and (fit.confidence[5:8] == 0).all()
    assert not fit.interpolated.any()
    filled = hm.interpolate_gaps(fit, max_gap=3)
    assert filled.valid.all() and filled.interpolated[5:8].all() and not filled.interpolated[:5].any()
    assert (filled.confidence[5:8] == 0).all() and np.isfinite(filled.joints).all()
    assert not hm.interpolate_gaps(fit, max_gap=2).valid[5:8].any()  # longer gaps are left alone
    # no hand at all: everything invalid, nothing made up
    none = hm.HandObservations([np.full((6, 21, 2), np.nan)])
    empty = hm.fit_sequence(none, [hm.View(K)], hm.SkeletonModel(shape), "right")
    assert not empty.valid.any() and np.isnan(empty.joints).all()


def test_handedness_from_geometry():
    _, _, Jr = true_sequence(T=20)
    _, _, Jl = true_sequence(T=20, side="left")
    assert (hm.chirality_score(Jr) > 0.3).all()
    assert (hm.chirality_score(Jl) < -0.3).all()
    assert hm.decide_handedness(Jr)[0] == "right"
    assert hm.decide_handedness(Jl)[0] == "left"
    # a left hand is fitted as the mirrored model
    uv = project(Jl, K)
    est = hm.estimate_shape(Jl, "left")
    fit = hm.fit_sequence(hm.HandObservations([uv], rel=Jl - Jl[:, :1]), [hm.View(K)], hm.SkeletonModel(est), "left", init_xyz=Jl)
    assert np.median(np.linalg.norm(fit.joints - Jl, axis=-1)) < 0.003


def test_triangulation_and_placement_round_trip():
    _, _, J = true_sequence(T=3)
    X = H.triangulate(project(J, K), project(J, K, T_RL), K, K, T_RL)
    np.testing.assert_allclose(X, J, atol=1e-9)
    F = H.fundamental(K, K, T_RL)
    assert np.abs(H.epipolar_px(F, project(J, K), project(J, K, T_RL))).max() < 1e-6
    placed = hm.place_relative(J[0] - J[0, 0] + 1.0, project(J[0], K), K)
    np.testing.assert_allclose(placed, J[0], atol=1e-9)


def test_a_mirrored_detection_is_invalid_not_fitted():
    """Frames where the detector's hand has the other hand's geometry (MediaPipe's mirror confusion on a
    curled hand) stay invalid; the rest of the right hand's sequence is fitted as before."""
    _, _, Jr = true_sequence(T=20)
    _, _, Jl = true_sequence(T=20, side="left")
    J = Jr.copy()
    J[8:12] = Jl[8:12]  # four frames of a left hand's geometry where the right hand is

    def cands(T_view):
        uv = project(J, K, T_view)
        return [[H.Candidate(uv[t], J[t] - J[t, :1], 0.9, "Right")] for t in range(len(J))]

    args = (cands(np.eye(4)), K, cands(T_RL), K, T_RL)
    res = H.track_from_candidates(*args, mirror_margin=0.3)
    assert res.fit.handedness == "right"
    assert res.mirrored[8:12].all() and not res.mirrored[:8].any() and not res.mirrored[12:].any()
    assert not res.fit.valid[8:12].any() and np.isnan(res.fit.joints[8:12]).all()
    assert res.fit.valid[:8].all() and res.fit.valid[12:].all()
    ok = res.fit.valid
    assert np.median(np.linalg.norm(res.fit.joints[ok] - Jr[ok], axis=-1)) < 0.004
    assert res.detected.all()  # the detector did see a hand: detection and validity stay apart
    assert not H.track_from_candidates(*args, mirror_margin=None).mirrored.any()  # the rule can be switched off
