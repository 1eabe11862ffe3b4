"""Deploy on the simulated robot: the closed loop with a tiny random policy, determinism, perception,
open-loop replay, the Wilson interval and the results table, and the deploy stage in a store."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from dppipe.errors import ConfigError
from dppipe.policy.inference import PolicyRunner
from dppipe.policy.language import hashed_embed
from dppipe.policy.model import PointPolicy, PolicyConfig
from dppipe.sim.deploy import (
    DeployConfig, Perception, Protocol, evaluate, replay, results_table, run_trial, trial_seed,
    wilson_interval,
)
from dppipe.sim.env import RobotEnv

RES = (128, 72)
TINY = dict(n_layer=1, n_head=2, n_embd=16, pointnet_width=16, horizon=4)


def tiny_model(arch="dpp", contact=True, seed=0, frame="world"):
    torch.manual_seed(seed)
    m = PointPolicy(PolicyConfig(arch=arch, use_contact=contact, frame=frame, **TINY))
    m.set_normalisation([0.0, 0.05, 0.55], [0.15])
    return m.eval()


def tiny_policy(arch="dpp", contact=True):
    return PolicyRunner(tiny_model(arch, contact), hashed_embed)


# --- statistics and the table ------------------------------------------------------------------------


def test_wilson_interval_known_values():
    z2 = 1.959963984540054**2
    lo, hi = wilson_interval(0, 24)
    assert lo == 0.0 and hi == pytest.approx(z2 / (24 + z2), abs=1e-12)  # closed form at k = 0
    lo, hi = wilson_interval(24, 24)
    assert hi == 1.0 and lo == pytest.approx(24 / (24 + z2), abs=1e-12)
    lo, hi = wilson_interval(5, 10)
    assert (round(lo, 4), round(hi, 4)) == (0.2366, 0.7634)  # the textbook value
    lo, hi = wilson_interval(12, 24)
    assert lo + hi == pytest.approx(1.0)  # symmetric about 1/2
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ConfigError, match="successes must be in 0..3"):
        wilson_interval(4, 3)


def test_results_table_paper_layout():
    md, table = results_table({"dpp": {"bottle": (23, 24), "box": (18, 24)}, "point-policy": {"bottle": (0, 24), "box": (1, 24)}},
                              ["bottle", "box"])
    lines = md.splitlines()
    assert lines[0] == "| Method | Bottle | Box | Avg. |"
    assert lines[2].startswith("| dpp | 95.8 [")
    assert table["columns"] == ["bottle", "box", "avg"]
    row = table["rows"][0]
    assert row["method"] == "dpp"
    assert row["cells"]["box"]["rate"] == pytest.approx(0.75)
    assert row["avg"]["rate"] == pytest.approx((23 / 24 + 18 / 24) / 2)
    assert row["avg"]["trials"] == 48
    lo, hi = row["cells"]["bottle"]["ci95"]
    assert lo < 23 / 24 < hi


def test_protocol_validates():
    with pytest.raises(ValueError, match="cells must be in 0..3"):
        Protocol(cells=(4,))
    with pytest.raises(ValueError, match="unknown task 'pick-place/mug'"):
        Protocol(objects=("mug",))
    assert trial_seed(0, 1, 2, 3) == trial_seed(0, 1, 2, 3) != trial_seed(0, 1, 2, 4)


# --- the closed loop ---------------------------------------------------------------------------------


def test_short_episode_runs_with_a_tiny_policy():
    env = RobotEnv("pick-place", "ball", cell=1, seed=3, resolution=RES)
    q0 = env.qpos()
    cfg = DeployConfig(timeout_s=1.0, resolution=RES, policy_fps=20.0)
    res = run_trial(tiny_policy(), env, cfg, seed=3, record=True)
    assert res.steps == 20 and res.reason == "timeout" and not res.success
    assert res.policy_calls == 5  # a 4-step chunk at 20 fps: re-plan every 4 control steps
    assert np.isfinite(res.ik_residual_mm)
    assert len(res.frames) == 20 and res.frames[0].shape == (RES[1], RES[0], 3)
    assert not np.allclose(env.qpos(), q0)  # the IK targets moved the robot
    assert 0 < res.closest_mm < 1000 and res.lift_mm > -5  # graded progress: the approach, the lift


def test_trace_keeps_each_control_steps_command_robot_and_target():
    from dppipe.sim import world as W

    cfg = DeployConfig(timeout_s=0.5, resolution=RES, policy_fps=20.0)
    plain = run_trial(tiny_policy(), RobotEnv("pick-place", "ball", cell=1, seed=3, resolution=RES), cfg, seed=3)
    env = RobotEnv("pick-place", "ball", cell=1, seed=3, resolution=RES)
    res = run_trial(tiny_policy(), env, cfg, seed=3, trace=True)
    assert plain.trace is None and (res.steps, res.closest_mm) == (plain.steps, plain.closest_mm)  # tracing changes nothing
    tr = res.trace
    assert {k: v.shape for k, v in tr.items()} == {"commanded": (10, 6, 3), "robot": (10, 6, 3), "target": (10, 3),
                                                   "grip": (10, 5), "touch": (10, 6), "t": (10,), "up": (3,)}
    # heights along `up` differ as the world's z does: the ball against the wrist
    wrist = env.data.site_xpos[env._sites[0]]
    ball_z = W.object_position(env.model, env.data, env.target)[2]
    assert (tr["target"][-1] - tr["robot"][-1, 0]) @ tr["up"] == pytest.approx(ball_z - wrist[2], abs=1e-5)
    np.testing.assert_allclose(tr["t"], np.arange(1, 11) * 0.05, atol=1e-6)
    np.testing.assert_allclose(tr["robot"][-1], env.keypoints(), atol=1e-6)
    ball = W.to_cam(env.T_cam_from_mj, W.object_position(env.model, env.data, env.target)[None])[0]
    np.testing.assert_allclose(tr["target"][-1], ball, atol=1e-6)
    mid = tr["robot"][:, 1:3].mean(1)
    assert np.linalg.norm(mid - tr["target"], axis=1).min() * 1e3 == pytest.approx(res.closest_mm, rel=1e-4)
    assert np.linalg.norm(tr["commanded"] - tr["robot"], axis=-1).max() < 0.3  # targets near the hand they move


def test_target_frame_policy_gets_the_first_observations_target_centroid():
    from dppipe.errors import ConfigError
    from dppipe.policy.dataset import scene_origin

    seen = []

    class Spy(PolicyRunner):
        def predict(self, **obs):
            seen.append((obs["origin"], obs["obj_points"], obs["obj_valid"]))
            return super().predict(**obs)

    pol = Spy(tiny_model(frame="target"), hashed_embed)
    assert pol.needs_origin and not tiny_policy().needs_origin
    env = RobotEnv("pick-place", "ball", cell=2, seed=4, resolution=RES)
    cfg = DeployConfig(timeout_s=0.6, resolution=RES, policy_fps=20.0, perception="privileged")
    res = run_trial(pol, env, cfg, seed=4)
    assert res.policy_calls == len(seen) == 3
    first = scene_origin(seen[0][1], seen[0][2])
    assert first is not None and np.linalg.norm(first - env.keypoints()[0]) > 0.02  # the ball, not the hand
    for o, _, _ in seen:  # one origin for the whole trial
        np.testing.assert_array_equal(o, first)
    with pytest.raises(ConfigError, match="frame 'target'.*pass origin"):
        pol.batch(instruction="pick the ball", obj_names=["ball"], obj_points=seen[0][1][:1], hand=env.keypoints())


def test_same_seed_same_result_and_ensemble():
    cfg = DeployConfig(timeout_s=0.6, resolution=RES, control="ensemble", replan_every=3, policy_fps=20.0)
    out = []
    for _ in range(2):
        env = RobotEnv("pick-place", "box", cell=0, seed=11, resolution=RES)
        r = run_trial(tiny_policy(), env, cfg, seed=11)
        out.append((r.steps, r.policy_calls, env.qpos(), env.keypoints()))
    assert out[0][0] == out[1][0] == 12 and out[0][1] == 4
    np.testing.assert_array_equal(out[0][2], out[1][2])
    np.testing.assert_array_equal(out[0][3], out[1][3])


def test_evaluate_protocol_is_deterministic(tmp_path):
    pol = tiny_policy("point-policy", contact=False)  # no contact head: IK without closing offsets
    proto = Protocol(objects=("ball", "towel"), cells=(0, 3), trials_per_cell=1, seed=5)
    cfg = DeployConfig(timeout_s=0.3, resolution=RES, perception="depth")
    a = evaluate(pol, proto, cfg, videos=1, video_dir=tmp_path)
    b = evaluate(pol, proto, cfg)
    assert a.objects == ["ball", "towel"] and list(a.cell) == [0, 3, 0, 3] and list(a.object_index) == [0, 0, 1, 1]
    for k in ("success", "seed", "steps", "policy_calls", "ik_residual_mm"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert a.counts() == {"ball": (0, 2), "towel": (0, 2)}
    (name, path), = a.videos.items()
    assert name.startswith("rollout_ball_cell0_trial0") and os.path.getsize(path) > 0


def test_perception_modes_agree():
    env = RobotEnv("multi-object", "ball", cell=2, seed=1, resolution=(320, 180))
    clouds = {}
    assert Perception(env, "depth").names == ["ball", "bowl"]  # what the instruction names, target first
    for mode in ("stereo", "depth", "privileged"):
        pts, ok = Perception(env, mode, seed=0, names=env.object_names)()
        assert pts.shape == (4, 128, 3) and pts.dtype == np.float32
        clouds[mode] = (pts, ok)
    true = env.object_positions()
    for mode, (pts, ok) in clouds.items():
        assert ok[0], mode  # the target is seen in every mode
        err = np.linalg.norm(pts[0].mean(0) - true[0])
        assert err < 0.03, (mode, err)  # a visible-side cloud sits within a radius of the centre
    from dppipe.vision.depth import chamfer_mm

    # SGBM at 320 px: one pixel of disparity is ~2.5 cm of depth at 0.6 m
    assert chamfer_mm(clouds["stereo"][0][0], clouds["depth"][0][0]) < 20.0


def test_camera_frame_keypoints_map_onto_the_robot_model():
    """The frames deploy chains: the sim's camera-frame keypoints, through T_base_from_cam, are the robot
    model's FK of its joint state (no frame error between perception, the policy and the IK)."""
    from dppipe.robot.kinematics import RobotKinematics, transform_points
    from dppipe.sim.deploy import _Robot

    env = RobotEnv("pick-place", "ball", cell=2, seed=4, resolution=RES)
    u = env.rest_ctrl()
    u[3] -= 0.4  # bend the elbow, curl the index
    u[env.actuated_joints.index("index_mcp")] = 0.6
    for _ in range(40):
        env.step(u)
    robot = _Robot(env, DeployConfig(resolution=RES))
    kin = RobotKinematics.from_manifest(env.robot, env.robot.model_path())
    np.testing.assert_allclose(transform_points(robot.T_base_from_cam, env.keypoints()), kin.fk(env.qpos()), atol=2e-3)
    # and the IK of those keypoints from rest lands on them
    q = robot.ik.solve(transform_points(robot.T_base_from_cam, env.keypoints()), kin.rest)
    assert robot.ik.last_residual.max() < 1e-3
    # the config's grip latch reaches the force injector
    assert not robot.inject.latch and _Robot(env, DeployConfig(resolution=RES, grip_latch=True), kin).inject.latch


