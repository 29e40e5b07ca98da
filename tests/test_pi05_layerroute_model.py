"""pi05_layerroute against LeRobot's pi05, across its two execution paths, and its memory."""

from __future__ import annotations

import pytest
import torch
from pi05_utils import (
    lerobot_reference,
    make_batch,
    model_inputs,
    randomize_routing,
    tiny_config,
    tiny_policy,
)
from routing_utils import assert_same_routing

from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import PI05LayerRouteConfig
from lerobot_layerroute.policies.pi05_layerroute.layerroute_pi05 import PI05LayerRoute
from lerobot_layerroute.policies.pi05_layerroute.presets import PI05_PRESETS
from lerobot_layerroute.routing import ROUTE_RULES, RoutingConfig

NATIVE = {"router": False, "reread": False}


def _noise_and_time(batch_size: int, config: PI05LayerRouteConfig, seed: int = 5):
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(batch_size, config.chunk_size, config.max_action_dim, generator=g)
    time = torch.rand(batch_size, generator=g) * 0.9 + 0.05
    return noise, time


def test_native_interface_equals_lerobot_pi05_training_loss():
    policy = tiny_policy(**NATIVE)
    reference = lerobot_reference(policy)
    batch = make_batch()
    inputs = model_inputs(policy, batch)
    actions = policy.prepare_action(batch)
    noise, time = _noise_and_time(2, policy.config)
    ours = policy.model.forward(*inputs, actions, noise, time)
    theirs = reference.model.forward(*inputs, actions, noise, time)
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-6)


def test_native_interface_equals_lerobot_pi05_inference():
    policy = tiny_policy(**NATIVE)
    reference = lerobot_reference(policy)
    batch = make_batch()
    inputs = model_inputs(policy, batch)
    noise, _ = _noise_and_time(2, policy.config)
    ours = policy.model.sample_actions(*inputs, noise=noise.clone())
    theirs = reference.model.sample_actions(*inputs, noise=noise.clone())
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)


def test_routing_changes_the_function():
    """Guard for the equivalence tests above: a routed policy is not the native one."""
    policy = tiny_policy()
    randomize_routing(policy)
    reference = lerobot_reference(policy)
    inputs = model_inputs(policy, make_batch())
    noise, _ = _noise_and_time(2, policy.config)
    ours = policy.model.sample_actions(*inputs, noise=noise.clone())
    theirs = reference.model.sample_actions(*inputs, noise=noise.clone())
    assert (ours - theirs).abs().max() > 1e-3


@pytest.mark.parametrize("route", ROUTE_RULES)
@pytest.mark.parametrize("reread", [True, False])
def test_training_and_inference_paths_route_identically(route, reread):
    policy = tiny_policy(route=route, reread=reread)
    randomize_routing(policy)
    inputs = model_inputs(policy, make_batch(pad_tokens=4))
    g = torch.Generator().manual_seed(11)
    x_t = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim, generator=g)
    t = torch.tensor([0.3, 0.8])
    model = policy.model
    with torch.no_grad(), policy.record_routing() as rec:
        joint = model.predict_velocity_joint(*inputs, x_t, t)
        context = model.encode_context(*inputs)
        step = model.denoise_step_routed(context, x_t, t)
    torch.testing.assert_close(joint, step, rtol=1e-4, atol=1e-5)
    train_pass, infer_pass = rec.passes
    assert len(train_pass.alpha) == 6
    assert_same_routing([infer_pass], [train_pass], rtol=1e-4, atol=1e-6)


