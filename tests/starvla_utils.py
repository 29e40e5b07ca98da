"""Shared builders for the starvla_layerroute tests (tiny preset, random weights, CPU)."""

from __future__ import annotations

from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_layerroute.policies.starvla_layerroute.configuration_starvla_layerroute import (
    StarVLALayerRouteConfig,
)
from lerobot_layerroute.policies.starvla_layerroute.modeling_starvla_layerroute import StarVLALayerRoutePolicy
from lerobot_layerroute.routing import RoutingConfig

CAMERAS = ("observation.images.top", "observation.images.wrist")
STATE_DIM, ACTION_DIM, CHUNK = 4, 3, 5
TASKS = ["pick the cube", "open the drawer and put the cube inside"]


def tiny_config(processor_dir: Path, **routing) -> StarVLALayerRouteConfig:
    return StarVLALayerRouteConfig(
        preset="tiny",
        tokenizer_name=str(processor_dir),
        device="cpu",
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        num_inference_steps=3,
        routing=RoutingConfig(**routing),
        input_features={
            **{cam: PolicyFeature(FeatureType.VISUAL, (3, 64, 64)) for cam in CAMERAS},
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )


def tiny_policy(processor_dir: Path, seed: int = 0, **routing) -> StarVLALayerRoutePolicy:
    torch.manual_seed(seed)
    return StarVLALayerRoutePolicy(tiny_config(processor_dir, **routing)).eval()


def make_batch(batch_size: int = 2, seed: int = 1) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        **{cam: torch.rand(batch_size, 3, 64, 64, generator=g) for cam in CAMERAS},
        "observation.state": torch.rand(batch_size, STATE_DIM, generator=g),
        "task": [TASKS[i % 2] for i in range(batch_size)],
        "action": torch.randn(batch_size, CHUNK, ACTION_DIM, generator=g),
    }


def randomize_routing(policy: StarVLALayerRoutePolicy, std: float = 0.5, seed: int = 3) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in policy.model.layerroute.named_parameters():
            if name.endswith(("q_proj.weight", "query", "beta")) or "norm" in name:
                p.add_(torch.randn(p.shape, generator=g) * std)