def test_home_moves_the_robot_to_the_start_keypoints():
    from dppipe.sim.deploy import _Robot, home

    env = RobotEnv("pick-place", "ball", cell=0, seed=6, resolution=RES)
    goal = env.keypoints() + np.array([0.04, -0.03, 0.02])  # the rest hand, moved 5.4 cm
    robot = _Robot(env, DeployConfig(resolution=RES))
    home(env, robot, goal, seconds=0.5)
    assert np.linalg.norm(env.keypoints() - goal, axis=1).max() < 0.01
    cfg = DeployConfig(resolution=RES, timeout_s=0.2, policy_fps=20.0, start_keypoints=tuple(map(tuple, goal)))
    res = run_trial(tiny_policy(), RobotEnv("pick-place", "ball", cell=0, seed=6, resolution=RES), cfg, seed=6)
    assert res.steps == 4  # homing is not timed
    with pytest.raises(ValueError, match="start_keypoints must be six"):
        DeployConfig(start_keypoints=((0.0, 0.0, 0.5),))


# --- open-loop replay ----------------------------------------------------------------------------------


def test_replay_follows_reachable_keypoints():
    env = RobotEnv("pick-place", "bottle", cell=0, seed=2, resolution=RES)
    start = env.keypoints()
    T = 20
    drift = np.linspace(0, 1, T)[:, None, None] * np.array([0.03, 0.02, 0.0])
    kp = start[None] + drift  # the rest hand slid 3.6 cm, 30 fps
    res = replay(env, kp, np.zeros((T, 5), np.uint8), fps=30.0, approach_s=0.2, hold_s=0.5, trace=True)
    assert res.reason in ("demo-end", "success") and res.ik_residual_mm < 2.0
    assert np.linalg.norm(env.keypoints()[0] - kp[-1, 0]) < 0.01  # the wrist got there
    tr = res.trace  # the run's log as run_trial keeps it: every control step, the last one where the robot is
    assert len(tr["t"]) == res.steps and tr["robot"].shape == (res.steps, 6, 3) and not tr["grip"].any()
    np.testing.assert_allclose(tr["robot"][-1], env.keypoints(), atol=1e-6)
    np.testing.assert_allclose(tr["commanded"][-1], kp[-1], atol=1e-6)  # the hold keeps the last frame
    with pytest.raises(ConfigError, match="replay: keypoints must be"):
        replay(env, kp[:, :5], np.zeros((T, 5)), fps=30.0)