# Hand-written from App. "Online memory in pi0.5": stored after [2,5,8,11,14,17]; before layer l
# the bank holds the outputs after stored b < l and the layer-l input unless that input is the
# output of the preceding stored layer. Entries name states: "out b" or "in l".
PAPER_BANK = {
    0: ["in 0"], 1: ["in 1"], 2: ["in 2"], 3: ["out 2"],
    4: ["out 2", "in 4"], 5: ["out 2", "in 5"], 6: ["out 2", "out 5"],
    7: ["out 2", "out 5", "in 7"], 8: ["out 2", "out 5", "in 8"], 9: ["out 2", "out 5", "out 8"],
    10: ["out 2", "out 5", "out 8", "in 10"], 11: ["out 2", "out 5", "out 8", "in 11"],
    12: ["out 2", "out 5", "out 8", "out 11"],
    13: ["out 2", "out 5", "out 8", "out 11", "in 13"], 14: ["out 2", "out 5", "out 8", "out 11", "in 14"],
    15: ["out 2", "out 5", "out 8", "out 11", "out 14"],
    16: ["out 2", "out 5", "out 8", "out 11", "out 14", "in 16"],
    17: ["out 2", "out 5", "out 8", "out 11", "out 14", "in 17"],
}  # fmt: skip


def _as_boundary(name: str) -> int:
    kind, layer = name.split()
    return int(layer) + 1 if kind == "out" else int(layer)


def test_online_memory_bank_matches_the_appendix_table_layer_by_layer():
    spec = PI05_PRESETS["full"]
    routing = RoutingConfig(vlm_layers=[2, 5, 8, 11, 14, 17], action_memory_layers=[2, 5, 8, 11, 14, 17])
    with torch.device("meta"):
        route = PI05LayerRoute(routing, spec)
    assert len(route.sites) == 18
    for layer, site in enumerate(route.sites):
        assert site.boundaries == [_as_boundary(n) for n in PAPER_BANK[layer]], f"layer {layer}"
        assert site.router.num_candidates == len(PAPER_BANK[layer]) <= 6
        assert site.memory_layers == [r for r in (2, 5, 8, 11, 14, 17) if r < layer]
    assert sum(len(s.boundaries) for s in route.sites) == 58
    assert 18 not in route.needed_boundaries  # the layer-17 output is stored but never read


def test_bank_holds_the_vlm_states_the_rule_names():
    """At run time the tensors routed at each site are the VLM's own hidden states."""
    policy = tiny_policy(vlm_layers=[1, 3, 4])
    model = policy.model
    inputs = model_inputs(policy, make_batch())
    context = model.encode_context(*inputs)
    seen: dict[int, list[torch.Tensor]] = {}

    def spy(site):
        def hook(module, args, kwargs):
            seen[site] = list(args[1])

        return hook

    for site in model.layerroute.sites:
        site.router.register_forward_pre_hook(spy(site.layer), with_kwargs=True)
    x_t = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim)
    with torch.no_grad():
        model.predict_velocity_joint(*inputs, x_t, torch.tensor([0.5, 0.5]))
    vlm_hidden = _vlm_hidden_states(model, inputs)
    valid = context.pad_masks  # padding rows are masked everywhere they are read
    for site in model.layerroute.sites:
        assert site.boundaries == _expected_boundaries(site.layer, [1, 3, 4])
        for h, tensor in zip(site.boundaries, seen[site.layer], strict=True):
            torch.testing.assert_close(tensor[valid], vlm_hidden[h][valid], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(
                context.routing.bank[h][valid], vlm_hidden[h][valid], rtol=1e-5, atol=1e-5
            )


def _expected_boundaries(layer: int, stored: list[int]) -> list[int]:
    return sorted({b + 1 for b in stored if b < layer} | {layer})


def _vlm_hidden_states(model, inputs):
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

    embs, pad, att = model.embed_prefix(*inputs)
    out = model._language_model.forward(
        inputs_embeds=embs,
        attention_mask=prepare_attention_masks_4d(make_att_2d_masks(pad, att)),
        position_ids=torch.cumsum(pad, dim=1) - 1,
        use_cache=False,
        output_hidden_states=True,
    )
    return out.hidden_states


def test_padding_tokens_change_nothing():
    policy = tiny_policy()
    randomize_routing(policy)
    batch = make_batch(pad_tokens=4)
    other = dict(batch)
    tokens = batch["observation.language.tokens"].clone()
    tokens[:, -4:] = 7  # different ids at masked positions
    other["observation.language.tokens"] = tokens
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim)
    with torch.no_grad():
        a = policy.model.sample_actions(*model_inputs(policy, batch), noise=noise.clone())
        b = policy.model.sample_actions(*model_inputs(policy, other), noise=noise.clone())
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_router_starts_uniform_on_every_site():
    policy = tiny_policy()
    with torch.no_grad(), policy.record_routing() as rec:
        policy.predict_action_chunk(make_batch())
    assert len(rec.passes) == policy.config.num_inference_steps
    for routing_pass in rec.passes:
        for alpha in routing_pass.alpha.values():
            torch.testing.assert_close(alpha, torch.full_like(alpha, 1.0 / alpha.shape[-1]))


