"""Action-Conditioned Layer Mixture Router (§4.1) and its route-rule controls.

At site ``s`` with candidates ``C_s``:

    p_a = Pool(a^(s)),  p_{V,n} = Pool(V_n)                       (mask-aware means)
    q   = W_q LN_a(p_a),  k_n = W_k LN_V(p_{V,n})                  (in R^{d_sel})
    l_n = <q, k_n> / sqrt(d_sel),  alpha = softmax_n(l)
    V~  = sum_n alpha_n V_n

One distribution per sample and site, shared by all VLM tokens. ``W_q`` is
zero-initialised, so every site starts uniform. Logits, softmax and pooled statistics
are computed in float32 whatever the backbone dtype.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import FORCED_GROUPS, QUERY_ROUTES, ROUTE_RULES
from .pooling import masked_mean


def forced_route_weights(slots: Sequence[int], group: Sequence[int]) -> Tensor:
    """Uniform weights over the candidates whose slot is in ``group``.

    Where no available candidate lies in the group (early pi0.5 layers see few slots),
    the weight goes uniformly to the available candidates closest to the group.
    """
    distance = torch.tensor([min(abs(s - g) for g in group) for s in slots], dtype=torch.float32)
    chosen = (distance == distance.min()).float()
    return chosen / chosen.sum()


def _layer_norm_fp32(norm: nn.LayerNorm, x: Tensor) -> Tensor:
    """LayerNorm in float32 whatever the dtype of its parameters."""
    weight = None if norm.weight is None else norm.weight.float()
    bias = None if norm.bias is None else norm.bias.float()
    return F.layer_norm(x.float(), norm.normalized_shape, weight, bias, norm.eps)


@dataclass
class RoutePlan:
    """One site's routing for one observation, prepared once for every denoising step.

    Inference only (:meth:`LayerMixtureRouter.plan`). Where alpha does not depend on the
    action state (fixed rules, ``static_mixture``, ``independent``, a single candidate) it
    is stored; otherwise the keys are folded into the query projection and the LayerNorm
    affine (exact up to float rounding), so that with ``x^ = LN_noaffine(p_a)``

        l = <W_q (w * x^ + b), k_n> / sqrt(d_sel) = (M x^)_n + c_n,
        M_n = (k_n^T W_q) * w / sqrt(d_sel),  c_n = k_n^T W_q b / sqrt(d_sel),

    one batched matrix-vector product per site and step replaces the LayerNorm affine, the
    query projection and the K dot products.
    """

    alpha: Tensor | None = None  # [B, K] float32, fixed over the denoising steps
    matrix: Tensor | None = None  # [B, K, D_a] float32
    offset: Tensor | None = None  # [B, K, 1] float32
    initial: bool = False  # query from a_init (route='initial') instead of the current state
    eps: float = 1e-5

    def weights(self, action: Tensor, action_init: Tensor | None = None) -> Tensor:
        """alpha [B, K] for ``action`` [B, T_a, D_a] (all tokens valid, as at inference)."""
        if self.alpha is not None:
            return self.alpha
        source = action_init if self.initial else action
        if source is None:
            raise ValueError("route='initial' needs action_init (the state entering the first site).")
        x = F.layer_norm(source.float().mean(dim=1), (source.shape[-1],), eps=self.eps)
        logits = torch.baddbmm(self.offset, self.matrix, x.unsqueeze(-1))
        return torch.softmax(logits.squeeze(-1), dim=-1)


class LayerMixtureRouter(nn.Module):
    """Depth router of one site over ``num_candidates`` token-aligned VLM states."""

    def __init__(
        self,
        d_action: int,
        d_vlm: int,
        num_candidates: int,
        route: str = "current",
        d_sel: int = 256,
        slots: Sequence[int] | None = None,
        c0_seed: int = 0,
    ) -> None:
        super().__init__()
        if route not in ROUTE_RULES:
            raise ValueError(f"Unknown route {route!r}; expected one of {', '.join(ROUTE_RULES)}.")
        if num_candidates < 1:
            raise ValueError("A router site needs at least one VLM candidate (the candidate set is empty).")
        self.route = route
        self.num_candidates = num_candidates
        self.d_sel = d_sel
        slots = list(range(num_candidates)) if slots is None else list(slots)
        if len(slots) != num_candidates:
            raise ValueError(f"Got {len(slots)} slot labels for {num_candidates} candidates.")
        self.slots = slots

        if route in QUERY_ROUTES:
            self.norm_a = nn.LayerNorm(d_action)
            self.norm_v = nn.LayerNorm(d_vlm)
            self.q_proj = nn.Linear(d_action, d_sel, bias=False)
            self.k_proj = nn.Linear(d_vlm, d_sel, bias=False)
            nn.init.zeros_(self.q_proj.weight)  # uniform routing at initialisation
            if route == "independent":
                g = torch.Generator().manual_seed(c0_seed)
                self.register_buffer("c0", torch.randn(d_action, generator=g))
        elif route == "static_mixture":
            self.beta = nn.Parameter(torch.zeros(num_candidates))
        else:
            fixed = (
                torch.full((num_candidates,), 1.0 / num_candidates)
                if route == "uniform"
                else forced_route_weights(slots, FORCED_GROUPS[route])
            )
            # A boolean support survives ``.to(bfloat16)``; alpha is rebuilt in float32.
            self.register_buffer("fixed_support", fixed > 0, persistent=False)

    @property
    def uses_query(self) -> bool:
        return self.route in QUERY_ROUTES

    def candidate_keys(self, pooled_v: Tensor) -> Tensor:
        """k_n = W_k LN_V(p_{V,n}) for pooled candidates [B, K, D_v] -> [B, K, d_sel].

        Depends on the VLM states only: constant over the denoising steps of one inference.
        """
        return F.linear(_layer_norm_fp32(self.norm_v, pooled_v), self.k_proj.weight.float())

    @torch.no_grad()
    def plan(self, batch_size: int, device: torch.device, keys: Tensor | None = None) -> RoutePlan:
        """The :class:`RoutePlan` of one observation (``keys`` from :meth:`candidate_keys`)."""
        if self.num_candidates == 1:
            return RoutePlan(alpha=torch.ones(batch_size, 1, device=device))
        if not self.uses_query or self.route == "independent":
            return RoutePlan(alpha=self.weights(batch_size, keys=keys).contiguous())
        if keys is None:
            raise ValueError("A query route needs the candidate keys.")
        w_q = self.q_proj.weight.float()  # [d_sel, D_a]
        scale = 1.0 / math.sqrt(self.d_sel)
        projected = keys.float() @ w_q  # [B, K, D_a]
        weight = torch.ones_like(w_q[0]) if self.norm_a.weight is None else self.norm_a.weight.float()
        bias = torch.zeros_like(w_q[0]) if self.norm_a.bias is None else self.norm_a.bias.float()
        return RoutePlan(
            matrix=(projected * weight * scale).contiguous(),
            offset=(projected @ bias * scale).unsqueeze(-1),
            initial=self.route == "initial",
            eps=self.norm_a.eps,
        )

    def query(self, pooled_a: Tensor) -> Tensor:
        """q = W_q LN_a(p) for a pooled action summary [B, D_a] (or c0) -> [B, d_sel]."""
        return F.linear(_layer_norm_fp32(self.norm_a, pooled_a), self.q_proj.weight.float())

    def weights(
        self,
        batch_size: int,
        pooled_a: Tensor | None = None,
        pooled_a_init: Tensor | None = None,
        keys: Tensor | None = None,
    ) -> Tensor:
        """Depth weights alpha [B, K] in float32 under this site's route rule."""
        if self.route == "static_mixture":
            return torch.softmax(self.beta.float(), dim=-1).expand(batch_size, -1)
        if not self.uses_query:
            support = self.fixed_support.float()
            return (support / support.sum()).expand(batch_size, -1)
        if keys is None:
            raise ValueError("A query route needs the candidate keys.")
        if self.route == "current":
            if pooled_a is None:
                raise ValueError("route='current' needs the pooled current action state.")
            q = self.query(pooled_a)
        elif self.route == "initial":
            if pooled_a_init is None:
                raise ValueError("route='initial' needs the pooled initial action state a_init.")
            q = self.query(pooled_a_init)
        else:  # independent: a fixed nonzero vector replaces p_a
            q = self.query(self.c0.unsqueeze(0)).expand(batch_size, -1)
        logits = torch.einsum("bd,bkd->bk", q, keys) / math.sqrt(self.d_sel)
        return torch.softmax(logits, dim=-1)

    def route_weights(
        self,
        action: Tensor,
        action_mask: Tensor | None = None,
        action_init: Tensor | None = None,
        pooled_v: Tensor | None = None,
        keys: Tensor | None = None,
    ) -> Tensor:
        """alpha [B, K] for ``action`` [B, T_a, D_a]; give ``keys`` (or ``pooled_v``) for query routes.

        Precomputed ``keys`` (:meth:`candidate_keys`) let one observation's keys serve every
        denoising step.
        """
        if self.num_candidates == 1:  # softmax over one candidate: alpha = 1 whatever the rule
            return torch.ones(action.shape[0], 1, device=action.device)
        pooled_a = pooled_a_init = None
        if self.uses_query:
            if keys is None:
                if pooled_v is None:
                    raise ValueError("A query route needs the pooled candidates or their keys.")
                keys = self.candidate_keys(pooled_v)
            if self.route == "current":
                pooled_a = masked_mean(action, action_mask)
            elif self.route == "initial":
                if action_init is None:
                    raise ValueError("route='initial' needs action_init (the state entering the first site).")
                pooled_a_init = masked_mean(action_init, action_mask)
        return self.weights(action.shape[0], pooled_a, pooled_a_init, keys)

    def forward(
        self,
        action: Tensor,
        candidates: Sequence[Tensor],
        action_mask: Tensor | None = None,
        vlm_mask: Tensor | None = None,
        action_init: Tensor | None = None,
        pooled_v: Tensor | None = None,
        keys: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Route ``candidates`` (K tensors [B, T_v, D_v]) for ``action`` [B, T_a, D_a].

        Returns the routed mixture V~ [B, T_v, D_v] (in the candidates' dtype) and
        alpha [B, K] (float32).
        """
        if len(candidates) != self.num_candidates:
            raise ValueError(f"Router built for {self.num_candidates} candidates got {len(candidates)}.")
        if self.uses_query and keys is None and pooled_v is None:
            pooled_v = torch.stack([masked_mean(v, vlm_mask) for v in candidates], dim=1)
        alpha = self.route_weights(action, action_mask, action_init, pooled_v, keys)
        return mix_candidates(alpha, candidates), alpha


def _batchable(routers: Sequence[LayerMixtureRouter]) -> bool:
    """Whether :func:`plan_routes` can fold these sites together (same query rule and sizes)."""
    first = routers[0]
    return len(routers) > 1 and all(
        r.uses_query
        and r.route in ("current", "initial")
        and r.route == first.route
        and r.num_candidates == first.num_candidates > 1
        and r.d_sel == first.d_sel
        and r.norm_v.eps == first.norm_v.eps
        and r.norm_v.weight is not None
        and r.norm_v.bias is not None
        and r.norm_a.weight is not None
        and r.norm_a.bias is not None
        for r in routers
    )


@torch.no_grad()
def plan_routes(
    routers: Sequence[LayerMixtureRouter], batch_size: int, device: torch.device, pooled_v: Tensor | None
) -> list[RoutePlan]:
    """The :class:`RoutePlan` of several sites that read the same pooled candidates [B, K, D_v].

    Equal to ``[r.plan(batch_size, device, r.candidate_keys(pooled_v)) for r in routers]`` up to
    float rounding. Where every site folds its keys (the same query rule, candidates and sizes:
    StarVLA-pi's fixed cache) all sites are folded at once, each product batched over the sites,
    so one observation's plans cost about a dozen operators instead of about eight per site:

        k_s = W_k,s (w_s * LN_noaffine(p_V) + b_s),  M_s = (k_s^T W_q,s) * w_a,s / sqrt(d_sel),
        c_s = k_s^T W_q,s b_a,s / sqrt(d_sel).
    """
    if not routers:
        return []
    if pooled_v is None or not _batchable(routers):
        return [
            r.plan(
                batch_size,
                device,
                r.candidate_keys(pooled_v) if r.uses_query and pooled_v is not None else None,
            )
            for r in routers
        ]
    first = routers[0]
    b, k, d_v = pooled_v.shape

    def stacked(get) -> Tensor:
        return torch.stack([get(r) for r in routers]).float()

    normed = F.layer_norm(pooled_v.float(), (d_v,), eps=first.norm_v.eps).view(1, b * k, d_v)
    normed = torch.addcmul(
        stacked(lambda r: r.norm_v.bias)[:, None], normed, stacked(lambda r: r.norm_v.weight)[:, None]
    )  # [S, B K, D_v]
    keys = torch.bmm(normed, stacked(lambda r: r.k_proj.weight).transpose(1, 2))  # [S, B K, d_sel]
    projected = torch.bmm(keys, stacked(lambda r: r.q_proj.weight))  # [S, B K, D_a]
    scale = 1.0 / math.sqrt(first.d_sel)
    matrix = projected * stacked(lambda r: r.norm_a.weight).mul_(scale)[:, None]
    offset = torch.bmm(projected, stacked(lambda r: r.norm_a.bias).mul_(scale)[..., None])  # [S, B K, 1]
    matrix, offset = matrix.view(len(routers), b, k, -1), offset.view(len(routers), b, k, 1)
    initial = first.route == "initial"
    return [
        RoutePlan(matrix=matrix[s], offset=offset[s], initial=initial, eps=r.norm_a.eps)
        for s, r in enumerate(routers)
    ]


class StackedCandidates:
    """Stacked candidates [B, K, ...] laid out once for their mixtures (:func:`mix_candidates`).

    The inference path mixes the same stack at every denoising step: its layout (trailing
    dimensions in memory order, flattened into one batched matrix) is worked out here once, so
    each :meth:`mix` is one batched matrix product and two views.
    """

    def __init__(self, candidates: Tensor) -> None:
        b, k = candidates.shape[:2]
        self.candidates = candidates
        self._alpha_shape = (b, 1, k)
        if k == 1:  # alpha is 1: the candidate itself
            return
        # Trailing dimensions in memory order, so that flattening them is a view (a permuted
        # layout such as the adapter's cached keys/values is mixed without a copy).
        trailing = range(2, candidates.dim())
        order = sorted(trailing, key=lambda i: -candidates.stride(i))
        laid_out = candidates.permute(0, 1, *order)
        self._flat = laid_out.reshape(b, k, -1)  # [B, K, prod(trailing)]
        self._mixed_shape = (b, *laid_out.shape[2:])
        inverse = [0] + [1 + order.index(i) for i in trailing]
        self._inverse = None if inverse == sorted(inverse) else inverse

    def mix(self, alpha: Tensor) -> Tensor:
        """V~ = sum_n alpha_n V_n [B, ...] for alpha [B, K]."""
        if self._alpha_shape[2] == 1:
            return self.candidates[:, 0]
        weights = alpha.to(self._flat.dtype).view(self._alpha_shape)
        mixed = torch.bmm(weights, self._flat).view(self._mixed_shape)
        return mixed if self._inverse is None else mixed.permute(*self._inverse)


def mix_candidates(alpha: Tensor, candidates: Sequence[Tensor] | Tensor) -> Tensor:
    """V~ = sum_n alpha_n V_n with one weight per sample, shared over tokens.

    ``candidates`` is a sequence of K tensors [B, T, D] or one stacked [B, K, ...] tensor
    (one batched matrix product whatever the trailing shape, :class:`StackedCandidates`; the
    inference path stacks once per observation). With one candidate, alpha is 1 and the
    candidate is returned as is.
    """
    if isinstance(candidates, Tensor):
        return StackedCandidates(candidates).mix(alpha)
    w = alpha.to(candidates[0].dtype)
    out = candidates[0] * w[:, 0, None, None]
    for n in range(1, len(candidates)):
        out = out + candidates[n] * w[:, n, None, None]
    return out
