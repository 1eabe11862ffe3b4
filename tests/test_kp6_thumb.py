"""The thumb in the fixed-shape fit: an anatomical lower bound on the thumb metacarpal in the sequence's
shape, a lower weight for the thumb's guessed landmarks so that they do not drag the palm, and the pull
of a thumb hidden under the palm towards the anatomical rest pose."""

import dataclasses

import numpy as np

from dppipe.vision import handmodel as hm
from dppipe.vision import hands as H

from tests.test_hand_fit import K, T_RL, project, true_sequence


def test_a_short_thumb_metacarpal_is_raised_to_the_anatomical_proportion():
    _, _, J = true_sequence(T=6)
    raw = hm.estimate_shape(J, thumb_prior=False)
    # move the thumb's MCP, IP and tip 12 mm back towards its base, as MediaPipe's thumb base makes it look
    short = J.copy()
    d = J[:, 2] - J[:, 1]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    short[:, 2:5] -= 0.012 * d[:, None]
    got = hm.estimate_shape(short)
    bound = hm.THUMB_METACARPAL_PER_MIDDLE_PROXIMAL * raw.bone_lengths[9]
    assert np.isclose(got.bone_lengths[1], bound)
    assert got.bone_lengths[1] > hm.estimate_shape(short, thumb_prior=False).bone_lengths[1] + 0.005
    np.testing.assert_allclose(np.delete(got.bone_lengths, 1), np.delete(raw.bone_lengths, 1), atol=1e-9)
    # a metacarpal measured longer than the bound is kept
    long = hm.SkeletonShape(hm.DEFAULT_BONE_LENGTHS).bone_lengths.copy()
    assert 0.9 * long[9] < 0.046
    long_J = J.copy()
    long_J[:, 2:5] += 0.010 * d[:, None]
    assert np.isclose(hm.estimate_shape(long_J).bone_lengths[1], hm.estimate_shape(long_J, thumb_prior=False).bone_lengths[1])


def test_down_weighted_thumb_guesses_move_the_palm_less():
    rng = np.random.default_rng(4)
    shape, _, J = true_sequence(T=16)
    # both views see a thumb the model cannot reach: pulled 15 mm back towards its base and 15 mm out of
    # the palm (a guessed thumb on a short metacarpal)
    seen = J.copy()
    d = J[:, 2] - J[:, 1]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    up = np.cross(J[:, 5] - J[:, 17], J[:, 9] - J[:, 0])
    up /= np.linalg.norm(up, axis=-1, keepdims=True)
    seen[:, 2:5] += (-0.015 * d - 0.015 * up)[:, None]
    uv_l = project(seen, K) + rng.normal(0, 0.3, J.shape[:2] + (2,))
    uv_r = project(seen, K, T_RL) + rng.normal(0, 0.3, J.shape[:2] + (2,))
    xyz = H.triangulate(uv_l, uv_r, K, K, T_RL)
    obs = hm.HandObservations([uv_l, uv_r], xyz=xyz, score=np.ones(len(J)))
    views = [hm.View(K), hm.View(K, T_RL)]
    others = [0, 8, 12, 16, 20]
    err = {}
    for wt in (1.0, 0.3):
        w = hm.FitWeights(sigma_px=1.5, bone_dir=0.0, thumb=wt, iterations=15)
        fit = hm.fit_sequence(obs, views, hm.SkeletonModel(shape), "right", w, init_xyz=xyz)
        assert fit.valid.all()
        err[wt] = float(np.median(np.linalg.norm(fit.joints[:, others] - J[:, others], axis=-1)))
    assert err[0.3] < 0.8 * err[1.0], err


def _with_thumb(J, shape, pose, thumb):
    """The same hands (J: world joints of `pose`) with the thumb's six angles set to `thumb`."""
    import torch

    model = hm.SkeletonModel(shape)
    p2 = pose.copy()
    p2[:, :6] = thumb
    loc0 = model.local_joints(torch.tensor(pose)).numpy()
    loc2 = model.local_joints(torch.tensor(p2)).numpy()
    palm = [0, *hm.PALM]
    out = np.empty_like(J)
    for t in range(len(J)):
        R, tr = hm.kabsch(loc0[t, palm], J[t, palm])
        out[t] = loc2[t] @ R.T + tr
    return out


