"""LayerMixtureRouter (§4.1 and App. "Ablation Details") against an independent re-computation."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from lerobot_layerroute.routing import ROUTE_RULES, LayerMixtureRouter, masked_mean

B, T_A, T_V, D_A, D_V, K, D_SEL = 2, 5, 7, 12, 16, 6, 8
ATOL = 1e-5
QUERY_ROUTES = ("current", "initial", "independent")
FORCED = {"shallow": (0, 1), "middle": (2, 3), "deep": (4, 5)}


# ---------------------------------------------------------------- reference


def ref_pool(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Mean over valid tokens, written token by token (no shared code with the module)."""
    x = x.float()
    out = torch.zeros(x.shape[0], x.shape[2])
    for b in range(x.shape[0]):
        rows = [x[b, t] for t in range(x.shape[1]) if mask is None or bool(mask[b, t])]
        out[b] = torch.stack(rows).mean(dim=0)
    return out


def ref_query_alpha(router, pooled_q: torch.Tensor, cands, vlm_mask) -> torch.Tensor:
    """alpha = softmax_n(<W_q LN_a(p), W_k LN_V(p_Vn)> / sqrt(d_sel)) for pooled_q [B, D_a]."""
    ln_a, ln_v = router.norm_a, router.norm_v
    q = F.layer_norm(pooled_q, (D_A,), ln_a.weight, ln_a.bias, ln_a.eps) @ router.q_proj.weight.T
    alpha = torch.empty(pooled_q.shape[0], len(cands))
    for b in range(pooled_q.shape[0]):
        logits = []
        for v in cands:
            p_v = ref_pool(v[b : b + 1], None if vlm_mask is None else vlm_mask[b : b + 1])[0]
            k = router.k_proj.weight @ F.layer_norm(p_v, (D_V,), ln_v.weight, ln_v.bias, ln_v.eps)
            logits.append(torch.dot(q[b], k) / math.sqrt(router.d_sel))
        alpha[b] = torch.softmax(torch.stack(logits), dim=0)
    return alpha


def ref_mix(alpha: torch.Tensor, cands) -> torch.Tensor:
    return sum(alpha[:, n, None, None] * cands[n].float() for n in range(len(cands)))


def ref_forced(slots, group) -> torch.Tensor:
    """Uniform over candidates in ``group``; otherwise uniform over the nearest-slot ones."""
    inside = [s in group for s in slots]
    if any(inside):
        w = torch.tensor(inside, dtype=torch.float32)
    else:
        dist = [min(abs(s - g) for g in group) for s in slots]
        w = torch.tensor([d == min(dist) for d in dist], dtype=torch.float32)
    return w / w.sum()


# ---------------------------------------------------------------- helpers


