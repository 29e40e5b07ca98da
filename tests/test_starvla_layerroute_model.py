"""starvla_layerroute: block layout, route rules on real intermediate tensors, static mapping."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from routing_utils import assert_same_routing
from starvla_utils import ACTION_DIM, CHUNK, make_batch, randomize_routing, tiny_config, tiny_policy

from lerobot_layerroute.policies.starvla_layerroute.dit import cross_block_indices, is_cross_block
from lerobot_layerroute.policies.starvla_layerroute.layerroute_starvla import (
    StarVLALayerRoute,
    static_vlm_layer,
)
from lerobot_layerroute.policies.starvla_layerroute.modeling_starvla_layerroute import StarVLALayerRoutePolicy
from lerobot_layerroute.routing import ROUTE_RULES, RoutingConfig


def test_full_size_block_layout():
    routing = RoutingConfig(vlm_layers=[5, 11, 17, 23, 29, 35], action_memory_layers=list(range(1, 36, 2)))
    with torch.device("meta"):
        route = StarVLALayerRoute(routing, num_blocks=36, width=2560, vlm_width=2560, vlm_depth=36)
    assert [b for b in range(36) if is_cross_block(b)] == list(range(0, 36, 2)) == route.cross_blocks
    assert sorted(int(k) for k in route.routers) == list(range(0, 36, 2))  # 18 router sites
    assert all(r.num_candidates == 6 for r in route.routers.values())
    assert len(route.rereads) == 36  # reread at every block
    for b in range(36):
        # retained post-FFN states after odd blocks below b
        assert route.reread_sources(b) == [r for r in range(1, 36, 2) if r < b]
    # native static interface: cross block b reads the VLM output after layer b
    assert route.static_layers == {b: b for b in range(0, 36, 2)}
    assert static_vlm_layer(0, num_blocks=36, vlm_depth=40) == 4


def _capture(policy):
    """Hooks that record every block's input, reread sources and attention context."""
    seen = {"block_in": {}, "context": {}, "sources": {}, "vlm": None}
    head = policy.model.head
    hooks = []
    for b, block in enumerate(head.blocks):
        hooks.append(
            block.norm1.register_forward_pre_hook(
                lambda m, args, b=b: seen["block_in"].__setitem__(b, args[0])
            )
        )
        hooks.append(
            block.attn.register_forward_pre_hook(lambda m, args, b=b: seen["context"].__setitem__(b, args[1]))
        )
    if policy.model.layerroute.rereads is not None:
        for b, reread in enumerate(policy.model.layerroute.rereads):
            hooks.append(_spy_read(reread, b, seen["sources"]))
    hooks.append(
        policy.model.vlm.register_forward_hook(
            lambda m, args, kwargs, out: seen.__setitem__("vlm", out), with_kwargs=True
        )
    )
    return seen, hooks


class _spy_read:  # noqa: N801  (used like a hook handle)
    """Records the sources each reread reads: the memory's states, then the current one."""

    def __init__(self, reread, block, store):
        self.reread, original = reread, reread.read

        def read(memory, current, query=None):
            store[block] = [memory.stacked[:, :, i] for i in range(len(memory))] + [current]
            return original(memory, current, query)

        reread.read = read

    def remove(self):
        del self.reread.read


def _masked_mean(x, mask):
    m = mask.float()[..., None]
    return (x.float() * m).sum(1) / m.sum(1)


def _expected_alpha(router, route, a, a_init, pooled_v):
    if route == "uniform":
        return torch.full((a.shape[0], 6), 1 / 6)
    if route in ("shallow", "middle", "deep"):
        group = {"shallow": [0, 1], "middle": [2, 3], "deep": [4, 5]}[route]
        w = torch.zeros(a.shape[0], 6)
        w[:, group] = 0.5
        return w
    if route == "static_mixture":
        return torch.softmax(router.beta.detach(), -1).expand(a.shape[0], -1)
    src = {"current": a.float().mean(1), "initial": a_init.float().mean(1)}.get(route)
    if route == "independent":
        src = router.c0[None].expand(a.shape[0], -1)
    ln_a = F.layer_norm(src, src.shape[-1:], router.norm_a.weight, router.norm_a.bias, router.norm_a.eps)
    ln_v = F.layer_norm(
        pooled_v, pooled_v.shape[-1:], router.norm_v.weight, router.norm_v.bias, router.norm_v.eps
    )
    q = ln_a @ router.q_proj.weight.T
    k = ln_v @ router.k_proj.weight.T
    return torch.softmax(torch.einsum("bd,bkd->bk", q, k) / math.sqrt(256), dim=-1)