def test_gradients_reach_every_new_parameter():
    policy = tiny_policy()
    randomize_routing(policy)  # at init W_q = 0 blocks the gradient to LN_a, LN_V and W_k
    policy.train()
    loss, _ = policy.forward(make_batch())
    loss.backward()
    for site in policy.model.layerroute.sites:
        # A site with a single causal candidate has alpha = 1 whatever its router says, so
        # its router is inert by construction (pi0.5 layers 0-3 at full size).
        inert = site.router.num_candidates == 1
        for name, p in site.named_parameters():
            reached = p.grad is not None and p.grad.abs().sum() > 0
            assert reached != (inert and name.startswith("router.")), f"layer {site.layer}: {name}"


def test_gradient_at_initialisation_reaches_the_query_projection():
    policy = tiny_policy()
    policy.train()
    loss, _ = policy.forward(make_batch())
    loss.backward()
    for site in policy.model.layerroute.sites:
        if site.router.num_candidates > 1:
            assert site.router.q_proj.weight.grad.abs().sum() > 0
        assert site.adapter.k_proj.weight.grad.abs().sum() > 0
        assert site.reread.query.grad.abs().sum() > 0


def test_gradient_checkpointing_covers_routed_layers(monkeypatch):
    from lerobot_layerroute.policies.pi05_layerroute import layerroute_pi05

    batch = make_batch()
    grads = []
    calls = []
    real_checkpoint = torch.utils.checkpoint.checkpoint

    def counting_checkpoint(fn, *args, **kwargs):
        calls.append(fn)
        return real_checkpoint(fn, *args, **kwargs)

    monkeypatch.setattr(torch.utils.checkpoint, "checkpoint", counting_checkpoint)
    for checkpointing in (False, True):
        policy = tiny_policy()
        randomize_routing(policy)
        if checkpointing:
            policy.model.gradient_checkpointing_enable()
        policy.train()
        inputs = model_inputs(policy, batch)
        noise, time = _noise_and_time(2, policy.config)
        loss = policy.model.forward(*inputs, policy.prepare_action(batch), noise, time).mean()
        loss.backward()
        # (single-candidate routers are inert: no gradient at all)
        grads.append(
            {
                n: torch.zeros_like(p) if p.grad is None else p.grad.clone()
                for n, p in policy.model.layerroute.named_parameters()
            }
        )
    assert calls.count(layerroute_pi05.joint_routed_layer) == 6
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=1e-4, atol=1e-6)


def test_bfloat16_keeps_routing_statistics_in_float32():
    torch.manual_seed(0)
    config = tiny_config()
    config.dtype = "bfloat16"
    from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy

    policy = PI05LayerRoutePolicy(config)
    randomize_routing(policy)
    site = policy.model.layerroute.sites[3]
    assert site.adapter.q_proj.weight.dtype == torch.bfloat16
    assert site.router.q_proj.weight.dtype == torch.float32
    with policy.record_routing() as rec:
        loss, _ = policy.forward(make_batch())
        actions = policy.predict_action_chunk(make_batch())
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(actions).all()
    alphas = [a for p in rec.passes for a in p.alpha.values()]
    assert alphas and all(a.dtype == torch.float32 for a in alphas)
    assert site.router.q_proj.weight.grad is not None


