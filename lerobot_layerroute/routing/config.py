"""Configuration of the LayerRoute interface (backbone-agnostic).

One dataclass, shared by every policy type; each policy sets its own default candidate
layers (``vlm_layers``) and action-state memory locations (``action_memory_layers``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

#: Route rules compared in the paper (Table 7, App. Table 11, "Ablation Details").
ROUTE_RULES: tuple[str, ...] = (
    "current",  # query from the current action state a^(s) (the paper's default)
    "initial",  # query from a_init, the state entering the first router site
    "independent",  # query from a fixed nonzero vector c0 (action-independent control)
    "uniform",  # equal weight on every candidate
    "shallow",  # uniform over {V1, V2}
    "middle",  # uniform over {V3, V4}
    "deep",  # uniform over {V5, V6}
    "static_mixture",  # learned per-site logits beta, softmax(beta)
)

#: Rules whose weights come from the query/key router (they own W_q, W_k and LayerNorms).
QUERY_ROUTES: frozenset[str] = frozenset({"current", "initial", "independent"})

#: Forced-depth groups, as zero-based slot indices into the six-slot memory (V1..V6).
FORCED_GROUPS: dict[str, tuple[int, ...]] = {"shallow": (0, 1), "middle": (2, 3), "deep": (4, 5)}


@dataclass
class RoutingConfig:
    """Switches and sizes of LayerRoute (§4, App. "Implementation Details").

    ``router=False`` and ``reread=False`` together give the backbone's native static
    interface. ``route`` picks the depth-weight rule of every router site.
    """

    router: bool = True
    reread: bool = True
    route: str = "current"
    #: VLM layers (zero-based, "after layer n") whose outputs enter the routing memory;
    #: None: the policy preset's (App. Table 8).
    vlm_layers: list[int] | None = None
    #: Action-module layers after which the post-FFN action state is retained for reread
    #: (an empty list keeps only the initial and current states); None: the preset's.
    action_memory_layers: list[int] | None = None
    #: Width of the shared router space (d_sel, §4.1).
    d_sel: int = 256
    #: Seed of the fixed nonzero vector c0 used by ``route=independent``.
    c0_seed: int = 0
    #: Std of the reread queries q_A at initialisation (0 gives uniform rereading).
    reread_init_std: float = 0.0

    def __post_init__(self) -> None:
        if self.route not in ROUTE_RULES:
            raise ValueError(
                f"Unknown routing.route={self.route!r}; expected one of {', '.join(ROUTE_RULES)}."
            )
        if self.d_sel <= 0:
            raise ValueError(f"routing.d_sel must be positive, got {self.d_sel}.")

    def with_defaults(self, vlm_layers: Sequence[int], action_memory_layers: Sequence[int]) -> None:
        """Fill the layer lists left at None with a preset's (explicit lists are kept)."""
        if self.vlm_layers is None:
            self.vlm_layers = list(vlm_layers)
        if self.action_memory_layers is None:
            self.action_memory_layers = list(action_memory_layers)

    def validate_layers(self, vlm_depth: int | None, action_depth: int) -> None:
        """Check the configured indices against the backbone depths (clear errors).

        ``vlm_depth=None`` checks the VLM indices' form only (the depth is known once the
        VLM is loaded). Call :meth:`with_defaults` first.
        """
        if self.router:
            _check_resolved("routing.vlm_layers", self.vlm_layers)
            _check_indices("routing.vlm_layers", self.vlm_layers, vlm_depth, "VLM")
            if self.route in FORCED_GROUPS and len(self.vlm_layers) != 6:
                raise ValueError(
                    f"routing.route={self.route!r} is defined on six VLM slots (V1..V6), "
                    f"but routing.vlm_layers has {len(self.vlm_layers)}."
                )
        if self.reread:
            # An empty list is allowed: the reread then reads the initial and current states.
            _check_resolved("routing.action_memory_layers", self.action_memory_layers)
            _check_indices(
                "routing.action_memory_layers",
                self.action_memory_layers,
                action_depth,
                "action",
                allow_empty=True,
            )

    @property
    def is_native(self) -> bool:
        return not self.router and not self.reread


def _check_resolved(name: str, indices: list[int] | None) -> None:
    if indices is None:
        raise ValueError(f"{name} is None here: RoutingConfig.with_defaults fills it from the preset first.")


def _check_indices(
    name: str, indices: list[int], depth: int | None, what: str, allow_empty: bool = False
) -> None:
    if len(indices) == 0 and not allow_empty:
        raise ValueError(f"{name} is empty: the candidate set must hold at least one layer.")
    bad = [i for i in indices if i < 0 or (depth is not None and i >= depth)]
    if bad:
        valid = "non-negative" if depth is None else f"valid: 0..{depth - 1}"
        raise ValueError(f"{name}={indices} has indices {bad} outside the {what} backbone's depth ({valid}).")
    if sorted(set(indices)) != list(indices):
        raise ValueError(f"{name}={indices} must be strictly increasing without duplicates.")
