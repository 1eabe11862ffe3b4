"""Training: overfitting, checkpoints, fine-tuning from a pretrained model, resume, DDP."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dppipe.errors import ConfigError, StageError
from dppipe.policy.dataset import PolicyDataset
from dppipe.policy.model import PointPolicy, PolicyConfig
from dppipe.policy.synthetic import make_arrays
from dppipe.policy.train import evaluate, load_policy, train



TINY = dict(n_layer=2, n_head=2, n_embd=32, pointnet_width=32, horizon=8)
FAST = dict(batch_size=16, log_every=5, val_samples=32)


@pytest.fixture(scope="module")
def data():
    return make_arrays(n=4, T=24, val_fraction=0.25)[0]


@pytest.fixture(scope="module")
def pretrained(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("pretrain")
    train(data, out, stage="pretrain", arch="dpp", sizes=TINY, steps=20, checkpoint_every=10, **FAST)
    return out


def _batch(data, n_obs=1, horizon=8):
    ds = PolicyDataset(data, split="all", n_obs=n_obs, horizon=horizon)
    return ds.batch(np.arange(0, len(ds), 5))


def test_overfits_a_tiny_dataset_to_near_zero_l1(tmp_path):
    # Margins, not a threshold the result sits on: the fitted model is compared with the same model
    # untrained, on the training frames. Across seeds and thread counts the ratios were 0.07-0.13 (rollout)
    # and 0.08-0.13 (teacher-forced); the bounds below are twice that or more.
    arrays = make_arrays(n=1, T=20, val_fraction=0.0)[0]
    res = train(arrays, tmp_path, stage="pretrain", arch="dpp", sizes=TINY, steps=150, lr=5e-3,
                warmup_steps=20, batch_size=20, log_every=50)
    ds = PolicyDataset(arrays, split="train", horizon=8)
    ev = evaluate(load_policy(tmp_path), ds)
    torch.manual_seed(0)
    fresh = PointPolicy(PolicyConfig(**TINY))
    fresh.set_normalisation(arrays["norm_mean"], arrays["norm_scale"])
    ev0 = evaluate(fresh, ds)
    assert ev["val_l1_tf"] < 0.3 * ev0["val_l1_tf"], (ev, ev0)  # teacher-forced, normalised units
    assert ev["val_l1_mm"] < 0.3 * ev0["val_l1_mm"], (ev, ev0)  # the autoregressive rollout
    assert ev["val_l1_mm"] < 8.0, ev  # mm; a fresh model is ~26 mm off here
    assert res.metrics["final_l1"] < 0.05  # the last batch (0.010-0.021 seen; a fresh model ~0.125)
    assert (tmp_path / "loss.png").stat().st_size > 1000
    assert any((tmp_path / "tb").iterdir())


def test_checkpoint_round_trips(pretrained, data):
    doc = json.loads((pretrained / "policy.json").read_text())
    assert doc["model"]["arch"] == "dpp" and doc["model"]["n_embd"] == 32
    assert doc["metrics"]["precision"] == "fp32"  # a CPU trains in fp32
    m = load_policy(pretrained)
    m2 = load_policy(pretrained / "policy.safetensors")
    b, t = _batch(data)
    for k, v in m.state_dict().items():
        assert torch.equal(v, m2.state_dict()[k]), k
    assert torch.equal(m.generate(b)["hand"], m2.generate(b)["hand"])
    state = torch.load(pretrained / "state.pt", weights_only=True)
    assert state["step"] == 20
    assert np.allclose(m.norm_mean.numpy(), data["norm_mean"])


def test_load_policy_names_what_the_folder_holds(tmp_path):
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ConfigError, match=r"no policy checkpoint here; the folder holds \['notes.txt'\]"):
        load_policy(tmp_path)


def test_finetune_at_step_0_predicts_exactly_what_the_pretrained_model_does(pretrained, data, tmp_path):
    train(data, tmp_path, stage="finetune", arch="dpp", init=pretrained, steps=0, **FAST)
    pre, ft = load_policy(pretrained), load_policy(tmp_path)
    assert ft.cfg.use_contact and not pre.cfg.use_contact
    b, t = _batch(data)
    assert torch.equal(pre.generate(b)["hand"], ft.generate(b)["hand"])
    assert torch.equal(pre(b, t)[0]["hand"], ft(b, t)[0]["hand"])
    assert ft.generate(b)["contact_logits"].shape == (b["lang"].shape[0], 8, 5)


def test_init_mix_starts_between_the_checkpoint_and_a_fresh_model(pretrained, data, tmp_path):
    """init_mix w: the starting weights are w * the checkpoint's + (1 - w) * a fresh initialisation's of the
    run's seed; the normalisation stays the checkpoint's; 1 is the checkpoint itself."""
    from dppipe.policy.train import fresh_parameters, mix_with_fresh

    pre = load_policy(pretrained)
    runs = {}
    for w in (0.0, 0.5):
        train(data, tmp_path / str(w), stage="finetune", arch="dpp", init=pretrained, steps=0, init_mix=w, **FAST)
        runs[w] = dict(load_policy(tmp_path / str(w)).named_parameters())
    fresh = fresh_parameters(pre.cfg, 0)  # the run's seed
    assert not torch.equal(next(iter(fresh.values())), next(pre.parameters()))
    for name, p in pre.named_parameters():
        torch.testing.assert_close(runs[0.0][name], fresh[name])
        torch.testing.assert_close(runs[0.5][name], 0.5 * p + 0.5 * fresh[name])
    assert torch.equal(load_policy(tmp_path / "0.5").norm_scale, pre.norm_scale)
    same = load_policy(pretrained)
    mix_with_fresh(same, 1.0)
    assert all(torch.equal(a, b) for a, b in zip(same.parameters(), pre.parameters()))
    with pytest.raises(ConfigError, match="init_mix must be within"):
        train(data, tmp_path / "bad", stage="finetune", init=pretrained, steps=0, init_mix=1.5, **FAST)
    with pytest.raises(ConfigError, match="this run has no init checkpoint"):
        train(data, tmp_path / "none", stage="finetune", steps=0, init_mix=0.5, **FAST)


def test_finetune_trains_the_contact_head(pretrained, data, tmp_path):
    res = train(data, tmp_path, stage="finetune", arch="dpp", init=pretrained, steps=10, **FAST)
    assert 0.0 <= res.metrics["val_contact_acc"] <= 1.0
    assert res.metrics["final_loss"] > res.metrics["final_l1"]  # total = L1 + BCE
    assert len(res.metrics["contact_pos_weight"]) == 5


def test_finetune_refuses_mismatched_sizes_and_missing_contacts(pretrained, data, tmp_path):
    with pytest.raises(ConfigError, match=r"sizes differ from the init checkpoint's.*'n_embd': \(64, 32\)"):
        train(data, tmp_path / "a", stage="finetune", arch="dpp", init=pretrained, sizes={"n_embd": 64}, steps=1)
    with pytest.raises(ConfigError, match="the init checkpoint is arch 'dpp', this run is 'no-ar'"):
        train(data, tmp_path / "b", stage="finetune", arch="no-ar", init=pretrained, steps=1)
    no_labels = dict(data, contact_valid=np.zeros_like(data["contact_valid"]))
    with pytest.raises(StageError, match="needs contact labels; the dataset has none"):
        train(no_labels, tmp_path / "c", stage="finetune", arch="dpp", init=pretrained, steps=1)


def test_resume_after_a_kill_gives_identical_results(data, tmp_path):
    kw = dict(stage="finetune", arch="no-ar", sizes=TINY, steps=12, checkpoint_every=4, **FAST)
    train(data, tmp_path / "whole", **kw)
    part = train(data, tmp_path / "killed", stop_after=6, **kw)  # dies after step 6; last state: step 4
    assert part.metrics == {"stopped_at": 6}
    assert not (tmp_path / "killed" / "policy.safetensors").exists()
    assert torch.load(tmp_path / "killed" / "state.pt", weights_only=True)["step"] == 4
    train(data, tmp_path / "killed", **kw)
    a, b = load_policy(tmp_path / "whole"), load_policy(tmp_path / "killed")
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_resume_with_early_stopping_gives_identical_results(data, tmp_path):
    """Killed between evaluations of an early-stopped run, the resumed run has the same best step, held-out
    history, stopping step and weights (the best-so-far state travels in the resumable state)."""
    kw = dict(stage="finetune", arch="dpp", sizes=TINY, steps=40, checkpoint_every=3, eval_every=2, patience=2,
              lr=3e-2, **FAST)
    whole = train(data, tmp_path / "whole", **kw)
    assert whole.metrics["stopped_early"] and whole.metrics["best_step"] < whole.metrics["steps"]
    # killed after the best evaluation and before the stop: the last resumable state carries the best weights
    part = train(data, tmp_path / "killed", stop_after=whole.metrics["steps"] - 2, **kw)
    assert part.metrics == {"stopped_at": whole.metrics["steps"] - 2}
    resumed = train(data, tmp_path / "killed", **kw)
    for k in ("best_step", "best_val_l1_tf", "stopped_early", "steps"):
        assert resumed.metrics.get(k) == whole.metrics.get(k), k
    assert whole.history["val_step"] == resumed.history["val_step"]
    assert whole.history["val_l1_tf"] == resumed.history["val_l1_tf"]
    a, b = load_policy(tmp_path / "whole"), load_policy(tmp_path / "killed")
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_the_same_training_gives_the_same_bytes(data, tmp_path):
    """Two runs of one training in two processes write byte-identical weights and policy.json (no
    timing, no absolute paths, no hash-map order in the file)."""
    import subprocess
    import sys

    code = ("import sys, numpy as np; from dppipe.policy.synthetic import make_arrays; from dppipe.policy.train import train;"
            "data = make_arrays(n=4, T=24, val_fraction=0.25)[0];"
            f"train(data, sys.argv[1], stage='pretrain', arch='dpp', sizes={TINY!r}, steps=6, **{FAST!r})")
    for d in ("a", "b"):
        subprocess.run([sys.executable, "-c", code, str(tmp_path / d)], check=True, capture_output=True, timeout=300)
    for f in ("policy.safetensors", "policy.json"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_resume_refuses_a_state_from_other_settings(data, tmp_path):
    train(data, tmp_path, stage="pretrain", arch="dpp", sizes=TINY, steps=4, checkpoint_every=2, **FAST)
    with pytest.raises(StageError, match="written by a run with other settings"):
        train(data, tmp_path, stage="pretrain", arch="dpp", sizes=TINY, steps=4, seed=1, **FAST)


def test_settings_are_validated():
    with pytest.raises(ConfigError, match="train stage 'posttrain' is not one of pretrain, finetune"):
        train({}, "/nonexistent", stage="posttrain")
    with pytest.raises(ConfigError, match="arch 'vit' is not one of dpp, no-ar, point-policy"):
        train({}, "/nonexistent", arch="vit")


def test_ddp_with_two_gloo_processes(data, tmp_path):
    np.savez(tmp_path / "data.npz", **data)
    # torchrun leaves a torchelastic_* folder in the temporary folder: keep it under tmp_path
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).resolve().parents[1]),
               TMPDIR=str(tmp_path))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "dppipe.policy.train", "--data", str(tmp_path / "data.npz"), "--out", str(tmp_path / "out"),
           "--steps", "3", "--batch-size", "8", "--size", "n_layer=1", "--size", "n_embd=16",
           "--size", "n_head=2", "--size", "pointnet_width=16", "--size", "horizon=4",
           "--frame", "target+world", "--hand-noise", "0.05", "--log-every", "1"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads((tmp_path / "out" / "policy.json").read_text())
    assert doc["metrics"]["world_size"] == 2 and doc["metrics"]["steps"] == 3
    assert doc["model"]["frame"] == "target+world" and doc["train"]["hand_noise"] == 0.05 and doc["train"]["log_every"] == 1
    assert json.loads(proc.stdout.strip().splitlines()[-1])["world_size"] == 2  # rank 0 prints the metrics
    load_policy(tmp_path / "out")


def test_two_data_parallel_processes_take_the_one_process_steps(data, tmp_path):
    """train_parallel(processes=2) splits every global batch between two gloo ranks and averages their
    gradients: the logged losses, the early stop and the weights are one process's, to float tolerance
    (the hand noise is drawn for the whole batch and sliced, so each sample gets the same noise)."""
    from safetensors.numpy import load_file

    from dppipe.policy.train import train_parallel

    kw = dict(stage="finetune", arch="dpp", sizes=TINY, steps=12, batch_size=16, log_every=1, val_samples=32,
              hand_noise=0.05, eval_every=2, patience=1, restore_best=False, lr=3e-3, warmup_steps=1)
    one = train(data, tmp_path / "one", **kw)
    heard = []
    two = train_parallel(data, tmp_path / "two", processes=2, progress=lambda f, m: heard.append(f), **kw)
    assert two.metrics["world_size"] == 2 and one.metrics["world_size"] == 1
    assert two.metrics["steps"] == one.metrics["steps"] == 4 and heard and max(heard) <= 1.0  # stopped together
    np.testing.assert_allclose(two.history["l1"], one.history["l1"], rtol=2e-4, atol=1e-6)
    np.testing.assert_allclose(two.history["val_l1_tf"], one.history["val_l1_tf"], rtol=2e-4, atol=1e-6)
    w1, w2 = load_file(str(one.weights)), load_file(str(two.weights))
    assert w1.keys() == w2.keys()
    for k in w1:
        np.testing.assert_allclose(w2[k], w1[k], atol=2e-4, err_msg=k)
    assert train_parallel(data, tmp_path / "inline", processes=1, **{**kw, "steps": 2}).metrics["world_size"] == 1
    with pytest.raises(ConfigError, match="processes must be >= 1"):
        train_parallel(data, tmp_path / "none", processes=0, **kw)


def test_runner_on_raw_observations_matches_the_dataset_batch(pretrained, data):
    from dppipe.policy.inference import PolicyRunner
    from dppipe.policy.language import hashed_embed

    texts = make_arrays(n=4, T=24, val_fraction=0.25)[1]["texts"]  # the `data` fixture's text table
    runner = PolicyRunner(load_policy(pretrained), hashed_embed)  # embedded as the data was
    ds = PolicyDataset(data, split="all", horizon=8)
    i = 3
    t = ds.index[i]
    names = [texts[j] for j in data["obj_text"][ds.ep[t]] if j >= 0]
    chunk = runner.predict(instruction=texts[data["text"][t]], obj_names=names,
                           obj_points=data["points"][t, : len(names)], hand=data["keypoints"][t],
                           contacts=data["contacts"][t], T_world_from_cam=data["T_world_from_cam"][t])
    b, _ = ds.batch(np.array([i]))
    ref = runner.model.denormalise_hand(runner.model.generate(b)["hand"])[0].numpy()
    np.testing.assert_allclose(chunk.keypoints, ref, atol=1e-5)
    assert chunk.keypoints.shape == (8, 6, 3) and chunk.contact_prob is None


def test_target_frame_trains_saves_and_runs_on_raw_observations(data, tmp_path):
    """A target+world policy: the frame survives the checkpoint and fine-tuning, and the runner, given the
    episode's start centroid of the target as its origin, predicts what the dataset batch gives."""
    from dppipe.policy.dataset import episode_origins, scene_origin
    from dppipe.policy.inference import PolicyRunner
    from dppipe.policy.language import hashed_embed

    pre = train(data, tmp_path / "pre", stage="pretrain", arch="dpp", sizes=dict(TINY, frame="target+world"),
                steps=10, **FAST)
    ft = train(data, tmp_path / "ft", stage="finetune", arch="dpp", init=pre.weights, sizes={}, steps=5, **FAST)
    assert ft.config["model"]["frame"] == "target+world"
    runner = PolicyRunner(load_policy(ft.weights), hashed_embed)
    texts = make_arrays(n=4, T=24, val_fraction=0.25)[1]["texts"]
    ds = PolicyDataset(data, split="all", horizon=8)
    i = 9
    t = ds.index[i]
    e = ds.ep[t]
    b0 = 0 if e == 0 else int(data["episode_ends"][e - 1])
    origin = scene_origin(data["points"][b0], data["obj_valid"][b0])
    np.testing.assert_allclose(origin, episode_origins(data)[e], atol=1e-6)
    names = [texts[j] for j in data["obj_text"][e] if j >= 0]
    obs = dict(instruction=texts[data["text"][t]], obj_names=names, obj_points=data["points"][t, : len(names)],
               hand=data["keypoints"][t], contacts=data["contacts"][t], T_world_from_cam=data["T_world_from_cam"][t])
    chunk = runner.predict(origin=origin, **obs)
    b, _ = ds.batch(np.array([i]))
    ref = runner.model.denormalise_hand(runner.model.generate(b)["hand"])[0].numpy()
    np.testing.assert_allclose(chunk.keypoints, ref, atol=1e-5)
    with pytest.raises(ConfigError, match="frame 'target\\+world'.*pass origin"):
        runner.predict(**obs)
    with pytest.raises(ConfigError, match="sizes differ"):
        train(data, tmp_path / "ft2", stage="finetune", arch="dpp", init=pre.weights, sizes={"frame": "world"},
              steps=1, **FAST)


