"""The sam3 backend on a tiny randomly initialised Sam3VideoModel saved to disk (no download)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

IMG, PATCH, HID = 56, 14, 128  # tracker hidden must exceed its 64-channel memory (transformers splits it)


def _tiny_sam3(folder):
    from tokenizers import AddedToken, Tokenizer, models, pre_tokenizers
    from transformers import (PreTrainedTokenizerFast, Sam3Config, Sam3TrackerVideoConfig, Sam3VideoConfig,
                              Sam3VideoModel, Sam3VisionConfig, Sam3ViTConfig)

    n = IMG // PATCH
    feats = [[4 * n, 4 * n], [2 * n, 2 * n], [n, n]]

    def vit(layers):
        return Sam3ViTConfig(hidden_size=32, num_hidden_layers=layers, num_attention_heads=2, intermediate_size=64,
                             image_size=IMG, patch_size=PATCH, window_size=2, global_attn_indexes=[layers - 1],
                             pretrain_image_size=IMG)

    small = dict(num_attention_heads=2, intermediate_size=64)
    detector = Sam3Config(
        vision_config=Sam3VisionConfig(backbone_config=vit(2), fpn_hidden_size=HID, backbone_feature_sizes=feats),
        text_config=dict(vocab_size=40, hidden_size=32, intermediate_size=64, projection_dim=32, num_hidden_layers=1,
                         num_attention_heads=2, max_position_embeddings=32, bos_token_id=0, eos_token_id=1),
        geometry_encoder_config=dict(hidden_size=HID, num_layers=1, **small),
        detr_encoder_config=dict(hidden_size=HID, num_layers=1, **small),
        detr_decoder_config=dict(hidden_size=HID, num_layers=1, num_queries=3, **small),
        mask_decoder_config=dict(hidden_size=HID, num_upsampling_stages=2, num_attention_heads=2),
    )
    tracker = Sam3TrackerVideoConfig(
        vision_config=Sam3VisionConfig(backbone_config=vit(1), fpn_hidden_size=HID, backbone_feature_sizes=feats),
        prompt_encoder_config=dict(hidden_size=HID, image_size=IMG, patch_size=PATCH),
        mask_decoder_config=dict(hidden_size=HID, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32),
        memory_attention_hidden_size=HID, memory_attention_num_layers=1, memory_attention_feed_forward_hidden_size=64,
        memory_attention_rope_feat_sizes=[n, n], memory_encoder_hidden_size=HID, mask_downsampler_embed_dim=HID,
        memory_fuser_embed_dim=HID, memory_fuser_intermediate_dim=64, memory_fuser_num_layers=1, num_maskmem=2,
        max_object_pointers_in_encoder=2, image_size=IMG,
    )
    cfg = Sam3VideoConfig(detector_config=detector, tracker_config=tracker, low_res_mask_size=4 * n, hotstart_delay=0,
                          score_threshold_detection=0.0, new_det_thresh=0.0, max_num_objects=2)
    torch.manual_seed(0)
    Sam3VideoModel(cfg).eval().save_pretrained(folder)
    # a character-level tokenizer standing in for CLIP's
    specials = ["<|startoftext|>", "<|endoftext|>"]
    vocab = {t: i for i, t in enumerate(specials + [chr(c) for c in range(97, 123)] + [" "])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<|endoftext|>"))
    tok.pre_tokenizer = pre_tokenizers.Split(pattern="", behavior="isolated")
    tok.add_special_tokens([AddedToken(s, special=True) for s in specials])
    PreTrainedTokenizerFast(tokenizer_object=tok, bos_token=specials[0], eos_token=specials[1],
                            pad_token=specials[1]).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def sam3_weights(tmp_path_factory):
    return _tiny_sam3(tmp_path_factory.mktemp("models") / "sam3-tiny")


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_sam3_segments_by_text_and_corrupt_frames_are_invalid(sam3_weights, one_thread):
    from dppipe.vision.segment import Sam3VideoSegmenter

    seg = Sam3VideoSegmenter(sam3_weights, device="cpu")
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    frames[1] = None  # corrupt
    res = seg.segment(frames, ["ball", "bowl"])
    assert res.masks.shape == (3, 2, 48, 64) and res.masks.dtype == np.uint8
    assert set(np.unique(res.masks)) <= {0, 1}
    assert not res.valid[1].any() and res.masks[1].sum() == 0
    assert res.valid[0].all()  # the random detector fires on everything at threshold 0
    for t, k in zip(*np.nonzero(res.valid)):
        assert res.masks[t, k].any() and 0 <= res.score[t, k] <= 1
    again = seg.segment(frames, ["ball", "bowl"])
    assert np.array_equal(again.masks, res.masks)


def test_sam3_weights_digest_enters_the_key(sam3_weights, tmp_path, monkeypatch):
    from dppipe.manifest import KeySpec
    from dppipe.stage import get_stage
    from dppipe.vision.backends import weights_digest

    monkeypatch.setenv("DPPIPE_MODELS", str(sam3_weights.parent))
    stage = get_stage("segment")
    p = stage.parse_params({"backend": "sam3", "weights": "sam3-tiny", "objects": "lexicon"})
    b = stage.backend(p)
    assert b.name == "sam3" and b.digest == weights_digest(sam3_weights)
    key = KeySpec(stage="segment", version=stage.version, params=p.model_dump(mode="json"), backend=b).key
    (sam3_weights / "config.json").write_text((sam3_weights / "config.json").read_text() + " ")
    b2 = stage.backend(p)
    assert b2.digest != b.digest
    assert KeySpec(stage="segment", version=stage.version, params=p.model_dump(mode="json"), backend=b2).key != key


def test_missing_weights_name_what_exists(tmp_path, monkeypatch):
    from dppipe.errors import ConfigError
    from dppipe.stage import get_stage

    (tmp_path / "other-model").mkdir()
    monkeypatch.setenv("DPPIPE_MODELS", str(tmp_path))
    stage = get_stage("segment")
    p = stage.parse_params({"backend": "sam3", "weights": "sam3-large"})
    with pytest.raises(ConfigError, match=r"sam3-large does not exist; .* holds: other-model"):
        stage.backend(p)


def test_stage_runs_sam3_from_the_models_folder(sam3_weights, tmp_path, monkeypatch, one_thread):
    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.testing import ingest_folder, make_episode

    monkeypatch.setenv("DPPIPE_MODELS", str(sam3_weights.parent))
    monkeypatch.setenv("DPPIPE_DEVICE", "cpu")
    store = Store(tmp_path / "store")
    make_episode(tmp_path / "eps", n_frames=3, size=(64, 48))
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    params = {"backend": "sam3", "weights": "sam3-tiny", "require_target": False}
    key = run_stage(store, "segment", params, inputs={"source": src}, episode="ep0")
    art = store.open("segment", key)
    assert art.attrs["names"] == ["ball", "bowl"]  # the sidecar's objects, each a text query
    assert art.array("masks").shape == (3, 2, 48, 64)
    assert art.manifest.spec.backend.digest is not None