def test_the_loops_ik_takes_the_deploy_settings_and_still_tracks():
    """DeployConfig's IK fields reach the online solver; with a stall of 1 the loop still follows reachable
    keypoints (each control step starts from the last solution) while iterating less than the reference."""
    from dppipe.sim.deploy import _Robot

    cfg = DeployConfig(ik_iterations=7, ik_polish_iterations=4, ik_stall_iterations=1)
    c = cfg.ik_config()
    assert (c.iterations, c.polish_iterations, c.stall_iterations) == (7, 4, 1)
    its = {}
    for stall in (1, 10):
        env = RobotEnv("pick-place", "bottle", cell=0, seed=2, resolution=RES)
        robot = _Robot(env, DeployConfig(ik_stall_iterations=stall))
        assert robot.ik.config.stall_iterations == stall
        start = env.keypoints()
        kp = start[None] + np.linspace(0, 1, 20)[:, None, None] * np.array([0.03, 0.02, 0.0])
        res = replay(env, kp, np.zeros((20, 5), np.uint8), fps=30.0, approach_s=0.2, hold_s=0.5,
                     cfg=DeployConfig(ik_stall_iterations=stall))
        assert res.ik_residual_mm < 2.0 and np.linalg.norm(env.keypoints()[0] - kp[-1, 0]) < 0.01
        robot.ik.solve(np.asarray(kp[-1]) + 0.2, robot.q)  # an unreachable target: the solve ends by stalling
        its[stall] = robot.ik.last_iterations
        env.close()
    assert its[1] < its[10]


