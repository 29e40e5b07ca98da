"""Backbone-agnostic LayerRoute mechanism (plain PyTorch; imports nothing from LeRobot)."""

from .adapter import CrossAttentionAdapter, all_visible, attention_mask
from .config import FORCED_GROUPS, QUERY_ROUTES, ROUTE_RULES, RoutingConfig
from .layout import RereadSite, RouterSite, RoutingLayout
from .memory import (
    boundary_slot,
    fixed_boundaries,
    online_causal_boundaries,
    output_boundary,
    reread_memory_layers,
)
from .pooling import masked_mean
from .recorder import RoutingPass, RoutingRecorder
from .reread import ActionMemory, ActionStateReread, folded_queries, write_into
from .router import (
    LayerMixtureRouter,
    RoutePlan,
    StackedCandidates,
    forced_route_weights,
    mix_candidates,
    plan_routes,
)

__all__ = [
    "FORCED_GROUPS",
    "QUERY_ROUTES",
    "ROUTE_RULES",
    "ActionMemory",
    "ActionStateReread",
    "CrossAttentionAdapter",
    "LayerMixtureRouter",
    "RereadSite",
    "RoutePlan",
    "RouterSite",
    "RoutingConfig",
    "RoutingLayout",
    "RoutingPass",
    "RoutingRecorder",
    "StackedCandidates",
    "all_visible",
    "attention_mask",
    "boundary_slot",
    "fixed_boundaries",
    "folded_queries",
    "forced_route_weights",
    "masked_mean",
    "mix_candidates",
    "online_causal_boundaries",
    "output_boundary",
    "plan_routes",
    "reread_memory_layers",
    "write_into",
]