# --- rollout robustness: pauses, input noise, the frame stride, the start hand -------------------------


def test_idle_frames_are_a_pause_but_its_last_frame():
    from dppipe.policy.dataset import idle_frames

    x = np.array([0, 0, 0, 0, 1, 2, 3, 3, 3, 4, 4, 4], np.float64) * 0.01  # metres along x, two episodes
    kp = np.zeros((12, 6, 3))
    kp[:, :, 0] = x[:, None]
    idle = idle_frames(kp, np.array([6, 12]), idle_m=0.001)
    # episode 1: frames 0-2 rest and 3 is the pause's last; episode 2: 6-7 rest (8 moves on), 9-11 rest to the end
    assert idle.tolist() == [True, True, True, False, False, False, True, True, False, True, True, False]
    ds_all = PolicyDataset({**make_arrays(n=2, T=12, val_fraction=0.0)[0]}, split="all")
    assert len(ds_all) == 24


def test_dataset_skips_pause_starts_and_spaces_steps_by_the_stride():
    arrays = make_arrays(n=2, T=30, val_fraction=0.0)[0]
    kp = np.array(arrays["keypoints"])
    kp[5:15] = kp[5]  # episode 0 rests over frames 5..14
    arrays = {**arrays, "keypoints": kp}
    ds = PolicyDataset(arrays, split="all", idle_m=0.001)
    assert set(range(5, 14)).isdisjoint(ds.index) and 14 in ds.index and len(ds) == 60 - 9
    s = PolicyDataset(arrays, split="all", horizon=4, n_obs=2, stride=3)
    b, t = s.batch(np.array([20]))  # frame 20 of episode 0 (frames 0..29)
    norm = lambda f: (kp[f].reshape(-1) - np.tile(s.mean, 6)) / s.scale  # noqa: E731
    np.testing.assert_allclose(b["hand_obs"][0].numpy(), np.stack([norm(17), norm(20)]), atol=1e-5)
    np.testing.assert_allclose(t["hand_fut"][0].numpy(), np.stack([norm(f) for f in (23, 26, 29, 29)]), atol=1e-5)