# --- the stage ---------------------------------------------------------------------------------------


def test_deploy_stage_in_a_store(tmp_path):
    from dppipe.manifest import Frozen
    from dppipe.policy.train import WEIGHTS, save_policy
    from dppipe.run import run_stage
    from dppipe.stage import ArraySpec, Outputs, Stage, register, unregister
    from dppipe.store import Store

    weights = tmp_path / WEIGHTS
    save_policy(tiny_model(), weights, {})

    class _P(Frozen):
        pass

    class FakeTrain(Stage):  # shaped like the train stage's artifact
        name, version, Params, mode = "t_policy", "1", _P, "set"
        slots = {}

        def outputs(self, p):
            return {"history": ArraySpec("float32", ("S", 3))}

        def run(self, ctx):
            return Outputs(arrays={"history": np.zeros((1, 3), np.float32)}, attrs={"language": "hashed"},
                           files={WEIGHTS: str(weights)})

    register(FakeTrain)
    try:
        store = Store(tmp_path / "cache")
        pk = run_stage(store, "t_policy", {})
        params = {"objects": ["ball"], "cells": [1], "trials_per_cell": 1, "timeout_s": 0.4, "resolution": list(RES),
                  "videos": 1, "policy_fps": 20.0}
        key = run_stage(store, "deploy", params, inputs={"policy": pk})
        art = store.open("deploy", key)
        assert art.array("success").tolist() == [False]
        assert art.array("steps").tolist() == [8] and art.array("cell").tolist() == [1]
        assert art.attrs["table_markdown"].splitlines()[0] == "| Method | Ball | Avg. |"
        assert art.attrs["table"]["rows"][0]["method"] == "dpp"
        (video,) = art.attrs["videos"]
        assert art.file_path(video).stat().st_size > 0
        assert run_stage(store, "deploy", params, inputs={"policy": pk}) == key  # a cache hit
    finally:
        unregister("t_policy")


