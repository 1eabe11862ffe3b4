"""bench/scaling.py's smallest setting end to end: synthesis, the ground-truth datasets, training with a tiny
model, the closed loop, the figures and the picture."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_scaling_bench_smallest_setting_prints_every_figure(tmp_path):
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    cmd = [sys.executable, str(ROOT / "bench" / "scaling.py"), "--quick", "--work", str(tmp_path),
           "--archs", "dpp,no-pretrain", "--objects", "ball", "--cells", "0", "--timeout", "1",
           "--hand-token", "human", "--pretrain-sizes", "0", "--pretrain-episodes", "2"]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=500)
    assert out.returncode == 0, out.stderr[-2000:]
    figs = {d["figure"]: d for d in map(json.loads, out.stdout.splitlines())}
    assert set(figs) == {"scaling_success_dpp_1", "scaling_val_l1_mm_dpp_1", "scaling_success_no-pretrain_1",
                         "scaling_val_l1_mm_no-pretrain_1", "scaling_pretrain_success_0",
                         "success_dpp_gt_avg", "success_no-pretrain_gt_avg"}
    assert figs["success_dpp_gt_avg"]["value"] == figs["scaling_success_dpp_1"]["value"]
    s = figs["scaling_success_dpp_1"]["settings"]
    assert s["trials"] == 1 and 0.0 <= figs["scaling_success_dpp_1"]["value"] <= 1.0
    assert s["pretrain_episodes"] == 2 and s["steps"] == 20 and s["final_l1"] > 0
    lo, hi = s["ci95"]
    assert 0.0 <= lo <= figs["scaling_success_dpp_1"]["value"] <= hi <= 1.0
    assert figs["scaling_pretrain_success_0"]["settings"]["pretrain_episodes"] == 0
    assert (tmp_path / "scaling.png").stat().st_size > 5000
    rows = json.loads((tmp_path / "scaling.json").read_text())["rows"]
    assert {(r["arch"], r["n"]) for r in rows} == {("dpp", 1), ("no-pretrain", 1)}

    # bench/closed_loop.py on the same policy and demonstration: the in-scene rate, the grasp offsets, a trace
    ckpt = next((tmp_path / "ckpt").glob("ft-n1-pre0-*"))
    cmd = [sys.executable, str(ROOT / "bench" / "closed_loop.py"), "--ckpt", str(ckpt), "--demos", str(tmp_path / "demos"),
           "--modes", "fk,replay", "--episodes", "0", "--timeout", "1", "--resolution", "64", "36",
           "--trace", str(tmp_path / "trace")]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    figs = {d["figure"]: d for d in map(json.loads, out.stdout.splitlines())}
    always = {"closed_loop_in_scene_success_fk", "closed_loop_grasp_offset_mm_fk", "closed_loop_grasp_offset_to_mean_mm_fk"}
    # the grip and carry figures come only where a trial gripped or carried, which a tiny policy may or may not
    optional = {"closed_loop_grip_opposed_fk", "closed_loop_carry_kept_fk", "closed_loop_carry_kept_replay"}
    assert always | {"closed_loop_in_scene_success_replay", "closed_loop_grip_opposed_replay"} <= set(figs)
    assert set(figs) - always - optional == {"closed_loop_in_scene_success_replay", "closed_loop_grip_opposed_replay"}
    # the replay grips with the demonstration's own contacts: where its thumb and index sat, per object
    grip = figs["closed_loop_grip_opposed_replay"]
    assert grip["settings"]["trials"] == 1 and 0.0 <= grip["value"] <= 1.0
    (obj, split), = grip["settings"]["per_object"].items()
    ok = figs["closed_loop_in_scene_success_replay"]["value"] == 1.0
    assert split["success" if ok else "failure"]["trials"] == 1 and split["failure" if ok else "success"] is None
    assert abs(split["success" if ok else "failure"]["index_mm"]) < 200  # near the target, not the origin
    off = figs["closed_loop_grasp_offset_mm_fk"]
    assert off["settings"]["trials"] == 1 and off["value"] > 0
    # one demonstration per object: the mean grasp is its grasp, so both offsets are the same
    assert figs["closed_loop_grasp_offset_to_mean_mm_fk"]["value"] == pytest.approx(off["value"], abs=0.11)
    depth = off["settings"]["plan_closest_mm_per_object"]
    assert len(depth) == 1 and 0 < next(iter(depth.values())) < 1000 and len(off["settings"]["grip_s"]) == 1
    assert set(depth) <= set(off["settings"]["demo_closest_mm_per_object"]) <= {"bottle", "box", "ball", "towel", "teddy"}
    trace = np.load(next((tmp_path / "trace" / "fk").glob("*.npz")))
    assert trace["robot"].shape == (20, 6, 3) and trace["grip"].shape == (20, 5)


def test_grasps_of_a_demonstration_and_a_trace():
    sys.path.insert(0, str(ROOT))
    from types import SimpleNamespace

    from bench.closed_loop import closest_approach, demo_grasp, trial_grasp

    kp = np.zeros((6, 6, 3))
    kp[:, :, 0] = np.arange(6)[:, None]  # the hand moves 1 m per frame along x
    poses = np.tile(np.eye(4), (6, 2, 1, 1))
    poses[:, 1, 0, 3] = 10.0  # the target (second object) at x = 10
    contacts = np.zeros((6, 5), np.uint8)
    contacts[2, 1] = 1  # a finger alone: not a grasp
    contacts[3, [0, 2]] = 1  # the thumb and a finger: the grasp
    demo = SimpleNamespace(keypoints=kp, contacts=contacts, object_poses=poses, names=["bowl", "ball"], target="ball")
    f, rel = demo_grasp(demo)
    assert f == 3 and np.allclose(rel[:, 0], -7.0)
    assert demo_grasp(SimpleNamespace(**{**vars(demo), "contacts": np.zeros_like(contacts)})) is None

    robot = np.zeros((4, 6, 3))
    robot[:, :, 1] = np.array([3.0, 1.0, 2.0, 5.0])[:, None]
    grip = np.zeros((4, 5), np.uint8)
    tr = dict(commanded=robot, robot=robot + 1.0, target=np.zeros((4, 3)), grip=grip)
    assert trial_grasp(tr)[0] == 1 and not trial_grasp(tr)[2]  # no grip: the closest approach
    grip[2, [0, 4]] = 1
    s, rel, shut = trial_grasp(tr)
    assert s == 2 and shut and np.allclose(rel[:, 1], 2.0)  # the plan's keypoints, not the robot's
    assert np.allclose(trial_grasp(tr, "robot")[1][:, 1], 3.0)
    assert closest_approach(robot, np.zeros((4, 3))) == pytest.approx(1.0)


def _carried(lose_at: int | None, open_at: int) -> dict:
    """A trace: the hand grips the target at step 5 and lifts it 0.01 m per step; the target stays in the hand
    until `lose_at` (then it stays where it is) and the grip bits open at `open_at`."""
    n = 40
    t = np.arange(1, n + 1) * 0.05
    robot = np.zeros((n, 6, 3))
    robot[:, 2:6, 0] = 0.05  # fingertips 5 cm from the thumb
    robot[:, :, 2] = np.clip(np.arange(n) - 5, 0, None)[:, None] * 0.01
    target = robot[:, 0].copy() + [0.0, 0.0, -0.02]  # held 2 cm under the thumb
    if lose_at is not None:
        target[lose_at:] = target[lose_at - 1]
    grip = np.zeros((n, 5), np.uint8)
    grip[5:open_at, :3] = 1
    touch = np.zeros((n, 6), np.uint8)
    touch[5:open_at if lose_at is None else lose_at, [0, 1]] = 1
    commanded = robot.copy()
    commanded[30:, 2:6, 0] = 0.07  # the plan opens the hand 2 cm from step 30
    return dict(commanded=commanded, robot=robot, target=target, grip=grip, touch=touch, t=t)


def test_carry_tells_an_object_lost_in_the_hand_from_a_release():
    sys.path.insert(0, str(ROOT))
    from bench.closed_loop import aperture, carry

    assert aperture(np.ones((2, 6, 3)))[0] == pytest.approx(0.0)
    kept = carry(_carried(None, 35))
    assert not kept["lost"] and kept["opposed"] == pytest.approx(1.0) and kept["touch"]["middle"] == 0.0
    assert kept["wrist_speed_median"] == pytest.approx(0.2, abs=1e-6)  # 1 cm per 50 ms step
    lost = carry(_carried(32, 38))
    # the target stops rising at step 32 (1.65 s) while the bits still hold: lost once 3 cm further from
    # both fingertips that held it (the thumb above it, the index 5 cm aside), at step 36
    assert lost["lost"] and lost["lost_s"] == pytest.approx(1.85)
    assert lost["plan_opened_mm"] == pytest.approx(20.0) and lost["robot_opened_mm"] == pytest.approx(0.0)
    assert lost["touch_before_loss"]["thumb"] < 1.0 and lost["touch"]["index"] > 0.5
    assert carry({**_carried(None, 35), "target": np.zeros((40, 3))}) is None  # never moved: not carried
    # the hand turns a quarter turn about its wrist with the object held: the object moves against the
    # wrist by 5.7 cm, but its distance from each fingertip does not change: no slip
    tr = _carried(None, 35)
    tr["target"] += [0.04, 0.0, 0.0]  # held between the fingertips, 4 cm out from the wrist
    for k in range(10, 40):
        a = np.pi / 2 * min(1.0, (k - 10) / 10)
        R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        w = tr["robot"][k, 0].copy()
        tr["robot"][k] = (tr["robot"][k] - w) @ R.T + w
        tr["target"][k] = (tr["target"][k] - w) @ R.T + w
    turned = carry(tr)
    assert np.linalg.norm((tr["target"] - tr["robot"][:, 0])[30] - (tr["target"] - tr["robot"][:, 0])[6]) > 0.05
    assert turned is not None and not turned["lost"]


def test_grip_hold_measures_the_pinch_height_along_up_from_the_first_grip():
    sys.path.insert(0, str(ROOT))
    from bench.closed_loop import grip_hold

    tr = _carried(None, 35)  # z up in this trace's frame; the grip holds the thumb and a finger from step 5
    tr["up"] = np.array([0.0, 0.0, 1.0])
    h = grip_hold(tr)
    # in the grip's first second (steps 5-24) the hand rises 0-19 cm with the target 2 cm under the thumb
    assert h["thumb_m"] == pytest.approx(0.02) and h["index_m"] == pytest.approx(0.02)
    assert h["opposed"] == pytest.approx(1.0)  # thumb and index touch through every gripping step
    tr["touch"][20:35] = 0  # they let go of it halfway: touched together in half the gripping steps
    assert grip_hold(tr)["opposed"] == pytest.approx(0.5)
    down = {**tr, "up": np.array([0.0, 0.0, -1.0])}  # the same trace seen with up the other way
    assert grip_hold(down)["index_m"] == pytest.approx(-0.02)
    assert grip_hold({**tr, "grip": np.zeros((40, 5))}) is None  # the grip never closed
    only_fingers = tr["grip"].copy()
    only_fingers[:, 0] = 0
    assert grip_hold({**tr, "grip": only_fingers}) is None  # fingers without the thumb: not a grip


def test_nested_sets_take_episodes_in_index_order_not_by_name(tmp_path):
    sys.path.insert(0, str(ROOT))
    from bench.scaling import episode_index

    names = ["pick-place_ball_0002", "pick-place_ball_0007", "pick-place_bottle_0000", "pick-place_box_0001",
             "pick-place_towel_0003", "pick-place_teddy_0004", "diverse_push_box_00011"]
    order = [p.name for p in sorted((tmp_path / n for n in names), key=episode_index)]
    # the first five are one per object (by name they were two balls, a bottle, a box and a teddy)
    assert order[:5] == ["pick-place_bottle_0000", "pick-place_box_0001", "pick-place_ball_0002",
                         "pick-place_towel_0003", "pick-place_teddy_0004"]
    assert order[-1] == "diverse_push_box_00011"


def test_pooled_rows_pool_seeds_count_a_rerun_once_and_filter_by_settings(tmp_path):
    sys.path.insert(0, str(ROOT))
    from bench.scaling import parse_where, plot, pooled_rows

    def line(name, k, n, **s):
        base = dict(successes=k, trials=n, trials_per_cell=6, hand_history="commanded", val_l1_mm=10.0,
                    demos_per_object=int(name.rsplit("_", 1)[1]))
        return json.dumps({"figure": name, "value": k / n, "settings": {**base, **s}})

    pre = dict(pretrain_episodes=100, hand_noise_finetune=0.15)
    lines = [line("scaling_success_dpp_100", 87, 120, seed=0, **pre),
             line("scaling_success_dpp_100", 37, 120, seed=1, val_l1_mm=12.0, **pre),
             line("scaling_success_dpp_100", 90, 120, seed=1, val_l1_mm=12.0, **pre),  # a rerun
             line("scaling_success_dpp_100", 50, 120, seed=1, **dict(pre, pretrain_episodes=1000)),  # another corpus
             json.dumps({"figure": "scaling_pretrain_success_1000", "value": 0.5, "settings": {  # the corpus sweep's
                 **json.loads(line("scaling_success_dpp_100", 60, 120, seed=2, **dict(pre, pretrain_episodes=1000)))[
                     "settings"]}}),
             line("scaling_success_no-pretrain_100", 65, 120, seed=0, hand_noise_finetune=0.15),
             line("scaling_success_dpp_100", 99, 120, seed=0, ema=0.999, **pre),  # its own line
             line("scaling_success_no-pretrain_4", 67, 120, seed=0),  # recorded before the noise was a setting
             line("scaling_success_no-pretrain_4", 9, 40, seed=0, trials_per_cell=2),  # filtered out
             json.dumps({"figure": "scaling_val_l1_mm_dpp_100", "value": 9.0, "settings": {}})]
    f = tmp_path / "scaling.jsonl"
    f.write_text("\n".join(lines) + "\n")
    rows = {(r["arch"], r["n"]): r for r in pooled_rows(f, parse_where("trials_per_cell=6,hand_history=commanded"))}
    dpp = "dpp (100 pretraining episodes), hand noise 0.15"
    assert set(rows) == {(dpp, 100), ("no-pretrain, hand noise 0.15", 100), ("no-pretrain, hand noise 0.05", 4),
                         (dpp + ", ema 0.999", 100), ("dpp (1,000 pretraining episodes), hand noise 0.15", 100)}
    dpp = rows[(dpp, 100)]
    assert (dpp["successes"], dpp["trials"]) == (87 + 90, 240)  # seed 1's newest line replaces its first
    assert dpp["seeds"] == {0: 0.725, 1: 0.75} and dpp["val_l1_mm"] == pytest.approx(11.0)
    lo, hi = dpp["ci95"]
    assert lo < 177 / 240 < hi and hi - lo < 0.13  # the pool's interval is narrower than one seed's
    assert rows[("no-pretrain, hand noise 0.05", 4)]["trials"] == 120
    assert rows[("dpp (1,000 pretraining episodes), hand noise 0.15", 100)]["seeds"] == {1: 0.4167, 2: 0.5}
    plot(list(rows.values()), tmp_path / "pooled.png")
    assert (tmp_path / "pooled.png").stat().st_size > 5000
    assert pooled_rows(f, parse_where("trials_per_cell=3")) == []
    f.write_text(lines[0] + "\n{not json\n")
    with pytest.raises(SystemExit, match=r"scaling.jsonl:2: not a JSON line"):
        pooled_rows(f, {})
    with pytest.raises(SystemExit, match="not key=value"):
        parse_where("trials_per_cell")
