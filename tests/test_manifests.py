"""The shipped pipeline manifests: every step's parameters parse, and the full-settings pick-and-place
runs the demo's path with the demo's policy and control settings (only sizes and step counts differ)."""

from pathlib import Path

import pytest

from dppipe.manifest import load_pipeline
from dppipe.stage import get_stage

ROOT = Path(__file__).resolve().parents[1]
PIPELINES = [ROOT / "manifests" / "pick_place.yaml", ROOT / "manifests" / "smoke" / "demo.yaml"]
# settings the two share (what the sixth session measured to work), per step
SHARED = {"pretrain": ("frame", "hand_noise", "idle_m"), "finetune": ("hand_noise", "idle_m"),
          "deploy": ("policy_fps", "start", "control", "perception", "observe")}


def _params(path):
    pipe, _ = load_pipeline(path)
    out = {}
    for step in pipe.steps:
        stage = get_stage(step.stage)
        out[step.step_id] = stage.parse_params(step.params, f"{path.name}, step '{step.step_id}'")
    return pipe, out


@pytest.mark.parametrize("path", PIPELINES, ids=lambda p: p.name)
def test_every_step_parses(path):
    pipe, params = _params(path)
    assert {"tokenize", "finetune", "deploy"} <= set(params)
    assert set(pipe.synth) == {"pretrain", "task"}


def test_full_settings_run_the_demos_path_with_its_policy_settings():
    full_pipe, full = _params(PIPELINES[0])
    demo_pipe, demo = _params(PIPELINES[1])
    assert [s.stage for s in full_pipe.steps] == [s.stage for s in demo_pipe.steps]
    for step, names in SHARED.items():
        for n in names:
            assert getattr(full[step], n) == getattr(demo[step], n), (step, n)
    assert full_pipe.synth["task"].episodes == 500 and full["deploy"].trials_per_cell == 6


def test_a_yaml_alias_bomb_is_refused_in_one_line(tmp_path):
    from dppipe.errors import ConfigError
    from dppipe.manifest import load_yaml

    lines = ['a0: &a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    lines += [f"a{i}: &a{i} [" + ",".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 10)]
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError) as exc:
        load_yaml(bomb)
    msg = str(exc.value)
    assert str(bomb) in msg and "aliases expand to" in msg and "\n" not in msg and len(msg) < 300
    ok = tmp_path / "ok.yaml"  # a few aliases, as people write them, still load
    ok.write_text("base: &b {x: 1, y: [1, 2]}\none: *b\ntwo: *b\n")
    assert load_yaml(ok) == {"base": {"x": 1, "y": [1, 2]}, "one": {"x": 1, "y": [1, 2]}, "two": {"x": 1, "y": [1, 2]}}
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\nb: {\n" + "x" * 2000)
    with pytest.raises(ConfigError) as exc:
        load_yaml(bad)
    assert "\n" not in str(exc.value) and len(str(exc.value)) < 400 and "not valid YAML" in str(exc.value)
