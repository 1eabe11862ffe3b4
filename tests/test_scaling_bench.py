"""bench/scaling.py's smallest setting end to end: synthesis, the ground-truth datasets, training with a tiny
model, the closed loop, the figures and the picture."""

import json
import os
import subprocess
import sys
from pathlib import Path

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
                         "scaling_val_l1_mm_no-pretrain_1", "scaling_pretrain_success_0"}
    s = figs["scaling_success_dpp_1"]["settings"]
    assert s["trials"] == 1 and 0.0 <= figs["scaling_success_dpp_1"]["value"] <= 1.0
    assert s["pretrain_episodes"] == 2 and s["steps"] == 20 and s["final_l1"] > 0
    lo, hi = s["ci95"]
    assert 0.0 <= lo <= figs["scaling_success_dpp_1"]["value"] <= hi <= 1.0
    assert figs["scaling_pretrain_success_0"]["settings"]["pretrain_episodes"] == 0
    assert (tmp_path / "scaling.png").stat().st_size > 5000
    rows = json.loads((tmp_path / "scaling.json").read_text())["rows"]
    assert {(r["arch"], r["n"]) for r in rows} == {("dpp", 1), ("no-pretrain", 1)}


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
