"""IK: the coupled Jacobian, FK(IK(x)) = x, the two solvers agree, limits, trajectories, feasibility."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
torch = pytest.importorskip("torch")
pytest.importorskip("pytorch_kinematics")

from dppipe.errors import ConfigError  # noqa: E402
from dppipe.robot.ik import IKConfig, MujocoIK, TorchIK, feasibility_report, retarget  # noqa: E402
from dppipe.robot.kinematics import MujocoKinematics, RobotKinematics, TorchKinematics  # noqa: E402

ASSETS = Path(__file__).parent / "assets"
TEST_ROBOT = ASSETS / "ik_test_robot.yaml"


@pytest.fixture(scope="module")
def kin():
    return RobotKinematics.load(TEST_ROBOT)


def smooth_trajectory(kin, rng, T=40, n_way=3):
    """A smooth random joint trajectory inside the limits and its FK keypoints."""
    way = kin.sample(rng, n_way, margin=0.15)
    s = np.linspace(0, n_way - 1, T)
    u = np.stack([np.interp(s, np.arange(n_way), way[:, j]) for j in range(kin.n_act)], axis=1)
    return u, kin.fk(u)


def test_couplings_fold_into_actuated_joints(kin):
    assert kin.n_act == 13 and len(kin.chain_joint_names) == 18
    u = kin.rest.copy()
    u[kin.joint_names.index("index_prox")] = 0.5
    q = kin.qpos(u)
    assert q[kin.model.joint("index_dist").qposadr[0]] == pytest.approx(1.1 * 0.5 + 0.05)
    # the coupled joint's range (0..1.8, offset 0.05, ratio 1.1) tightens its source's limit
    assert kin.upper[kin.joint_names.index("index_prox")] == pytest.approx((1.8 - 0.05) / 1.1)


@pytest.mark.parametrize("backend", ["mujoco", "torch"])
def test_coupled_jacobian_matches_finite_differences(kin, backend):
    rng = np.random.default_rng(3)
    if backend == "mujoco":
        mk = MujocoKinematics(kin)
        f = lambda u: mk.fk_jac(u)  # noqa: E731
    else:
        tk = TorchKinematics(kin)
        f = lambda u: tuple(None if a is None else a[0].numpy() for a in tk.fk_jac(torch.tensor(u[None])))  # noqa: E731
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny batches: threads only add overhead
    try:
        _fd_check(kin, rng, f)
    finally:
        torch.set_num_threads(threads)


def _fd_check(kin, rng, f):
    for u in kin.sample(rng, 3, margin=0.1):
        _, J = f(u)
        eps = 1e-6
        Jfd = np.zeros_like(J)
        for a in range(kin.n_act):
            du = np.zeros(kin.n_act)
            du[a] = eps
            Jfd[..., a] = (f(u + du)[0] - f(u - du)[0]) / (2 * eps)
        np.testing.assert_allclose(J, Jfd, atol=1e-8)
        # the finger's coupled distal joint contributes: the index tip moves more than with its proximal alone
        assert np.linalg.norm(J[2, :, kin.joint_names.index("index_prox")]) > 0.05


def test_torch_chain_matches_mujoco_fk(kin):
    rng = np.random.default_rng(4)
    u = kin.sample(rng, 16)
    tk = TorchKinematics(kin)
    x, _ = tk.fk_jac(torch.tensor(u), with_jac=False)
    np.testing.assert_allclose(x.numpy(), kin.fk(u), atol=1e-12)


def test_fk_ik_roundtrip_mujoco(kin):
    rng = np.random.default_rng(5)
    ik = MujocoIK(kin)
    U = kin.sample(rng, 12, margin=0.1)
    for u in U:
        x = kin.fk(u)
        q = ik.solve(x, u + rng.normal(0, 0.05, u.shape))
        assert np.all(q >= kin.lower) and np.all(q <= kin.upper)
        np.testing.assert_allclose(ik.fk(q), x, atol=1e-4)
        assert ik.last_residual.max() < 1e-4


def test_fk_ik_roundtrip_torch_batched(kin):
    rng = np.random.default_rng(6)
    U = kin.sample(rng, 16, margin=0.1)
    X = kin.fk(U)
    ik = TorchIK(kin)
    q, res = ik.solve(X, U + rng.normal(0, 0.05, U.shape))
    assert q.shape == (16, kin.n_act) and res.shape == (16, 6)
    np.testing.assert_allclose(kin.fk(q), X, atol=1e-4)
    assert np.median(res) < 1e-5 and res.max() < 1e-4


def test_solvers_agree(kin):
    rng = np.random.default_rng(7)
    U = kin.sample(rng, 6, margin=0.1)
    X = kin.fk(U)
    init = kin.clip(U + rng.normal(0, 0.1, U.shape))
    cfg = IKConfig(iterations=40, polish_iterations=20)
    mj, tq = MujocoIK(kin, cfg), TorchIK(kin, cfg)
    q_t, res_t = tq.solve(X, init)
    for k in range(len(U)):
        q_m = mj.solve(X[k], init[k])
        np.testing.assert_allclose(q_m, q_t[k], atol=1e-6)
        np.testing.assert_allclose(mj.last_residual, res_t[k], atol=1e-7)
    # and on an unreachable target (same iterations, the same answer)
    far = X[0] + np.array([0.0, 0.0, 2.0])
    q_m = mj.solve(far, init[0])
    q_t, _ = tq.solve(far[None], init[:1])
    np.testing.assert_allclose(q_m, q_t[0], atol=1e-6)


def test_rest_pull_acts_in_the_null_space_only(kin):
    """Two rest postures, one target: both reach it, and the redundant arm settles differently."""
    rng = np.random.default_rng(8)
    u = kin.sample(rng, 1, margin=0.2)[0]
    x = kin.fk(u)
    ik = MujocoIK(kin, IKConfig(rest_weight=0.3, iterations=150))
    q_a = ik.solve(x, u)
    elbow = kin.joint_names.index("arm3")
    kin_b = RobotKinematics.load(TEST_ROBOT)
    kin_b.rest = kin_b.rest.copy()
    kin_b.rest[elbow] = kin.rest[elbow] + 1.5
    ik_b = MujocoIK(kin_b, IKConfig(rest_weight=0.3, iterations=150))
    q_b = ik_b.solve(x, u)
    assert ik.last_residual.max() < 1e-4 and ik_b.last_residual.max() < 1e-4
    assert abs(q_b[elbow] - q_a[elbow]) > 0.05


def test_unreachable_target_is_reported(kin):
    rng = np.random.default_rng(9)
    u, kp = smooth_trajectory(kin, rng, T=20)
    kp = kp.copy()
    kp[8:12] += np.array([0.0, 0.0, 1.5])  # 1.5 m above: beyond the arm's reach
    kp[15, 2] = kp[15, 0] + 1.8 * (kp[15, 2] - kp[15, 0])  # index tip far beyond the finger's length
    out = retarget(kp, kin, solver="mujoco", q_init=u[0])
    assert out.reachable.tolist() == [t not in (8, 9, 10, 11, 15) for t in range(20)]
    segs = out.feasibility["unreachable_segments"]
    assert [(s["start"], s["stop"]) for s in segs] == [(8, 12), (15, 16)]
    assert segs[0]["max_mm"] > 500 and 10 < segs[1]["max_mm"] < 150
    assert out.feasibility["n_reachable"] == 15
    # the cause: the wrist alone cannot get 1.5 m up (the arm), but it can where only a finger is too short
    assert [s["cause"] for s in segs] == ["arm", "hand"]
    assert out.arm_reachable.tolist() == [t not in (8, 9, 10, 11) for t in range(20)]
    rep = out.feasibility
    assert rep["n_out_of_arm_reach"] == 4 and rep["n_hand_shape_limited"] == 1
    assert rep["arm_reachable_fraction"] == pytest.approx(16 / 20)
    assert rep["reachable_fraction_at_mm"]["10"] == pytest.approx(15 / 20)
    assert np.all(out.q >= kin.lower - 1e-6) and np.all(out.q <= kin.upper + 1e-6)


@pytest.mark.parametrize("solver", ["mujoco", "torch"])
def test_retarget_trajectory_reaches_fk_targets(kin, solver):
    rng = np.random.default_rng(10)
    u, kp = smooth_trajectory(kin, rng, T=16)
    out = retarget(kp.astype(np.float32), kin, solver=solver, config=IKConfig(restarts=2), chunks=2, q_init=u[0])
    assert out.q.shape == (16, 13) and out.q.dtype == np.float32
    assert out.residuals.shape == (16, 6) and out.residuals.dtype == np.float32
    assert out.reachable.all(), out.feasibility
    assert out.feasibility["residual_median_mm"] < 1.0
    assert out.joint_names == kin.joint_names
    # started on the true branch, the warm start follows it without a branch flip (within the first
    # chunk); the rest pull moves the redundant arm along its null space more than the true path does
    assert np.abs(np.diff(out.q[:8], axis=0)).max() < 1.0


def test_cold_started_trajectory_is_reached(kin):
    rng = np.random.default_rng(12)
    u, kp = smooth_trajectory(kin, rng, T=8)
    out = retarget(kp, kin, solver="mujoco", config=IKConfig(restarts=4))
    assert out.reachable.all(), out.feasibility


def test_nan_keypoints(kin):
    rng = np.random.default_rng(11)
    u, kp = smooth_trajectory(kin, rng, T=10)
    kp = kp.copy()
    kp[0] = np.nan  # no hand in the first frame
    kp[4] = np.nan
    kp[6, 5] = np.nan  # the pinky alone missing
    for solver in ("mujoco", "torch"):
        out = retarget(kp, kin, solver=solver, config=IKConfig(restarts=1), q_init=None)
        assert np.isnan(out.residuals[0]).all() and np.isnan(out.residuals[4]).all()
        assert not out.reachable[0] and not out.reachable[4]
        np.testing.assert_array_equal(out.q[4], out.q[3])  # held
        np.testing.assert_array_equal(out.q[0], out.q[1])  # backfilled
        assert np.isnan(out.residuals[6, 5]) and out.reachable[6]
        assert np.isfinite(out.q).all()


def test_feasibility_report_numbers():
    res = np.array([[0.001] * 6, [0.02] + [0.001] * 5, [np.nan] * 6])
    rep = feasibility_report(res, 0.01)
    assert rep["n_frames"] == 3 and rep["n_with_targets"] == 2 and rep["n_reachable"] == 1
    assert rep["unreachable_segments"] == [{"start": 1, "stop": 2, "max_mm": 20.0, "worst_site": 0}]
    assert rep["reachable_fraction_at_mm"] == {"10": 0.5, "20": 1.0, "30": 1.0}
    assert "arm_reachable_fraction" not in rep
    rep = feasibility_report(res, 0.01, arm_reachable=np.array([True, False, False]))
    assert rep["unreachable_segments"][0]["cause"] == "arm"
    assert rep["arm_reachable_fraction"] == 0.5 and rep["n_out_of_arm_reach"] == 1 and rep["n_hand_shape_limited"] == 0
    with pytest.raises(ConfigError, match=r"arm_reachable has shape \(2,\), expected \(3,\)"):
        feasibility_report(res, 0.01, arm_reachable=np.ones(2, bool))


def test_errors_name_what_exists(tmp_path):
    text = TEST_ROBOT.read_text().replace("[wrist, thumb_tip", "[wristt, thumb_tip")
    (tmp_path / "r.yaml").write_text(text)
    (tmp_path / "ik_test_robot.xml").write_text((ASSETS / "ik_test_robot.xml").read_text())
    with pytest.raises(ConfigError, match=r"keypoint site 'wristt' is not a site of ik_test_robot.xml; sites: \['wrist'"):
        RobotKinematics.load(tmp_path / "r.yaml")
    with pytest.raises(ConfigError, match="unknown solver 'scipy'"):
        retarget(np.zeros((2, 6, 3)), TEST_ROBOT, solver="scipy")
    with pytest.raises(ConfigError, match=r"expected keypoints of shape \(None, 6, 3\), got \(2, 5, 3\)"):
        retarget(np.zeros((2, 5, 3)), TEST_ROBOT)


def test_robot_view_is_the_fk_of_the_ik_per_episode(kin):
    from dppipe.robot.ik import robot_view

    rng = np.random.default_rng(3)
    _, a = smooth_trajectory(kin, rng, T=12)  # reachable: the robot's view is the trajectory itself
    _, b = smooth_trajectory(kin, rng, T=10)
    b_far = b.copy()
    b_far[:, 1:] *= 1.5  # fingertips half again as far from the origin: not this hand's shape
    kp = np.concatenate([a, b_far])
    kp[3] = np.nan  # a frame without a hand
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]  # the keypoints' world in the robot's frame
    world = kp - T[:3, 3]
    rv = robot_view(world, kin, T, episode_ends=np.array([12, 22]), config=IKConfig(restarts=2))
    assert rv.shape == kp.shape and np.isnan(rv[3]).all() and np.isfinite(np.delete(rv, 3, axis=0)).all()
    err_a = np.linalg.norm(rv[:12] - world[:12], axis=-1)
    assert np.nanmedian(err_a) < 1e-3  # reachable frames map onto themselves
    err_b = np.linalg.norm(rv[12:] - world[12:], axis=-1)[:, 1:]
    assert np.median(err_b) > 5e-3  # what the hand cannot take is replaced by what it can
    # and it is reachable: the robot's view of the robot's view is itself
    again = robot_view(rv[12:], kin, T, config=IKConfig(restarts=2))
    assert np.median(np.linalg.norm(again - rv[12:], axis=-1)) < 2e-3