def test_hand_noise_perturbs_the_inputs_only(data):
    from dppipe.policy.train import add_hand_noise

    b, t = _batch(data)
    obs, fut = b["hand_obs"].clone(), t["hand_fut"].clone()
    add_hand_noise(b, t, 0.1, np.random.default_rng(0))
    assert torch.equal(t["hand_fut"], fut)  # the targets stay clean
    d_obs, d_in = (b["hand_obs"] - obs).std().item(), (t["hand_fut_in"] - fut).std().item()
    assert 0.07 < d_obs < 0.13 and 0.07 < d_in < 0.13
    b2, t2 = _batch(data)
    add_hand_noise(b2, t2, 0.1, np.random.default_rng(0))
    assert torch.equal(b2["hand_obs"], b["hand_obs"]) and torch.equal(t2["hand_fut_in"], t["hand_fut_in"])
    with pytest.raises(ConfigError, match="hand_noise must be >= 0"):
        train(data, "unused", steps=1, hand_noise=-1.0)


def test_noise_trained_rollout_tracks_its_demonstration_across_chunks(tmp_path):
    """A tiny dpp overfit on one trajectory that starts with a pause, with the deploy defaults' hand noise
    and pause skipping, run autoregressively over whole chunks on its own predictions (the deploy loop's
    re-planning without the robot): it must pass every demonstrated wrist position within 2 cm, not stall
    in the pause, and end within 2 cm of the demonstration's end; and its checkpoint carries the start hand."""
    from dppipe.policy.inference import PolicyRunner
    from dppipe.policy.language import hashed_embed
    from dppipe.policy.synthetic import make_episodes
    from dppipe.policy.tokenize import tokenize

    ep = make_episodes(1, seed=3, T=48)[0]
    kp = np.array(ep.keypoints)
    kp = np.concatenate([kp[:1].repeat(8, 0), kp])  # rest 8 frames before moving, as the demonstrations do
    pts = np.concatenate([ep.points[:1].repeat(8, 0), ep.points])
    con = np.concatenate([ep.contacts[:1].repeat(8, 0), ep.contacts])
    import dataclasses

    ep = dataclasses.replace(ep, keypoints=kp, points=pts, obj_valid=np.ones(pts.shape[:2], bool), contacts=con)
    arrays, _ = tokenize([ep], embed=hashed_embed, val_fraction=0.0)
    sizes = dict(n_layer=2, n_head=2, n_embd=32, pointnet_width=32, horizon=8)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a tiny model: a second thread only waits
    try:
        r = train(arrays, tmp_path / "m", stage="finetune", arch="dpp", sizes=sizes, steps=int(os.environ.get("T_STEPS", 200)),
                  batch_size=32, lr=2e-3, warmup_steps=20, checkpoint_every=10**6, val_samples=16,
                  hand_noise=float(os.environ.get("T_NOISE", 0.05)), idle_m=float(os.environ.get("T_IDLE", 0.001)))
    finally:
        torch.set_num_threads(threads)
    pol = PolicyRunner.load(r.weights, embed=hashed_embed)
    np.testing.assert_allclose(pol.start_hand, kp[0], atol=1e-5)  # the checkpoint carries its first hand
    hand, c, t, path = kp[0], con[0], 0, [kp[0]]
    while t < len(kp) - 1:
        ch = pol.predict(instruction=ep.instruction, obj_names=ep.obj_names, obj_points=pts[t], hand=hand[None],
                         contacts=c[None])
        n = min(8, len(kp) - 1 - t)
        path += list(ch.keypoints[:n])
        hand, c, t = ch.keypoints[n - 1], (ch.contact_prob[n - 1] > 0.5).astype(np.uint8), t + n
    path = np.stack(path)
    # every demonstrated wrist position is passed within 2 cm, and the rollout ends within 2 cm of the end
    gap = np.linalg.norm(kp[:, None, 0] - path[None, :, 0], axis=-1).min(1)
    assert gap.max() < 0.02, gap.max()
    assert np.linalg.norm(path[-1, 0] - kp[-1, 0]) < 0.02


