"""Backbone sizes of ``starvla_layerroute`` behind ``--policy.preset``.

``full`` is the paper's StarVLA-pi (Qwen3-VL-4B feeding a 36-block action DiT at the VLM
width, §4.3, App. Table 8); ``tiny`` is a random-initialised miniature Qwen3-VL and DiT of
the same architecture that builds and trains on a CPU without any download; ``small`` is a
wider miniature whose training activations outweigh its weights (the CPU checks of
``lerobot-layerroute-bench memory``).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class QwenVLSpec:
    """Text and vision sizes of a Qwen3-VL model (used to build it without a download)."""

    hidden_size: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    intermediate_size: int
    vocab_size: int
    vision_hidden: int
    vision_depth: int
    vision_heads: int
    vision_intermediate: int
    deepstack_indexes: tuple[int, ...]
    patch_size: int = 16
    spatial_merge_size: int = 2
    temporal_patch_size: int = 2


@dataclass(frozen=True)
class StarVLABackboneSpec:
    """Qwen-VL + action DiT sizes, and where LayerRoute reads and retains states."""

    vlm: QwenVLSpec
    num_blocks: int  # DiT blocks (even: cross-attention, odd: self-attention)
    head_dim: int  # DiT attention head width
    num_future_tokens: int
    encoder_hidden: int  # state encoder / action decoder hidden width
    #: VLM outputs cached for the routers ("after layer n").
    vlm_layers: tuple[int, ...]
    image_size: int

    @property
    def vlm_depth(self) -> int:
        return self.vlm.num_layers

    @property
    def action_depth(self) -> int:
        return self.num_blocks

    @property
    def action_memory_layers(self) -> tuple[int, ...]:
        """Post-FFN states retained for the reread: after every odd (self-attention) block
        (App. "Action-state memory locations")."""
        return tuple(range(1, self.num_blocks, 2))


STARVLA_PRESETS: dict[str, StarVLABackboneSpec] = {
    # Qwen3-VL-4B-Instruct's published sizes; the DiT runs at the VLM width (QwenPI).
    "full": StarVLABackboneSpec(
        vlm=QwenVLSpec(
            hidden_size=2560,
            num_layers=36,
            num_heads=32,
            num_kv_heads=8,
            head_dim=128,
            intermediate_size=9728,
            vocab_size=151_936,
            vision_hidden=1024,
            vision_depth=24,
            vision_heads=16,
            vision_intermediate=4096,
            deepstack_indexes=(5, 11, 17),
        ),
        num_blocks=36,
        head_dim=64,
        num_future_tokens=32,
        encoder_hidden=1024,
        vlm_layers=(5, 11, 17, 23, 29, 35),
        image_size=224,
    ),
    "tiny": StarVLABackboneSpec(
        vlm=QwenVLSpec(
            hidden_size=64,
            num_layers=6,
            num_heads=4,
            num_kv_heads=2,
            head_dim=16,
            intermediate_size=128,
            vocab_size=1024,
            vision_hidden=32,
            vision_depth=1,
            vision_heads=2,
            vision_intermediate=64,
            deepstack_indexes=(0,),
        ),
        num_blocks=6,
        head_dim=16,
        num_future_tokens=4,
        encoder_hidden=64,
        vlm_layers=(0, 1, 2, 3, 4, 5),
        image_size=64,
    ),
    # Wider than tiny, still CPU-sized: a training step's activations outweigh the weights,
    # gradients and optimizer state (memory-plan checks).
    "small": StarVLABackboneSpec(
        vlm=QwenVLSpec(
            hidden_size=256,
            num_layers=6,
            num_heads=4,
            num_kv_heads=2,
            head_dim=64,
            intermediate_size=768,
            vocab_size=1024,
            vision_hidden=128,
            vision_depth=2,
            vision_heads=4,
            vision_intermediate=512,
            deepstack_indexes=(0,),
        ),
        num_blocks=6,
        head_dim=32,
        num_future_tokens=8,
        encoder_hidden=256,
        vlm_layers=(0, 1, 2, 3, 4, 5),
        image_size=128,
    ),
}
