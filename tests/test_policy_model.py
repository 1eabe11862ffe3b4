"""The point policy's model: shapes, teacher forcing = autoregression, KV cache, the contact channel."""

import numpy as np
import pytest
import torch

from dppipe.policy.dataset import PolicyDataset
from dppipe.policy.model import ARCHS, PointPolicy, PolicyConfig
from dppipe.policy.synthetic import make_arrays



TINY = dict(n_layer=2, n_head=2, n_embd=32, pointnet_width=32)


@pytest.fixture(scope="module")
def batch():
    arrays, _ = make_arrays(n=3, T=24)
    ds = PolicyDataset(arrays, split="all", n_obs=2)
    return ds.batch(np.arange(0, len(ds), 7))


def _model(arch="dpp", contact=False, n_obs=2, seed=0):
    torch.manual_seed(seed)
    return PointPolicy(PolicyConfig(arch=arch, use_contact=contact, n_obs=n_obs, **TINY)).eval()


@pytest.mark.parametrize("arch", [a for a in ARCHS if a != "joint-space"])  # its own: test_joint_space.py
def test_forward_shapes_and_loss(batch, arch):
    b, t = batch
    contact = arch != "point-policy"
    out, loss = _model(arch, contact)(b, t)
    B = b["lang"].shape[0]
    assert out["hand"].shape == (B, 16, 18)
    assert (out["contact_logits"] is None) == (not contact)
    if contact:
        assert out["contact_logits"].shape == (B, 16, 5)
        assert set(loss) == {"l1", "bce", "total"}
        torch.testing.assert_close(loss["total"], loss["l1"] + loss["bce"])
    else:
        assert set(loss) == {"l1", "total"}


@pytest.mark.parametrize("contact", [False, True])
def test_teacher_forcing_equals_step_by_step_rollout_fed_ground_truth(batch, contact):
    b, t = batch
    m = _model("dpp", contact)
    with torch.no_grad():
        m.contact_proj[2].weight.normal_() if contact else None  # a non-trivial contact input
        tf, _ = m(b, t)
    for use_cache in (True, False):
        ar = m.generate(b, use_cache=use_cache, teacher=t)
        torch.testing.assert_close(ar["hand"], tf["hand"], atol=1e-5, rtol=1e-5)
        if contact:
            torch.testing.assert_close(ar["contact_logits"], tf["contact_logits"], atol=1e-5, rtol=1e-5)


def test_kv_cache_rollout_equals_recomputed_rollout(batch):
    b, _ = batch
    m = _model("dpp", contact=True)
    kv, nokv = m.generate(b, use_cache=True), m.generate(b, use_cache=False)
    torch.testing.assert_close(kv["hand"], nokv["hand"], atol=1e-5, rtol=1e-5)
    assert kv["hand"].shape == (b["lang"].shape[0], 16, 18)


def test_causal_outputs_do_not_see_the_future(batch):
    b, t = batch
    m = _model("dpp")
    out1, _ = m(b, t)
    t2 = dict(t)
    t2["hand_fut"] = t["hand_fut"].clone()
    t2["hand_fut"][:, 8:] += 1.0  # change the inputs from step 8 on
    out2, _ = m(b, t2)
    assert torch.equal(out1["hand"][:, :9], out2["hand"][:, :9])
    assert not torch.equal(out1["hand"][:, 9:], out2["hand"][:, 9:])


def test_empty_object_slots_are_zero_embeddings(batch):
    b, _ = batch
    m = _model("dpp")
    b2 = dict(b)
    b2["obj_pts"] = b["obj_pts"] + torch.randn_like(b["obj_pts"]) * (~b["obj_valid"])[..., None, None]
    b2["obj_sem"] = b["obj_sem"] + torch.randn_like(b["obj_sem"]) * (~b["obj_valid"])[..., None]
    assert (~b["obj_valid"]).any()
    p1, p2 = m.embed_prefix(b), m.embed_prefix(b2)
    assert torch.equal(p1, p2)
    K = b["obj_valid"].shape[1]
    empty = (~b["obj_valid"]).nonzero()
    i, k = empty[0].tolist()
    assert torch.count_nonzero(p1[i, 1 + 2 * k]) == 0 and torch.count_nonzero(p1[i, 2 + 2 * k]) == 0
    assert p1.shape[1] == 2 + 2 * K


def test_fresh_contact_channel_leaves_hand_predictions_bit_identical(batch):
    b, t = batch
    m = _model("dpp", contact=False)
    before_tf, _ = m(b, t)
    before_ar = m.generate(b)
    m.add_contact_channel()
    after_tf, _ = m(b, t)
    after_ar = m.generate(b)
    assert torch.equal(before_tf["hand"], after_tf["hand"])
    assert torch.equal(before_ar["hand"], after_ar["hand"])


