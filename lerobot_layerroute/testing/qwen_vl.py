"""Tiny, randomly initialised Qwen-VL checkpoints written on the spot (no download).

:func:`build_tiny_qwen3_vl` writes a directory that loads offline with
``AutoConfig`` / ``AutoProcessor`` / ``AutoModelForImageTextToText.from_pretrained`` and
has the same structure as ``Qwen/Qwen3-VL-4B-Instruct`` (vision tower with deepstack
mergers, interleaved M-RoPE text decoder), only tiny: text width 64, ``num_layers``
decoder layers, 4 heads / 2 KV heads of dim 16, a depth-1 vision tower of width 32 with
patch 16 / merge 2 / temporal patch 2. The image processor's pixel budget is small
(``min_pixels = 32 * 32``, ``max_pixels = 64 * 64``), so a 56x56 (or 64x64) image is
resized to 64x64 = 4x4 patches = **4 vision tokens** after the 2x2 merge.

:func:`build_tiny_qwen2_5_vl` does the same for the Qwen2.5-VL architecture (patch 14,
windowed vision attention, no deepstack); a 56x56 image gives 4 vision tokens there too.

The tokenizer is a WordPiece tokenizer built explicitly with the ``tokenizers`` library
(:func:`lerobot_layerroute.testing.tokenizer.build_wordpiece_backend`: no trainer,
byte-for-byte deterministic): single characters (alone and as ``##``
continuations), the words of a few robot-task texts plus ``vocab_texts``, at most
:data:`MAX_BASE_VOCAB` entries, followed by the Qwen-VL special tokens
(:data:`QWEN_SPECIAL_TOKENS`). The config's ``image_token_id`` / ``video_token_id`` /
``vision_start_token_id`` / ``vision_end_token_id`` are those tokens' ids. The processor
carries a small Qwen-style chat template (``<|im_start|>user\\n<|vision_start|><|image_pad|>
<|vision_end|>...text<|im_end|>\\n<|im_start|>assistant\\n``) so
``processor.apply_chat_template`` works as with the real checkpoints.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

#: Upper bound on the regular (non-special) vocabulary.
MAX_BASE_VOCAB = 1024

PAD = "<|endoftext|>"
IM_START, IM_END = "<|im_start|>", "<|im_end|>"
VISION_START, VISION_END = "<|vision_start|>", "<|vision_end|>"
VISION_PAD, IMAGE_PAD, VIDEO_PAD = "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>"
UNK = "[UNK]"
#: Qwen-VL special tokens, appended after the regular vocabulary in this order.
QWEN_SPECIAL_TOKENS = (PAD, IM_START, IM_END, VISION_START, VISION_END, VISION_PAD, IMAGE_PAD, VIDEO_PAD)

#: Image processor pixel budget: a 56x56 image becomes 64x64 -> 4 merged vision tokens.
MIN_PIXELS = 32 * 32
MAX_PIXELS = 64 * 64

#: Words always in the vocabulary (chat roles and common robot-task words).
BASE_TEXTS = (
    "user assistant system",
    "Pick up the red cube. Place the cube in the blue bowl.",
    "Push the T-shaped block onto the T-shaped target.",
    "push pick place put move open close grasp lift insert transfer stack turn the a an to on in into "
    "of and with from cube block object peg socket bowl plate drawer red blue green yellow black white "
    "left right top bottom front back",
)

#: A small Qwen-style chat template: images/videos become ``<|vision_start|><|X_pad|><|vision_end|>``
#: (the processor expands the pad token to the number of vision tokens), text is copied verbatim.
CHAT_TEMPLATE = (
    "{%- for message in messages -%}"
    "{{- '<|im_start|>' + message['role'] + '\\n' -}}"
    "{%- if message['content'] is string -%}"
    "{{- message['content'] -}}"
    "{%- else -%}"
    "{%- for item in message['content'] -%}"
    "{%- if item['type'] == 'image' or 'image' in item or 'image_url' in item -%}"
    "{{- '<|vision_start|><|image_pad|><|vision_end|>' -}}"
    "{%- elif item['type'] == 'video' or 'video' in item -%}"
    "{{- '<|vision_start|><|video_pad|><|vision_end|>' -}}"
    "{%- elif item['type'] == 'text' -%}"
    "{{- item['text'] -}}"
    "{%- endif -%}"
    "{%- endfor -%}"
    "{%- endif -%}"
    "{{- '<|im_end|>\\n' -}}"
    "{%- endfor -%}"
    "{%- if add_generation_prompt -%}"
    "{{- '<|im_start|>assistant\\n' -}}"
    "{%- endif -%}"
)


def _build_backend(texts: Sequence[str]):
    from tokenizers import AddedToken

    from .tokenizer import build_wordpiece_backend, character_tokens

    tokenizer = build_wordpiece_backend(
        [UNK, *character_tokens()], (*BASE_TEXTS, *texts), MAX_BASE_VOCAB, UNK
    )
    # Appended after the regular vocabulary (ids len(vocab) ...), never split.
    tokenizer.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in QWEN_SPECIAL_TOKENS])
    return tokenizer


def _build_processor(
    out_dir: Path, vocab_texts: Sequence[str], *, patch_size: int, processor_cls_name: str
) -> tuple[object, dict[str, int]]:
    """Write tokenizer + image/video processors + chat template; return (processor, token ids)."""
    import transformers
    from transformers import PreTrainedTokenizerFast, Qwen2VLImageProcessor

    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=_build_backend(vocab_texts),
        pad_token=PAD,
        eos_token=IM_END,
        unk_token=UNK,
        padding_side="left",  # StarVLA pads on the left (processor.tokenizer.padding_side = "left")
        model_max_length=4096,
    )
    image_kwargs = {
        "size": {"shortest_edge": MIN_PIXELS, "longest_edge": MAX_PIXELS},
        "patch_size": patch_size,
        "temporal_patch_size": 2,
        "merge_size": 2,
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.5, 0.5],
    }
    image_processor = Qwen2VLImageProcessor(**image_kwargs)
    if processor_cls_name == "Qwen3VLProcessor":
        from transformers import Qwen3VLVideoProcessor

        video_processor = Qwen3VLVideoProcessor(
            size={"shortest_edge": MIN_PIXELS * 2, "longest_edge": MAX_PIXELS * 8},
            patch_size=patch_size,
            temporal_patch_size=2,
            merge_size=2,
            image_mean=[0.5, 0.5, 0.5],
            image_std=[0.5, 0.5, 0.5],
        )
    else:
        from transformers import Qwen2VLVideoProcessor

        video_processor = Qwen2VLVideoProcessor(
            size={"shortest_edge": MIN_PIXELS, "longest_edge": MAX_PIXELS * 8},
            patch_size=patch_size,
            temporal_patch_size=2,
            merge_size=2,
        )
    processor_cls = getattr(transformers, processor_cls_name)
    processor = processor_cls(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video_processor,
        chat_template=CHAT_TEMPLATE,
    )
    processor.save_pretrained(str(out_dir))
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIAL_TOKENS}
    ids["vocab_size"] = len(tokenizer)
    return processor, ids


def _save_random_model(config, out_dir: Path, seed: int) -> None:
    import torch
    from transformers import AutoModelForImageTextToText

    with torch.random.fork_rng(devices=[]):  # leave the caller's RNG state alone
        torch.manual_seed(seed)
        model = AutoModelForImageTextToText.from_config(config, dtype=torch.float32)
    model.save_pretrained(str(out_dir))


def build_tiny_qwen3_vl(
    out_dir: Path,
    num_layers: int = 6,
    hidden_size: int = 64,
    vocab_texts: Sequence[str] = (),
    *,
    save_weights: bool = True,
    seed: int = 0,
) -> Path:
    """Write a tiny random Qwen3-VL checkpoint directory (config, processor, weights).

    Args:
        out_dir: Directory to write into (created if missing).
        num_layers: Number of text decoder layers.
        hidden_size: Text width (also the vision tower's ``out_hidden_size``); the
            attention keeps 4 heads / 2 KV heads of ``head_dim`` 16.
        vocab_texts: Extra strings (e.g. task descriptions) whose words become whole tokens.
        save_weights: Also save random weights (``model.safetensors``, about 2 MB) so that
            ``AutoModelForImageTextToText.from_pretrained(out_dir)`` works.
        seed: Seed of the random initialisation.

    Returns:
        ``out_dir`` as a :class:`~pathlib.Path`.
    """
    from dataclasses import replace

    from lerobot_layerroute.policies.starvla_layerroute.backbone import qwen3_vl_config
    from lerobot_layerroute.policies.starvla_layerroute.presets import STARVLA_PRESETS

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _, ids = _build_processor(out_dir, vocab_texts, patch_size=16, processor_cls_name="Qwen3VLProcessor")
    spec = replace(
        STARVLA_PRESETS["tiny"].vlm,
        hidden_size=hidden_size,
        intermediate_size=2 * hidden_size,
        num_layers=num_layers,
    )
    token_ids = {
        "image_token_id": ids[IMAGE_PAD],
        "video_token_id": ids[VIDEO_PAD],
        "vision_start_token_id": ids[VISION_START],
        "vision_end_token_id": ids[VISION_END],
    }
    config = qwen3_vl_config(spec, token_ids, vocab_size=ids["vocab_size"])
    config.text_config.pad_token_id = ids[PAD]
    config.save_pretrained(str(out_dir))
    if save_weights:
        _save_random_model(config, out_dir, seed)
    return out_dir


def build_tiny_qwen2_5_vl(
    out_dir: Path,
    num_layers: int = 4,
    hidden_size: int = 64,
    vocab_texts: Sequence[str] = (),
    *,
    save_weights: bool = True,
    seed: int = 0,
) -> Path:
    """Write a tiny random Qwen2.5-VL checkpoint directory (same layout as :func:`build_tiny_qwen3_vl`).

    Text: 4 heads (``head_dim = hidden_size // 4``) / 2 KV heads, M-RoPE section ``[2, 3, 3]``
    (for ``head_dim`` 16). Vision: depth 1, width 32, patch 14, merge 2, window 56, no deepstack.
    """
    from transformers import Qwen2_5_VLConfig

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _, ids = _build_processor(out_dir, vocab_texts, patch_size=14, processor_cls_name="Qwen2_5_VLProcessor")
    half = hidden_size // 4 // 2
    section = [half - 2 * (half * 3 // 8), half * 3 // 8, half * 3 // 8]
    config = Qwen2_5_VLConfig(
        text_config={
            "vocab_size": ids["vocab_size"],
            "hidden_size": hidden_size,
            "intermediate_size": 2 * hidden_size,
            "num_hidden_layers": num_layers,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "max_position_embeddings": 4096,
            "rope_parameters": {"rope_type": "default", "rope_theta": 1_000_000.0, "mrope_section": section},
            "pad_token_id": ids[PAD],
            "bos_token_id": None,
            "eos_token_id": ids[IM_END],
        },
        vision_config={
            "depth": 1,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "patch_size": 14,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "window_size": 56,
            "out_hidden_size": hidden_size,
            "fullatt_block_indexes": [0],
        },
        image_token_id=ids[IMAGE_PAD],
        video_token_id=ids[VIDEO_PAD],
        vision_start_token_id=ids[VISION_START],
        vision_end_token_id=ids[VISION_END],
        tie_word_embeddings=True,
    )
    config.save_pretrained(str(out_dir))
    if save_weights:
        _save_random_model(config, out_dir, seed)
    return out_dir
