"""Where LayerRoute sits inside the StarVLA-pi action DiT (§4.3, App. "Ablation Details",
"Action-state memory locations").

* Router sites: every cross-attention block (even blocks 0, 2, ..., 34). All sites read
  the same cached VLM states (after ``routing.vlm_layers``); the routed mixture replaces
  the encoder context, ``Z = V~``. The first site captures ``a_init`` (no detach) for
  ``route=initial``.
* Reread: every block. Sources are detached copies of the initial state and of the
  post-FFN states retained after ``routing.action_memory_layers`` (odd blocks) below the
  block, plus the current post-attention state (not detached). The result feeds the FFN.
* Native static interface (router off): each cross block reads its own fixed VLM layer
  (:func:`static_vlm_layer`), as QwenPI does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from lerobot_layerroute.routing import (
    QUERY_ROUTES,
    ActionMemory,
    ActionStateReread,
    LayerMixtureRouter,
    RereadSite,
    RoutePlan,
    RouterSite,
    RoutingConfig,
    RoutingLayout,
    RoutingRecorder,
    StackedCandidates,
    fixed_boundaries,
    folded_queries,
    masked_mean,
    mix_candidates,
    plan_routes,
    reread_memory_layers,
)

from .dit import StarVLAActionHead, cross_block_indices


def static_vlm_layer(block: int, num_blocks: int, vlm_depth: int) -> int:
    """The VLM layer (zero-based, "after layer n") that DiT ``block`` reads natively.

    QwenPI feeds block ``b`` the ``b``-th of the last ``num_blocks`` hidden states, i.e.
    the output of VLM layer ``vlm_depth - num_blocks + b`` (layer ``b`` when depths match).
    """
    layer = vlm_depth - num_blocks + block
    if layer < 0:
        raise ValueError(f"The VLM has {vlm_depth} layers, fewer than the {num_blocks} DiT blocks need.")
    return layer


@dataclass
class VLMContext:
    """VLM states of one observation, prepared once and reused by every denoising step."""

    states: dict[int, Tensor]  # VLM layer -> [B, T_v, D_v]
    mask: Tensor  # [B, T_v] valid tokens
    keys: dict[int, Tensor] = field(default_factory=dict)  # router site (block) -> [B, K, d_sel]
    pooled: Tensor | None = None  # [B, K, D_v] mask-aware pooled candidates
    stacked: Tensor | None = None  # [B, K, T_v, D_v] the router candidates, stacked once
    #: Inference only: each cross block's route plan, and the mixture itself where alpha is fixed.
    plans: dict[int, RoutePlan] = field(default_factory=dict)
    mixtures: dict[int, Tensor] = field(default_factory=dict)
    candidates: StackedCandidates | None = None  # ``stacked``, laid out once for every step's mix
    #: Inference: every block's folded reread query [num_blocks, D], once per observation;
    #: with it each denoising step keeps its reread sources in a preallocated buffer.
    reread_queries: Tensor | None = None


class StarVLALayerRoute(nn.Module):
    """Routers of the cross blocks and rereads of all blocks of one action DiT."""

    def __init__(
        self, routing: RoutingConfig, num_blocks: int, width: int, vlm_width: int, vlm_depth: int
    ) -> None:
        super().__init__()
        self.routing = routing
        self.num_blocks = num_blocks
        self.cross_blocks = cross_block_indices(num_blocks)
        self.static_layers = {b: static_vlm_layer(b, num_blocks, vlm_depth) for b in self.cross_blocks}
        self.routers = nn.ModuleDict()
        if routing.router:
            for b in self.cross_blocks:
                self.routers[str(b)] = LayerMixtureRouter(
                    width,
                    vlm_width,
                    len(routing.vlm_layers),
                    route=routing.route,
                    d_sel=routing.d_sel,
                    c0_seed=routing.c0_seed,
                )
        self.rereads = (
            nn.ModuleList(
                ActionStateReread(width, init_std=routing.reread_init_std) for _ in range(num_blocks)
            )
            if routing.reread
            else None
        )
        # A state retained after the last block is read by no block: it is not kept.
        self.retained = frozenset(
            r for r in (routing.action_memory_layers if routing.reread else ()) if r < num_blocks - 1
        )

    @property
    def vlm_layers(self) -> list[int]:
        """The VLM layers the DiT reads: the routing memory, or the static mapping."""
        if self.routing.router:
            return list(self.routing.vlm_layers)
        return sorted(set(self.static_layers.values()))

    def reread_sources(self, block: int) -> list[int]:
        return reread_memory_layers(sorted(self.retained), block)

    def layout(self) -> RoutingLayout:
        """The 18 (preset: ``num_blocks / 2``) router sites over one fixed six-state cache and
        the reread at every block (§4.3)."""
        routers = ()
        if self.routing.router:
            boundaries = tuple(fixed_boundaries(self.routing.vlm_layers))
            slots = tuple(range(len(boundaries)))
            routers = tuple(RouterSite(b, boundaries, slots) for b in self.cross_blocks)
        rereads = ()
        if self.rereads is not None:
            rereads = tuple(RereadSite(b, tuple(self.reread_sources(b))) for b in range(self.num_blocks))
        return RoutingLayout("starvla_layerroute", tuple(self.routing.vlm_layers), routers, rereads)

    def components(self) -> dict[str, list[nn.Module]]:
        """The modules of each LayerRoute component (routers, rereads)."""
        return {"router": list(self.routers.values()), "reread": list(self.rereads or ())}

    def build_context(self, states: dict[int, Tensor], mask: Tensor, cache_keys: bool = True) -> VLMContext:
        """Stack and pool the candidates and project the router keys once per observation.

        The keys depend on the VLM states only, so all denoising steps share them;
        ``cache_keys=False`` recomputes them at every site call (the direct computation).
        """
        context = VLMContext(states=states, mask=mask)
        if not self.routing.router:
            return context
        context.stacked = torch.stack([states[n] for n in self.routing.vlm_layers], dim=1)
        if self.routing.route in QUERY_ROUTES:
            context.pooled = masked_mean(context.stacked, mask)
        if cache_keys and context.pooled is not None:
            for b in self.cross_blocks:
                context.keys[b] = self.routers[str(b)].candidate_keys(context.pooled)
        return context

    def prepare_inference(self, context: VLMContext) -> None:
        """Per-observation work of the inference path, shared by every denoising step.

        Each cross block gets its :class:`~lerobot_layerroute.routing.RoutePlan`: the keys
        folded into the query projection (all sites at once, :func:`~lerobot_layerroute.routing.plan_routes`,
        from the pooled candidates), or the fixed alpha and its mixture for rules that ignore
        the action state.
        """
        if self.rereads is not None:
            context.reread_queries = folded_queries(list(self.rereads))
        if not self.routing.router:
            return
        batch, device = context.stacked.shape[0], context.stacked.device
        context.candidates = StackedCandidates(context.stacked)
        routers = [self.routers[str(b)] for b in self.cross_blocks]
        plans = plan_routes(routers, batch, device, context.pooled)  # every site at once
        for b, plan in zip(self.cross_blocks, plans, strict=True):
            context.plans[b] = plan
            if plan.alpha is not None:
                context.mixtures[b] = context.candidates.mix(plan.alpha)

    def run(
        self,
        head: StarVLAActionHead,
        a: Tensor,
        temb: Tensor,
        context: VLMContext,
        recorder: RoutingRecorder | None = None,
    ) -> Tensor:
        """All DiT blocks with LayerRoute; returns the final action sequence."""
        if recorder is not None:
            recorder.begin_pass()
        a_init = a  # state entering the first router site (block 0), not detached
        queries = context.reread_queries if not torch.is_grad_enabled() else None
        memory = ActionMemory(capacity=None if queries is None else 1 + len(self.retained))
        if self.rereads is not None:
            memory.append(a.detach())  # the initial state
        for b, block in enumerate(head.blocks):
            z = None
            if block.cross:
                if self.routing.router:
                    z, alpha = self._route(b, a, a_init, context)
                    if recorder is not None:
                        recorder.record_alpha(b, alpha)
                else:
                    z = context.states[self.static_layers[b]]
            # buffered inference: the residual sum is written straight into the reread's slot
            slot = memory.current_slot(a) if memory.buffered and self.rereads is not None else None
            h = block.attention_residual(a, temb, z, context.mask, out=slot)
            if self.rereads is not None:
                # detached initial + retained states below b (appended in order), current h
                h, rho = self.rereads[b].read(memory, h, None if queries is None else queries[b])
                if recorder is not None:
                    recorder.record_rho(b, rho)
            a = block.ffn_residual(h)
            if b in self.retained:
                memory.append(a.detach())
        return a

    def _route(self, block: int, a: Tensor, a_init: Tensor, context: VLMContext) -> tuple[Tensor, Tensor]:
        plan = context.plans.get(block)
        if plan is not None:  # inference: one batched matrix-vector product, softmax, one mix
            alpha = plan.weights(a, a_init)
            mixture = context.mixtures.get(block)
            return (context.candidates.mix(alpha) if mixture is None else mixture), alpha
        router: LayerMixtureRouter = self.routers[str(block)]
        alpha = router.route_weights(
            a, action_init=a_init, pooled_v=context.pooled, keys=context.keys.get(block)
        )
        return mix_candidates(alpha, context.stacked), alpha
