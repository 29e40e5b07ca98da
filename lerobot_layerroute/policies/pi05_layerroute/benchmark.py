"""Workloads of ``pi05_layerroute`` for ``lerobot-layerroute-bench`` (Table 10 protocol).

Every policy package offers the same four functions; the bench finds them by the
package's name (``<policy package>.benchmark``), as LeRobot finds ``modeling_<type>``:

* :func:`meta_model`: the routed model at a preset's size on the ``meta`` device;
* :func:`flop_workload`: one inference and one training step of that model;
* :func:`build_policy` and :func:`example_batch`: a real policy and a preprocessed batch.

Optionally, :func:`build_lerobot_policy`: LeRobot's own policy on a built policy's base
weights (the bench's ``lerobot`` row).

Protocol: two 224x224 cameras (the preset's resolution), a 200-token prompt, 10 Euler
steps, batch 1.

Memory planning (``lerobot-layerroute-bench memory``) uses six more: :func:`memory_model`,
:func:`memory_inputs`, :func:`memory_loss` (one training forward), :func:`memory_inference`
(the per-observation inference caches), :func:`memory_param_groups` and
:func:`memory_settings` (what a training config fixes of a plan).

The GPU check (``scripts/gpu_check.py``) uses :func:`device_check` (a
:class:`~lerobot_layerroute.policies.device_check.DeviceCheckSpec`).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch import nn

from lerobot_layerroute.routing import RoutingConfig

from ..device_check import DeviceCheckSpec, LocalDir
from .configuration_pi05_layerroute import PI05LayerRouteConfig
from .modeling_pi05_layerroute import (
    PI05LayerRoutePolicy,
    PI05LayerRoutePytorch,
    build_paligemma_with_expert,
)

#: Prompt tokens of a benchmark batch, by preset (the processor pads to ``tokenizer_max_length``).
PROMPT_TOKENS = {"full": 200, "small": 48, "tiny": 48}
#: Euler steps of one benchmark inference.
NUM_STEPS = 10
NUM_CAMERAS = 2
#: Caveats of a memory plan, by strategy.
MEMORY_NOTES = {
    "zero2": "planned in pi0.5's own bfloat16 mode (--policy.dtype=bfloat16: vision tower and norms "
    "float32), which DeepSpeed must keep (by default it casts every parameter to bf16)",
}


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


@contextlib.contextmanager
def _lerobot_builds_preset(config: PI05LayerRouteConfig) -> Iterator[None]:
    """LeRobot's ``PI05Pytorch`` builds the preset's backbone (LeRobot hard-codes the full sizes).

    At ``full`` nothing changes. Otherwise LeRobot's two module-level factories
    (``get_gemma_config``, ``PaliGemmaWithExpertModel``) give the preset's sizes for the
    duration of the constructor; every other line of ``PI05Policy``/``PI05Pytorch.__init__``
    (action projections, gradient checkpointing, ``compile_model``) is LeRobot's.
    """
    if config.preset == "full":
        yield
        return
    from lerobot.policies.pi05 import modeling_pi05

    spec = config.backbone_spec
    gemma = {"gemma_2b": spec.vlm, "gemma_300m": spec.expert}

    def get_gemma_config(variant: str):
        g = gemma[variant]
        return modeling_pi05.GemmaConfig(g.width, g.depth, g.mlp_dim, g.num_heads, g.num_kv_heads, g.head_dim)

    def paligemma_with_expert(*args: Any, **kwargs: Any):
        return build_paligemma_with_expert(config, spec)

    saved = modeling_pi05.get_gemma_config, modeling_pi05.PaliGemmaWithExpertModel
    modeling_pi05.get_gemma_config = get_gemma_config
    modeling_pi05.PaliGemmaWithExpertModel = paligemma_with_expert
    try:
        yield
    finally:
        modeling_pi05.get_gemma_config, modeling_pi05.PaliGemmaWithExpertModel = saved


def lerobot_config(config: PI05LayerRouteConfig, **overrides: Any):
    """LeRobot's ``PI05Config`` equivalent to ``config`` (every field they share)."""
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    names = {f.name for f in dataclasses.fields(PI05Config) if f.init}
    values = {n: copy.deepcopy(getattr(config, n)) for n in names if hasattr(config, n)}
    values.update(overrides)
    return PI05Config(**values)


def build_lerobot_policy(
    policy: PI05LayerRoutePolicy, *, compile_model: bool = False, compile_mode: str = "default"
):
    """LeRobot's own ``PI05Policy`` with ``policy``'s base weights, built as LeRobot builds it.

    The ``PI05Config`` is ``policy``'s (same preset sizes, dtype, chunk, features) with
    LeRobot's ``compile_model``/``compile_mode``: ``torch.compile`` of its whole
    ``sample_actions`` and training ``forward``. ``policy`` must be a routed or static
    ``pi05_layerroute``; its LayerRoute tensors are left out.
    """
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    config = lerobot_config(policy.config, compile_model=compile_model, compile_mode=compile_mode)
    with _lerobot_builds_preset(policy.config):
        reference = PI05Policy(config)
    state = {k: v for k, v in policy.state_dict().items() if not policy.is_routing_key(k)}
    reference.load_state_dict(state, strict=True)
    return reference.to(config.device)


