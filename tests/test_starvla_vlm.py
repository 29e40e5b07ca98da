"""The StarVLA-pi VLM wrapper (``starvla_layerroute.vlm``) on tiny offline Qwen-VL checkpoints.

The checkpoints are written by :mod:`lerobot_layerroute.fixtures.qwen_vl` (random weights,
local tokenizer, no download). Checked here: offline loading, StarVLA-style inputs (one
image placeholder per view, then the instruction), the cached states' shapes, the
"after layer n" = ``hidden_states[n + 1]`` rule (with forward hooks on the decoder
layers; the last entry carries the final norm), the valid-token mask for both padding
sides, and the error messages for a too-deep ``routing.vlm_layers`` and an unknown VLM id.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from lerobot_layerroute.fixtures.qwen_vl import (
    IMAGE_PAD,
    PAD,
    VIDEO_PAD,
    VISION_END,
    VISION_START,
    build_tiny_qwen2_5_vl,
    build_tiny_qwen3_vl,
)

VLM_MODULE = "lerobot_layerroute.policies.starvla_layerroute.vlm"
NUM_LAYERS = 6
WIDTH = 64
LAYERS = [1, 3, 5]
TOKENS_PER_56PX_IMAGE = 4  # 56x56 -> 64x64 (patch 16, merge 2) -> 2x2 merged tokens
INSTRUCTIONS = ["Pick up the red cube.", "Place the cube in the blue bowl, then push the block to the left."]


def _import_vlm():
    try:
        return importlib.import_module(VLM_MODULE)
    except ImportError:  # the package __init__ is missing or broken: load the file itself
        path = Path(__file__).resolve().parents[1] / "lerobot_layerroute/policies/starvla_layerroute/vlm.py"
        spec = importlib.util.spec_from_file_location(VLM_MODULE, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[VLM_MODULE] = module
        spec.loader.exec_module(module)
        return module


vlm = _import_vlm()


def _images(batch: int, views: int, size: int = 56, seed: int = 0) -> list[list[torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    return [[torch.rand(3, size, size, generator=g) for _ in range(views)] for _ in range(batch)]


@pytest.fixture(scope="module")
def qwen3_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_tiny_qwen3_vl(
        tmp_path_factory.mktemp("tiny_qwen3_vl"),
        num_layers=NUM_LAYERS,
        hidden_size=WIDTH,
        vocab_texts=INSTRUCTIONS,
    )


@pytest.fixture(scope="module")
def cache(qwen3_dir: Path):
    model, processor = vlm.load_vlm(str(qwen3_dir))
    return vlm.VLMHiddenStateCache(model, processor, LAYERS).eval()


def test_tiny_checkpoint_loads_offline(qwen3_dir: Path) -> None:
    from transformers import (
        AutoConfig,
        AutoProcessor,
        Qwen3VLConfig,
        Qwen3VLForConditionalGeneration,
        Qwen3VLProcessor,
    )

    config = AutoConfig.from_pretrained(qwen3_dir)
    processor = AutoProcessor.from_pretrained(qwen3_dir)
    assert isinstance(config, Qwen3VLConfig) and isinstance(processor, Qwen3VLProcessor)
    text = config.text_config
    assert (text.num_hidden_layers, text.hidden_size, text.num_attention_heads, text.num_key_value_heads) == (
        NUM_LAYERS,
        WIDTH,
        4,
        2,
    )
    assert text.head_dim == 16 and config.vision_config.out_hidden_size == WIDTH
    tok = processor.tokenizer
    assert config.image_token_id == tok.convert_tokens_to_ids(IMAGE_PAD) == processor.image_token_id
    assert config.video_token_id == tok.convert_tokens_to_ids(VIDEO_PAD)
    assert config.vision_start_token_id == tok.convert_tokens_to_ids(VISION_START)
    assert config.vision_end_token_id == tok.convert_tokens_to_ids(VISION_END)
    assert tok.pad_token == PAD and text.vocab_size == len(tok) <= 1024 + 8
    # Words of vocab_texts are whole tokens (no [UNK]).
    assert tok.unk_token_id not in tok(INSTRUCTIONS[1])["input_ids"]
    assert (qwen3_dir / "model.safetensors").stat().st_size < 5 * 2**20
    assert isinstance(Qwen3VLForConditionalGeneration(config), Qwen3VLForConditionalGeneration)


def test_states_shapes_and_prompt(cache) -> None:
    inputs = cache.prepare_inputs(_images(2, 2), INSTRUCTIONS)
    ids = inputs["input_ids"]
    config = cache.model.config
    # One <|vision_start|><|image_pad|>*4<|vision_end|> block per view.
    assert ((ids == config.image_token_id).sum(1) == 2 * TOKENS_PER_56PX_IMAGE).all()
    assert ((ids == config.vision_start_token_id).sum(1) == 2).all()
    assert inputs["image_grid_thw"].tolist() == [[1, 4, 4]] * 4
    prompt = cache.processor.tokenizer.decode(ids[1][inputs["attention_mask"][1].bool()])
    assert prompt.startswith("<|im_start|>")
    assert prompt.index(VISION_END) < prompt.index("Place")  # views first, then the instruction
    assert prompt.rstrip().endswith("assistant")  # add_generation_prompt=True, as in StarVLA

    with torch.no_grad():
        out = cache(**inputs)
    assert cache.text_width == WIDTH and cache.num_layers == NUM_LAYERS and cache.layers == LAYERS
    assert len(out.states) == len(LAYERS) and out.all_hidden_states is None
    T = ids.shape[1]
    for state in out.states:
        assert state.shape == (2, T, WIDTH) and torch.isfinite(state).all()
    assert out.mask.shape == (2, T) and out.mask.dtype == torch.bool


def test_manual_prompt_matches_chat_template(cache, monkeypatch: pytest.MonkeyPatch) -> None:
    with_template = cache.build_prompts([2, 1], INSTRUCTIONS)
    monkeypatch.setattr(cache.processor, "chat_template", None)
    assert cache.build_prompts([2, 1], INSTRUCTIONS) == with_template


def _hooked_forward(cache, inputs):
    """Run the cache with hooks recording each decoder layer's input and output."""
    layer_in, layer_out, handles = {}, {}, []
    for n, layer in enumerate(cache.language_model.layers):
        handles.append(
            layer.register_forward_pre_hook(
                lambda m, a, kw, n=n: layer_in.__setitem__(n, a[0] if a else kw["hidden_states"]),
                with_kwargs=True,
            )
        )
        handles.append(
            layer.register_forward_hook(
                lambda m, a, o, n=n: layer_out.__setitem__(n, o[0] if isinstance(o, tuple) else o)
            )
        )
    try:
        with torch.no_grad():
            out = cache(**inputs, return_all_hidden_states=True)
    finally:
        for h in handles:
            h.remove()
    return out, layer_in, layer_out