@pytest.mark.parametrize("arch", ["dpp", "no-ar"])
def test_contact_loss_puts_no_gradient_on_the_backbone(batch, arch):
    b, t = batch
    m = _model(arch, contact=True).train()
    _, loss = m(b, t)
    loss["bce"].backward()
    head = {n for n, p in m.named_parameters() if n.startswith("contact_head.")}
    assert head and all(m.get_parameter(n).grad is not None and m.get_parameter(n).grad.abs().sum() > 0 for n in head)
    for n, p in m.named_parameters():
        if n not in head:
            assert p.grad is None or torch.count_nonzero(p.grad) == 0, n


def test_config_is_validated_with_a_message():
    with pytest.raises(ValueError, match="arch 'transformer' is not one of dpp, no-ar, point-policy"):
        PolicyConfig(arch="transformer")
    with pytest.raises(ValueError, match="no contact channel"):
        PolicyConfig(arch="point-policy", use_contact=True)
    with pytest.raises(ValueError, match="unknown PolicyConfig keys \\['n_embed'\\]"):
        PolicyConfig.from_dict({"n_embed": 3})


# --- the target frame ------------------------------------------------------------------------------


def _shifted(b, t, d):
    """The same scene moved by d (normalised units): hand, points, camera position and origin."""
    d = torch.as_tensor(d, dtype=torch.float32)
    b = dict(b, hand_obs=b["hand_obs"] + d.repeat(6), obj_pts=b["obj_pts"] + d, origin=b["origin"] + d)
    extr = b["extr"].clone()
    extr[:, 3::4] += d
    b["extr"] = extr
    return b, dict(t, hand_fut=t["hand_fut"] + d.repeat(6))


def _frame_model(arch, frame, seed=0):
    torch.manual_seed(seed)
    contact = arch != "point-policy"
    return PointPolicy(PolicyConfig(arch=arch, use_contact=contact, n_obs=2, frame=frame, **TINY)).eval()