def test_early_stopping_keeps_the_best_held_out_weights(tmp_path):
    arrays = make_arrays(n=6, T=24, val_fraction=0.34, seed=5)[0]
    res = train(arrays, tmp_path, stage="pretrain", arch="dpp", sizes=TINY, steps=2000, lr=2e-2, warmup_steps=5,
                eval_every=10, patience=3, val_samples=64, **{k: v for k, v in FAST.items() if k != "val_samples"})
    m = res.metrics
    assert m["stopped_early"] and m["steps"] < 2000
    assert m["steps"] - m["best_step"] == 3 * 10  # three evaluations without a better one
    vals = dict(zip(res.history["val_step"], res.history["val_l1_tf"]))
    assert m["best_val_l1_tf"] == min(vals.values()) == vals[m["best_step"]]
    # the saved weights are the best ones: their held-out loss is the best one, not the last evaluation's
    val = PolicyDataset(arrays, split="val", horizon=8)
    ev = evaluate(load_policy(tmp_path), val, n_samples=64)
    assert ev["val_l1_tf"] == pytest.approx(m["best_val_l1_tf"], rel=1e-5)


def test_patience_needs_evaluations(tmp_path):
    arrays = make_arrays(n=2, T=12, val_fraction=0.5)[0]
    with pytest.raises(ConfigError, match="needs eval_every"):
        train(arrays, tmp_path, sizes=TINY, steps=5, patience=2)


