"""Workloads of ``starvla_layerroute`` for ``lerobot-layerroute-bench`` (Table 10 protocol).

The same four functions as every policy package (see
:mod:`lerobot_layerroute.policies.pi05_layerroute.benchmark`). Protocol: the Qwen3-VL text
decoder over 300 tokens (on ``inputs_embeds``; the vision tower, the same for every
variant, is reported as ``extra["vision_tower_2x"]`` = 2 x params x patches of two 224x224
views), then the action DiT with LayerRoute for 4 Euler steps, batch 1.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import FeatureType, PolicyFeature
from torch import nn

from lerobot_layerroute.routing import RoutingConfig

from .backbone import build_full_size_vlm_on_meta
from .configuration_starvla_layerroute import StarVLALayerRouteConfig
from .modeling_starvla_layerroute import StarVLALayerRoutePolicy, StarVLALayerRoutePytorch

VLM_TOKENS = 300
NUM_STEPS = 4
#: Sizes of the robot in the benchmark: a 7-D state and a 7-D action.
STATE_DIM = ACTION_DIM = 7
NUM_VIEWS = 2
#: The tiny preset reads its Qwen-VL processor from a local directory (``tokenizer_name``):
#: the bench writes one of this kind (``lerobot_layerroute.testing.build_tiny_qwen3_vl``).
TINY_PROCESSOR = "qwen3_vl"


def meta_model(routing: RoutingConfig, preset: str = "full", inference_cache: bool = True) -> nn.Module:
    """``StarVLALayerRoutePytorch`` with the default Qwen3-VL-4B architecture on ``meta``."""
    if preset != "full":
        raise ValueError(f"starvla_layerroute builds on meta at the 'full' preset only, not {preset!r}.")
    config = StarVLALayerRouteConfig(
        preset=preset,
        device="cpu",
        routing=routing,
        inference_cache=inference_cache,
        num_inference_steps=NUM_STEPS,
        input_features={
            "observation.images.primary": PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    vlm = build_full_size_vlm_on_meta(config.backbone_spec.vlm)
    with torch.device("meta"):
        return StarVLALayerRoutePytorch(config, vlm=(vlm, None))


def flop_workload(model: nn.Module) -> tuple[Callable[[], Any], Callable[[], Any], dict[str, int]]:
    """(inference, training step, extra counts) of a :func:`meta_model`, batch 1."""
    config = model.config
    qwen = model.vlm.model.model  # Qwen3VLModel: .visual and .language_model
    width = qwen.language_model.config.hidden_size
    horizon = config.chunk_size
    with torch.device("meta"):
        embeds = torch.zeros(1, VLM_TOKENS, width)
        positions = torch.arange(VLM_TOKENS)[None, None].expand(3, 1, -1)
        mask = torch.ones(1, VLM_TOKENS, dtype=torch.bool)
        x = torch.zeros(1, horizon, ACTION_DIM)
        state = torch.zeros(1, STATE_DIM)

    def context(inference: bool):
        out = qwen.language_model(
            inputs_embeds=embeds, position_ids=positions, output_hidden_states=True, use_cache=False
        )
        states = {n: out.hidden_states[n + 1] for n in model.vlm.layers}
        return model.context_from_states(states, mask, inference=inference)

    def inference() -> None:
        with torch.no_grad():
            ctx = context(inference=True)
            for k in range(NUM_STEPS):
                t = torch.full((1,), int(1000 * k / NUM_STEPS), device="meta")
                model.velocity(ctx, x, t, state)

    def train_step() -> None:
        ctx = context(inference=False)
        model.velocity(ctx, x, torch.full((1,), 500, device="meta"), state).sum().backward()

    vision_params = sum(p.numel() for p in qwen.visual.parameters())
    patches = NUM_VIEWS * (224 // config.backbone_spec.vlm.patch_size) ** 2
    return inference, train_step, {"vision_tower_2x": 2 * vision_params * patches}


def build_policy(
    routing: RoutingConfig, preset: str, workdir: Path, **fields: Any
) -> StarVLALayerRoutePolicy:
    """A policy with random weights (at ``tiny``, ``fields`` name the :data:`TINY_PROCESSOR`)."""
    return StarVLALayerRoutePolicy(StarVLALayerRouteConfig(preset=preset, routing=routing, **fields))


def example_batch(policy: StarVLALayerRoutePolicy, device: str) -> dict[str, Any]:
    """One observation (camera frames, state, instruction) and its action chunk."""
    config = policy.config
    batch: dict[str, Any] = {
        key: torch.rand(1, *feature.shape, device=device) for key, feature in config.image_features.items()
    }
    state = config.input_features.get("observation.state")
    if state is not None:
        batch["observation.state"] = torch.rand(1, *state.shape, device=device)
    batch["task"] = ["pick up the cube"]
    action_dim = config.output_features["action"].shape[0]
    batch["action"] = torch.randn(1, config.chunk_size, action_dim, device=device)
    return batch
