"""Tokenizing episodes: concatenation, gaps, the text table, the split, VITRA-1M, MiniLM, the stages."""

import io
import pickle
from pathlib import Path

import numpy as np
import pytest

from dppipe.errors import ConfigError
from dppipe.policy.dataset import PolicyDataset
from dppipe.policy.language import TEXT_DIM, hashed_embed
from dppipe.policy.synthetic import make_episodes
from dppipe.policy.tokenize import EpisodeData, load_vitra, split_episodes, tokenize

VITRA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "vitra_example"
VITRA_NPY = VITRA / "Ego4D_03cc49c3-a7d1-445b-9a2a-545c4fae6843_ep_example.npy"


def test_episodes_are_concatenated_with_episode_ends_and_a_shared_text_table():
    eps = make_episodes(3, T=10)
    arrays, attrs = tokenize(eps, embed=hashed_embed, val_fraction=0.34, seed=1)
    assert arrays["episode_ends"].tolist() == [10, 20, 30]
    assert arrays["keypoints"].shape == (30, 6, 3) and arrays["points"].shape == (30, 4, 128, 3)
    np.testing.assert_array_equal(arrays["keypoints"][10:20], eps[1].keypoints)
    assert len(attrs["texts"]) == len(set(attrs["texts"])) == arrays["text_emb"].shape[0]
    for i, ep in enumerate(eps):  # names and instructions map to their rows
        k = len(ep.obj_names)
        assert [attrs["texts"][j] for j in arrays["obj_text"][i, :k]] == list(ep.obj_names)
        assert (arrays["obj_text"][i, k:] == -1).all() and not arrays["obj_valid"][10 * i, k:].any()
        assert attrs["texts"][arrays["text"][10 * i]] == ep.instruction
    assert arrays["is_val"].sum() == 1 and arrays["contact_valid"].all()
    again, _ = tokenize(eps, embed=hashed_embed, val_fraction=0.34, seed=1)
    for k in arrays:
        np.testing.assert_array_equal(arrays[k], again[k])


def test_tracker_gaps_are_filled_but_not_supervised_and_nan_points_replaced():
    ep = make_episodes(1, T=12)[0]
    kp = ep.keypoints.copy()
    kp[4:6] = np.nan
    pts = ep.points.copy()
    pts[3, 0, :100] = np.nan  # 28 valid points left in frame 3
    pts[7, 0] = np.nan  # none left in frame 7
    src_kp, src_pts = kp.copy(), pts.copy()
    arrays, _ = tokenize([EpisodeData(ep.name, kp, ep.instruction, points=pts, obj_valid=ep.obj_valid,
                                      obj_names=ep.obj_names)], embed=hashed_embed)
    np.testing.assert_array_equal(kp, src_kp)  # inputs untouched
    np.testing.assert_array_equal(pts, src_pts)
    assert np.isfinite(arrays["keypoints"]).all() and np.isfinite(arrays["points"]).all()
    np.testing.assert_allclose(arrays["keypoints"][4], (2 * kp[3] + kp[6]) / 3, atol=1e-6)
    assert arrays["hand_valid"].tolist() == [True] * 4 + [False] * 2 + [True] * 6
    assert arrays["obj_valid"][3, 0] and not arrays["obj_valid"][7, 0]
    assert set(map(tuple, arrays["points"][3, 0])) <= set(map(tuple, src_pts[3, 0, 100:]))
    ds = PolicyDataset(arrays, split="all", horizon=4)
    assert 4 not in ds.index and 5 not in ds.index
    _, t = ds.batch(np.flatnonzero(ds.index == 2))
    assert t["fut_mask"][0].tolist() == [True, False, False, True]  # frames 3, 4, 5, 6


def test_episodes_without_any_hand_frame_are_dropped_and_named():
    good, bad = make_episodes(2, T=6)
    bad.keypoints = np.full_like(bad.keypoints, np.nan)
    arrays, attrs = tokenize([good, bad], embed=hashed_embed)
    assert attrs["dropped"] == [bad.name] and arrays["episode_ends"].tolist() == [6]
    with pytest.raises(ConfigError, match=r"no episode has a valid hand frame \(1 given: ep001\)"):
        tokenize([bad], embed=hashed_embed)
    with pytest.raises(ConfigError, match=r"episode 'x': keypoints have shape \(6, 21, 3\), expected \(T, 6, 3\)"):
        tokenize([EpisodeData("x", np.zeros((6, 21, 3)), "t")], embed=hashed_embed)


def test_split_is_seeded_and_by_episode():
    a, b = split_episodes(20, 0.2, seed=3), split_episodes(20, 0.2, seed=3)
    assert a.sum() == 4 and (a == b).all() and (a != split_episodes(20, 0.2, seed=4)).any()
    assert not split_episodes(1, 0.5, 0).any() and split_episodes(2, 0.01, 0).sum() == 1
    arrays, _ = tokenize(make_episodes(4, T=5), embed=hashed_embed, val_fraction=0.5)
    train, val = PolicyDataset(arrays, split="train"), PolicyDataset(arrays, split="val")
    assert set(train.ep[train.index]).isdisjoint(val.ep[val.index]) and len(train) + len(val) == 20