@pytest.mark.slow
def test_repeated_batch_loss_falls():
    """Same batch, same flow-matching noise and time: the loss must go down."""
    policy = tiny_policy()
    policy.train()
    batch = make_batch(batch_size=4)
    inputs = model_inputs(policy, batch)
    actions = policy.prepare_action(batch)
    noise, time = _noise_and_time(4, policy.config)
    optimizer = torch.optim.AdamW([{"params": g["params"], "lr": 1e-3} for g in policy.get_optim_params()])
    losses = []
    for _ in range(20):
        loss = policy.model.forward(*inputs, actions, noise, time).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert all(torch.isfinite(torch.tensor(losses)))
    assert losses[-1] < 0.7 * losses[0], losses


@pytest.mark.parametrize(
    ("route", "pad_tokens"),
    [*((route, 2) for route in ROUTE_RULES), ("current", 0)],  # 0: no padding, no attention mask
)
def test_inference_cache_gives_the_direct_computation(route, pad_tokens):
    """Route plans once per observation and per-candidate adapter K/V mixed per step (exact rewrite)."""
    policy = tiny_policy(route=route)
    randomize_routing(policy)
    inputs = model_inputs(policy, make_batch(pad_tokens=pad_tokens))
    noise, _ = _noise_and_time(2, policy.config)
    policy.config.inference_cache = False
    with policy.record_routing() as direct_rec:
        direct = policy.model.sample_actions(*inputs, noise=noise.clone())
    policy.config.inference_cache = True
    direct_projections = []
    for site in policy.model.layerroute.sites:
        site.adapter.register_forward_hook(lambda *args: direct_projections.append(1))
    with policy.record_routing() as cached_rec:
        cached = policy.model.sample_actions(*inputs, noise=noise.clone())
    assert direct_projections == []  # no per-step projection of a T_v x D_v mixture
    torch.testing.assert_close(cached, direct, rtol=1e-5, atol=1e-5)
    assert_same_routing(cached_rec.passes, direct_rec.passes, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_compiled_denoise_step_gives_the_eager_actions():
    """compile_denoise_step: torch.compile of the Euler step, same actions (float rounding)."""
    from lerobot_layerroute.policies import common

    policy = tiny_policy()
    randomize_routing(policy)
    inputs = model_inputs(policy, make_batch(pad_tokens=2))
    noise, _ = _noise_and_time(2, policy.config)
    eager = policy.model.sample_actions(*inputs, noise=noise.clone())
    policy.config.compile_denoise_step = True
    policy.config.compile_mode = "default"
    compiled = policy.model.sample_actions(*inputs, noise=noise.clone())
    assert (type(policy.model), "denoise_step_routed", "default") in common._COMPILED
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-4)


def test_lerobot_compile_model_flag_is_honoured_at_the_tiny_preset():
    """LeRobot compiles sample_actions and forward when compile_model is set; so do we at tiny size."""
    from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy

    previous = torch.get_float32_matmul_precision()
    try:
        config = tiny_config()
        config.compile_model = True
        model = PI05LayerRoutePolicy(config).model
        for name in ("sample_actions", "forward"):
            assert getattr(getattr(model, name), "_torchdynamo_orig_callable", None) is not None, name
    finally:
        torch.set_float32_matmul_precision(previous)


@pytest.mark.slow
def test_compiled_sampling_gives_the_eager_actions():
    """compile_sampling (issue 23): the prefix pass and the whole Euler loop compiled, same actions."""
    from lerobot_layerroute.policies import common

    policy = tiny_policy()
    randomize_routing(policy)
    inputs = model_inputs(policy, make_batch(pad_tokens=2))
    noise, _ = _noise_and_time(2, policy.config)
    eager = policy.model.sample_actions(*inputs, noise=noise.clone())
    policy.config.compile_sampling = True
    policy.config.compile_mode = "default"
    compiled = policy.model.sample_actions(*inputs, noise=noise.clone())
    assert (type(policy.model), "integrate", "default") in common._COMPILED
    torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-4)
