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
