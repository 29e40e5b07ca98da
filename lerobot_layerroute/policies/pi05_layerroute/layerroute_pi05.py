"""Where LayerRoute sits inside pi0.5 (App. "Online memory", "Cross-attention adapter",
"Action-state memory locations").

Per expert layer ``l`` (zero-based), in execution order:

1. router over the online causal VLM memory (:func:`online_causal_boundaries`) and the
   unshared action-to-VLM cross-attention adapter: ``A_pre = A_in + C`` (suffix stream
   only; the prefix input is unchanged);
2. LeRobot's native prefix/suffix joint attention and its first gated residual;
3. Action-State Reread of the suffix over the initial state, the post-FFN states retained
   after ``action_memory_layers`` below ``l`` and the current post-attention state; the
   result is the FFN input and the base of the second residual;
4. the native FFN.

The same routing functions serve the training path (prefix and suffix run jointly, layer by
layer, :func:`joint_routed_layer`) and the inference path (prefix once into a KV cache, then
suffix-only Euler steps, :func:`~.suffix_pass.suffix_layer`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from lerobot.policies.pi_gemma import _gated_residual, layernorm_forward
from torch import Tensor, nn
from transformers.models.gemma import modeling_gemma

from lerobot_layerroute.routing import (
    QUERY_ROUTES,
    ActionMemory,
    ActionStateReread,
    CrossAttentionAdapter,
    LayerMixtureRouter,
    RereadSite,
    RoutePlan,
    RouterSite,
    RoutingConfig,
    RoutingLayout,
    RoutingRecorder,
    StackedCandidates,
    attention_mask,
    boundary_slot,
    folded_queries,
    masked_mean,
    mix_candidates,
    online_causal_boundaries,
    reread_memory_layers,
)

from .presets import PI05BackboneSpec


class PI05RouteSite(nn.Module):
    """The LayerRoute modules of one expert layer (any of them may be absent)."""

    def __init__(
        self,
        layer: int,
        routing: RoutingConfig,
        spec: PI05BackboneSpec,
        adapter_heads: int,
    ) -> None:
        super().__init__()
        self.layer = layer
        self.boundaries = online_causal_boundaries(routing.vlm_layers, layer) if routing.router else []
        self.memory_layers = (
            reread_memory_layers(routing.action_memory_layers, layer) if routing.reread else []
        )
        self.router = self.adapter = self.reread = None
        self.slots = tuple(boundary_slot(routing.vlm_layers, h) for h in self.boundaries)
        if routing.router:
            slots = list(self.slots)
            self.router = LayerMixtureRouter(
                spec.expert.width,
                spec.vlm.width,
                len(self.boundaries),
                route=routing.route,
                d_sel=routing.d_sel,
                slots=slots,
                c0_seed=routing.c0_seed,
            )
            self.adapter = CrossAttentionAdapter(spec.expert.width, spec.vlm.width, num_heads=adapter_heads)
        if routing.reread:
            self.reread = ActionStateReread(spec.expert.width, init_std=routing.reread_init_std)


@dataclass
class RouteState:
    """Per-pass routing state: VLM bank, action memory, a_init, masks and the recorder."""

    vlm_mask: Tensor | None
    bank: dict[int, Tensor] = field(default_factory=dict)  # VLM boundary -> [B, T_v, D_v]
    action_init: Tensor | None = None  # incoming suffix state of the first layer
    #: Reread sources before the current state: the initial state, then the retained ones.
    action_memory: ActionMemory = field(default_factory=ActionMemory)
    pooled_bank: dict[int, Tensor] = field(default_factory=dict)  # boundary -> [B, D_v] float32
    recorder: RoutingRecorder | None = None
    #: Inference cache (:meth:`PI05LayerRoute.prepare_inference`): each site's route plan and the
    #: adapter keys/values of its causally available candidates, [B, K, 2, H, T_v, d_h]
    #: (or their fixed mixture [B, 2, H, T_v, d_h] where alpha is fixed), and the SDPA mask.
    plans: dict[int, RoutePlan] = field(default_factory=dict)
    projected: dict[int, Tensor] = field(default_factory=dict)
    #: The ``projected`` stacks that each step mixes (alpha follows the action state), laid out once.
    projected_stacks: dict[int, StackedCandidates] = field(default_factory=dict)
    adapter_mask: Tensor | None = None
    #: Inference: every reread site's folded query [S, D_a] (row = layer), computed once per
    #: observation; with it each denoising step keeps its reread sources in a preallocated buffer.
    reread_queries: Tensor | None = None


class PI05LayerRoute(nn.Module):
    """All routing sites of the 18 (preset: ``depth``) expert layers."""

    def __init__(self, routing: RoutingConfig, spec: PI05BackboneSpec, adapter_heads: int = 8) -> None:
        super().__init__()
        self.routing = routing
        self.sites = nn.ModuleList(
            PI05RouteSite(layer, routing, spec, adapter_heads) for layer in range(spec.expert.depth)
        )
        needed = {h for site in self.sites for h in site.boundaries}
        self.needed_boundaries: frozenset[int] = frozenset(needed)
        # A state retained after the last layer is read by no site: it is not kept.
        self.retained_layers: frozenset[int] = frozenset(
            r for r in (routing.action_memory_layers if routing.reread else []) if r < spec.expert.depth - 1
        )

    @property
    def active(self) -> bool:
        return self.routing.router or self.routing.reread

    def layout(self) -> RoutingLayout:
        """Router and reread sites of every expert layer (App. "Online memory in pi0.5")."""
        return RoutingLayout(
            policy_type="pi05_layerroute",
            vlm_layers=tuple(self.routing.vlm_layers),
            routers=tuple(
                RouterSite(site.layer, tuple(site.boundaries), site.slots)
                for site in self.sites
                if site.router is not None
            ),
            rereads=tuple(
                RereadSite(site.layer, tuple(site.memory_layers))
                for site in self.sites
                if site.reread is not None
            ),
        )

    def components(self) -> dict[str, list[nn.Module]]:
        """The modules of each LayerRoute component (router, cross-attention adapter, reread)."""
        return {
            kind: [getattr(site, kind) for site in self.sites if getattr(site, kind) is not None]
            for kind in ("router", "adapter", "reread")
        }

    @property
    def pools_keys(self) -> bool:
        return self.routing.router and self.routing.route in QUERY_ROUTES

    def store_boundary(self, boundary: int, hidden: Tensor, state: RouteState) -> None:
        """Put a VLM boundary state into the bank if some site reads it.

        Pooling happens here, once per boundary and pass, outside any checkpointed layer.
        """
        if boundary in self.needed_boundaries:
            state.bank[boundary] = hidden
            if self.pools_keys:
                state.pooled_bank[boundary] = masked_mean(hidden, state.vlm_mask)

    def store_bank(self, hidden: dict[int, Tensor], state: RouteState) -> None:
        """Put all VLM boundary states of one prefix pass into the bank at once (inference).

        Same as :meth:`store_boundary` for each, with every needed boundary pooled in one
        masked mean over their stack.
        """
        needed = sorted(h for h in hidden if h in self.needed_boundaries)
        state.bank.update({h: hidden[h] for h in needed})
        if self.pools_keys and needed:
            pooled = masked_mean(torch.stack([hidden[h] for h in needed], dim=1), state.vlm_mask)
            state.pooled_bank.update({h: pooled[:, i] for i, h in enumerate(needed)})

    @torch.no_grad()
    def prepare_inference(self, state: RouteState) -> None:
        """Per-observation work of the inference path, shared by every Euler step.

        Router keys depend only on the VLM bank, so each site's :class:`RoutePlan` folds
        them into its query projection once. The adapter's keys and values are linear in the
        routed mixture, ``(sum_n alpha_n V_n) W = sum_n alpha_n (V_n W)``, so each (site,
        candidate) pair is projected once (58 pairs at full size) and mixed per step in the
        D_a-wide space; where alpha is fixed the mixture itself is formed here. Same
        function, up to float rounding.
        """
        state.adapter_mask = attention_mask(state.vlm_mask)
        if self.routing.reread:
            state.reread_queries = folded_queries([site.reread for site in self.sites])
        for site in self.sites:
            if site.router is None:
                continue
            keys = None
            if site.router.uses_query and site.router.num_candidates > 1:
                pooled = torch.stack([state.pooled_bank[h] for h in site.boundaries], dim=1)
                keys = site.router.candidate_keys(pooled)
            candidates = (
                torch.stack([state.bank[h] for h in site.boundaries], dim=1)
                if len(site.boundaries) > 1
                else state.bank[site.boundaries[0]].unsqueeze(1)
            )
            plan = site.router.plan(candidates.shape[0], candidates.device, keys)
            projected = site.adapter.project_context_heads(candidates)  # [B, K, 2, H, T_v, d_h]
            state.plans[site.layer] = plan
            if plan.alpha is None:
                state.projected[site.layer] = projected
                state.projected_stacks[site.layer] = StackedCandidates(projected)
            else:
                state.projected[site.layer] = mix_candidates(plan.alpha, projected)

    def adapt(self, site: PI05RouteSite, suffix: Tensor, state: RouteState) -> Tensor:
        """Step 1: routed VLM mixture through the cross-attention adapter (residual)."""
        if site.router is None:
            return suffix
        plan = state.plans.get(site.layer)
        if plan is not None:  # inference cache
            alpha = plan.weights(suffix, state.action_init)
            stack = state.projected_stacks.get(site.layer)
            kv = state.projected[site.layer] if stack is None else stack.mix(alpha)
            out = site.adapter.attend_residual(suffix, kv, state.adapter_mask)
        else:
            candidates = [state.bank[h] for h in site.boundaries]
            pooled = (
                torch.stack([state.pooled_bank[h] for h in site.boundaries], dim=1)
                if site.router.uses_query
                else None
            )
            mixed, alpha = site.router(
                suffix, candidates, vlm_mask=state.vlm_mask, action_init=state.action_init, pooled_v=pooled
            )
            out = site.adapter(suffix, mixed, state.vlm_mask)
        if state.recorder is not None:
            state.recorder.record_alpha(site.layer, alpha)
        return out

    def reread(self, site: PI05RouteSite, current: Tensor, state: RouteState) -> Tensor:
        """Step 3: Action-State Reread over initial, retained and current states."""
        if site.reread is None:
            return current
        # initial + states retained after layers below this one (appended in order) + current
        query = None if state.reread_queries is None else state.reread_queries[site.layer]
        a_hat, rho = site.reread.read(state.action_memory, current, query)
        if state.recorder is not None:
            state.recorder.record_rho(site.layer, rho)
        return a_hat

    def current_slot(self, site: PI05RouteSite, like: Tensor, state: RouteState) -> Tensor | None:
        """Where the inference path may write the site's post-attention state for its reread
        (:meth:`ActionMemory.current_slot`, sparing the read a copy), or None."""
        if site.reread is None or not state.action_memory.buffered:
            return None
        return state.action_memory.current_slot(like)

    def start_memory(self, state: RouteState, buffered: bool = False) -> None:
        """A fresh reread memory holding the pass's initial action state.

        ``buffered`` (inference, no autograd): one preallocated buffer for the initial and the
        retained states (:class:`ActionMemory` with a capacity).
        """
        capacity = 1 + len(self.retained_layers) if buffered else None
        state.action_memory = ActionMemory(capacity=capacity)
        if self.routing.reread:
            state.action_memory.append(state.action_init)

    def retain(self, layer: int, suffix_out: Tensor, state: RouteState) -> None:
        if layer in self.retained_layers:
            state.action_memory.append(suffix_out)


def _ffn_block(layer: nn.Module, x: Tensor, cond: Tensor | None) -> Tensor:
    """Native second half of a PiGemma layer: norm, MLP, gated residual on ``x``."""
    h, gate = layernorm_forward(layer.post_attention_layernorm, x, cond)
    if layer.mlp.up_proj.weight.dtype == torch.bfloat16:
        h = h.to(dtype=torch.bfloat16)
    return _gated_residual(x, layer.mlp(h), gate)


def _qkv(layer: nn.Module, x: Tensor, cond: Tensor | None) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    h, gate = layernorm_forward(layer.input_layernorm, x, cond)
    shape = (*h.shape[:-1], -1, layer.self_attn.head_dim)
    q = layer.self_attn.q_proj(h).view(shape).transpose(1, 2)
    k = layer.self_attn.k_proj(h).view(shape).transpose(1, 2)
    v = layer.self_attn.v_proj(h).view(shape).transpose(1, 2)
    return q, k, v, gate


def _attention_out(layer: nn.Module, att: Tensor, x: Tensor, gate: Tensor | None) -> Tensor:
    if att.dtype != layer.self_attn.o_proj.weight.dtype:
        att = att.to(layer.self_attn.o_proj.weight.dtype)
    return _gated_residual(x, layer.self_attn.o_proj(att), gate)


def joint_routed_layer(
    prefix: Tensor,
    suffix: Tensor,
    attention_mask: Tensor,
    position_ids: Tensor,
    adarms_cond: Tensor,
    vlm_layer: nn.Module,
    expert_layer: nn.Module,
    rotary_emb: nn.Module,
    route: PI05LayerRoute,
    site: PI05RouteSite,
    state: RouteState,
) -> tuple[Tensor, Tensor]:
    """One layer of the training path (prefix and suffix jointly), with LayerRoute."""
    suffix = route.adapt(site, suffix, state)
    q_p, k_p, v_p, gate_p = _qkv(vlm_layer, prefix, None)
    q_s, k_s, v_s, gate_s = _qkv(expert_layer, suffix, adarms_cond)
    q = torch.cat([q_p, q_s], dim=2)
    k = torch.cat([k_p, k_s], dim=2)
    v = torch.cat([v_p, v_s], dim=2)
    dummy = torch.zeros(q.shape[0], q.shape[2], q.shape[-1], device=q.device, dtype=q.dtype)
    cos, sin = rotary_emb(dummy, position_ids)
    q, k = modeling_gemma.apply_rotary_pos_emb(q, k, cos, sin, unsqueeze_dim=1)
    att, _ = modeling_gemma.eager_attention_forward(
        vlm_layer.self_attn, q, k, v, attention_mask, vlm_layer.self_attn.scaling
    )
    att = att.reshape(att.shape[0], att.shape[1], -1)
    t_p = prefix.shape[1]
    prefix_mid = _attention_out(vlm_layer, att[:, :t_p], prefix, gate_p)
    suffix_mid = _attention_out(expert_layer, att[:, t_p:], suffix, gate_s)
    suffix_mid = route.reread(site, suffix_mid, state)
    return _ffn_block(vlm_layer, prefix_mid, None), _ffn_block(expert_layer, suffix_mid, adarms_cond)