@pytest.mark.skipif(not VITRA_NPY.exists(), reason="../shared/data/vitra_example is absent")
def test_vitra_episode_keypoints_captions_and_extrinsics():
    from dppipe.io.safe_pickle import safe_load

    raw = safe_load(VITRA_NPY)
    eps = load_vitra(VITRA_NPY, hands=("left", "right"))
    assert [e.name for e in eps] == ["03cc49c3-a7d1-445b-9a2a-545c4fae6843:right"]  # the left hand is absent
    ep = eps[0]
    np.testing.assert_allclose(ep.keypoints, raw["right"]["joints_worldspace"][:, [0, 4, 8, 12, 16, 20]], rtol=1e-6)
    np.testing.assert_allclose(ep.T_world_from_cam @ raw["extrinsics"], np.broadcast_to(np.eye(4), (25, 4, 4)), atol=1e-9)
    assert ep.instruction == [("Pick up the spray bottle.", 0, 25)]
    arrays, attrs = tokenize(eps, embed=hashed_embed)
    assert arrays["hand_valid"].all() and attrs["texts"] == ["Pick up the spray bottle."]
    assert not arrays["obj_valid"].any()  # no extraction attached: empty slots


def test_vitra_pickle_with_foreign_classes_is_refused(tmp_path):
    evil = tmp_path / "evil.npy"
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "|O", "fortran_order": False, "shape": ()})
    buf.write(pickle.dumps({"extrinsics": Path("/etc")}))
    evil.write_bytes(buf.getvalue())
    with pytest.raises(ConfigError, match="not admitted"):
        load_vitra(evil)


def test_minilm_embeds_offline_and_caches_by_text(monkeypatch):
    from dppipe.policy import language

    e = language.embed(["pick up the bottle", "grasp the bottle", "open the microwave door"])
    assert e.shape == (3, TEXT_DIM) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    assert e[0] @ e[1] > e[0] @ e[2] + 0.2  # related instructions are closer
    monkeypatch.setattr(language, "_model", lambda: pytest.fail("a cached text was encoded again"))
    np.testing.assert_array_equal(language.embed(["grasp the bottle"])[0], e[1])


def test_a_text_embeds_to_the_same_bits_whatever_its_company_and_the_thread_count(monkeypatch):
    """Which other texts are embedded alongside, in which order, and with how many torch threads must
    not change a text's bits (two runs of one pipeline gave other bytes when they did)."""
    import torch

    from dppipe.policy import language

    texts = ["pick the ball and place it in the bowl", "ball", "bowl", "a much longer instruction about a teddy bear"]
    monkeypatch.setattr(language, "_CACHE", {})
    a = language.embed(texts)
    monkeypatch.setattr(language, "_CACHE", {})
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        b = language.embed(texts[::-1] + ["another text entirely"])
    finally:
        torch.set_num_threads(threads)
    assert torch.get_num_threads() == threads
    np.testing.assert_array_equal(a, b[:4][::-1])


@pytest.mark.skipif(not VITRA_NPY.exists(), reason="../shared/data/vitra_example is absent")
def test_vitra_objects_come_from_the_matching_video_frames():
    from dppipe.policy.tokenize import vitra_frames, with_objects

    ep = load_vitra(VITRA_NPY)[0]
    video_pts = np.arange(30 * 2 * 128 * 3, dtype=np.float32).reshape(30, 2, 128, 3)
    frames = vitra_frames(VITRA_NPY) + 3  # pretend the annotation starts at video frame 3
    frames[-1] = 99  # outside the video: empty slots there
    ep2 = with_objects(ep, video_pts, np.ones((30, 2), bool), ["spray bottle", "table"], frames)
    arrays, attrs = tokenize([ep2], embed=hashed_embed)
    np.testing.assert_array_equal(arrays["points"][0, :2], video_pts[3])
    assert arrays["obj_valid"][:-1, :2].all() and not arrays["obj_valid"][-1].any()
    assert [attrs["texts"][i] for i in arrays["obj_text"][0, :2]] == ["spray bottle", "table"]


@pytest.mark.skipif(not VITRA_NPY.exists(), reason="../shared/data/vitra_example is absent")
def test_tokenize_stage_reads_a_vitra_folder(tmp_path):
    from dppipe.run import run_stage
    from dppipe.store import Store

    store = Store(tmp_path / "cache")
    key = run_stage(store, "tokenize", {"language": "hashed", "vitra": str(VITRA)}, {})
    art = store.open("tokenize", key)
    assert art.attrs["episodes"] == ["03cc49c3-a7d1-445b-9a2a-545c4fae6843:right"]
    assert art.array("keypoints").shape == (25, 6, 3) and art.manifest.metrics["n_frames"] == 25
    with pytest.raises(Exception, match="holds no \\*.npy annotation"):
        run_stage(store, "tokenize", {"language": "hashed", "vitra": str(tmp_path)}, {})
