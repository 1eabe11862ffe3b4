"""The robot model: loads from its manifest, idles stably, couplings hold, tip sites sit at the tips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from dppipe.robot.manifest import load_robot  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = ROOT / "manifests" / "robots" / "openarm_inspire.yaml"


@pytest.fixture(scope="module")
def robot():
    manifest, path = load_robot(MANIFEST)
    model = mujoco.MjModel.from_xml_path(str(path))
    return manifest, model


def test_manifest_names_exist_in_model(robot):
    manifest, model = robot
    for s in manifest.keypoint_sites:
        assert model.site(s).id >= 0
    for j in manifest.actuated_joints:
        assert model.joint(j).id >= 0
        act = model.actuator(manifest.actuators[j])
        assert act.trntype == mujoco.mjtTrn.mjTRN_JOINT and act.trnid[0] == model.joint(j).id
    assert model.nu == 13 and len(manifest.hand_joints) == 6
    hand_joints = [model.joint(i).name for i in range(model.njnt) if model.joint(i).name not in manifest.arm_joints]
    assert len(hand_joints) == 12
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and model.opt.impratio >= 10


def test_idle_10s_stable(robot):
    _, model = robot
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    wrist0 = data.site("wrist").xpos.copy()
    for _ in range(int(10.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()
    assert np.abs(data.qvel).max() < 1e-2
    assert np.linalg.norm(data.site("wrist").xpos - wrist0) < 5e-3


def test_couplings_hold_while_closing(robot):
    manifest, model = robot
    data = mujoco.MjData(model)
    targets = {"thumb_yaw": 1.2, "thumb_bend": 0.5, "index_mcp": 1.2, "middle_mcp": 1.0, "ring_mcp": 0.8, "pinky_mcp": 1.4}
    for j, q in targets.items():
        data.ctrl[model.actuator(manifest.actuators[j]).id] = q
    for _ in range(750):
        mujoco.mj_step(model, data)
    for c in manifest.couplings:
        expect = c.ratio * data.joint(c.source).qpos[0] + c.offset
        assert data.joint(c.joint).qpos[0] == pytest.approx(expect, abs=0.02), c.joint
    for j, q in targets.items():
        assert data.joint(j).qpos[0] == pytest.approx(q, abs=0.05), j


def test_fingertip_sites_at_fingertips(robot):
    manifest, model = robot
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for site in manifest.keypoint_sites[1:]:
        sid = model.site(site).id
        body = model.site_bodyid[sid]
        # the site is inside its segment's capsule, within 5 mm of the segment's far end,
        # and that segment is the last one of its chain (no child body)
        assert not any(model.body_parentid[b] == body for b in range(model.nbody) if b != body)
        geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
        assert geoms
        g = geoms[0]
        axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
        half, r = model.geom_size[g][1], model.geom_size[g][0]
        ends = [data.geom_xpos[g] + sign * axis * (half + r) for sign in (1.0, -1.0)]
        far_end = max(ends, key=lambda e: np.linalg.norm(e - data.xpos[body]))
        assert np.linalg.norm(data.site_xpos[sid] - far_end) < 5e-3, site
    # and the tips are where the public dimensions put them: index tip 32.1 + 45.3 mm past its MCP
    mcp = data.xpos[model.body("index_proximal").id]
    assert np.linalg.norm(data.site("index_tip").xpos - mcp) == pytest.approx(0.0321 + 0.0453 - 0.003, abs=1e-4)


def test_arm_tracks_a_target_moving_at_demonstration_speed():
    """A grasp-centre target circling at 0.4 m/s (IK per 20 Hz control step): the arm stays within a few mm
    of it at the end of each control period, and settles on it when it stops."""
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    from dppipe.sim.control import ArmIK, hand_rotation
    from dppipe.sim.env import RobotEnv

    env = RobotEnv("pick-place", "ball", cell=0, seed=0, resolution=(32, 18))
    ik = ArmIK(env.model, env.robot.arm_joints, rest=env.robot.rest_posture)
    arm = [env.actuated_joints.index(j) for j in env.robot.arm_joints]
    ctrl = env.rest_ctrl()
    R = hand_rotation([0, 0, -1.0], [0, 1, 0])
    site = env.model.site("grasp_center").id
    centre, r, speed = np.array([0.05, 0.03, 0.15]), 0.08, 0.4

    def path(th):
        return centre + r * np.array([np.cos(th), np.sin(th), 0.3 * np.sin(2 * th)])

    for _ in range(30):  # go to the start
        ctrl[arm], _ = ik.solve(env.data.qpos, path(0.0), R, q0=ctrl[arm], iters=30)
        env.step(ctrl)
    th, gaps = 0.0, []
    for k in range(1, 60):
        th += speed / r * min(1.0, k / 10) / 20  # speed up over 0.5 s, then 0.4 m/s
        target = path(th)
        ctrl[arm], _ = ik.solve(env.data.qpos, target, R, q0=ctrl[arm], iters=15)
        env.step(ctrl)
        gaps.append(np.linalg.norm(env.data.site_xpos[site] - target))
    gaps = np.array(gaps[10:]) * 1e3
    assert np.isfinite(env.data.qpos).all()
    assert np.median(gaps) < 3.0 and gaps.max() < 8.0, (np.median(gaps), gaps.max())
    for _ in range(10):
        env.step(ctrl)
    assert np.linalg.norm(env.data.site_xpos[site] - target) * 1e3 < 3.0
    assert np.abs(env.data.qvel).max() < 0.05