@pytest.mark.parametrize("arch", [a for a in ARCHS if a != "joint-space"])
def test_target_frame_moves_the_prediction_with_the_scene(batch, arch):
    b, t = batch
    d = [0.7, -0.4, 0.25]
    m = _frame_model(arch, "target")
    with torch.no_grad():
        out, loss = m(b, t)
        out2, loss2 = m(*_shifted(b, t, d))
    torch.testing.assert_close(out2["hand"], out["hand"] + torch.tensor(d).repeat(6), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(loss2["l1"], loss["l1"], atol=1e-6, rtol=1e-5)
    if out["contact_logits"] is not None:
        torch.testing.assert_close(out2["contact_logits"], out["contact_logits"], atol=1e-5, rtol=1e-5)
    gen, gen2 = m.generate(b), m.generate(_shifted(b, t, d)[0])
    torch.testing.assert_close(gen2["hand"], gen["hand"] + torch.tensor(d).repeat(6), atol=1e-5, rtol=1e-5)
    w = _frame_model(arch, "world")  # the paper's frame reads absolute positions: the same move changes it
    with torch.no_grad():
        for p in w.parameters():  # weights of a trained size, not the init's near-zero output
            p.add_(0.1 * torch.randn_like(p))
        a, a2 = w(b, t)[0]["hand"], w(*_shifted(b, t, d))[0]["hand"]
    assert (a2 - a - torch.tensor(d).repeat(6)).abs().max() > 1e-3


@pytest.mark.parametrize("frame", ["target", "target+world"])
def test_target_frame_teacher_forcing_equals_rollout_fed_ground_truth(batch, frame):
    b, t = batch
    m = _frame_model("dpp", frame)
    with torch.no_grad():
        tf, _ = m(b, t)
    for use_cache in (True, False):
        ar = m.generate(b, use_cache=use_cache, teacher=t)
        torch.testing.assert_close(ar["hand"], tf["hand"], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("arch", [a for a in ARCHS if a != "joint-space"])
def test_target_plus_world_frame_also_sees_the_hands_world_position(batch, arch):
    """Moving only the hand's world position (not its offset from the target) changes a target+world
    policy's step and leaves a target policy's unchanged."""
    b, t = batch
    d = [0.5, 0.2, -0.3]
    for frame, moves in (("target", False), ("target+world", True)):
        m = _frame_model(arch, frame)
        with torch.no_grad():
            for p in m.parameters():
                p.add_(0.1 * torch.randn_like(p))
            out = m(b, t)[0]["hand"]
            b2, t2 = _shifted(b, t, d)
            out2 = m(b2, t2)[0]["hand"] - torch.tensor(d).repeat(6)
        assert ((out2 - out).abs().max() > 1e-3) == moves, frame


def test_target_frame_needs_an_origin_and_no_joint_space(batch):
    b, t = batch
    m = _frame_model("dpp", "target")
    with pytest.raises(ValueError, match="needs batch\\['origin'\\]"):
        m({k: v for k, v in b.items() if k != "origin"}, t)
    with pytest.raises(ValueError, match="frame 'side' is not one of world, target"):
        PolicyConfig(frame="side")
    with pytest.raises(ValueError, match="joint-space.*frame must be 'world'"):
        PolicyConfig(arch="joint-space", action_dim=7, frame="target")


def test_episode_origin_is_the_targets_first_seen_centroid():
    from dppipe.policy.dataset import episode_origins, scene_origin

    arrays, _ = make_arrays(n=3, T=24)
    arrays = {k: np.array(v) for k, v in arrays.items()}
    ends = arrays["episode_ends"]
    b1 = int(ends[0])  # episode 1: its target unseen for the first 5 frames
    arrays["obj_valid"][b1:b1 + 5, 0] = False
    b2 = int(ends[1])  # episode 2: its target never seen -> its first wrist
    arrays["obj_valid"][b2:, 0] = False
    o = episode_origins(arrays)
    np.testing.assert_allclose(o[0], arrays["points"][0, 0].mean(0), atol=1e-6)
    np.testing.assert_allclose(o[1], arrays["points"][b1 + 5, 0].mean(0), atol=1e-6)
    np.testing.assert_allclose(o[2], arrays["keypoints"][b2, 0], atol=1e-6)
    assert scene_origin(np.full((1, 4, 3), np.nan), [True]) is None  # non-finite points are no origin
    ds = PolicyDataset(arrays, split="all")
    bt, _ = ds.batch(np.arange(len(ds)))
    want = (o[ds.ep[ds.index]] - ds.mean) / ds.scale
    np.testing.assert_allclose(bt["origin"].numpy(), want, atol=1e-5)


@pytest.mark.parametrize("arch", ["dpp", "no-ar", "point-policy"])
def test_encoding_only_valid_slots_gives_the_reference_loss_and_gradients(batch, arch):
    """The training fast path (PointNet over the valid object slots only) against the reference (every
    slot encoded, empty ones masked to zero): the same tokens, loss and gradients to float tolerance."""
    b, t = batch
    b = dict(b)
    valid = b["obj_valid"].clone()
    valid[::2, 1:] = False  # a batch with empty slots in some samples, full ones in others
    valid[1::3] = True
    b["obj_valid"] = valid
    m = _model(arch, contact=arch != "point-policy").train()

    def reference(pts, v):
        return m.pointnet(pts) * v[..., None].to(pts.dtype)  # (B, K, C): every slot encoded

    grads = []
    for encode in (m.encode_objects, reference):
        m.zero_grad(set_to_none=True)
        tok = encode(b["obj_pts"], b["obj_valid"])
        assert tok.shape == (*valid.shape, TINY["n_embd"])
        assert torch.all(tok[~valid] == 0)
        orig = m.encode_objects
        m.encode_objects = encode
        try:
            _, loss = m(b, t)
        finally:
            m.encode_objects = orig
        loss["total"].backward()
        grads.append((loss["total"].detach(), tok.detach(), {n: p.grad.clone() for n, p in m.named_parameters()
                                                              if p.grad is not None}))
    (l_fast, tok_fast, g_fast), (l_ref, tok_ref, g_ref) = grads
    torch.testing.assert_close(tok_fast, tok_ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(l_fast, l_ref, rtol=1e-5, atol=1e-7)
    assert set(g_fast) == set(g_ref) and any("pointnet" in n for n in g_fast)
    for n in g_ref:
        torch.testing.assert_close(g_fast[n], g_ref[n], rtol=1e-4, atol=1e-6, msg=n)


def test_encoding_with_no_valid_slot_is_all_zero_tokens(batch):
    b, _ = batch
    m = _model()
    tok = m.encode_objects(b["obj_pts"], torch.zeros_like(b["obj_valid"]))
    assert tok.shape == (*b["obj_valid"].shape, TINY["n_embd"]) and torch.all(tok == 0)


def test_robot_hand_token_feeds_the_robots_view_and_keeps_human_targets():
    arrays, _ = make_arrays(n=2, T=20)
    shift = np.array([0.0, 0.01, 0.0], np.float32)
    arrays = dict(arrays, robot_keypoints=arrays["keypoints"] + shift)
    arrays["robot_keypoints"][5] = np.nan  # unknown there: the human hand stands in
    human = PolicyDataset(arrays, split="all", n_obs=2)
    robot = PolicyDataset(arrays, split="all", n_obs=2, hand_token="robot")
    idx = np.arange(len(human))
    (bh, th), (br, tr) = human.batch(idx), robot.batch(idx)
    for k in th:  # the targets, the teacher-forced future hands among them, are the human keypoints
        assert torch.equal(th[k], tr[k]), k
    d = (br["hand_obs"] - bh["hand_obs"]).numpy().reshape(len(idx), 2, 6, 3)
    frames = robot.index[idx]
    hist = np.stack([np.clip(frames - 1, robot.ep_start[frames], None), frames], 1)  # (B, 2) history frames
    expect = np.where((hist == 5)[..., None, None], 0.0, shift / human.scale)
    np.testing.assert_allclose(d, np.broadcast_to(expect, d.shape), atol=1e-5)
    with pytest.raises(Exception, match="robot_keypoints"):
        PolicyDataset({k: v for k, v in arrays.items() if k != "robot_keypoints"}, hand_token="robot")
