"""One full-size forward of the StarVLA-pi action DiT + LayerRoute on random VLM states (slow)."""

from __future__ import annotations

import pytest
import torch

from lerobot_layerroute.policies.starvla_layerroute.dit import DiTSpec, StarVLAActionHead
from lerobot_layerroute.policies.starvla_layerroute.layerroute_starvla import StarVLALayerRoute
from lerobot_layerroute.policies.starvla_layerroute.presets import STARVLA_PRESETS
from lerobot_layerroute.routing import RoutingConfig, RoutingRecorder


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_full_size_dit_and_router_forward_on_cpu():
    spec = STARVLA_PRESETS["full"]
    width, tokens = spec.vlm.hidden_size, 96
    routing = RoutingConfig(vlm_layers=list(spec.vlm_layers), action_memory_layers=list(range(1, 36, 2)))
    torch.manual_seed(0)
    dtype = torch.bfloat16  # 3.3 B DiT parameters: bfloat16 keeps the run inside 24 GB
    head = StarVLAActionHead(DiTSpec.from_backbone(spec, width), action_dim=7, state_dim=7).to(dtype)
    route = StarVLALayerRoute(routing, 36, width, width, spec.vlm.num_layers)
    assert sum(p.numel() for p in head.blocks.parameters()) > 3e9
    states = {n: torch.randn(1, tokens, width, dtype=dtype) for n in spec.vlm_layers}
    mask = torch.ones(1, tokens, dtype=torch.bool)
    recorder = RoutingRecorder()
    with torch.no_grad():
        context = route.build_context(states, mask)
        x_t = torch.randn(1, 16, 7, dtype=dtype)
        a, temb = head.embed(x_t, torch.tensor([500]), torch.randn(1, 7, dtype=dtype))
        out = head.decode(route.run(head, a, temb, context, recorder), 16)
    assert out.shape == (1, 16, 7) and torch.isfinite(out.float()).all()
    assert sorted(recorder.passes[0].alpha) == list(range(0, 36, 2))
    assert all(alpha.dtype == torch.float32 for alpha in recorder.passes[0].alpha.values())
