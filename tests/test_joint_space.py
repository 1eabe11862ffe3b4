"""The joint-space baseline (the paper's VITRA adaptation): the same transformer on IK-retargeted robot
joints. Tokenize with a joints slot, a tiny model that overfits, a checkpoint round trip, and a short
deploy episode where the chunk drives the joints directly."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from dppipe.errors import ConfigError, StageError
from dppipe.policy.dataset import PolicyDataset
from dppipe.policy.language import hashed_embed
from dppipe.policy.model import PointPolicy, PolicyConfig
from dppipe.policy.synthetic import make_episode
from dppipe.policy.tokenize import tokenize

N_JOINTS = 13
TINY = dict(n_layer=1, n_head=2, n_embd=32, pointnet_width=16, horizon=4)


def _joints(ep, rng):
    """Smooth joint trajectories that follow the hand (a stand-in for IK output), a few unreachable."""
    T = ep.n_frames
    kp = np.nan_to_num(np.asarray(ep.keypoints, np.float64)).reshape(T, -1)
    W = rng.standard_normal((kp.shape[1], N_JOINTS)) * 2.0
    q = np.tanh(kp @ W).astype(np.float32)  # (T, 13) rad
    reach = np.ones(T, bool)
    reach[T // 2 : T // 2 + 3] = False
    return q, reach


def _episodes(n=3, T=24, seed=0):
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        ep = make_episode(rng, f"ep{i}", T=T, contacts=False, n_objects=1)
        ep.joints, ep.joints_valid = _joints(ep, rng)
        eps.append(ep)
    return eps


def test_tokenize_stores_joints_validity_and_per_joint_statistics():
    eps = _episodes()
    arrays, attrs = tokenize(eps, embed=hashed_embed, val_fraction=0.0)
    N = sum(e.n_frames for e in eps)
    assert arrays["joints"].shape == (N, N_JOINTS) and arrays["joints"].dtype == np.float32
    np.testing.assert_array_equal(arrays["joints"][:24], eps[0].joints)
    np.testing.assert_array_equal(arrays["joints_valid"][:24], eps[0].joints_valid & arrays["hand_valid"][:24])
    assert not arrays["joints_valid"][12:15].any()
    ok = arrays["joints_valid"]
    np.testing.assert_allclose(arrays["joint_mean"], arrays["joints"][ok].mean(0), atol=1e-5)
    np.testing.assert_allclose(arrays["joint_scale"], arrays["joints"][ok].std(0), atol=1e-5)
    assert attrs["n_joint_frames"] == int(ok.sum())
    # without joints nothing changes; joints for only some episodes are refused
    plain, _ = tokenize([make_episode(np.random.default_rng(1), "x", T=10)], embed=hashed_embed)
    assert "joints" not in plain
    mixed = _episodes(2)
    mixed[1].joints = None
    with pytest.raises(ConfigError, match=r"not for \['ep1'\]"):
        tokenize(mixed, embed=hashed_embed)


class _Art:
    """A read-only artifact stand-in: arrays, attrs, episode."""

    def __init__(self, stage, episode, arrays, attrs=None):
        self.stage, self.episode, self.key = stage, episode, f"{stage}-{episode}"
        self._a, self.attrs = arrays, attrs or {}

    def array(self, name):
        return self._a[name]

    def has(self, name):
        return name in self._a


def test_tokenize_stage_reads_the_joints_slot():
    from dppipe.stage import Context, check_outputs
    from stages.tokenize import Tokenize

    stage = Tokenize()
    p = stage.parse_params({"language": "hashed", "val_fraction": 0.0}, "test")
    eps = _episodes(2, T=12)
    names = [f"j{k}" for k in range(N_JOINTS)]
    hands = [_Art("hand_track", e.name, {"keypoints": e.keypoints, "valid": e.hand_valid}) for e in eps]
    sources = [_Art("ingest", e.name, {"T_world_from_cam": np.tile(np.eye(4), (12, 1, 1))},
                    {"sidecar": {"instruction": "pick up the ball"}}) for e in eps]
    joints = [_Art("ik_retarget", e.name, {"q": e.joints, "reachable": e.joints_valid},
                   {"joint_names": names, "robot": "openarm_inspire"}) for e in eps]
    ctx = Context(params=p, inputs={"hand": hands, "source": sources, "joints": joints}, episode=None, key="k")
    out = stage.run(ctx)
    check_outputs(stage, p, out)
    assert out.arrays["joints"].shape == (24, N_JOINTS)
    np.testing.assert_array_equal(out.arrays["joints"][12:], eps[1].joints)
    assert out.attrs["joint_names"] == names and out.attrs["robot"] == "openarm_inspire"
    # an episode without its retarget is an error naming it
    ctx = Context(params=p, inputs={"hand": hands, "source": sources, "joints": joints[:1]}, episode=None, key="k")
    with pytest.raises(StageError, match="ep1"):
        stage.run(ctx)
    # and without the slot the stage is unchanged
    ctx = Context(params=p, inputs={"hand": hands, "source": sources}, episode=None, key="k")
    out = stage.run(ctx)
    check_outputs(stage, p, out)
    assert "joints" not in out.arrays


def test_config_validates_the_action_space():
    assert PolicyConfig(arch="joint-space", action_dim=N_JOINTS).causal
    with pytest.raises(ValueError, match="no contact channel"):
        PolicyConfig(arch="joint-space", action_dim=N_JOINTS, use_contact=True)
    with pytest.raises(ValueError, match="action_dim must be 18"):
        PolicyConfig(arch="dpp", action_dim=N_JOINTS)


def test_joint_space_teacher_forcing_equals_rollout_fed_ground_truth():
    arrays, _ = tokenize(_episodes(2, T=12), embed=hashed_embed, val_fraction=0.0)
    ds = PolicyDataset(arrays, split="all", n_obs=2, horizon=4, action="joints")
    assert len(ds) == 24 - 2 * 3  # unreachable frames start no sample
    b, t = ds.batch(np.arange(0, 18, 3))
    assert b["hand_obs"].shape == (6, 2, N_JOINTS) and t["hand_fut"].shape == (6, 4, N_JOINTS)
    assert not t["fut_mask"].all()  # the unreachable frames are not targets
    torch.manual_seed(0)
    m = PointPolicy(PolicyConfig(arch="joint-space", action_dim=N_JOINTS, n_obs=2, **TINY)).eval()
    tf, loss = m(b, t)
    assert tf["hand"].shape == (6, 4, N_JOINTS) and tf["contact_logits"] is None and set(loss) == {"l1", "total"}
    for use_cache in (True, False):
        ar = m.generate(b, use_cache=use_cache, teacher=t)
        torch.testing.assert_close(ar["hand"], tf["hand"], atol=1e-5, rtol=1e-5)


def test_tiny_joint_space_model_overfits_and_round_trips(tmp_path):
    from dppipe.policy.inference import PolicyRunner
    from dppipe.policy.train import evaluate, load_policy, train

    arrays, _ = tokenize(_episodes(1, T=16), embed=hashed_embed, val_fraction=0.0)
    names = [f"j{k}" for k in range(N_JOINTS)]
    res = train(arrays, tmp_path / "run", arch="joint-space", sizes=TINY, steps=300, batch_size=16, lr=3e-3,
                warmup_steps=10, log_every=50, checkpoint_every=1000, language="hashed", joint_names=names)
    assert res.history["l1"][-1] < 0.02  # normalised units (per-joint standard deviations)
    model = load_policy(res.weights)
    assert model.cfg.arch == "joint-space" and model.cfg.action_dim == N_JOINTS
    np.testing.assert_allclose(model.act_mean.numpy(), arrays["joint_mean"])
    # the rollout on training frames lands near the joints (radians), far better than holding still
    ds = PolicyDataset(arrays, split="all", n_obs=1, horizon=4, action="joints")
    batch, tgt = ds.batch(np.arange(len(ds)))
    out = model.generate(batch)
    pred = model.denormalise_hand(out["hand"])
    gt = model.denormalise_hand(tgt["hand_fut"])
    hold = model.denormalise_hand(batch["hand_obs"][:, -1:].expand_as(tgt["hand_fut"]))
    m = tgt["fut_mask"][..., None].float()
    err = float(((pred - gt).abs() * m).sum() / (m.sum() * N_JOINTS))
    base = float(((hold - gt).abs() * m).sum() / (m.sum() * N_JOINTS))
    print(f"rollout L1 {err:.4f} rad, holding still {base:.4f} rad")
    assert err < 0.3 * base
    ev = evaluate(model, ds, n_samples=len(ds))
    assert ev["val_l1_rad"] == pytest.approx(err, rel=1e-4) and "val_l1_mm" not in ev
    runner = PolicyRunner.load(res.weights)
    assert runner.joint_names == names
    chunk = runner.predict(instruction="grasp the ball", obj_names=[], obj_points=None,
                           hand=arrays["joints"][0])
    assert chunk.keypoints is None and chunk.joints.shape == (4, N_JOINTS)


def test_joint_space_cannot_start_from_a_keypoint_checkpoint(tmp_path):
    from dppipe.policy.train import save_policy, train

    arrays, _ = tokenize(_episodes(1, T=8), embed=hashed_embed, val_fraction=0.0)
    kp_model = PointPolicy(PolicyConfig(arch="dpp", **TINY))
    save_policy(kp_model, tmp_path / "kp.safetensors", {})
    with pytest.raises(ConfigError, match="arch 'dpp'"):
        train(arrays, tmp_path / "run", arch="joint-space", init=tmp_path / "kp.safetensors", steps=1)
    plain = {k: v for k, v in arrays.items() if not k.startswith("joint")}
    with pytest.raises(StageError, match="lacks"):
        train(plain, tmp_path / "run2", arch="joint-space", sizes=TINY, steps=1)


def test_short_deploy_episode_drives_the_joints_directly():
    from dppipe.policy.inference import PolicyRunner
    from dppipe.sim.deploy import DeployConfig, run_trial
    from dppipe.sim.env import RobotEnv

    res_px = (128, 72)
    env = RobotEnv("pick-place", "ball", cell=1, seed=3, resolution=res_px)
    torch.manual_seed(0)
    model = PointPolicy(PolicyConfig(arch="joint-space", action_dim=len(env.actuated_joints), **TINY))
    model.set_normalisation([0.0, 0.05, 0.55], [0.15])
    model.set_action_normalisation(env.qpos(), np.full(len(env.actuated_joints), 0.3))
    policy = PolicyRunner(model.eval(), hashed_embed, joint_names=env.actuated_joints)
    cfg = DeployConfig(timeout_s=0.6, resolution=res_px, policy_fps=20.0)
    res = run_trial(policy, env, cfg, seed=3)
    assert res.steps == 12 and res.policy_calls == 3  # a 4-step chunk per call at 20 Hz
    assert np.isnan(res.ik_residual_mm)  # no IK ran
    q = env.qpos()
    assert np.isfinite(q).all()
    # the same again is the same result; a policy for other joints is refused
    env2 = RobotEnv("pick-place", "ball", cell=1, seed=3, resolution=res_px)
    res2 = run_trial(policy, env2, cfg, seed=3)
    np.testing.assert_array_equal(env2.qpos(), q)
    assert res2.steps == res.steps
    bad = PolicyRunner(model.eval(), hashed_embed, joint_names=list(reversed(env.actuated_joints)))
    with pytest.raises(ConfigError, match="acts on joints"):
        run_trial(bad, RobotEnv("pick-place", "ball", cell=1, seed=3, resolution=res_px), cfg, seed=3)