# ----------------------------------------------------------------- memory planning
def memory_model(
    preset: str,
    *,
    gradient_checkpointing: bool = False,
    cameras: int = NUM_CAMERAS,
    dtype: torch.dtype = torch.float32,
) -> PI05LayerRoutePytorch:
    """The routed model of one training step on the current default device (``meta``: no memory).

    ``dtype=torch.bfloat16`` is the policy's own bfloat16 mode (``--policy.dtype=bfloat16``:
    the vision path and the norms stay float32); ``cameras`` does not change the model.
    """
    if dtype not in (torch.float32, torch.bfloat16):
        raise ValueError(f"pi05_layerroute runs in float32 or bfloat16, not {dtype}.")
    config = PI05LayerRouteConfig(
        preset=preset, device="cpu", dtype="bfloat16" if dtype == torch.bfloat16 else "float32"
    )
    model = PI05LayerRoutePytorch(config)
    if gradient_checkpointing:
        model.gradient_checkpointing_enable()
    return model


def memory_inputs(
    model: PI05LayerRoutePytorch,
    batch_size: int,
    cameras: int = NUM_CAMERAS,
    prompt_tokens: int | None = None,
) -> dict[str, Any]:
    """A preprocessed training batch as CPU tensors: camera frames, prompt tokens, actions, noise, time."""
    config = model.config
    size = config.image_resolution[0]
    tokens = PROMPT_TOKENS[config.preset] if prompt_tokens is None else prompt_tokens
    generator = torch.Generator().manual_seed(0)
    chunk = (batch_size, config.chunk_size, config.max_action_dim)
    return {
        "images": [
            torch.rand(batch_size, 3, size, size, generator=generator) * 2 - 1 for _ in range(cameras)
        ],
        "img_masks": [torch.ones(batch_size, dtype=torch.bool) for _ in range(cameras)],
        "tokens": torch.randint(0, 1000, (batch_size, tokens), generator=generator),
        "masks": torch.ones(batch_size, tokens, dtype=torch.bool),
        "actions": torch.randn(chunk, generator=generator),
        "noise": torch.randn(chunk, generator=generator),
        "time": torch.rand(batch_size, generator=generator) * 0.998 + 0.001,
    }


def memory_loss(model: PI05LayerRoutePytorch, inputs: dict[str, Any]) -> torch.Tensor:
    """One training forward through ``model(...)``: the flow-matching loss, averaged as the policy does."""
    args = ("images", "img_masks", "tokens", "masks", "actions", "noise", "time")
    return model(*(inputs[k] for k in args)).mean()


def memory_inference(model: PI05LayerRoutePytorch, inputs: dict[str, Any]) -> dict[str, list[torch.Tensor]]:
    """The per-observation inference caches of ``encode_context``, by kind (call under ``no_grad``)."""
    context = model.encode_context(inputs["images"], inputs["img_masks"], inputs["tokens"], inputs["masks"])
    routing, attention = context.routing, context.attention
    plans = [t for plan in routing.plans.values() for t in (plan.alpha, plan.matrix, plan.offset)]
    return {
        "kv_cache": [*attention.keys, *attention.values],  # prefix cache and the suffix's slots
        "vlm_bank": [*routing.bank.values(), *routing.pooled_bank.values()],
        "router_keys": [t for t in plans if t is not None],
        "adapter_kv": list(routing.projected.values()),
        "masks": [t for t in (context.pad_masks, routing.adapter_mask, attention.mask) if t is not None],
    }


def memory_settings(config: PI05LayerRouteConfig) -> dict[str, Any]:
    """What a training config fixes of a memory plan: preset, checkpointing, cameras (None:
    not known before the dataset is read) and prompt tokens (the processor pads to the maximum)."""
    cameras = len(config.image_features)
    if cameras and not any(".empty_camera_" in k for k in config.image_features):
        cameras += config.empty_cameras
    return {
        "preset": config.preset,
        "gradient_checkpointing": bool(config.gradient_checkpointing),
        "cameras": cameras or None,
        "prompt_tokens": config.tokenizer_max_length,
    }


def memory_param_groups(model: PI05LayerRoutePytorch) -> list[list[nn.Parameter]]:
    """The optimizer's parameter groups in ``get_optim_params`` order: base, then routing."""
    groups: dict[str, list[nn.Parameter]] = {"base": [], "routing": []}
    for name, param in model.named_parameters():
        if param.requires_grad:
            groups["routing" if name.startswith("layerroute.") else "base"].append(param)
    return [group for group in groups.values() if group]


# ----------------------------------------------------------------- device check
def device_check(preset: str, *, bfloat16: bool, local_dir: LocalDir) -> DeviceCheckSpec:
    """The GPU check's pi0.5 (``scripts/gpu_check.py``): LeRobot's own bf16 mode for inference
    (the training step: bf16 autocast over float32 weights), checkpointing every PaliGemma
    and expert layer; no local files (``local_dir`` unused)."""
    return DeviceCheckSpec(
        inference_fields={"dtype": "bfloat16"} if bfloat16 else {},
        training_fields={"gradient_checkpointing": True},
        precision="policy dtype=bfloat16 (LeRobot's own bf16 mode)" if bfloat16 else "float32",
        checkpointing="pi05 gradient_checkpointing=true (every PaliGemma and expert layer)",
    )