def test_replay_demo_sets_the_scene_from_ground_truth(tmp_path):
    """A ground_truth.zarr shaped like the synthesizer's: the robot scene starts from its object poses."""
    import zarr

    from dppipe.sim.deploy import env_for_demo, load_demo, replay_demo

    env = RobotEnv("pick-place", "ball", cell=2, seed=0, resolution=RES)
    T_cam_from_mj = env.T_cam_from_mj
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.05, 0.035]  # MuJoCo world: between the cells, resting on the table
    T = 10
    g = zarr.open_group(str(tmp_path / "ep" / "ground_truth.zarr"), mode="w")
    g.create_array("keypoints", data=np.repeat(env.keypoints()[None], T, 0).astype(np.float32))
    g.create_array("contacts", data=np.zeros((T, 5), np.uint8))
    g.create_array("object_poses", data=np.repeat((T_cam_from_mj @ pose)[None, None], T, 0).astype(np.float32))
    g.attrs.update({"names": ["ball"], "target": "ball", "task": "pick-place", "cell": 2, "fps": 30.0, "success": True})
    env.close()
    demo = load_demo(tmp_path / "ep")
    env2 = env_for_demo(demo, RES)
    from dppipe.sim import world as W

    np.testing.assert_allclose(W.object_position(env2.model, env2.data, "ball")[:2], [0.0, 0.05], atol=2e-3)
    res = replay_demo(tmp_path / "ep", DeployConfig(resolution=RES), approach_s=0.1, hold_s=0.2)
    assert res.reason == "demo-end" and not res.success and res.tracking_mm < 5.0
    # another trajectory of the same demonstration (what extraction made of it) replaces the ground truth's
    with pytest.raises(ConfigError, match="no frame with all six keypoints"):
        replay_demo(tmp_path / "ep", DeployConfig(resolution=RES), keypoints=np.full((T + 3, 6, 3), np.nan))
    with pytest.raises(ConfigError, match="12 frames of keypoints but 10 of contacts"):
        replay_demo(tmp_path / "ep", DeployConfig(resolution=RES), keypoints=np.zeros((12, 6, 3)),
                    contacts=np.zeros((10, 5)))
    with pytest.raises(ConfigError, match="not a synthesized ground truth"):
        load_demo(tmp_path / "nothing")


# --- the hand token and the start ------------------------------------------------------------------------


class _Recorder:
    """A policy stand-in: records the hand it is shown and asks to move the hand 2 cm along x per chunk."""

    def __init__(self, start_hand=None):
        self.cfg = PolicyConfig(**TINY)
        self.start_hand = start_hand
        self.hands = []

    def predict(self, *, hand, **_):
        from dppipe.policy.inference import Chunk

        self.hands.append(np.array(hand[-1]))
        H = self.cfg.horizon
        step = np.linspace(0.005, 0.02, H)[:, None, None] * np.array([1.0, 0.0, 0.0])
        return Chunk((hand[-1][None] + step).astype(np.float32), np.zeros((H, 5), np.float32))


def test_hand_history_commanded_feeds_the_plan_and_fk_the_robot():
    cfgs = {h: DeployConfig(timeout_s=0.6, resolution=RES, policy_fps=20.0, hand_history=h, start="rest")
            for h in ("fk", "commanded")}
    seen = {}
    for h, cfg in cfgs.items():
        pol = _Recorder()
        env = RobotEnv("pick-place", "ball", cell=0, seed=2, resolution=RES)
        run_trial(pol, env, cfg, seed=2)
        seen[h] = np.stack(pol.hands)  # (calls, 6, 3)
    assert len(seen["fk"]) == len(seen["commanded"]) == 3
    np.testing.assert_allclose(seen["fk"][0], seen["commanded"][0])  # both start from the robot's FK at rest
    # commanded: each call sees exactly where the last chunk ended (2 cm further along x every call)
    np.testing.assert_allclose(np.diff(seen["commanded"][:, :, 0], axis=0), 0.02, atol=1e-6)
    # fk: the robot's own keypoints, which lag the plan and do not keep its shape exactly
    assert not np.allclose(seen["fk"][1:], seen["commanded"][1:], atol=1e-3)