def test_hidden_state_index_rule(cache) -> None:
    """``hidden_states[n + 1]`` is decoder layer n's output; the last one has the final norm applied."""
    inputs = cache.prepare_inputs(_images(2, 2), INSTRUCTIONS)
    out, layer_in, layer_out = _hooked_forward(cache, inputs)
    hs = out.all_hidden_states
    last = NUM_LAYERS - 1
    assert len(hs) == NUM_LAYERS + 1
    assert torch.equal(hs[0], layer_in[0])  # index 0: the decoder's input (embeddings + vision features)
    for n in range(last):
        assert torch.equal(hs[n + 1], layer_out[n]), n
    # Last entry = final_norm(output of the last decoder layer), not the raw output.
    norm = cache.language_model.norm
    with torch.no_grad():
        normed = norm(layer_out[last])
    torch.testing.assert_close(hs[last + 1], normed, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(hs[last + 1], layer_out[last], atol=1e-3)
    # The cached states are exactly those entries, in the order of `layers`.
    for n, state in zip(LAYERS, out.states, strict=True):
        assert state is hs[n + 1]
    # DeepStack (deepstack_visual_indexes=[0]): vision features are added to the image positions
    # after layer 0, *after* hidden_states[1] was recorded; text positions are untouched.
    image_pos = inputs["input_ids"] == cache.model.config.image_token_id
    assert torch.equal(layer_in[1][~image_pos], hs[1][~image_pos])
    assert not torch.allclose(layer_in[1][image_pos], hs[1][image_pos])
    for n in range(1, last):  # no injection after later layers
        assert torch.equal(layer_in[n + 1], hs[n + 1])


@pytest.mark.parametrize("padding_side", ["left", "right"])
def test_mask_marks_padding(cache, padding_side: str) -> None:
    images = _images(2, 2)
    inputs = cache.prepare_inputs(images, INSTRUCTIONS, padding_side=padding_side)
    with torch.no_grad():
        out = cache(**inputs)
    lengths = [
        len(cache.prepare_inputs(images[i : i + 1], INSTRUCTIONS[i : i + 1])["input_ids"][0])
        for i in range(2)
    ]
    assert lengths[0] < lengths[1]
    assert out.mask.sum(1).tolist() == lengths
    T = inputs["input_ids"].shape[1]
    pad_count = T - lengths[0]
    expected = torch.ones(T, dtype=torch.bool)
    if padding_side == "left":
        expected[:pad_count] = False
    else:
        expected[T - pad_count :] = False
    assert torch.equal(out.mask[0], expected) and out.mask[1].all()
    pad_id = cache.processor.tokenizer.pad_token_id
    assert (inputs["input_ids"][0][~out.mask[0]] == pad_id).all()
    # The valid tokens' states do not depend on the padding (M-RoPE positions follow the mask).
    alone = cache.prepare_inputs(images[:1], INSTRUCTIONS[:1], padding_side=padding_side)
    with torch.no_grad():
        ref = cache(**alone)
    for state, ref_state in zip(out.states, ref.states, strict=True):
        torch.testing.assert_close(state[0][out.mask[0]], ref_state[0], rtol=1e-4, atol=1e-5)


def test_layer_depth_validation(cache) -> None:
    with pytest.raises(ValueError, match=r"routing\.vlm_layers=\[1, 6\].*only 6 decoder layers"):
        vlm.VLMHiddenStateCache(cache.model, cache.processor, [1, NUM_LAYERS])
    with pytest.raises(ValueError, match=r"routing\.vlm_layers.*negative"):
        vlm.VLMHiddenStateCache(cache.model, cache.processor, [-1, 2])
    with pytest.raises(ValueError, match=r"routing\.vlm_layers is empty"):
        vlm.VLMHiddenStateCache(cache.model, cache.processor, [])
    assert vlm.VLMHiddenStateCache(cache.model, cache.processor, [NUM_LAYERS - 1]).layers == [NUM_LAYERS - 1]


def test_unknown_vlm_id_offline(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    name = "nonexistent-org/no-such-vlm-for-layerroute"
    with pytest.raises(vlm.VLMNotAvailableError, match=r"available locally.*downloadable") as info:
        vlm.load_vlm(name)
    assert name in str(info.value) and "HF_HUB_OFFLINE" in str(info.value)
    assert isinstance(info.value, OSError)
    with pytest.raises(vlm.VLMNotAvailableError, match="empty_dir"):
        vlm.build_vlm_from_config(tmp_path / "empty_dir")


def test_build_vlm_from_config(qwen3_dir: Path, cache) -> None:
    from transformers import AutoConfig

    model, processor = vlm.build_vlm_from_config(qwen3_dir)
    assert type(model) is type(cache.model) and type(processor) is type(cache.processor)
    model2, _ = vlm.build_vlm_from_config(AutoConfig.from_pretrained(qwen3_dir), processor_dir=qwen3_dir)
    assert vlm.text_config_of(model2.config).num_hidden_layers == NUM_LAYERS
    # Random init, not the saved weights.
    saved = cache.model.get_input_embeddings().weight
    assert not torch.allclose(model.get_input_embeddings().weight, saved)


def test_qwen2_5_vl_same_interface(tmp_path: Path) -> None:
    d = build_tiny_qwen2_5_vl(tmp_path / "tiny_qwen2_5_vl", num_layers=3, vocab_texts=INSTRUCTIONS)
    model, processor = vlm.load_vlm(str(d))
    cache = vlm.VLMHiddenStateCache(model, processor, [0, 2]).eval()
    inputs = cache.prepare_inputs(_images(2, 2), INSTRUCTIONS)
    assert ((inputs["input_ids"] == model.config.image_token_id).sum(1) == 2 * TOKENS_PER_56PX_IMAGE).all()
    out, _, layer_out = _hooked_forward(cache, inputs)
    T = inputs["input_ids"].shape[1]
    assert [s.shape for s in out.states] == [(2, T, 64)] * 2
    assert torch.equal(out.states[0], layer_out[0])
    with torch.no_grad():
        torch.testing.assert_close(
            out.states[1], cache.language_model.norm(layer_out[2]), rtol=1e-5, atol=1e-6
        )
    assert out.mask.sum(1).tolist() == inputs["attention_mask"].sum(1).tolist()