@pytest.mark.parametrize("route", ROUTE_RULES)
def test_route_rules_match_the_equations_on_real_intermediate_tensors(tiny_qwen_vl_dir, route):
    policy = tiny_policy(tiny_qwen_vl_dir, route=route)
    randomize_routing(policy)
    seen, hooks = _capture(policy)
    with torch.no_grad(), policy.record_routing() as rec:
        policy.predict_action_chunk(make_batch())
    for h in hooks:
        h.remove()
    vlm = seen["vlm"]
    layers = policy.model.vlm.layers
    assert layers == [0, 1, 2, 3, 4, 5]
    candidates = [vlm.states[layers.index(n)] for n in policy.config.routing.vlm_layers]
    pooled_v = torch.stack([_masked_mean(v, vlm.mask) for v in candidates], dim=1)
    a_init = seen["block_in"][0]
    last_pass = rec.passes[-1]  # hooks keep the last denoising step's tensors
    for b in cross_block_indices(len(policy.model.head.blocks)):
        router = policy.model.layerroute.routers[str(b)]
        expected = _expected_alpha(router, route, seen["block_in"][b], a_init, pooled_v)
        torch.testing.assert_close(last_pass.alpha[b], expected, rtol=1e-5, atol=1e-6)
        mixed = sum(expected[:, n, None, None] * candidates[n] for n in range(6))
        torch.testing.assert_close(seen["context"][b], mixed, rtol=1e-5, atol=1e-5)


def test_routing_is_uniform_at_initialisation(tiny_qwen_vl_dir):
    policy = tiny_policy(tiny_qwen_vl_dir)
    with torch.no_grad(), policy.record_routing() as rec:
        policy.predict_action_chunk(make_batch())
    assert len(rec.passes) == policy.config.num_inference_steps
    for p in rec.passes:
        assert sorted(p.alpha) == [0, 2, 4]
        for alpha in p.alpha.values():
            torch.testing.assert_close(alpha, torch.full_like(alpha, 1 / 6))


def test_static_interface_reads_the_paired_vlm_layer_exactly(tiny_qwen_vl_dir):
    policy = tiny_policy(tiny_qwen_vl_dir, router=False, reread=False)
    assert policy.model.layerroute.routers.__len__() == 0 and policy.model.layerroute.rereads is None
    seen, hooks = _capture(policy)
    with torch.no_grad():
        policy.predict_action_chunk(make_batch())
    for h in hooks:
        h.remove()
    vlm = seen["vlm"]
    layers = policy.model.vlm.layers
    for b in cross_block_indices(6):
        paired = static_vlm_layer(b, num_blocks=6, vlm_depth=6)
        # router weights would be one-hot on the paired layer: the context is that state, bit for bit
        assert torch.equal(seen["context"][b], vlm.states[layers.index(paired)])
    for b in range(1, 6, 2):
        assert seen["context"][b] is None  # self-attention blocks read no VLM context


def test_reread_sources_detached_except_the_current_state(tiny_qwen_vl_dir):
    policy = tiny_policy(tiny_qwen_vl_dir)
    randomize_routing(policy)
    policy.train()
    seen, hooks = _capture(policy)
    loss, _ = policy.forward(make_batch())
    for h in hooks:
        h.remove()
    for b, sources in seen["sources"].items():
        expected_count = 2 + len([r for r in (1, 3, 5) if r < b])
        assert len(sources) == expected_count, b
        assert all(not s.requires_grad for s in sources[:-1]), f"block {b}: earlier states must be detached"
        assert sources[-1].requires_grad, f"block {b}: the current state keeps its gradient"
    # the initial source is a detached copy of the block-0 input, which itself keeps its graph
    assert torch.equal(seen["sources"][0][0], seen["block_in"][0]) and seen["block_in"][0].requires_grad
    loss.backward()
    for name, p in policy.model.layerroute.named_parameters():
        if name.endswith("norm_v.bias"):
            continue  # a shift shared by every logit: softmax cancels it, its gradient is 0
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_initial_route_query_comes_from_the_first_site_with_gradient(tiny_qwen_vl_dir):
    policy = tiny_policy(tiny_qwen_vl_dir, route="initial", reread=False)
    randomize_routing(policy)
    policy.train()
    loss, _ = policy.forward(make_batch())
    loss.backward()
    # a_init is not detached: the router of a late site sends gradient into the embeddings
    assert policy.model.head.future_tokens.weight.grad.abs().sum() > 0
    assert policy.model.layerroute.routers["4"].q_proj.weight.grad.abs().sum() > 0


def test_eighteen_candidate_granularity_builds():
    full = RoutingConfig(vlm_layers=list(range(0, 36, 2)), action_memory_layers=list(range(1, 36, 2)))
    with torch.device("meta"):
        route = StarVLALayerRoute(full, num_blocks=36, width=2560, vlm_width=2560, vlm_depth=36)
    assert all(r.num_candidates == 18 for r in route.routers.values())


def test_per_group_learning_rates_partition_the_parameters(tiny_qwen_vl_dir):
    policy = tiny_policy(tiny_qwen_vl_dir)
    groups = {g["name"]: g for g in policy.get_optim_params()}
    assert {n: g["lr"] for n, g in groups.items()} == {"vlm": 2.5e-5, "action": 1e-4, "routing": 1e-4}
    ids = [id(p) for g in groups.values() for p in g["params"]]
    assert len(ids) == len(set(ids))
    assert set(ids) == {id(p) for p in policy.parameters() if p.requires_grad}
    assert {id(p) for p in groups["vlm"]["params"]} == {id(p) for p in policy.model.vlm.parameters()}
    assert {id(p) for p in groups["routing"]["params"]} == {
        id(p) for p in policy.model.layerroute.parameters()
    }


