"""Workloads of ``starvla_layerroute`` for ``lerobot-layerroute-bench`` (Table 10 protocol).

The same four functions as every policy package (see
:mod:`lerobot_layerroute.policies.pi05_layerroute.benchmark`). Protocol: the Qwen3-VL text
decoder over 300 tokens (on ``inputs_embeds``; the vision tower, the same for every
variant, is reported as ``extra["vision_tower_2x"]`` = 2 x params x patches of two 224x224
views), then the action DiT with LayerRoute for 4 Euler steps, batch 1. Memory planning:
the same six ``memory_*`` functions too, on an already tokenised batch. The GPU check:
:func:`device_check`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import FeatureType, PolicyFeature
from torch import nn

from lerobot_layerroute.routing import RoutingConfig

from ..device_check import DeviceCheckSpec, LocalDir
from .backbone import QWEN3_VL_TOKEN_IDS, build_full_size_vlm_on_meta, qwen3_vl_config
from .configuration_starvla_layerroute import StarVLALayerRouteConfig
from .modeling_starvla_layerroute import StarVLALayerRoutePolicy, StarVLALayerRoutePytorch
from .presets import QwenVLSpec

VLM_TOKENS = 300
NUM_STEPS = 4
#: Sizes of the robot in the benchmark: a 7-D state and a 7-D action.
STATE_DIM = ACTION_DIM = 7
NUM_VIEWS = 2
#: The tiny preset reads its Qwen-VL processor from a local directory (``tokenizer_name``):
#: the bench writes one of this kind (``lerobot_layerroute.fixtures.build_tiny_qwen3_vl``).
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
    state = config.model_input_features.get("observation.state")  # what the network receives
    if state is not None:
        batch["observation.state"] = torch.rand(1, *state.shape, device=device)
    batch["task"] = ["pick up the cube"]
    action_dim = config.output_features["action"].shape[0]
    batch["action"] = torch.randn(1, config.chunk_size, action_dim, device=device)
    return batch


# ----------------------------------------------------------------- memory planning
#: Cameras of a memory-planning batch (as :data:`NUM_VIEWS`).
NUM_CAMERAS = NUM_VIEWS
#: Text tokens of a memory-planning prompt (chat template + instruction), by preset; each
#: camera adds its merged image tokens between a vision start and end token.
PROMPT_TOKENS = {"full": 48, "small": 24, "tiny": 16}
#: With bfloat16 parameters (DeepSpeed's bf16 cast) the action head gets float32 actions its
#: first layer does not cast (``ActionEncoder``: "mat1 and mat2 must have the same dtype");
#: memory planning runs such a step under autocast, which casts them as a fix would.
MEMORY_HALF_AUTOCAST = True
#: Caveats of a memory plan, by strategy.
MEMORY_NOTES = {
    "zero2": "with bf16 parameters the action head's first layer gets float32 actions it does not cast "
    "(a DeepSpeed bf16 step fails there today); planned under autocast, as a fix would run it",
}


def _token_ids(spec: QwenVLSpec) -> dict[str, int]:
    """Qwen3-VL-4B's special-token ids, or the last four ids of a miniature's vocabulary."""
    if spec.vocab_size > max(QWEN3_VL_TOKEN_IDS.values()):
        return dict(QWEN3_VL_TOKEN_IDS)
    return {name: spec.vocab_size - 4 + i for i, name in enumerate(QWEN3_VL_TOKEN_IDS)}


def memory_model(
    preset: str,
    *,
    gradient_checkpointing: bool = False,
    cameras: int = NUM_CAMERAS,
    dtype: torch.dtype = torch.float32,
) -> StarVLALayerRoutePytorch:
    """The routed model of one training step on the current default device (``meta``: no memory).

    The Qwen3-VL of the preset's sizes is built from its config (no processor: the batch
    comes tokenised, :func:`memory_inputs`); ``gradient_checkpointing`` is the VLM's
    (transformers' ``gradient_checkpointing_enable``; the DiT has none). ``dtype`` casts the
    parameters (buffers stay float32, as DeepSpeed casts).
    """
    from transformers import AutoModelForImageTextToText

    features = {
        f"observation.images.camera{i}": PolicyFeature(FeatureType.VISUAL, (3, 224, 224))
        for i in range(cameras)
    }
    config = StarVLALayerRouteConfig(
        preset=preset,
        device="cpu",
        input_features={**features, "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    spec = config.backbone_spec.vlm
    vlm = AutoModelForImageTextToText.from_config(qwen3_vl_config(spec, _token_ids(spec)))
    model = StarVLALayerRoutePytorch(config, vlm=(vlm, None))
    if gradient_checkpointing:
        vlm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    if dtype != torch.float32:
        for param in model.parameters():
            param.data = param.data.to(dtype)
    return model


def memory_inputs(
    model: StarVLALayerRoutePytorch,
    batch_size: int,
    cameras: int = NUM_CAMERAS,
    prompt_tokens: int | None = None,
) -> dict[str, Any]:
    """A training batch as CPU tensors: the VLM inputs the processor would give, state and actions.

    Per sample: for every camera a vision start token, its merged image tokens and a vision
    end token, then ``prompt_tokens`` text tokens; no padding.
    """
    from transformers import BatchFeature

    config = model.config
    spec = config.backbone_spec.vlm
    ids = _token_ids(spec)
    grid = config.image_resolution[0] // spec.patch_size
    merged = (grid // spec.spatial_merge_size) ** 2
    text = PROMPT_TOKENS[config.preset] if prompt_tokens is None else prompt_tokens
    generator = torch.Generator().manual_seed(0)
    view = [ids["vision_start_token_id"], *[ids["image_token_id"]] * merged, ids["vision_end_token_id"]]
    row = torch.tensor(view * cameras)
    words = torch.randint(0, min(spec.vocab_size - 4, 1000), (batch_size, text), generator=generator)
    input_ids = torch.cat([row.expand(batch_size, -1), words], dim=1)
    patch = 3 * spec.temporal_patch_size * spec.patch_size**2
    vlm = {
        "input_ids": input_ids,
        "attention_mask": torch.ones_like(input_ids),
        "mm_token_type_ids": (input_ids == ids["image_token_id"]).int(),
        "pixel_values": torch.rand(batch_size * cameras * grid * grid, patch, generator=generator),
        "image_grid_thw": torch.tensor([[1, grid, grid]] * (batch_size * cameras)),
    }
    return {
        "vlm": BatchFeature(vlm),
        "batch_size": batch_size,
        "cameras": cameras,
        "state": torch.rand(batch_size, STATE_DIM, generator=generator),
        "actions": torch.randn(batch_size, config.chunk_size, ACTION_DIM, generator=generator),
    }


def _use_tokenised(model: StarVLALayerRoutePytorch, inputs: dict[str, Any]) -> tuple[list, list[str]]:
    """Make ``model.vlm.prepare_inputs`` return the tokenised batch (the processor's part, done);
    returns the (unused) images and instructions to call the model with."""
    model.vlm.prepare_inputs = lambda images, instructions: inputs["vlm"]
    return [[] for _ in range(inputs["batch_size"])], [""] * inputs["batch_size"]


def memory_loss(model: StarVLALayerRoutePytorch, inputs: dict[str, Any]) -> torch.Tensor:
    """One training forward through ``model(...)`` (with the tokenised batch): the mean loss."""
    images, instructions = _use_tokenised(model, inputs)
    try:
        losses = model(images, instructions, inputs["state"], inputs["actions"])
    finally:
        del model.vlm.prepare_inputs
    return losses.mean(dim=(1, 2)).mean()


def memory_inference(
    model: StarVLALayerRoutePytorch, inputs: dict[str, Any]
) -> dict[str, list[torch.Tensor]]:
    """The per-observation inference caches of ``encode_context``, by kind (call under ``no_grad``).

    The VLM runs without a KV cache (the DiT reads its hidden states).
    """
    images, instructions = _use_tokenised(model, inputs)
    try:
        context = model.encode_context(images, instructions, inference=True)
    finally:
        del model.vlm.prepare_inputs
    plans = [t for plan in context.plans.values() for t in (plan.alpha, plan.matrix, plan.offset)]
    return {
        "kv_cache": [],
        "vlm_states": list(context.states.values()),
        "router_candidates": [t for t in (context.stacked, context.pooled) if t is not None],
        "router_keys": [*context.keys.values(), *(t for t in plans if t is not None)],
        "mixtures": list(context.mixtures.values()),
        "masks": [context.mask],
    }


def memory_settings(config: StarVLALayerRouteConfig) -> dict[str, Any]:
    """What a training config fixes of a memory plan: the preset and the cameras (None: not known
    before the dataset is read); the policy has no gradient-checkpointing flag."""
    return {
        "preset": config.preset,
        "gradient_checkpointing": False,
        "cameras": len(config.image_features) or None,
        "prompt_tokens": None,
    }


def memory_param_groups(model: StarVLALayerRoutePytorch) -> list[list[nn.Parameter]]:
    """The optimizer's parameter groups in ``get_optim_params`` order: vlm, action, routing."""
    groups: dict[str, list[nn.Parameter]] = {"vlm": [], "action": [], "routing": []}
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        if name.startswith("vlm."):
            groups["vlm"].append(param)
        elif name.startswith("layerroute."):
            groups["routing"].append(param)
        else:
            groups["action"].append(param)
    return [group for group in groups.values() if group]


# ----------------------------------------------------------------- device check
#: The offline Qwen3-VL-4B architecture (no weights) the full-size device check builds on.
FULL_ARCHITECTURE = "qwen3_vl_4b"


def _bf16_keep_routing(policy: StarVLALayerRoutePolicy) -> None:
    """bf16 weights except the LayerRoute modules (router statistics stay float32)."""
    policy.to(torch.bfloat16)
    policy.model.layerroute.float()


def _vlm_checkpointing(policy: StarVLALayerRoutePolicy) -> None:
    policy.model.vlm.model.gradient_checkpointing_enable(
        gradient_checkpointing_kwargs={"use_reentrant": False}
    )


def device_check(preset: str, *, bfloat16: bool, local_dir: LocalDir) -> DeviceCheckSpec:
    """The GPU check's StarVLA-pi (``scripts/gpu_check.py``): at ``full`` the Qwen3-VL-4B
    architecture without weights (random initialisation, offline), at ``tiny`` the
    :data:`TINY_PROCESSOR`; bf16 inference as bf16 weights (LayerRoute float32) under
    autocast; transformers' gradient checkpointing of the Qwen-VL for the training step."""
    if preset == "full":
        fields = {"vlm_name_or_path": str(local_dir(FULL_ARCHITECTURE)), "load_vlm_weights": False}
    else:
        fields = {"tokenizer_name": str(local_dir(TINY_PROCESSOR))}
    return DeviceCheckSpec(
        inference_fields=fields,
        training_fields=dict(fields),
        prepare_inference=_bf16_keep_routing if bfloat16 else None,
        prepare_training=_vlm_checkpointing,
        inference_autocast=bfloat16,
        precision="bf16 weights (LayerRoute modules float32) under bf16 autocast" if bfloat16 else "float32",
        checkpointing="transformers gradient checkpointing of the Qwen-VL (the action DiT has none)",
    )
