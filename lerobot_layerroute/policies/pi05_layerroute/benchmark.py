"""Workloads of ``pi05_layerroute`` for ``lerobot-layerroute-bench`` (Table 10 protocol).

Every policy package offers the same four functions; the bench finds them by the
package's name (``<policy package>.benchmark``), as LeRobot finds ``modeling_<type>``:

* :func:`meta_model`: the routed model at a preset's size on the ``meta`` device;
* :func:`flop_workload`: one inference and one training step of that model;
* :func:`build_policy` and :func:`example_batch`: a real policy and a preprocessed batch.

Protocol: two 224x224 cameras (the preset's resolution), a 200-token prompt, 10 Euler
steps, batch 1.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from lerobot_layerroute.routing import RoutingConfig

from .configuration_pi05_layerroute import PI05LayerRouteConfig
from .modeling_pi05_layerroute import PI05LayerRoutePolicy, PI05LayerRoutePytorch

#: Prompt tokens of a benchmark batch, by preset.
PROMPT_TOKENS = {"full": 200, "tiny": 48}
#: Euler steps of one benchmark inference.
NUM_STEPS = 10
NUM_CAMERAS = 2


def meta_model(routing: RoutingConfig, preset: str = "full", inference_cache: bool = True) -> nn.Module:
    """``PI05LayerRoutePytorch`` at ``preset`` size on ``meta`` (no weights allocated)."""
    config = PI05LayerRouteConfig(
        preset=preset, device="cpu", routing=routing, inference_cache=inference_cache
    )
    config.num_inference_steps = NUM_STEPS
    with torch.device("meta"):
        return PI05LayerRoutePytorch(config)


def flop_workload(model: nn.Module) -> tuple[Callable[[], Any], Callable[[], Any], dict[str, int]]:
    """(inference, training step, extra counts) of a :func:`meta_model`, batch 1."""
    config = model.config
    size, tokens = config.image_resolution[0], PROMPT_TOKENS[config.preset]
    with torch.device("meta"):
        images = [torch.zeros(1, 3, size, size) for _ in range(NUM_CAMERAS)]
        img_masks = [torch.ones(1, dtype=torch.bool) for _ in range(NUM_CAMERAS)]
        prompt = torch.zeros(1, tokens, dtype=torch.long)
        prompt_mask = torch.ones(1, tokens, dtype=torch.bool)
        noise = torch.zeros(1, config.chunk_size, config.max_action_dim)
        time = torch.full((1,), 0.5)

    def inference() -> None:
        model.eval()
        model.sample_actions(images, img_masks, prompt, prompt_mask, noise=noise)

    def train_step() -> None:
        model.train()
        model.forward(images, img_masks, prompt, prompt_mask, noise, noise, time).mean().backward()

    return inference, train_step, {}


def build_policy(routing: RoutingConfig, preset: str, workdir: Path, **fields: Any) -> PI05LayerRoutePolicy:
    """A policy with random weights (``workdir`` is unused: pi0.5 needs no local files)."""
    return PI05LayerRoutePolicy(PI05LayerRouteConfig(preset=preset, routing=routing, **fields))


def example_batch(policy: PI05LayerRoutePolicy, device: str) -> dict[str, Any]:
    """A preprocessed batch of one observation (tokenized prompt) and its action chunk."""
    config = policy.config
    tokens = PROMPT_TOKENS[config.preset]
    batch: dict[str, Any] = {
        key: torch.rand(1, *feature.shape, device=device) for key, feature in config.image_features.items()
    }
    batch["observation.language.tokens"] = torch.randint(0, 1000, (1, tokens), device=device)
    batch["observation.language.attention_mask"] = torch.ones(1, tokens, dtype=torch.bool, device=device)
    action_dim = config.output_features["action"].shape[0]
    batch["action"] = torch.randn(1, config.chunk_size, action_dim, device=device)
    return batch