def test_hand_history_fk_plus_residual_is_the_fk_moved_by_the_ik_residual():
    """fk+residual: the robot's FK plus what its IK could not reach of the last command, so a hand the robot
    cannot shape is seen as the commanded one where the robot tracks it."""
    class Spread(_Recorder):  # asks for a hand spread wider than this one can be (an unreachable shape)
        def predict(self, *, hand, **kw):
            ch = super().predict(hand=hand, **kw)
            kp = ch.keypoints.copy()
            kp[:, 1:] += 0.5 * (kp[:, 1:] - kp[:, :1])
            ch.keypoints = kp if len(self.hands) == 1 else ch.keypoints
            return ch

    seen = {}
    for h in ("fk", "fk+residual", "commanded"):
        pol = Spread()
        env = RobotEnv("pick-place", "ball", cell=0, seed=2, resolution=RES)
        cfg = DeployConfig(timeout_s=0.6, resolution=RES, policy_fps=20.0, hand_history=h, start="rest")
        run_trial(pol, env, cfg, seed=2)
        seen[h] = np.stack(pol.hands)  # (calls, 6, 3)
    np.testing.assert_allclose(seen["fk+residual"][0], seen["fk"][0])  # at rest nothing was commanded yet
    gap = lambda a: np.linalg.norm(a - seen["commanded"][1:], axis=-1).max()  # noqa: E731
    # nearer the commanded hand than the bare FK, but not equal to it: the robot lags the plan
    assert gap(seen["fk+residual"][1:]) < 0.5 * gap(seen["fk"][1:])
    assert gap(seen["fk+residual"][1:]) > 1e-4


def test_start_demonstrations_homes_to_the_checkpoints_first_hand():
    from dppipe.sim.deploy import start_pose

    env = RobotEnv("pick-place", "ball", cell=0, seed=6, resolution=RES)
    goal = env.keypoints() + np.array([0.04, -0.03, 0.02])
    pol = _Recorder(start_hand=goal)
    assert start_pose(pol, DeployConfig(resolution=RES, start="rest")) is None
    np.testing.assert_allclose(start_pose(pol, DeployConfig(resolution=RES)), goal)  # the default
    assert start_pose(_Recorder(start_hand=np.zeros(7)), DeployConfig(resolution=RES)) is None  # joint angles: rest
    cfg = DeployConfig(resolution=RES, timeout_s=0.2, policy_fps=20.0, hand_history="commanded")
    run_trial(pol, env, cfg, seed=6)
    np.testing.assert_allclose(pol.hands[0], goal)  # the first hand token is the start hand itself
    assert np.linalg.norm(env.keypoints()[0] - goal[0]) < 0.03  # and the robot went there


def test_frame_stride_of_the_checkpoint_stretches_the_chunk():
    pol = _Recorder()
    pol.frame_stride = 2  # each chunk step is 2 demonstration frames: 4 steps span 8 frames at 20 fps
    env = RobotEnv("pick-place", "ball", cell=1, seed=3, resolution=RES)
    res = run_trial(pol, env, DeployConfig(timeout_s=1.0, resolution=RES, policy_fps=20.0, start="rest"), seed=3)
    assert res.policy_calls == 3  # re-plan every 8 control steps instead of 4


def test_evaluation_progress_figures():
    """The graded progress that the deploy stage and bench/deploy.py both report: the median closest
    approach and the share of trials whose target rose more than 2 cm."""
    from dppipe.sim.deploy import Evaluation

    n = 4
    z = np.zeros(n, np.int64)
    ev = Evaluation(objects=["ball"], success=np.zeros(n, bool), object_index=z, cell=z, trial=np.arange(n), seed=z,
                    steps=z, policy_calls=z, ik_residual_mm=np.full(n, np.nan, np.float32),
                    tracking_mm=np.zeros(n, np.float32), reasons=["timeout"] * n, videos={},
                    closest_mm=np.array([10, 30, 50, 200], np.float32), lift_mm=np.array([0, 20, 21, 90], np.float32))
    assert ev.progress() == {"closest_mm_median": 40.0, "lifted_20mm_fraction": 0.5}
    assert ev.progress(lifted_mm=5.0)["lifted_20mm_fraction"] == 0.75


