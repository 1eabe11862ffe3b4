"""The tokenize and train stages in a store: extraction artifacts -> dataset -> pretrain -> finetune."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dppipe.manifest import Frozen
from dppipe.policy.synthetic import make_episodes
from dppipe.policy.train import load_policy
from dppipe.run import run_stage
from dppipe.stage import ArraySpec, Outputs, Slot, Stage, register, unregister
from dppipe.store import Store
from dppipe.testing import ingest_folder, make_episode

N_FRAMES = 12
TINY = dict(n_layer=1, n_head=2, n_embd=16, pointnet_width=16, horizon=4)


class _P(Frozen):
    pass


def _synthetic(ep_name):
    return make_episodes(3, seed=7, T=N_FRAMES)[int(ep_name[-1])]


class FakeHand(Stage):  # shaped like hand_track's outputs
    name, version, Params, mode = "t_hand", "1", _P, "episode"
    slots = {"source": Slot(default="ingest")}

    def outputs(self, p):
        return {"keypoints": ArraySpec("float32", ("T", 6, 3), doc="NaN where invalid"), "valid": ArraySpec("bool", ("T",)),
                "interpolated": ArraySpec("bool", ("T",))}

    def run(self, ctx):
        ep = _synthetic(ctx.episode)
        kp = ep.keypoints.copy()
        kp[2] = np.nan
        interp = np.zeros(len(kp), bool)
        interp[5] = True  # a gap the tracker filled: valid, but not a target
        return Outputs(arrays={"keypoints": kp, "valid": np.isfinite(kp).all(axis=(1, 2)), "interpolated": interp})


class FakeObjects(Stage):  # shaped like depth_lift's outputs
    name, version, Params, mode = "t_objects", "1", _P, "episode"
    slots = {"source": Slot(default="ingest")}

    def outputs(self, p):
        return {"points": ArraySpec("float32", ("T", "K", 128, 3), doc="NaN where invalid"), "valid": ArraySpec("bool", ("T", "K"))}

    def run(self, ctx):
        ep = _synthetic(ctx.episode)
        return Outputs(arrays={"points": ep.points, "valid": ep.obj_valid}, attrs={"names": list(ep.obj_names)})


class FakeContacts(Stage):  # shaped like contact_annotate's outputs
    name, version, Params, mode = "t_contacts", "1", _P, "episode"
    slots = {"source": Slot(default="ingest")}

    def outputs(self, p):
        return {"contacts": ArraySpec("uint8", ("T", 5))}

    def run(self, ctx):
        return Outputs(arrays={"contacts": _synthetic(ctx.episode).contacts}, attrs={"origin": "auto"})


@pytest.fixture(scope="module")
def store_and_dataset(tmp_path_factory):
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    for cls in (FakeHand, FakeObjects, FakeContacts):
        register(cls)
    root = tmp_path_factory.mktemp("store")
    vids = root / "videos"
    for i in range(3):
        make_episode(vids, name=f"ep{i}", n_frames=N_FRAMES, size=(32, 24), seed=i, instruction=f"pick the thing {i % 2}")
    store = Store(root / "cache")
    src = ingest_folder(store, vids)
    eps = sorted(src)
    keys = {s: [run_stage(store, s, {}, {"source": src[e]}, episode=e) for e in eps]
            for s in ("t_hand", "t_objects", "t_contacts")}
    ds = run_stage(store, "tokenize", {"language": "hashed", "val_fraction": 0.34},
                   {"hand": keys["t_hand"], "objects": keys["t_objects"], "contacts": keys["t_contacts"],
                    "source": [src[e] for e in eps]})
    yield store, ds
    for cls in (FakeHand, FakeObjects, FakeContacts):
        unregister(cls.name)
    torch.set_num_threads(n)


def test_tokenize_stage_writes_the_dataset(store_and_dataset):
    store, ds = store_and_dataset
    art = store.open("tokenize", ds)
    assert art.array("episode_ends").tolist() == [12, 24, 36]
    assert art.attrs["episodes"] == ["ep0", "ep1", "ep2"]
    assert set(art.attrs["texts"]) >= {"pick the thing 0", "pick the thing 1"}
    hv = art.array("hand_valid")
    assert not hv[2] and not hv[5] and hv[[0, 1, 3, 4, 6]].all() and art.array("contact_valid").all()
    assert art.manifest.metrics["n_val_episodes"] == 1
    assert art.spec.backend.name == "hashed"


def test_pretrain_then_finetune_stages_rebuild_from_their_artifacts(store_and_dataset):
    store, ds = store_and_dataset
    common = dict(steps=3, batch_size=8, checkpoint_every=2, val_samples=8, **TINY)
    pre = run_stage(store, "train", {"stage": "pretrain", **common}, {"dataset": ds})
    assert run_stage(store, "train", {"stage": "pretrain", **common}, {"dataset": ds}) == pre  # cached
    art = store.open("train", pre)
    assert {"policy.safetensors", "policy.json", "loss.png"} <= set(art.manifest.files)
    assert art.attrs["model"]["n_embd"] == 16 and art.manifest.metrics["precision"] == "fp32"
    assert art.array("history").shape[1] == 3
    assert not (Path(store.root) / ".resume" / "train" / pre).exists()  # the resume folder is cleaned up
    ft = run_stage(store, "train", {"stage": "finetune", "steps": 2, "batch_size": 8, "val_samples": 8},
                   {"dataset": ds, "init": pre})
    fa = store.open("train", ft)
    assert fa.attrs["init"] == pre and fa.attrs["model"]["use_contact"] and fa.attrs["model"]["n_embd"] == 16
    m = load_policy(fa.file_path("policy.safetensors"))
    assert m.cfg.use_contact and json.loads(fa.read_file("policy.json"))["train"]["stage"] == "finetune"


def test_a_killed_train_stage_resumes_from_its_state_to_the_same_weights(store_and_dataset, tmp_path, monkeypatch):
    """A real process running the train stage is SIGKILLed after its first resumable state; the rerun
    resumes from that state (not from step 0) and commits the same weights, byte for byte, as an
    undisturbed run in a copy of the store."""
    import os
    import shutil
    import signal
    import subprocess
    import sys
    import time

    store, ds = store_and_dataset
    root = Path(store.root)
    other = Store(shutil.copytree(root, tmp_path / "copy"))
    params = {"stage": "pretrain", "steps": 600, "batch_size": 8, "checkpoint_every": 25, "val_samples": 8, **TINY}
    script = ("import sys, torch; torch.set_num_threads(1); from dppipe.store import Store; from dppipe.run import run_stage; "
              f"run_stage(Store(sys.argv[1]), 'train', {params!r}, {{'dataset': sys.argv[2]}})")
    # TMPDIR: the killed process's scratch folder stays under tmp_path, not in the system's temporary folder
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]), TMPDIR=str(tmp_path))
    before = {k for s, k in other.iter_keys("train") if other.exists(s, k)}
    proc = subprocess.Popen([sys.executable, "-c", script, str(other.root), ds], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    resume = Path(other.root) / ".resume" / "train"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not list(resume.glob("*/state.pt")):
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    states = list(resume.glob("*/state.pt"))
    assert states, "the run ended before its first resumable state"
    killed_at = int(torch.load(states[0], weights_only=True)["step"])
    assert 0 < killed_at < params["steps"]
    assert {k for s, k in other.iter_keys("train") if other.exists(s, k)} == before  # nothing committed
    import dppipe.policy.train as T

    loaded = []
    real_load = T._load_state
    monkeypatch.setattr(T, "_load_state", lambda path: loaded.append(real_load(path)) or loaded[-1])
    resumed = run_stage(other, "train", params, {"dataset": ds})
    assert [int(st["step"]) for st in loaded] == [killed_at]  # it went on from the killed run's state
    whole = run_stage(store, "train", params, {"dataset": ds})
    assert resumed == whole
    a, b = other.open("train", resumed), store.open("train", whole)
    assert a.file_path("policy.safetensors").read_bytes() == b.file_path("policy.safetensors").read_bytes()
    np.testing.assert_array_equal(a.array("history"), b.array("history"))


def test_train_stage_in_two_data_parallel_processes(store_and_dataset):
    """processes: 2 trains in two DDP ranks: the committed policy says so, and its weights and losses are the
    one-process run's to float tolerance, with frames masked out of the loss (a hand frame invalid, one
    interpolated), so the two halves of a batch hold different numbers of targets."""
    from safetensors.numpy import load_file

    store, ds = store_and_dataset
    common = dict(stage="pretrain", steps=4, batch_size=8, val_samples=8, hand_noise=0.05, lr=3e-3, warmup_steps=1, **TINY)
    one = store.open("train", run_stage(store, "train", common, {"dataset": ds}))
    two = store.open("train", run_stage(store, "train", {**common, "processes": 2}, {"dataset": ds}))
    assert two.key != one.key and two.manifest.metrics["world_size"] == 2 and one.manifest.metrics["world_size"] == 1
    w1, w2 = (load_file(str(a.file_path("policy.safetensors"))) for a in (one, two))
    for k in w1:
        np.testing.assert_allclose(w2[k], w1[k], atol=2e-5, err_msg=k)
    np.testing.assert_allclose(two.array("history"), one.array("history"), rtol=2e-4, atol=1e-6)
    assert abs(one.array("history")[-1, 1] - one.array("history")[0, 1]) > 0.01  # the steps moved the weights
