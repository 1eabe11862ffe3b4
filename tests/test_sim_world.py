"""The simulated world: camera convention, success check, task registry, RobotEnv, the oracle, the human hand."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
mujoco = pytest.importorskip("mujoco")

from dppipe.errors import ConfigError  # noqa: E402
from dppipe.sim import world as W  # noqa: E402
from dppipe.sim.env import RobotEnv  # noqa: E402
from dppipe.sim.tasks import TaskSpec, get_task, register, task_names  # noqa: E402


def _scene(placements, agent="none", cam=None, human=None):
    sc = W.Scene(tuple(placements), agent=agent, camera=cam or W.Camera(width=96, height=54), human=human)
    m = mujoco.MjModel.from_xml_string(W.build_xml(sc))
    return sc, m, mujoco.MjData(m)


def test_camera_projection_matches_the_rendered_object():
    """A point in the OpenCV camera frame projects (K) onto the pixels MuJoCo renders it at."""
    cam = W.Camera(width=160, height=90)
    spec = W.DEFAULT_OBJECTS["ball"]
    sc, m, d = _scene([W.Placement(spec, 0.05, 0.04)], cam=cam)
    mujoco.mj_forward(m, d)
    p_cam = W.to_cam(cam.T_cam_from_mj(), d.xpos[m.body("ball").id])
    assert p_cam[2] > 0.2  # in front of the camera (OpenCV z forward)
    u, v, _ = cam.K() @ (p_cam / p_cam[2])
    r = mujoco.Renderer(m, cam.height, cam.width)
    r.enable_segmentation_rendering()
    r.update_scene(d, camera="ego_left")
    seg = r.render()
    r.close()
    ys, xs = np.nonzero((seg[..., 0] == m.geom("ball/ball").id) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)))
    assert len(xs) > 10
    assert abs(xs.mean() - u) < 1.0 and abs(ys.mean() - v) < 1.0
    # the right camera sits at +baseline along the left camera's x axis
    T = cam.T_cam_from_mj()
    assert np.allclose(W.to_cam(T, cam.right_pos()), [cam.baseline, 0, 0], atol=1e-9)
    sidecar = cam.sidecar_fields()
    assert sidecar["intrinsics"].fx == pytest.approx(525.0 * 160 / 1280)
    assert sidecar["stereo"].baseline() == pytest.approx(0.12)


def test_success_means_at_rest_inside_the_container():
    spec = W.DEFAULT_OBJECTS["box"]
    for xy, expect in ((W.CONTAINER_XY, True), (W.CELLS[0], False)):
        _, m, d = _scene([W.Placement(spec, float(xy[0]), float(xy[1]))])
        if expect:  # start it above the bowl's floor
            d.qpos[2] += 0.01
        for _ in range(400):
            mujoco.mj_step(m, d)
        assert W.in_container(m, d, "box") is expect


def test_task_registry_composes_and_refuses_duplicates():
    names = task_names()
    for cat in W.CATEGORIES:
        assert {f"pick-place/{cat}", f"multi-object/{cat}", f"novel/{cat}"} <= set(names)
    rng = np.random.default_rng(0)
    multi = get_task("multi-object/ball").sample(rng, cell=2)
    assert multi[0].spec.name == "ball" and multi[0].cell == 2 and len(multi) == 4
    assert sorted(p.cell for p in multi) == [0, 1, 2, 3]
    novel = get_task("novel/box").sample(rng, cell=1)[0].spec
    assert novel.category == "box" and novel.scale != 1.0
    with pytest.raises(ConfigError, match="already registered"):
        register(TaskSpec("pick-place/ball", "pick-place", "ball", lambda *a: []))
    with pytest.raises(ConfigError, match="registered: .*pick-place/ball"):
        get_task("pick-place/spoon")


def test_task_suites_load_and_name_registered_tasks():
    from pathlib import Path

    from dppipe.sim.tasks import load_suite

    files = sorted((Path(__file__).resolve().parents[1] / "manifests" / "tasks").glob("*.yaml"))
    assert {f.stem for f in files} >= {"pick_place", "multi_object", "novel"}
    for f in files:
        suite = load_suite(f)
        assert len(suite.trials()) == 5 * 4 * 6  # the paper's 24 trials per object
        for name, _, _ in suite.trials()[:3]:
            get_task(name)
    bad = f.parent / "__missing__.yaml"
    with pytest.raises(ConfigError):
        load_suite(bad)
    from dppipe.manifest import parse
    from dppipe.sim.tasks import TaskSuite

    with pytest.raises(ConfigError, match="spoon"):
        parse(TaskSuite, {"name": "x", "kind": "pick-place", "objects": ["spoon"]}, "suite.yaml")


def test_robot_env_api_and_idle_stability():
    env = RobotEnv("pick-place", "bottle", cell=1, seed=3, resolution=(64, 36))
    assert env.object_names[0] == "bottle" and env.instruction == "pick the bottle and place it in the bowl"
    kp0 = env.keypoints()
    assert kp0.shape == (6, 3) and (kp0[:, 2] > 0).all()  # in front of the camera
    rest = env.rest_ctrl()
    for _ in range(int(10 * 20)):  # 10 s at 20 Hz
        obs = env.step(rest)
    assert np.isfinite(env.data.qpos).all()
    assert np.abs(obs["keypoints"] - kp0).max() < 0.01
    assert np.abs(obs["qpos"][:7] - rest[:7]).max() < 0.05
    left, right = env.render_stereo()
    assert left.shape == right.shape == (36, 64, 3) and not np.array_equal(left, right)
    masks = env.masks()
    assert masks.shape == (1, 36, 64) and masks.sum() > 0
    assert env.depth().shape == (36, 64)
    assert env.sidecar().objects == ["bottle"]
    assert not env.success()
    with pytest.raises(ConfigError, match="ctrl must have shape"):
        env.step(np.zeros(3))
    env.close()


def test_oracle_picks_and_places_the_ball():
    from dppipe.sim.oracle import run_oracle

    env = RobotEnv("pick-place", "ball", cell=0, seed=0, resolution=(32, 18))
    step, seen = env.step, []

    def logged(ctrl, *a, **k):  # which parts of the hand touch the ball, and how high it is, per control step
        out = step(ctrl, *a, **k)
        seen.append((env.touching(), W.object_position(env.model, env.data, "ball")[2]))
        return out

    env.step = logged
    z0 = W.object_position(env.model, env.data, "ball")[2]
    assert run_oracle(env)
    touch = np.array([t for t, _ in seen])
    up = np.array([z - z0 > 0.05 for _, z in seen])
    assert touch.shape[1] == 6 and not touch[0].any()  # nothing touches it before the reach
    # carried 5 cm above the table: held between the thumb and at least one finger (an opposed grasp)
    held = touch[up][:, 0] & touch[up][:, 1:5].any(1)
    assert up.sum() > 20 and held.mean() > 0.8


@pytest.mark.parametrize("obj,seed,cell,across", [("box", 0, 0, False), ("box", 1, 2, True), ("towel", 0, 0, False)])
def test_oracle_box_and_towel_by_friction(obj, seed, cell, across):
    """The pinch across the box's thin side, its across-fallback, and the pitched-palm towel grasp; no weld or
    other attachment exists in the robot's world."""
    from dppipe.sim.oracle import Oracle

    env = RobotEnv("pick-place", obj, cell=cell, seed=seed, resolution=(32, 18))
    assert env.model.neq == 6  # only the hand's six joint couplings
    o = Oracle(env)
    assert o.pick_place(), o.outcome
    assert o.outcome == "success" and o.log[0]["across"] is across