def test_early_stopping_can_keep_the_last_weights(tmp_path):
    arrays = make_arrays(n=6, T=24, val_fraction=0.34, seed=5)[0]
    kw = dict(stage="pretrain", arch="dpp", sizes=TINY, steps=2000, lr=2e-2, warmup_steps=5, eval_every=10, patience=3,
              val_samples=64, **{k: v for k, v in FAST.items() if k != "val_samples"})
    last = train(arrays, tmp_path / "last", restore_best=False, **kw)
    best = train(arrays, tmp_path / "best", **kw)
    assert last.metrics["steps"] == best.metrics["steps"] < 2000  # the same run, stopped at the same step
    val = PolicyDataset(arrays, split="val", horizon=8)
    ev_last = evaluate(load_policy(tmp_path / "last"), val, n_samples=64)
    ev_best = evaluate(load_policy(tmp_path / "best"), val, n_samples=64)
    assert ev_best["val_l1_tf"] == pytest.approx(best.metrics["best_val_l1_tf"], rel=1e-5)
    assert ev_last["val_l1_tf"] > ev_best["val_l1_tf"]  # the last evaluation was not the best one
    assert ev_last["val_l1_tf"] == pytest.approx(last.history["val_l1_tf"][-1], rel=1e-5)


def test_train_parallel_from_a_script_without_a_main_guard_fails_with_the_reason(tmp_path):
    """Spawned ranks re-import the calling script; without `if __name__ == "__main__":` they die at import.
    The caller gets a one-line StageError naming the guard (it used to block, writing the dataset down a
    dead child's pipe)."""
    script = tmp_path / "unguarded.py"
    script.write_text(
        "from dppipe.policy.synthetic import make_arrays\n"
        "from dppipe.policy.train import train_parallel\n"
        "arrays, _ = make_arrays(n=2, T=20, val_fraction=0.0, seed=3)\n"
        f"train_parallel(arrays, {str(tmp_path / 'out')!r}, processes=2, stage='pretrain', steps=2, batch_size=4,\n"
        "               sizes=dict(n_layer=1, n_head=1, n_embd=16, pointnet_width=16, horizon=4))\n")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode != 0
    assert 'StageError: train_parallel' in proc.stderr and '__name__ == "__main__"' in proc.stderr.splitlines()[-1]


