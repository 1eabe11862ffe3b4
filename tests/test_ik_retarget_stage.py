"""The ik_retarget stage: schema, frames, key digest; and the IK on the real robot model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("pytorch_kinematics")

from dppipe.errors import ConfigError  # noqa: E402
from dppipe.robot.ik import IKConfig, MujocoIK, TorchIK, retarget  # noqa: E402
from dppipe.robot.kinematics import MujocoKinematics, RobotKinematics, TorchKinematics, transform_points  # noqa: E402
from dppipe.stage import Context, check_outputs  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TEST_ROBOT = Path(__file__).parent / "assets" / "ik_test_robot.yaml"
REAL_ROBOT = ROOT / "manifests" / "robots" / "openarm_inspire.yaml"
needs_real = pytest.mark.skipif(not REAL_ROBOT.exists(), reason="the openarm_inspire robot is not in this checkout")


class FakeArtifact:
    def __init__(self, arrays):
        self._a = arrays
        self.attrs = {}

    def array(self, name):
        return self._a[name]

    def has(self, name):
        return name in self._a


def trajectory(kin, T=12, seed=0):
    rng = np.random.default_rng(seed)
    a, b = kin.sample(rng, 2, margin=0.2)
    u = a + np.linspace(0, 1, T)[:, None] * (b - a)
    return u, kin.fk(u)


def run_stage_direct(params, arrays):
    from stages.ik_retarget import IkRetarget

    st = IkRetarget()
    p = st.parse_params(params)
    ctx = Context(params=p, inputs={"hand": FakeArtifact(arrays)}, episode="ep0", key="k" * 64)
    out = st.run(ctx)
    check_outputs(st, p, out)
    return st, p, out


def test_stage_retargets_camera_frame_keypoints():
    kin = RobotKinematics.load(TEST_ROBOT)
    u, kp_robot = trajectory(kin)
    T_scene_from_cam = np.eye(4)
    T_scene_from_cam[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # a camera looking along +y of the scene
    T_scene_from_cam[:3, 3] = [0.3, -0.5, 0.6]
    kp_cam = transform_points(np.linalg.inv(kin.T_base_from_camera(T_scene_from_cam)), kp_robot)
    valid = np.ones(len(kp_cam), bool)
    valid[5] = False
    st, p, out = run_stage_direct(
        {"robot": str(TEST_ROBOT), "solver": "mujoco", "T_scene_from_cam": T_scene_from_cam.tolist(), "restarts": 2},
        {"keypoints": kp_cam.astype(np.float32), "valid": valid},
    )
    assert out.arrays["q"].shape == (12, 13) and out.arrays["reachable"].sum() == 11
    assert not out.arrays["reachable"][5] and np.isnan(out.arrays["residuals"][5]).all()
    assert np.nanmax(out.arrays["residuals"]) < 1e-3  # float32 keypoints: sub-mm
    assert out.attrs["joint_names"] == kin.joint_names and out.attrs["feasibility"]["n_reachable"] == 11
    b = st.backend(p)
    assert b.name == "ik-mujoco" and len(b.digest) == 64


def test_stage_params_refuse_unknown_keys_and_missing_robot():
    from stages.ik_retarget import IkRetarget

    with pytest.raises(ConfigError, match="unknown key 'dampin'"):
        IkRetarget().parse_params({"dampin": 0.1})
    with pytest.raises(ConfigError, match="T_scene_from_cam.*must be a 4x4 rigid transform"):
        IkRetarget().parse_params({"T_scene_from_cam": [[1, 0, 0, 0]] * 3})
    p = IkRetarget().parse_params({"robot": "manifests/robots/nope.yaml"})
    with pytest.raises(ConfigError, match="robot manifest 'manifests/robots/nope.yaml' not found"):
        IkRetarget().backend(p)


@needs_real
def test_real_robot_chain_and_jacobian_match_mujoco():
    import torch

    kin = RobotKinematics.load(REAL_ROBOT)
    assert kin.n_act == 13
    rng = np.random.default_rng(1)
    U = kin.sample(rng, 4, margin=0.05)
    x_t, J_t = TorchKinematics(kin).fk_jac(torch.tensor(U))
    mk = MujocoKinematics(kin)
    for k, u in enumerate(U):
        x, J = mk.fk_jac(u)
        np.testing.assert_allclose(x_t[k].numpy(), x, atol=1e-12)
        np.testing.assert_allclose(J_t[k].numpy(), J, atol=1e-12)
        eps = 1e-6
        for a in (0, 8, 9):  # an arm joint, the thumb bend (two coupled joints), the index (one)
            du = np.zeros(13)
            du[a] = eps
            fd = (mk.fk_jac(u + du, False)[0] - mk.fk_jac(u - du, False)[0]) / (2 * eps)
            np.testing.assert_allclose(J[..., a], fd, atol=1e-8)


@needs_real
def test_real_robot_fk_ik_roundtrip_both_solvers():
    kin = RobotKinematics.load(REAL_ROBOT)
    rng = np.random.default_rng(2)
    U = kin.sample(rng, 6, margin=0.1)
    X = kin.fk(U)
    init = kin.clip(U + rng.normal(0, 0.05, U.shape))
    q_t, res_t = TorchIK(kin).solve(X, init)
    mj = MujocoIK(kin)
    for k in range(len(U)):
        q_m = mj.solve(X[k], init[k])
        assert mj.last_residual.max() < 1e-4
        np.testing.assert_allclose(q_m, q_t[k], atol=1e-6)
    assert res_t.max() < 1e-4


@needs_real
def test_real_robot_sim_camera_trajectory_through_the_stage():
    from dppipe.sim.world import Camera

    kin = RobotKinematics.load(REAL_ROBOT)
    u, kp_robot = trajectory(kin, T=10, seed=3)
    T_base_from_cam = kin.T_base_from_camera(Camera().T_mj_from_cam())
    kp_cam = transform_points(np.linalg.inv(T_base_from_cam), kp_robot).astype(np.float32)
    _, _, out = run_stage_direct({"solver": "torch", "restarts": 2}, {"keypoints": kp_cam})
    assert out.arrays["reachable"].all(), out.attrs["feasibility"]
    direct = retarget(kp_robot, kin, solver="mujoco", config=IKConfig(restarts=2))
    assert direct.reachable.all()