def test_human_hand_model_loads_idles_and_has_21_keypoints():
    from dppipe.sim.human import HumanHand, bone_lengths

    hand = HumanHand()
    _, m, d = _scene([], agent="human", human=hand)
    assert m.nskin == 1 and m.skin_vertnum[0] > 1000
    assert m.nu == 20
    mujoco.mj_forward(m, d)
    bound = HumanHand.bind(m)
    k0 = HumanHand.keypoints21(m, d, bound)
    for _ in range(5000):  # 10 s hanging from the mocap wrist
        mujoco.mj_step(m, d)
    k1 = HumanHand.keypoints21(m, d, bound)
    assert np.isfinite(d.qpos).all() and np.abs(k1[0] - k0[0]).max() < 0.01
    bones = bone_lengths(k0)
    assert bones.shape == (20,) and (bones > 0.015).all() and (bones < 0.1).all()
    # adult proportions differ from the robot hand's: the human index finger is longer
    assert np.linalg.norm(k0[8] - k0[5]) > 0.0321 + 0.0453 + 0.005


def test_towel_roll_starts_at_rest_where_it_was_placed():
    """The rolled towel's segments do not collide with each other, and it is never placed through the bowl's
    wall (seed 1032 at cell 3 used to be: the roll was launched 18 cm at reset)."""
    for seed, cell in ((1032, 3), (1000, 0)):
        env = RobotEnv("pick-place", "towel", cell=cell, seed=seed, resolution=(32, 18))
        m, d = env.model, env.data
        p = env.placements[0]
        c = W.object_position(m, d, "towel")
        assert np.linalg.norm(c[:2] - [p.x, p.y]) < 0.005 and abs(c[2] - p.spec.half_height) < 0.003
        assert W.object_speed(m, d, "towel") < 0.02
        towel = set(W.object_geoms(m, ["towel"])[0].tolist())
        for i in range(d.ncon):
            assert not {d.contact[i].geom1, d.contact[i].geom2} <= towel