def test_the_weights_moving_average_is_what_is_saved_and_resumes_exactly(data, tmp_path):
    """ema: the saved policy is the average of the raw weights (after one step with the warm-up's decay
    2/11: 2/11 of the initial weights and 9/11 of the stepped ones), training follows the raw weights
    (the same losses as without it), and a killed run resumes to the same average."""
    kw = dict(stage="pretrain", arch="dpp", sizes=TINY, **FAST)
    w0 = load_policy(train(data, tmp_path / "w0", steps=0, **kw).weights).state_dict()
    w1 = load_policy(train(data, tmp_path / "w1", steps=1, **kw).weights).state_dict()
    we = load_policy(train(data, tmp_path / "we", steps=1, ema=0.999, **kw).weights).state_dict()
    params = {n for n, _ in PointPolicy(PolicyConfig(**TINY)).named_parameters()}
    d = 2.0 / 11.0
    moved = 0
    for k in params:
        assert torch.allclose(we[k], d * w0[k] + (1 - d) * w1[k], atol=1e-6), k
        moved += int(not torch.equal(w0[k], w1[k]))
    assert moved > len(params) // 2  # one step moved most parameters, so the test can tell
    kw = dict(kw, steps=12, checkpoint_every=4, log_every=1)
    raw = train(data, tmp_path / "raw", **kw)
    whole = train(data, tmp_path / "whole", ema=0.9, **kw)
    assert whole.history["loss"] == raw.history["loss"]  # the average does not steer training
    a, b = load_policy(tmp_path / "raw").state_dict(), load_policy(tmp_path / "whole").state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in params)
    train(data, tmp_path / "killed", ema=0.9, stop_after=6, **kw)
    train(data, tmp_path / "killed", ema=0.9, **kw)
    c = load_policy(tmp_path / "killed").state_dict()
    for k, v in b.items():
        assert torch.equal(v, c[k]), k
    with pytest.raises(ConfigError, match="ema must be within"):
        train(data, tmp_path / "bad", **dict(kw, steps=1, ema=1.0))