def make_inputs(seed: int = 0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    action = torch.randn(B, T_A, D_A, generator=g).to(dtype)
    a_init = torch.randn(B, T_A, D_A, generator=g).to(dtype)
    # candidates with different means so that keys differ clearly
    cands = [(torch.randn(B, T_V, D_V, generator=g) + n).to(dtype) for n in range(K)]
    return action, a_init, cands


def randomise(router: LayerMixtureRouter, seed: int = 1) -> LayerMixtureRouter:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in router.named_parameters():
            if name.endswith("norm_a.weight") or name.endswith("norm_v.weight"):
                p.copy_(1.0 + 0.5 * torch.randn(p.shape, generator=g))
            elif name.endswith("_proj.weight"):  # logits of order one: softmax not saturated
                p.copy_(0.3 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(torch.randn(p.shape, generator=g))
    return router


def build(route: str, randomised: bool = True, **kw) -> LayerMixtureRouter:
    torch.manual_seed(0)
    r = LayerMixtureRouter(D_A, D_V, kw.pop("num_candidates", K), route=route, d_sel=D_SEL, **kw)
    return randomise(r) if randomised else r


def run(router, action, a_init, cands, **kw):
    return router(action, cands, action_init=a_init if router.route == "initial" else None, **kw)


def expected_alpha(router, action, a_init, cands, action_mask=None, vlm_mask=None):
    route = router.route
    if route == "current":
        return ref_query_alpha(router, ref_pool(action, action_mask), cands, vlm_mask)
    if route == "initial":
        return ref_query_alpha(router, ref_pool(a_init, action_mask), cands, vlm_mask)
    if route == "independent":
        c0 = router.c0.float().unsqueeze(0).expand(action.shape[0], -1)
        return ref_query_alpha(router, c0, cands, vlm_mask)
    if route == "uniform":
        return torch.full((action.shape[0], len(cands)), 1.0 / len(cands))
    if route == "static_mixture":
        return torch.softmax(router.beta.detach(), dim=0).expand(action.shape[0], -1)
    return ref_forced(router.slots, FORCED[route]).expand(action.shape[0], -1)


# ---------------------------------------------------------------- equations, every rule


def test_route_rules_are_the_paper_set():
    assert set(ROUTE_RULES) == {*QUERY_ROUTES, "uniform", "shallow", "middle", "deep", "static_mixture"}


@pytest.mark.parametrize("route", ROUTE_RULES)
def test_matches_reference_equations(route):
    router = build(route)
    action, a_init, cands = make_inputs()
    with torch.no_grad():
        mixed, alpha = run(router, action, a_init, cands)
        ref_alpha = expected_alpha(router, action, a_init, cands)
    assert alpha.shape == (B, K)
    assert alpha.dtype == torch.float32
    torch.testing.assert_close(alpha, ref_alpha, atol=ATOL, rtol=0)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(B), atol=ATOL, rtol=0)
    assert mixed.shape == (B, T_V, D_V)
    torch.testing.assert_close(mixed, ref_mix(ref_alpha, cands), atol=ATOL, rtol=ATOL)


@pytest.mark.parametrize("route", QUERY_ROUTES)
def test_randomised_query_routes_are_not_uniform(route):
    """Guards the non-triviality of the comparison above."""
    router = build(route)
    action, a_init, cands = make_inputs()
    with torch.no_grad():
        _, alpha = run(router, action, a_init, cands)
    assert (alpha - 1.0 / K).abs().max() > 1e-2


def test_static_mixture_with_random_beta_is_not_uniform():
    router = build("static_mixture")
    action, a_init, cands = make_inputs()
    with torch.no_grad():
        _, alpha = run(router, action, a_init, cands)
    assert (alpha - 1.0 / K).abs().max() > 1e-2
    torch.testing.assert_close(alpha[0], alpha[1], atol=0, rtol=0)  # action-independent


@pytest.mark.parametrize("route", QUERY_ROUTES)
def test_fresh_router_is_exactly_uniform(route):
    router = build(route, randomised=False)
    assert torch.count_nonzero(router.q_proj.weight) == 0
    action, a_init, cands = make_inputs()
    with torch.no_grad():
        mixed, alpha = run(router, action, a_init, cands)
    torch.testing.assert_close(alpha, torch.full((B, K), 1.0 / K), atol=0, rtol=0)
    torch.testing.assert_close(mixed, sum(cands) / K, atol=ATOL, rtol=ATOL)


def test_fresh_static_mixture_is_uniform():
    router = build("static_mixture", randomised=False)
    action, a_init, cands = make_inputs()
    with torch.no_grad():
        _, alpha = run(router, action, a_init, cands)
    torch.testing.assert_close(alpha, torch.full((B, K), 1.0 / K), atol=0, rtol=0)


# ---------------------------------------------------------------- which state drives the query


def test_current_depends_on_action():
    router = build("current")
    action, _, cands = make_inputs()
    with torch.no_grad():
        _, a1 = router(action, cands)
        _, a2 = router(action + torch.randn_like(action) * 3.0, cands)
    assert (a1 - a2).abs().max() > 1e-3


def test_initial_uses_a_init_not_current_action():
    router = build("initial")
    action, a_init, cands = make_inputs()
    with torch.no_grad():
        _, a1 = router(action, cands, action_init=a_init)
        _, a2 = router(torch.randn_like(action) * 3.0, cands, action_init=a_init)
        _, a3 = router(action, cands, action_init=torch.randn_like(a_init) * 3.0)
    torch.testing.assert_close(a1, a2, atol=0, rtol=0)
    assert (a1 - a3).abs().max() > 1e-3


def test_initial_without_a_init_raises():
    router = build("initial")
    action, _, cands = make_inputs()
    with pytest.raises(ValueError, match="action_init"):
        router(action, cands)


def test_independent_ignores_action_but_depends_on_vlm_content():
    router = build("independent")
    assert torch.count_nonzero(router.c0) > 0
    action, _, cands = make_inputs()
    with torch.no_grad():
        _, a1 = router(action, cands)
        _, a2 = router(torch.randn_like(action) * 5.0 + 2.0, cands)
        _, a3 = router(action, make_inputs(seed=5)[2])  # other VLM content
    torch.testing.assert_close(a1, a2, atol=0, rtol=0)
    assert (a1 - a3).abs().max() > 1e-3  # keys remain content-dependent


def test_independent_c0_is_seeded():
    torch.manual_seed(123)
    r1 = LayerMixtureRouter(D_A, D_V, K, route="independent", d_sel=D_SEL, c0_seed=3)
    torch.manual_seed(456)
    r2 = LayerMixtureRouter(D_A, D_V, K, route="independent", d_sel=D_SEL, c0_seed=3)
    r3 = LayerMixtureRouter(D_A, D_V, K, route="independent", d_sel=D_SEL, c0_seed=4)
    torch.testing.assert_close(r1.c0, r2.c0, atol=0, rtol=0)
    assert not torch.equal(r1.c0, r3.c0)


# ---------------------------------------------------------------- forced depth routes


@pytest.mark.parametrize(
    ("route", "expected"),
    [
        ("shallow", [0.5, 0.5, 0, 0, 0, 0]),
        ("middle", [0, 0, 0.5, 0.5, 0, 0]),
        ("deep", [0, 0, 0, 0, 0.5, 0.5]),
        ("uniform", [1 / 6] * 6),
    ],
)
def test_fixed_routes_on_six_slots(route, expected):
    router = build(route)
    action, a_init, cands = make_inputs()
    mixed, alpha = run(router, action, a_init, cands)
    exp = torch.tensor(expected).expand(B, -1)
    torch.testing.assert_close(alpha, exp, atol=ATOL, rtol=0)
    torch.testing.assert_close(mixed, ref_mix(exp, cands), atol=ATOL, rtol=ATOL)


@pytest.mark.parametrize(
    ("route", "slots", "expected"),
    [
        ("deep", [0], [1.0]),
        ("deep", [0, 1, 2], [0.0, 0.0, 1.0]),
        ("deep", [0, 1, 2, 3, 4], [0, 0, 0, 0, 1.0]),
        ("middle", [0, 1], [0.0, 1.0]),
        ("middle", [0, 1, 2], [0.0, 0.0, 1.0]),
        ("shallow", [0, 1, 2], [0.5, 0.5, 0.0]),
        ("middle", [0, 5], [0.5, 0.5]),  # tie in distance
        ("shallow", [2, 3, 4], [1.0, 0.0, 0.0]),
    ],
)
def test_forced_route_fallback_to_nearest_slots(route, slots, expected):
    router = LayerMixtureRouter(D_A, D_V, len(slots), route=route, d_sel=D_SEL, slots=slots)
    action, _, _ = make_inputs()
    g = torch.Generator().manual_seed(2)
    cands = [torch.randn(B, T_V, D_V, generator=g) for _ in slots]
    mixed, alpha = router(action, cands)
    exp = torch.tensor(expected).expand(B, -1)
    torch.testing.assert_close(alpha, exp, atol=ATOL, rtol=0)
    torch.testing.assert_close(alpha, ref_forced(slots, FORCED[route]).expand(B, -1), atol=ATOL, rtol=0)
    torch.testing.assert_close(mixed, ref_mix(exp, cands), atol=ATOL, rtol=ATOL)


def test_forced_route_has_no_parameters():
    for route in ("uniform", "shallow", "middle", "deep"):
        assert list(LayerMixtureRouter(D_A, D_V, K, route=route).parameters()) == []


# ---------------------------------------------------------------- masks


def padded_inputs():
    action, a_init, cands = make_inputs(seed=3)
    action_mask = torch.ones(B, T_A, dtype=torch.bool)
    action_mask[0, 3:] = False
    action_mask[1, 4:] = False
    vlm_mask = torch.ones(B, T_V, dtype=torch.bool)
    vlm_mask[0, 5:] = False
    vlm_mask[1, 2:] = False
    return action, a_init, cands, action_mask, vlm_mask


def fill_garbage(x: torch.Tensor, mask: torch.Tensor, scale: float = 1e3) -> torch.Tensor:
    """Large non-constant values at padding (a constant shift would be cancelled by LayerNorm)."""
    x = x.clone()
    g = torch.Generator().manual_seed(int(abs(scale)) % 1000)
    x[~mask] = scale * torch.randn(x[~mask].shape, generator=g).to(x.dtype)
    return x


@pytest.mark.parametrize("route", ("current", "initial"))
def test_masked_padding_is_ignored(route):
    router = build(route)
    action, a_init, cands, am, vm = padded_inputs()
    with torch.no_grad():
        _, alpha = run(router, action, a_init, cands, action_mask=am, vlm_mask=vm)
        ref = expected_alpha(router, action, a_init, cands, am, vm)
        g_action, g_init = fill_garbage(action, am), fill_garbage(a_init, am)
        g_cands = [fill_garbage(c, vm, 1e3 * (n + 1)) for n, c in enumerate(cands)]
        _, alpha_g = run(router, g_action, g_init, g_cands, action_mask=am, vlm_mask=vm)
        _, alpha_nomask = run(router, g_action, g_init, g_cands)
    torch.testing.assert_close(alpha, ref, atol=ATOL, rtol=0)
    torch.testing.assert_close(alpha_g, alpha, atol=ATOL, rtol=0)
    assert (alpha_nomask - alpha).abs().max() > 1e-3  # the check above can fail


@pytest.mark.parametrize("route", ("current", "initial"))
def test_action_padding_alone_is_ignored(route):
    router = build(route)
    action, a_init, cands, am, _ = padded_inputs()
    with torch.no_grad():
        _, alpha = run(router, action, a_init, cands, action_mask=am)
        _, alpha_g = run(router, fill_garbage(action, am), fill_garbage(a_init, am), cands, action_mask=am)
        _, alpha_nomask = run(router, fill_garbage(action, am), fill_garbage(a_init, am), cands)
    torch.testing.assert_close(alpha_g, alpha, atol=ATOL, rtol=0)
    assert (alpha_nomask - alpha).abs().max() > 1e-3


@pytest.mark.parametrize("route", QUERY_ROUTES)
def test_vlm_padding_alone_is_ignored(route):
    router = build(route)
    action, a_init, cands, _, vm = padded_inputs()
    g_cands = [fill_garbage(c, vm, -1e3 * (n + 1)) for n, c in enumerate(cands)]
    with torch.no_grad():
        _, alpha = run(router, action, a_init, cands, vlm_mask=vm)
        _, alpha_g = run(router, action, a_init, g_cands, vlm_mask=vm)
        _, alpha_nomask = run(router, action, a_init, g_cands)
    torch.testing.assert_close(
        alpha, expected_alpha(router, action, a_init, cands, None, vm), atol=ATOL, rtol=0
    )
    torch.testing.assert_close(alpha_g, alpha, atol=ATOL, rtol=0)
    assert (alpha_nomask - alpha).abs().max() > 1e-3


def test_masked_mean_matches_reference():
    _, _, cands, _, vm = padded_inputs()
    x = cands[0].to(torch.bfloat16)
    pooled = masked_mean(x, vm)
    assert pooled.dtype == torch.float32
    torch.testing.assert_close(pooled, ref_pool(x, vm), atol=ATOL, rtol=ATOL)
    torch.testing.assert_close(masked_mean(x, None), ref_pool(x, None), atol=ATOL, rtol=ATOL)
    empty = torch.zeros_like(vm)
    empty[1] = vm[1]
    pooled = masked_mean(x, empty)  # a sample without valid tokens pools to zero
    torch.testing.assert_close(pooled[0], torch.zeros(D_V), atol=0, rtol=0)
    torch.testing.assert_close(pooled[1], ref_pool(x[1:], vm[1:])[0], atol=ATOL, rtol=ATOL)
    with pytest.raises(ValueError):
        masked_mean(x, vm[:, :-1])


def test_precomputed_pooled_v_matches():
    router = build("current")
    action, _, cands, am, vm = padded_inputs()
    pooled_v = torch.stack([ref_pool(c, vm) for c in cands], dim=1)
    with torch.no_grad():
        m1, a1 = router(action, cands, action_mask=am, vlm_mask=vm)
        m2, a2 = router(action, cands, action_mask=am, vlm_mask=vm, pooled_v=pooled_v)
    torch.testing.assert_close(a1, a2, atol=ATOL, rtol=0)
    torch.testing.assert_close(m1, m2, atol=ATOL, rtol=ATOL)


# ---------------------------------------------------------------- gradients


@pytest.mark.parametrize("route", (*QUERY_ROUTES, "static_mixture"))
def test_gradients_reach_every_parameter(route):
    router = build(route)
    action, a_init, cands = make_inputs()
    cands = [c.requires_grad_() for c in cands]
    mixed, _ = run(router, action, a_init, cands)
    weight = torch.randn(mixed.shape, generator=torch.Generator().manual_seed(9))
    (mixed * weight).sum().backward()
    names = {n for n, _ in router.named_parameters()}
    if route == "static_mixture":
        assert names == {"beta"}
    else:
        assert names == {
            "norm_a.weight",
            "norm_a.bias",
            "norm_v.weight",
            "norm_v.bias",
            "q_proj.weight",
            "k_proj.weight",
        }
    for name, p in router.named_parameters():
        assert p.grad is not None, name
        if name == "norm_v.bias":
            # LN_V's bias adds W_k b to every key, i.e. the same <q, W_k b> to every logit,
            # which the softmax cancels: its gradient is zero by construction.
            assert p.grad.abs().max() < 1e-4 * router.norm_v.weight.grad.abs().max()
            continue
        assert p.grad.abs().max() > 1e-6, name
    for c in cands:
        assert c.grad is not None and c.grad.abs().max() > 0


# ---------------------------------------------------------------- dtype rule


@pytest.mark.parametrize("route", ROUTE_RULES)
def test_bfloat16_inputs_give_float32_alpha_and_bfloat16_mixture(route):
    router = build(route)
    action, a_init, cands = make_inputs(dtype=torch.bfloat16)
    with torch.no_grad():
        mixed, alpha = run(router, action, a_init, cands)
        ref = expected_alpha(router, action, a_init, cands)
    assert alpha.dtype == torch.float32
    assert mixed.dtype == torch.bfloat16
    torch.testing.assert_close(alpha, ref, atol=ATOL, rtol=0)  # pooled stats/logits in float32
    torch.testing.assert_close(mixed.float(), ref_mix(ref, cands), atol=0.1, rtol=0.02)


# ---------------------------------------------------------------- bad input


def test_unknown_route_raises():
    with pytest.raises(ValueError, match="nope"):
        LayerMixtureRouter(D_A, D_V, K, route="nope")


def test_zero_candidates_raises():
    with pytest.raises(ValueError, match="empty"):
        LayerMixtureRouter(D_A, D_V, 0)


def test_slot_count_mismatch_raises():
    with pytest.raises(ValueError):
        LayerMixtureRouter(D_A, D_V, 3, route="deep", slots=[0, 1])


@pytest.mark.parametrize("route", ROUTE_RULES)
@pytest.mark.parametrize("n", (K - 1, K + 1))
def test_wrong_number_of_candidates_raises(route, n):
    router = build(route)
    action, a_init, _ = make_inputs()
    cands = [torch.randn(B, T_V, D_V) for _ in range(n)]
    with pytest.raises(ValueError, match=str(n)):
        run(router, action, a_init, cands)


# ---------------------------------------------------------------- router parameters in bfloat16
# Even with its parameters cast to bfloat16, the router computes LayerNorms, logits and alpha
# in float32 and mixes in the candidates' dtype.


@pytest.mark.parametrize("route", ROUTE_RULES)
def test_bfloat16_router_keeps_float32_alpha(route):
    router = build(route).to(torch.bfloat16)
    action, a_init, cands = make_inputs(dtype=torch.bfloat16)
    with torch.no_grad():
        mixed, alpha = run(router, action, a_init, cands)
    assert alpha.dtype == torch.float32
    assert mixed.dtype == torch.bfloat16
    if route in ("uniform", "shallow", "middle", "deep"):
        torch.testing.assert_close(alpha, expected_alpha(router, action, a_init, cands), atol=ATOL, rtol=0)


# ---------------------------------------------------------------- inference plans (exact rewrites)


@pytest.mark.parametrize("route", ROUTE_RULES)
def test_route_plan_gives_the_reference_alpha(route):
    """Keys folded into W_q and the LayerNorm affine: the same alpha as the equations."""
    router = build(route)
    if router.uses_query:
        with torch.no_grad():
            router.norm_a.bias.normal_()  # the folded offset must carry the LayerNorm bias
    action, a_init, cands = make_inputs()
    with torch.no_grad():
        pooled = torch.stack([ref_pool(v, None) for v in cands], dim=1)
        keys = router.candidate_keys(pooled) if router.uses_query else None
        plan = router.plan(B, action.device, keys)
        alpha = plan.weights(action, a_init)
        ref_alpha = expected_alpha(router, action, a_init, cands)
    assert alpha.shape == (B, K) and alpha.dtype == torch.float32
    torch.testing.assert_close(alpha, ref_alpha, atol=ATOL, rtol=0)
    # alpha is stored only where it cannot depend on the action state
    assert (plan.alpha is None) == (route in ("current", "initial"))


@pytest.mark.parametrize("route", ROUTE_RULES)
def test_plans_of_several_sites_at_once_give_each_sites_reference_alpha(route):
    """Issue 23: plan_routes folds every site's keys in batched products (query rules) or falls
    back to each site's own plan; either way each site gets the alpha of its own equations."""
    from lerobot_layerroute.routing import plan_routes

    routers = [randomise(build(route, randomised=False), seed=1 + s) for s in range(3)]
    if routers[0].uses_query:
        with torch.no_grad():
            for r in routers:
                r.norm_a.bias.normal_()
                r.norm_v.bias.normal_()
    action, a_init, cands = make_inputs()
    with torch.no_grad():
        pooled = torch.stack([ref_pool(v, None) for v in cands], dim=1)
        plans = plan_routes(routers, B, action.device, pooled)
        alphas = [plan.weights(action, a_init) for plan in plans]
        references = [expected_alpha(r, action, a_init, cands) for r in routers]
    assert len(plans) == len(routers)
    for alpha, reference in zip(alphas, references, strict=True):
        torch.testing.assert_close(alpha, reference, atol=ATOL, rtol=0)
    if route in ("current", "initial"):  # the sites really route differently
        assert (alphas[0] - alphas[1]).abs().max() > 1e-3


def test_route_plan_follows_the_action_state():
    router = build("current")
    action, a_init, cands = make_inputs()
    with torch.no_grad():
        keys = router.candidate_keys(torch.stack([ref_pool(v, None) for v in cands], dim=1))
        plan = router.plan(B, action.device, keys)
        assert (plan.weights(action) - plan.weights(a_init)).abs().max() > 1e-3
        torch.testing.assert_close(
            plan.weights(a_init), expected_alpha(router, a_init, a_init, cands), atol=ATOL, rtol=0
        )


def test_route_plan_of_one_candidate_is_one():
    router = build("current", num_candidates=1)
    plan = router.plan(B, torch.device("cpu"))
    torch.testing.assert_close(plan.weights(torch.randn(B, T_A, D_A)), torch.ones(B, 1))


def test_initial_plan_without_a_init_raises():
    router = build("initial")
    keys = torch.randn(B, K, D_SEL)
    with pytest.raises(ValueError, match="action_init"):
        router.plan(B, torch.device("cpu"), keys).weights(torch.randn(B, T_A, D_A))


def test_query_plan_without_keys_raises():
    with pytest.raises(ValueError, match="keys"):
        build("current").plan(B, torch.device("cpu"))


@pytest.mark.parametrize("trailing", [(T_V, D_V), (2, 3, T_V, 4)])
def test_mix_of_stacked_candidates_equals_the_sum(trailing):
    from lerobot_layerroute.routing import mix_candidates

    g = torch.Generator().manual_seed(3)
    stacked = torch.randn(B, K, *trailing, generator=g)
    alpha = torch.softmax(torch.randn(B, K, generator=g), dim=-1)
    expected = sum(alpha[:, n].view(B, *[1] * len(trailing)) * stacked[:, n] for n in range(K))
    torch.testing.assert_close(mix_candidates(alpha, stacked), expected, atol=ATOL, rtol=ATOL)
    # the list form gives the same mixture
    if len(trailing) == 2:
        listed = mix_candidates(alpha, list(stacked.unbind(1)))
        torch.testing.assert_close(listed, expected, atol=ATOL, rtol=ATOL)
    # one candidate: alpha is 1 and the candidate passes through
    torch.testing.assert_close(mix_candidates(torch.ones(B, 1), stacked[:, :1]), stacked[:, 0])


def test_masked_mean_of_a_stack_is_per_candidate():
    _, _, cands = make_inputs()
    mask = torch.ones(B, T_V, dtype=torch.bool)
    mask[0, 3:] = False
    stacked = torch.stack(cands, dim=1)
    for m in (mask, None):
        expected = torch.stack([ref_pool(v, m) for v in cands], dim=1)
        torch.testing.assert_close(masked_mean(stacked, m), expected, atol=ATOL, rtol=ATOL)
    with pytest.raises(ValueError, match="mask shape"):
        masked_mean(stacked, mask[:, :-1])
