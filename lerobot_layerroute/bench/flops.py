"""FLOPs and operator counts of one inference and one training step, on the ``meta`` device.

``torch.utils.flop_counter.FlopCounterMode`` counts the matmul/attention FLOPs of the
real forward code on meta tensors (no weights allocated), so the figures are
machine-independent and cheap enough for CI. The same runs count the kernel-launching
operators (:class:`~lerobot_layerroute.bench.op_count.OpCounterMode`), a proxy for
latency at batch 1, where each small kernel costs a launch. Protocol (pi0.5): two 224x224
cameras, a 200-token prompt, 10 Euler steps, batch 1. StarVLA-pi: the action head with LayerRoute on
the cached VLM states plus the VLM forward, 4 Euler steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode

from lerobot_layerroute.routing import RoutingConfig

from .op_count import OpCounterMode
from .params import VARIANTS


@dataclass(frozen=True)
class FlopCount:
    variant: str
    inference: int
    train_step: int
    extra: dict[str, int]
    inference_ops: int  # kernel-launching ATen operators of one eager inference
    train_step_ops: int


def _count(fn) -> tuple[int, int]:
    """(FLOPs, kernel-launching operators) of one call of ``fn``."""
    flops, ops = FlopCounterMode(display=False), OpCounterMode()
    with flops, ops:
        fn()
    return flops.get_total_flops(), ops.total


def _flop_count(variant: str, inference, train_step, extra: dict[str, int]) -> FlopCount:
    (inference_flops, inference_ops), (train_flops, train_ops) = _count(inference), _count(train_step)
    return FlopCount(variant, inference_flops, train_flops, extra, inference_ops, train_ops)


def pi05_flops(
    variant: str,
    inference_cache: bool = True,
    preset: str = "full",
    prompt_tokens: int = 200,
    num_steps: int = 10,
) -> FlopCount:
    from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import PI05LayerRouteConfig
    from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePytorch

    config = PI05LayerRouteConfig(
        preset=preset,
        device="cpu",
        routing=RoutingConfig(**VARIANTS[variant]),
        inference_cache=inference_cache,
    )
    config.num_inference_steps = num_steps
    size = config.image_resolution[0]
    with torch.device("meta"):
        model = PI05LayerRoutePytorch(config)
        images = [torch.zeros(1, 3, size, size) for _ in range(2)]
        img_masks = [torch.ones(1, dtype=torch.bool) for _ in range(2)]
        tokens = torch.zeros(1, prompt_tokens, dtype=torch.long)
        masks = torch.ones(1, prompt_tokens, dtype=torch.bool)
        noise = torch.zeros(1, config.chunk_size, config.max_action_dim)
        time = torch.full((1,), 0.5)

    def inference():
        model.eval()
        model.sample_actions(images, img_masks, tokens, masks, noise=noise)

    def train_step():
        model.train()
        loss = model.forward(images, img_masks, tokens, masks, noise, noise, time).mean()
        loss.backward()

    return _flop_count(variant, inference, train_step, {})


def starvla_flops(
    variant: str, inference_cache: bool = True, vlm_tokens: int = 300, num_steps: int = 4, horizon: int = 16
) -> FlopCount:
    """Action head + LayerRoute on meta, plus the Qwen3-VL text decoder over ``vlm_tokens``.

    The decoder runs on ``inputs_embeds`` (its vision tower's FLOPs are the same for every
    variant and are reported separately by ``extra["vision_tower_2x"]`` as 2 x params x patches).
    """
    from lerobot_layerroute.policies.starvla_layerroute.backbone import build_full_size_vlm_on_meta
    from lerobot_layerroute.policies.starvla_layerroute.dit import DiTSpec, StarVLAActionHead
    from lerobot_layerroute.policies.starvla_layerroute.layerroute_starvla import StarVLALayerRoute
    from lerobot_layerroute.presets import STARVLA_PRESETS

    spec = STARVLA_PRESETS["full"]
    width = spec.vlm.hidden_size
    routing = RoutingConfig(
        vlm_layers=list(spec.vlm_layers),
        action_memory_layers=list(range(1, spec.num_blocks, 2)),
        **VARIANTS[variant],
    )
    vlm = build_full_size_vlm_on_meta(spec.vlm)
    text = vlm.model.language_model
    with torch.device("meta"):
        head = StarVLAActionHead(DiTSpec(width=width, context_dim=width), action_dim=7, state_dim=7)
        route = StarVLALayerRoute(routing, spec.num_blocks, width, width, spec.vlm.num_layers)
        embeds = torch.zeros(1, vlm_tokens, width)
        positions = torch.arange(vlm_tokens)[None, None].expand(3, 1, -1)
        mask = torch.ones(1, vlm_tokens, dtype=torch.bool)
        x = torch.zeros(1, horizon, 7)
        state = torch.zeros(1, 7)
    layers = route.vlm_layers

    def encode(inference: bool = False):
        out = text(inputs_embeds=embeds, position_ids=positions, output_hidden_states=True, use_cache=False)
        states = {n: out.hidden_states[n + 1] for n in layers}
        return route.prepare(states, mask, cache_keys=inference_cache, inference=inference)

    def inference():
        with torch.no_grad():
            context = encode(inference=True)
            for k in range(num_steps):
                t = torch.full((1,), int(1000 * k / num_steps), device="meta")
                a, temb = head.embed(x, t, state)
                head.decode(route.run(head, a, temb, context), horizon)

    def train_step():
        context = encode()
        a, temb = head.embed(x, torch.full((1,), 500, device="meta"), state)
        head.decode(route.run(head, a, temb, context), horizon).sum().backward()

    vision_params = sum(p.numel() for p in vlm.model.visual.parameters())
    patches = 2 * (224 // spec.vlm.patch_size) ** 2  # two 224x224 views
    return _flop_count(variant, inference, train_step, {"vision_tower_2x": 2 * vision_params * patches})
