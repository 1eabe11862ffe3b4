"""The fit's model of refined fingertip landmarks: a rounded fingertip's outline ends where the finger's
end meets the view's line of sight, nearer the camera than the tip keypoint when the finger points away
from the camera (`handmodel._silhouette_tips`), and a stereo fit that models it recovers the tip keypoints
from such outline landmarks."""

import numpy as np
import torch

from dppipe.vision import handmodel as hm
from dppipe.vision import hands as H

from tests.test_hand_fit import K, T_RL, project, true_sequence

R_TIP = 0.008


def _one_finger(direction):
    """Joints (1, 21, 3) all at 0.4 m straight ahead except the index DIP -> tip along `direction`."""
    J = np.zeros((1, 21, 3))
    J[..., 2] = 0.4
    u = np.asarray(direction, float) / np.linalg.norm(direction)
    J[0, 7] = [0.0, 0.0, 0.4]
    J[0, 8] = J[0, 7] + 0.025 * u
    return torch.as_tensor(J)


def test_a_finger_across_the_view_ends_at_its_tip_keypoint():
    J = _one_finger([1.0, 0.0, 0.0])  # lies across the optical axis
    out = hm._silhouette_tips(J, np.eye(4), R_TIP).numpy()
    # the line of sight through the fingertip is 2.4 degrees off the optical axis: 0.3 mm from the keypoint
    np.testing.assert_allclose(out[0, 8], J.numpy()[0, 8], atol=5e-4)
    np.testing.assert_allclose(out[0, :8], J.numpy()[0, :8])  # only the tips move


def test_a_finger_pointing_away_ends_nearer_the_camera():
    J = _one_finger([1.0, 0.0, 1.0])  # 45 degrees away from the camera
    out = hm._silhouette_tips(J, np.eye(4), R_TIP).numpy()[0, 8]
    tip = J.numpy()[0, 8]
    c = tip - R_TIP * np.array([1, 0, 1]) / np.sqrt(2)
    assert np.isclose(np.linalg.norm(out - c), R_TIP, atol=1e-6)  # on the fingertip's sphere
    assert out[2] < tip[2] - 0.002  # nearer the camera than the tip keypoint
    ray = c / np.linalg.norm(c)
    assert abs(np.dot(out - c, ray)) < 1e-6  # where the line of sight grazes the sphere
    # pointing straight at the camera there is no outline end along the finger: no offset
    J = _one_finger([0.0, 0.0, 1.0])
    out = hm._silhouette_tips(J, np.eye(4), R_TIP).numpy()[0, 8]
    np.testing.assert_allclose(out, J.numpy()[0, 8] - [0, 0, R_TIP], atol=1e-9)


def test_the_right_views_outline_uses_its_own_line_of_sight():
    J = _one_finger([1.0, 0.0, 1.0])
    left = hm._silhouette_tips(J, np.eye(4), R_TIP).numpy()[0, 8]
    right = hm._silhouette_tips(J, T_RL, R_TIP).numpy()[0, 8]
    assert np.linalg.norm(left - right) > 1e-4  # the two cameras see different outline points


def test_stereo_fit_with_outline_tips_recovers_the_tip_keypoints():
    rng = np.random.default_rng(3)
    shape, _, J = true_sequence(T=16)
    Jt = torch.as_tensor(J)
    # what the refined detector reports: each view's outline ends of the fingertips
    uv_l = project(hm._silhouette_tips(Jt, np.eye(4), R_TIP).numpy(), K) + rng.normal(0, 0.3, J.shape[:2] + (2,))
    uv_r = project(hm._silhouette_tips(Jt, T_RL, R_TIP).numpy(), K, T_RL) + rng.normal(0, 0.3, J.shape[:2] + (2,))
    xyz = H.triangulate(uv_l, uv_r, K, K, T_RL)
    obs = hm.HandObservations([uv_l, uv_r], xyz=xyz, score=np.ones(len(J)))
    views = [hm.View(K), hm.View(K, T_RL)]
    model = hm.SkeletonModel(shape)
    tips = list(hm.KP6[1:])
    errs = {}
    for r in (0.0, R_TIP):
        w = hm.FitWeights(sigma_px=1.5, bone_dir=0.0, tip_radius_m=r, iterations=15)
        fit = hm.fit_sequence(obs, views, model, "right", w, init_xyz=xyz)
        assert fit.valid.all()
        errs[r] = float(np.median(np.linalg.norm(fit.joints[:, tips] - J[:, tips], axis=-1)))
    assert errs[R_TIP] < 0.002, errs  # modelled: the tips come back
    assert errs[R_TIP] < 0.5 * errs[0.0], errs  # unmodelled: the fit is pulled towards the outline ends
