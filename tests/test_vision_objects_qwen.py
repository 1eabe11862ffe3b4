"""The qwen-vl backend on a tiny randomly initialised Qwen3-VL saved to disk (no download)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

TEMPLATE = (
    "{% for m in messages %}<|im_start|>{{ m['role'] }}\n{% for c in m['content'] %}"
    "{% if c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>{% else %}{{ c['text'] }}{% endif %}"
    "{% endfor %}<|im_end|>\n{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def _tiny_qwen(folder):
    from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen3VLConfig, Qwen3VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    specials = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                "<|image_pad|>", "<|video_pad|>"]
    vocab = {t: i for i, t in enumerate(specials + [chr(c) for c in range(32, 127)] + ["\n"])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<|endoftext|>"))  # one token per character
    tok.pre_tokenizer = pre_tokenizers.Split(pattern="", behavior="isolated")
    tok.decoder = decoders.Fuse()
    tok.add_special_tokens([AddedToken(s, special=True, normalized=False) for s in specials])
    PreTrainedTokenizerFast(tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>",
                            chat_template=TEMPLATE).save_pretrained(folder)
    Qwen2VLImageProcessorPil(min_pixels=32 * 32 * 4, max_pixels=64 * 64, patch_size=8, merge_size=2,
                             temporal_patch_size=2).save_pretrained(folder)
    cfg = Qwen3VLConfig(
        text_config=dict(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=16, max_position_embeddings=512,
                         rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3],
                                          "mrope_interleaved": True}),
        vision_config=dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=8,
                           spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=32,
                           num_position_embeddings=64, deepstack_visual_indexes=[0]),
        image_token_id=vocab["<|image_pad|>"], video_token_id=vocab["<|video_pad|>"],
        vision_start_token_id=vocab["<|vision_start|>"], vision_end_token_id=vocab["<|vision_end|>"],
    )
    torch.manual_seed(0)
    Qwen3VLForConditionalGeneration(cfg).eval().save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def qwen_weights(tmp_path_factory):
    return _tiny_qwen(tmp_path_factory.mktemp("models") / "qwen-tiny")


def test_inputs_expand_the_image_placeholder_per_merged_patch(qwen_weights):
    from dppipe.vision.objects import QwenVLNamer

    q = QwenVLNamer(qwen_weights, device="cpu", max_new_tokens=6)
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    inp = q.inputs(img, "pick the cup")
    n_img = int((inp["input_ids"] == q.model.config.image_token_id).sum())
    assert n_img == int(inp["image_grid_thw"][0].prod()) // 4
    a = q.answer(img, "pick the cup")
    assert isinstance(a, str) and a == q.answer(img, "pick the cup")  # greedy: deterministic


def test_names_come_from_the_parsed_answer(qwen_weights, monkeypatch):
    from dppipe.errors import StageError
    from dppipe.vision.objects import QwenVLNamer

    q = QwenVLNamer(qwen_weights, device="cpu", max_new_tokens=4)
    img = np.zeros((48, 64, 3), np.uint8)
    monkeypatch.setattr(q, "answer", lambda image, instruction: '```json\n["Spray Bottle", "plant"]\n```')
    assert q.names(img, "spray the plant") == ["spray bottle", "plant"]
    monkeypatch.setattr(q, "answer", lambda image, instruction: "")
    with pytest.raises(StageError, match="gave no object names"):
        q.names(img, "spray the plant")


def test_stage_key_carries_both_digests(qwen_weights, monkeypatch):
    from dppipe.stage import get_stage
    from dppipe.vision.backends import weights_digest

    monkeypatch.setenv("DPPIPE_MODELS", str(qwen_weights.parent))
    stage = get_stage("segment")
    p = stage.parse_params({"objects": "qwen-vl", "qwen_weights": "qwen-tiny"})
    b = stage.backend(p)
    assert b.name == "prompted+qwen-vl" and b.digest == weights_digest(qwen_weights)


def test_stage_takes_its_names_from_qwen_vl(qwen_weights, tmp_path, monkeypatch):
    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.testing import ingest_folder, make_episode
    from dppipe.vision.objects import QwenVLNamer

    monkeypatch.setenv("DPPIPE_MODELS", str(qwen_weights.parent))
    monkeypatch.setenv("DPPIPE_DEVICE", "cpu")
    seen = {}

    def answer(self, image, instruction):  # the random model's text is noise; the wiring is what is tested
        seen["image"], seen["instruction"] = image.shape, instruction
        return '["ball"]'

    monkeypatch.setattr(QwenVLNamer, "answer", answer)
    store = Store(tmp_path / "store")
    make_episode(tmp_path / "eps", n_frames=3, size=(64, 48), instruction="pick up the red thing")
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    key = run_stage(store, "segment", {"objects": "qwen-vl", "qwen_weights": "qwen-tiny"}, inputs={"source": src},
                    episode="ep0")
    assert store.open("segment", key).attrs["names"] == ["ball"]
    assert seen == {"image": (48, 64, 3), "instruction": "pick up the red thing"}