def test_grip_gate_lets_a_finger_close_only_near_the_seen_object_and_holds_it():
    from dppipe.sim.deploy import GripGate

    gate = GripGate(0.03)
    on = np.ones(5, bool)
    tips = np.zeros((5, 3))
    tips[:, 0] = [0.02, 0.05, 0.10, 0.10, 0.10]  # thumb 2 cm and index 5 cm from the point at the origin
    assert not gate(on, tips).any()  # nothing seen yet: nothing is near
    pts = np.full((4, 3), np.nan)
    pts[0] = 0.0
    gate.observe(pts)
    assert gate(on, tips).tolist() == [True, False, False, False, False]
    gate.observe(np.full((4, 3), np.nan))  # the hand hides the object: the last points stay
    tips[1, 0] = 0.025
    assert gate(on, tips).tolist() == [True, True, False, False, False]
    # once passed, a finger's bit follows the policy's while it stays on, wherever the object went ...
    gate.observe(np.array([[1.0, 1.0, 1.0]]))
    assert gate(on, tips).tolist() == [True, True, False, False, False]
    # ... and a bit the policy turns off has to pass again
    off_thumb = on.copy()
    off_thumb[0] = False
    assert gate(off_thumb, tips).tolist() == [False, True, False, False, False]
    assert gate(on, tips).tolist() == [False, True, False, False, False]


def test_grip_gate_keeps_the_grip_open_in_the_loop_until_the_hand_is_at_the_object():
    class Gripping(_Recorder):  # predicts contact everywhere, from the first chunk on
        def predict(self, **kw):
            ch = super().predict(**kw)
            ch.contact_prob = np.ones_like(ch.contact_prob)
            return ch

    grips = {}
    for gate in (None, 0.01):
        env = RobotEnv("pick-place", "ball", cell=0, seed=2, resolution=RES)
        cfg = DeployConfig(timeout_s=0.3, resolution=RES, policy_fps=20.0, start="rest", perception="depth",
                           observe="target", grip_gate_m=gate)
        grips[gate] = run_trial(Gripping(), env, cfg, seed=2, trace=True).trace["grip"]
    assert grips[None][-1].all()  # the policy's bits alone: the hand closes at rest, far from the ball
    assert not grips[0.01].any()  # gated: no fingertip came within 1 cm of the ball


def test_last_seen_keeps_an_object_out_of_sight_at_its_last_points():
    from dppipe.sim.deploy import LastSeen

    a, b = np.full((2, 4, 3), 1.0), np.full((2, 4, 3), 2.0)
    frames = iter([(a, np.array([True, False])), (b, np.array([False, False])), (b, np.array([True, False]))])
    seen = LastSeen(lambda: next(frames))
    pts, ok = seen()
    assert ok.tolist() == [True, False] and (pts[0] == 1.0).all()
    pts, ok = seen()  # the target hidden: its last points, still valid; the never-seen slot stays invalid
    assert ok.tolist() == [True, False] and (pts[0] == 1.0).all() and (pts[1] == 2.0).all()
    pts, ok = seen()  # back in sight: its new points
    assert ok.tolist() == [True, False] and (pts[0] == 2.0).all()
    assert (a == 1.0).all()  # the perception's own arrays are not written to


def test_a_policy_trained_with_object_memory_is_deployed_remembering(monkeypatch):
    from dppipe.sim import deploy as Dp

    made = []
    monkeypatch.setattr(Dp, "LastSeen", lambda perceive: made.append(perceive) or perceive)
    cfg = DeployConfig(timeout_s=0.2, resolution=RES, policy_fps=20.0)
    for memory in (False, True):
        env = RobotEnv("pick-place", "ball", cell=1, seed=3, resolution=RES)
        policy = tiny_policy()
        policy.object_memory = memory
        run_trial(policy, env, cfg, seed=3)
        env.close()
        assert len(made) == int(memory)