@pytest.mark.slow
def test_repeated_batch_loss_falls(tiny_qwen_vl_dir):
    policy = tiny_policy(tiny_qwen_vl_dir)
    policy.train()
    batch = make_batch(batch_size=4)
    optimizer = torch.optim.AdamW([{"params": g["params"], "lr": 1e-3} for g in policy.get_optim_params()])
    losses = []
    for _ in range(20):
        torch.manual_seed(0)  # same flow-matching noise and time every step
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < 0.7 * losses[0], losses


def test_save_pretrained_round_trip(tiny_qwen_vl_dir, tmp_path):
    policy = tiny_policy(tiny_qwen_vl_dir, route="initial")
    randomize_routing(policy)
    policy.save_pretrained(tmp_path)
    loaded = StarVLALayerRoutePolicy.from_pretrained(tmp_path)
    assert loaded.loading_report["new"] == []
    noise = torch.randn(2, CHUNK, ACTION_DIM)
    torch.testing.assert_close(
        policy.predict_action_chunk(make_batch(), noise=noise),
        loaded.predict_action_chunk(make_batch(), noise=noise),
    )


def test_static_checkpoint_loads_as_base_with_new_routing(tiny_qwen_vl_dir, tmp_path):
    static = tiny_policy(tiny_qwen_vl_dir, vlm_layers=[1, 3, 5], router=False, reread=False)
    static.save_pretrained(tmp_path)
    config = tiny_config(tiny_qwen_vl_dir)
    routed = StarVLALayerRoutePolicy.from_pretrained(tmp_path, config=config)
    routing_keys = sorted(k for k in routed.state_dict() if k.startswith("model.layerroute."))
    assert sorted(routed.loading_report["new"]) == routing_keys and routing_keys
    for k, v in static.state_dict().items():
        torch.testing.assert_close(routed.state_dict()[k], v, rtol=0, atol=0)


@pytest.mark.parametrize("route", ROUTE_RULES)
def test_inference_cache_gives_the_direct_computation(tiny_qwen_vl_dir, route):
    """Route plans (folded keys, or fixed alpha and mixture) = routing from scratch every step."""
    policy = tiny_policy(tiny_qwen_vl_dir, route=route)
    randomize_routing(policy)
    noise = torch.randn(2, CHUNK, ACTION_DIM)
    policy.config.inference_cache = False
    with policy.record_routing() as direct_rec:
        direct = policy.predict_action_chunk(make_batch(), noise=noise)
    policy.config.inference_cache = True
    with policy.record_routing() as cached_rec:
        cached = policy.predict_action_chunk(make_batch(), noise=noise)
    torch.testing.assert_close(cached, direct, rtol=1e-5, atol=1e-5)
    assert_same_routing(cached_rec.passes, direct_rec.passes, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_compiled_denoise_step_gives_the_eager_actions(tiny_qwen_vl_dir):
    from lerobot_layerroute.policies import common

    policy = tiny_policy(tiny_qwen_vl_dir)
    randomize_routing(policy)
    noise = torch.randn(2, CHUNK, ACTION_DIM)
    with policy.record_routing() as eager_rec:
        eager = policy.predict_action_chunk(make_batch(), noise=noise)
    policy.config.compile_denoise_step = True
    with policy.record_routing() as compiled_rec:  # recording works inside the compiled step
        compiled = policy.predict_action_chunk(make_batch(), noise=noise)
    assert (type(policy.model), "velocity", policy.config.compile_mode) in common._COMPILED
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-4)
    assert len(eager_rec.passes) == policy.config.num_inference_steps
    assert_same_routing(compiled_rec.passes, eager_rec.passes, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_compiled_sampling_gives_the_eager_actions(tiny_qwen_vl_dir):
    """compile_sampling (issue 23): the VLM pass and the whole Euler loop compiled, same actions."""
    from lerobot_layerroute.policies import common

    policy = tiny_policy(tiny_qwen_vl_dir)
    randomize_routing(policy)
    noise = torch.randn(2, CHUNK, ACTION_DIM)
    eager = policy.predict_action_chunk(make_batch(), noise=noise)
    policy.config.compile_sampling = True
    compiled = policy.predict_action_chunk(make_batch(), noise=noise)
    assert (type(policy.model), "integrate", policy.config.compile_mode) in common._COMPILED
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-4)


def test_eval_and_train_reach_every_module_after_a_submodule_changed_mode(tiny_qwen_vl_dir):
    """``train``/``eval`` skip their walk only where every module already is in that mode."""
    policy = tiny_policy(tiny_qwen_vl_dir)
    assert policy.eval() is policy and not any(m.training for m in policy.modules())
    policy.model.head.blocks[1].train()  # one submodule back in training mode
    policy.eval()
    assert not any(m.training for m in policy.modules())
    policy.model.layerroute.eval()
    policy.train()
    assert all(m.training for m in policy.modules())