def test_object_memory_shows_a_hidden_object_at_its_last_seen_points_and_tells_deploy(data, tmp_path):
    """object_memory: a frame where an object is hidden shows the points of the last frame of its episode
    that saw it (valid), never a frame of another episode and never a later one; the checkpoint carries
    the setting to the deploy runner, which then remembers as training did."""
    from dppipe.policy.dataset import last_seen_frames
    from dppipe.policy.inference import PolicyRunner

    ov = np.array([[0, 1], [1, 0], [0, 0], [0, 1], [1, 0], [0, 0]], bool)
    src = last_seen_frames(ov, np.array([3, 6]))
    assert src[:, 0].tolist() == [0, 1, 1, 3, 4, 4]  # frame 3 starts an episode and never saw slot 0: itself
    assert src[:, 1].tolist() == [0, 0, 0, 3, 3, 3]
    arrays = dict(data)
    ov = np.asarray(arrays["obj_valid"], bool).copy()
    t = 5  # hide the target from frame t of the first episode on
    end = int(np.asarray(arrays["episode_ends"])[0])
    ov[t:end, 0] = False
    arrays["obj_valid"] = ov
    kw = dict(split="all", horizon=8)
    plain, memory = PolicyDataset(arrays, **kw), PolicyDataset(arrays, object_memory=True, **kw)
    i = int(np.flatnonzero(plain.index == t + 2)[0])  # a sample starting where the target is hidden
    b0, _ = plain.batch(np.array([i]))
    b1, _ = memory.batch(np.array([i]))
    seen, _ = plain.batch(np.array([int(np.flatnonzero(plain.index == t - 1)[0])]))
    assert bool(seen["obj_valid"][0, 0]) and not bool(b0["obj_valid"][0, 0]) and bool(b1["obj_valid"][0, 0])
    assert torch.equal(b1["obj_pts"][0, 0], seen["obj_pts"][0, 0])  # the last sighting's points
    res = train(arrays, tmp_path / "m", stage="pretrain", arch="dpp", sizes=TINY, steps=2, object_memory=True, **FAST)
    assert PolicyRunner.load(res.out_dir, embed=lambda texts: np.zeros((len(texts), 384), np.float32)).object_memory
    res = train(arrays, tmp_path / "p", stage="pretrain", arch="dpp", sizes=TINY, steps=2, **FAST)
    assert not PolicyRunner.load(res.out_dir, embed=lambda texts: np.zeros((len(texts), 384), np.float32)).object_memory
