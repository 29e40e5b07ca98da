"""Backbone sizes of ``pi05_layerroute`` behind ``--policy.preset``.

``full`` is the paper's backbone (PaliGemma 2B + Gemma 300M expert, App. Table 8);
``tiny`` is a random-initialised miniature of the same architecture (same layer types,
heads and routing layout, small widths and depth) that builds and trains on a CPU in
seconds without any download; ``small`` is a wider miniature whose training activations
outweigh its weights (the CPU checks of ``lerobot-layerroute-bench memory``).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class GemmaSpec:
    """One Gemma decoder stack (mirrors LeRobot's ``GemmaConfig`` fields)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int


@dataclass(frozen=True)
class VisionSpec:
    """The SigLIP image encoder of PaliGemma."""

    hidden_size: int
    num_layers: int
    num_heads: int
    intermediate_size: int
    patch_size: int


@dataclass(frozen=True)
class PI05BackboneSpec:
    """PaliGemma + action expert sizes, and where LayerRoute reads and retains states."""

    vlm: GemmaSpec
    expert: GemmaSpec
    vision: VisionSpec
    vocab_size: int
    image_size: int
    #: VLM outputs stored for the routers ("after layer n", App. Table 8 for ``full``).
    vlm_layers: tuple[int, ...]
    #: Expert layers after which the post-FFN action state is retained for the reread.
    action_memory_layers: tuple[int, ...]

    @property
    def vlm_depth(self) -> int:
        return self.vlm.depth

    @property
    def action_depth(self) -> int:
        return self.expert.depth


#: The paper's pi0.5 memory: VLM outputs after PaliGemma layers 2, 5, ..., 17 and action
#: states retained after expert layers 2, 5, ..., 17 (App. Table 8).
PAPER_MEMORY_LAYERS = (2, 5, 8, 11, 14, 17)

PI05_PRESETS: dict[str, PI05BackboneSpec] = {
    "full": PI05BackboneSpec(
        vlm=GemmaSpec(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
        expert=GemmaSpec(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
        vision=VisionSpec(
            hidden_size=1152, num_layers=27, num_heads=16, intermediate_size=4304, patch_size=14
        ),
        vocab_size=257_152,
        image_size=224,
        vlm_layers=PAPER_MEMORY_LAYERS,
        action_memory_layers=PAPER_MEMORY_LAYERS,
    ),
    # Eight attention heads and one KV head as in the real model (LeRobot's joint attention
    # reshape assumes 8 heads); the projection width equals the text width.
    "tiny": PI05BackboneSpec(
        vlm=GemmaSpec(width=64, depth=6, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
        expert=GemmaSpec(width=32, depth=6, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=16),
        vision=VisionSpec(hidden_size=32, num_layers=1, num_heads=2, intermediate_size=64, patch_size=14),
        vocab_size=1024,
        image_size=56,
        vlm_layers=(0, 1, 2, 3, 4, 5),
        action_memory_layers=(1, 3, 5),
    ),
    # Larger than tiny, still CPU-sized: wide enough that a training step's activations
    # outweigh the weights, gradients and optimizer state (memory-plan checks).
    "small": PI05BackboneSpec(
        vlm=GemmaSpec(width=256, depth=6, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=32),
        expert=GemmaSpec(width=128, depth=6, mlp_dim=512, num_heads=8, num_kv_heads=1, head_dim=32),
        vision=VisionSpec(hidden_size=128, num_layers=2, num_heads=4, intermediate_size=512, patch_size=14),
        vocab_size=1024,
        image_size=112,
        vlm_layers=(0, 1, 2, 3, 4, 5),
        action_memory_layers=(1, 3, 5),
    ),
}
