"""Both policy types answer the same routing surface, and it matches what their passes record."""

from __future__ import annotations

import dataclasses

import draccus
import pi05_utils
import pytest
import starvla_utils
import torch

from lerobot_layerroute.bench.policies import benchmark_module, routing_config
from lerobot_layerroute.diagnostics import STARVLA_BINS, layout_from_routing, pi05_layout, starvla_layout
from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import PI05LayerRouteConfig
from lerobot_layerroute.policies.starvla_layerroute.configuration_starvla_layerroute import (
    StarVLALayerRouteConfig,
)
from lerobot_layerroute.routing import RoutingLayout

#: Reread sources at sites 0..5 with states retained after layers 1 and 3: those strictly below.
RETAINED_BELOW_SITE = {0: (), 1: (), 2: (1,), 3: (1,), 4: (1, 3), 5: (1, 3)}


@pytest.fixture(params=["pi05", "starvla"])
def tiny(request, tiny_qwen_vl_dir):
    """(policy, batch) of each policy type at the tiny preset, routing moved off its init."""
    if request.param == "pi05":
        policy = pi05_utils.tiny_policy()
        pi05_utils.randomize_routing(policy)
        return policy, pi05_utils.make_batch()
    policy = starvla_utils.tiny_policy(tiny_qwen_vl_dir)
    starvla_utils.randomize_routing(policy)
    return policy, starvla_utils.make_batch()


def test_routing_layout_names_the_sites_and_candidates_a_pass_records(tiny):
    policy, batch = tiny
    layout = policy.routing_layout()
    assert isinstance(layout, RoutingLayout) and layout.policy_type == policy.config.type
    assert layout.vlm_layers == tuple(policy.config.routing.vlm_layers)
    with torch.no_grad(), policy.record_routing() as recorder:
        policy.predict_action_chunk(batch)
    assert len(recorder.passes) == policy.config.num_inference_steps
    for recorded in recorder.passes:
        assert sorted(recorded.alpha) == layout.router_sites
        assert sorted(recorded.rho) == layout.reread_sites
        for site in layout.routers:
            assert recorded.alpha[site.index].shape[-1] == len(site.boundaries) == len(site.slots)
        for site in layout.rereads:  # initial + retained below the site + current
            assert recorded.rho[site.index].shape[-1] == len(site.retained_layers) + 2


def test_pi05_layout_is_the_online_causal_memory():
    """Candidates written out from App. "Online memory in pi0.5" at the tiny preset's memory."""
    layout = pi05_utils.tiny_policy(vlm_layers=[1, 3, 4], action_memory_layers=[1, 3]).routing_layout()
    # before layer l: outputs after stored b < l (boundary b + 1), plus the layer-l input (boundary l)
    expected = {0: (0,), 1: (1,), 2: (2,), 3: (2, 3), 4: (2, 4), 5: (2, 4, 5)}
    assert {s.index: s.boundaries for s in layout.routers} == expected
    # slot k holds the boundaries up to the output of stored layer k
    assert {s.index: s.slots for s in layout.routers} == {
        0: (0,),
        1: (0,),
        2: (0,),
        3: (0, 1),
        4: (0, 1),
        5: (0, 1, 2),
    }
    assert {s.index: s.retained_layers for s in layout.rereads} == RETAINED_BELOW_SITE


def test_starvla_layout_reads_one_fixed_cache_at_every_cross_block(tiny_qwen_vl_dir):
    layout = starvla_utils.tiny_policy(tiny_qwen_vl_dir).routing_layout()
    assert layout.router_sites == [0, 2, 4]
    assert all(s.boundaries == (1, 2, 3, 4, 5, 6) and s.slots == tuple(range(6)) for s in layout.routers)
    assert {s.index: s.retained_layers for s in layout.rereads} == RETAINED_BELOW_SITE


@pytest.mark.parametrize("variant", ["static", "reread-only"])
def test_no_router_no_router_sites(variant, tiny_qwen_vl_dir):
    switches = {"router": False, "reread": variant == "reread-only"}
    for policy in (
        pi05_utils.tiny_policy(**switches),
        starvla_utils.tiny_policy(tiny_qwen_vl_dir, **switches),
    ):
        layout = policy.routing_layout()
        assert layout.routers == ()
        assert bool(layout.rereads) == switches["reread"]


def test_routing_parameters_are_the_routing_group(tiny):
    policy, _ = tiny
    routing = policy.routing_parameters()
    assert routing and all(policy.is_routing_key(name) for name in routing)
    named = dict(policy.named_parameters())
    assert all(named[name] is p for name, p in routing.items())
    groups = {g["name"]: g for g in policy.get_optim_params()}
    assert {id(p) for p in groups["routing"]["params"]} == {id(p) for p in routing.values()}
    counts = policy.model.routing_parameter_counts()
    assert sum(counts.values()) == sum(p.numel() for p in routing.values())


def test_full_size_layouts_give_the_paper_bins():
    """On meta at full size: StarVLA-pi's 18 sites are App. "Routing Diagnostics"' bins."""
    starvla = layout_from_routing(
        benchmark_module("starvla").meta_model(routing_config("full")).routing_layout()
    )
    paper = starvla_layout()
    assert starvla.bins == paper.bins == STARVLA_BINS and starvla.groups == paper.groups
    assert all(starvla.site_slots(s, 6) == paper.site_slots(s, 6) for s in paper.sites)
    pi05 = benchmark_module("pi05").meta_model(routing_config("full")).routing_layout()
    assert pi05.vlm_layers == (2, 5, 8, 11, 14, 17)
    assert sum(len(s.boundaries) for s in pi05.routers) == 58
    assert layout_from_routing(pi05) == pi05_layout((2, 5, 8, 11, 14, 17), 18)


@pytest.mark.parametrize(
    ("config_class", "preset_size"), [(PI05LayerRouteConfig, 56), (StarVLALayerRouteConfig, 64)]
)
def test_image_resolution_is_the_presets_only_when_left_out(config_class, preset_size):
    explicit = draccus.parse(config_class, args=["--preset=tiny", "--image_resolution=[224,224]"])
    assert tuple(explicit.image_resolution) == (224, 224)
    default = draccus.parse(config_class, args=["--preset=tiny"])
    assert tuple(default.image_resolution) == (preset_size, preset_size)
    other = draccus.parse(config_class, args=["--preset=tiny", "--image_resolution=[96,96]"])
    assert tuple(other.image_resolution) == (96, 96)


def test_pi05_tiny_at_224_takes_224_images():
    config = dataclasses.replace(pi05_utils.tiny_config(), image_resolution=(224, 224))
    torch.manual_seed(0)
    from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy

    policy = PI05LayerRoutePolicy(config).eval()
    vision = policy.model.paligemma_with_expert.paligemma.config.vision_config
    assert vision.image_size == 224
    batch = pi05_utils.make_batch(batch_size=1)
    with torch.no_grad():
        chunk = policy.predict_action_chunk(batch)  # 56x56 frames are resized to 224
    assert chunk.shape[:2] == (1, config.chunk_size) and torch.isfinite(chunk).all()
