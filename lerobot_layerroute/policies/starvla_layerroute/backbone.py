"""Building the StarVLA-pi VLM for a preset: pretrained, from a config, or a tiny random one."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .presets import QwenVLSpec
from .vlm import VLMNotAvailableError, load_vlm

#: Qwen special tokens whose ids the model config must agree on with the tokenizer.
QWEN_TOKENS = {
    "image_token_id": "<|image_pad|>",
    "video_token_id": "<|video_pad|>",
    "vision_start_token_id": "<|vision_start|>",
    "vision_end_token_id": "<|vision_end|>",
}
#: Qwen3-VL-4B-Instruct's token ids, for building the full-size model without its tokenizer.
QWEN3_VL_TOKEN_IDS = {
    "image_token_id": 151655,
    "video_token_id": 151656,
    "vision_start_token_id": 151652,
    "vision_end_token_id": 151653,
}


def mrope_section(head_dim: int) -> list[int]:
    """Split of the rotary half-dimension over (t, h, w); [24, 20, 20] for head_dim 128."""
    half = head_dim // 2
    hw = half * 5 // 16
    return [half - 2 * hw, hw, hw]


def qwen3_vl_config(spec: QwenVLSpec, token_ids: dict[str, int], vocab_size: int | None = None) -> Any:
    """A ``Qwen3VLConfig`` of the given sizes (no download)."""
    from transformers import Qwen3VLConfig

    return Qwen3VLConfig(
        text_config={
            "vocab_size": vocab_size or spec.vocab_size,
            "hidden_size": spec.hidden_size,
            "intermediate_size": spec.intermediate_size,
            "num_hidden_layers": spec.num_layers,
            "num_attention_heads": spec.num_heads,
            "num_key_value_heads": spec.num_kv_heads,
            "head_dim": spec.head_dim,
            "hidden_act": "silu",
            "max_position_embeddings": 4096 if spec.hidden_size < 1024 else 262_144,
            "rms_norm_eps": 1e-6,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 5_000_000.0,
                "mrope_section": mrope_section(spec.head_dim),
                "mrope_interleaved": True,
            },
        },
        vision_config={
            "depth": spec.vision_depth,
            "hidden_size": spec.vision_hidden,
            "intermediate_size": spec.vision_intermediate,
            "num_heads": spec.vision_heads,
            "patch_size": spec.patch_size,
            "spatial_merge_size": spec.spatial_merge_size,
            "temporal_patch_size": spec.temporal_patch_size,
            "out_hidden_size": spec.hidden_size,
            "num_position_embeddings": 64 if spec.vision_hidden < 256 else 2304,
            "deepstack_visual_indexes": list(spec.deepstack_indexes),
        },
        tie_word_embeddings=True,
        **token_ids,
    )


def load_processor(name_or_path: str) -> Any:
    from transformers import AutoProcessor

    try:
        return AutoProcessor.from_pretrained(name_or_path)
    except (OSError, ValueError) as err:
        raise VLMNotAvailableError(
            f"Cannot load the VLM processor {name_or_path!r} (policy.tokenizer_name / policy.vlm_name_or_path): "
            f"it must be a local directory or a hub id available online. ({err})"
        ) from err


def tokenizer_ids(processor: Any) -> tuple[dict[str, int], int]:
    tokenizer = processor.tokenizer
    ids = {}
    for field, token in QWEN_TOKENS.items():
        token_id = tokenizer.convert_tokens_to_ids(token)
        if token_id is None or token_id == tokenizer.unk_token_id:
            raise ValueError(f"The processor's tokenizer has no {token!r} token, which Qwen-VL needs.")
        ids[field] = token_id
    return ids, len(tokenizer)


def build_vlm(config) -> tuple[nn.Module, Any]:
    """(model, processor) for a ``StarVLALayerRouteConfig``.

    * ``preset=tiny`` (or ``small``): a random-initialised Qwen3-VL of the preset's sizes whose
      token ids and vocabulary come from the local processor (``policy.tokenizer_name``).
    * ``preset=full`` with ``load_vlm_weights``: the pretrained ``vlm_name_or_path``.
    * ``preset=full`` without: the architecture of ``vlm_name_or_path`` with random weights
      (a checkpoint supplies them, as in ``from_pretrained``).
    """
    from transformers import AutoConfig, AutoModelForImageTextToText

    if config.preset != "full":
        processor = load_processor(config.processor_name)
        ids, vocab = tokenizer_ids(processor)
        model = AutoModelForImageTextToText.from_config(qwen3_vl_config(config.backbone_spec.vlm, ids, vocab))
        return model, processor
    if config.load_vlm_weights:
        model, processor = load_vlm(config.vlm_name_or_path)
        if config.tokenizer_name is not None:
            processor = load_processor(config.tokenizer_name)
        return model, processor
    processor = load_processor(config.processor_name)
    try:
        hf_config = AutoConfig.from_pretrained(config.vlm_name_or_path)
    except (OSError, ValueError) as err:
        raise VLMNotAvailableError(
            f"Cannot load the VLM config {config.vlm_name_or_path!r}: it must be available locally or online. ({err})"
        ) from err
    return AutoModelForImageTextToText.from_config(hf_config), processor


def build_full_size_vlm_on_meta(spec: QwenVLSpec) -> nn.Module:
    """The default Qwen3-VL-4B architecture on the ``meta`` device (parameter counts, FLOPs)."""
    from transformers import AutoModelForImageTextToText

    with torch.device("meta"):
        return AutoModelForImageTextToText.from_config(qwen3_vl_config(spec, QWEN3_VL_TOKEN_IDS))
