"""The thumb in the fixed-shape fit: an anatomical lower bound on the thumb metacarpal in the sequence's
shape, and a lower weight for the thumb's guessed landmarks so that they do not drag the palm."""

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