def test_the_view_tells_when_the_palm_hides_the_thumb():
    _, _, J = true_sequence(T=6)  # seen from the back of the hand
    assert (hm.thumb_hidden(J) == 1.0).all()
    # the same hands turned about their long axis so that the palm faces the camera
    flipped = J.copy()
    for t in range(len(J)):
        x = J[t, 9] - J[t, 0]
        x /= np.linalg.norm(x)
        R = 2 * np.outer(x, x) - np.eye(3)  # 180 degrees about x
        flipped[t] = (J[t] - J[t, 0]) @ R.T + J[t, 0]
    assert (hm.thumb_hidden(flipped) == 0.0).all()
    assert (hm.thumb_hidden(np.full((2, 21, 3), np.nan)) == 0.0).all()


def test_the_rest_prior_keeps_a_hidden_thumb_under_the_palm():
    """Seen from the back, the truth's thumb rests under the palm (the anatomical rest pose) and both views
    draw it laid along the palm's edge: with the prior (and the hidden thumb's landmarks dropped) the fitted
    thumb stays near the truth, without it follows the guesses; where the palm does not hide the thumb the
    prior changes nothing."""
    rng = np.random.default_rng(5)
    shape, pose, J0 = true_sequence(T=16)
    truth = _with_thumb(J0, shape, pose, hm.THUMB_REST_POSE)
    guess = _with_thumb(J0, shape, pose, [0.0, -0.35, 0.0, 0.0, 0.1, 0.1])  # out along the palm plane
    seen = truth.copy()
    seen[:, list(hm.THUMB_DISTAL)] = guess[:, list(hm.THUMB_DISTAL)]
    uv_l = project(seen, K) + rng.normal(0, 0.3, J0.shape[:2] + (2,))
    uv_r = project(seen, K, T_RL) + rng.normal(0, 0.3, J0.shape[:2] + (2,))
    xyz = H.triangulate(uv_l, uv_r, K, K, T_RL)
    obs = hm.HandObservations([uv_l, uv_r], xyz=xyz, score=np.ones(len(J0)))
    views = [hm.View(K), hm.View(K, T_RL)]
    tip, others = {}, {}
    for rest in (0.0, 1.0):
        w = hm.FitWeights(sigma_px=1.5, bone_dir=0.0, thumb=0.5, thumb_rest=rest, thumb_hidden_drop=1.0, iterations=15)
        fit = hm.fit_sequence(obs, views, hm.SkeletonModel(shape), "right", w, init_xyz=xyz)
        assert fit.valid.all()
        tip[rest] = float(np.median(np.linalg.norm(fit.joints[:, 4] - truth[:, 4], axis=-1)))
        others[rest] = float(np.median(np.linalg.norm(fit.joints[:, [0, 8, 12, 16, 20]] - truth[:, [0, 8, 12, 16, 20]], axis=-1)))
    assert tip[0.0] > 0.03 and tip[1.0] < 0.3 * tip[0.0], tip
    assert others[1.0] < others[0.0] + 0.002, others
    # a prior with no hidden frame (the view's cosine never reaches the ramp) is no prior at all
    w_off = hm.FitWeights(sigma_px=1.5, bone_dir=0.0, thumb=0.5, iterations=4)
    w_on = dataclasses.replace(w_off, thumb_rest=1.0, thumb_hidden_cos=(1.5, 2.0))
    a = hm.fit_sequence(obs, views, hm.SkeletonModel(shape), "right", w_off, init_xyz=xyz)
    b = hm.fit_sequence(obs, views, hm.SkeletonModel(shape), "right", w_on, init_xyz=xyz)
    np.testing.assert_allclose(a.joints, b.joints, atol=1e-9)


def test_the_stage_turns_the_prior_on_for_stereo_skeleton_fits_only():
    from stages.hand_track import Params

    w = Params().weights(stereo=True)
    assert w.thumb_rest > 0 and np.allclose(w.thumb_rest_pose, hm.THUMB_REST_POSE)
    assert Params().weights(stereo=False).thumb_rest == 0.0
    assert Params(hand_model="mano", mano="MANO_RIGHT.pkl").weights(stereo=True).thumb_rest == 0.0
