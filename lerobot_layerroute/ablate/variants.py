"""The rows of the paper's ablation tables, as the policies' existing ``RoutingConfig`` switches.

Every variant is three flags of ``lerobot-layerroute-train``: ``--policy.routing.router``,
``--policy.routing.reread`` and ``--policy.routing.route`` (:mod:`lerobot_layerroute.routing.config`);
nothing else differs between the rows of a table. Variants with the same switches share one
run (``run_name``): Table 7's "current-state route" is Table 6's "full" and both tables'
static rows are the same training run, so studies of both tables in one ``--output_dir``
train each configuration once.

Tables (:data:`TABLES`):

* ``components`` (Table 6): static interface, VLM router only, action-state reread only,
  VLM router + action-state reread.
* ``route-controls`` (Table 7): the original static interface (the reference of Δ), uniform,
  forced shallow / middle / deep, action-independent query, current-state route. Every routed
  row keeps the action-state reread (App. "Routing-Policy Controls").
* ``route-controls-supp`` (App. Table 11): static, static mixture (no action reread),
  initial-state route, current-state route.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the routing package imports torch: loaded only to validate
    from lerobot_layerroute.routing.config import RoutingConfig

#: The reference row of every Δ column.
REFERENCE = "static"


@dataclass(frozen=True)
class Variant:
    """One table row: its name, the paper's label and the routing switches it trains with."""

    name: str
    label: str
    router: bool
    reread: bool
    route: str = "current"

    @property
    def switches(self) -> dict[str, object]:
        return {"router": self.router, "reread": self.reread, "route": self.route}

    @property
    def run_name(self) -> str:
        """The run directory shared by every variant with these switches."""
        for name, variant in VARIANTS.items():
            if variant.switches == self.switches:
                return name
        return self.name

    @property
    def routed(self) -> bool:
        """Has router weights to analyse (``routing.router=true``)."""
        return self.router

    def train_flags(self) -> list[str]:
        """The ``lerobot-layerroute-train`` flags of this row."""
        return [
            f"--policy.routing.router={str(self.router).lower()}",
            f"--policy.routing.reread={str(self.reread).lower()}",
            f"--policy.routing.route={self.route}",
        ]

    def routing_config(self) -> RoutingConfig:
        """The switches as a ``RoutingConfig`` (raises on an unknown route)."""
        from lerobot_layerroute.routing.config import RoutingConfig

        return RoutingConfig(router=self.router, reread=self.reread, route=self.route)


def _component(name: str, label: str, router: bool, reread: bool) -> Variant:
    return Variant(name, label, router=router, reread=reread)


def _routed(name: str, label: str, route: str, reread: bool = True) -> Variant:
    return Variant(name, label, router=True, reread=reread, route=route)


#: Every variant by name: the one variant table (issue 22); the first four are Table 6's components.
VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        _component("static", "static interface", router=False, reread=False),
        _component("router-only", "VLM router only", router=True, reread=False),
        _component("reread-only", "action-state reread only", router=False, reread=True),
        _component("full", "VLM router + action-state reread", router=True, reread=True),
        _routed("uniform", "uniform route", "uniform"),
        _routed("shallow", "forced shallow route", "shallow"),
        _routed("middle", "forced middle route", "middle"),
        _routed("deep", "forced deep route", "deep"),
        _routed("independent", "action-independent query", "independent"),
        _routed("current", "current-state route", "current"),
        _routed("initial", "initial-state route", "initial"),
        _routed("static-mixture", "static mixture (no action reread)", "static_mixture", reread=False),
    )
}


#: Table 6's component variants as ``RoutingConfig`` switches (``lerobot-layerroute-bench --variant``),
#: in the bench's order; derived from :data:`VARIANTS`.
COMPONENT_SWITCHES: dict[str, dict[str, bool]] = {
    name: {"router": VARIANTS[name].router, "reread": VARIANTS[name].reread}
    for name in ("static", "reread-only", "router-only", "full")
}


@dataclass(frozen=True)
class Table:
    name: str
    title: str
    rows: tuple[str, ...]
    #: Row labels that differ from :attr:`Variant.label` in this table.
    labels: dict[str, str]

    def label(self, variant: str) -> str:
        return self.labels.get(variant, VARIANTS[variant].label)


TABLES: dict[str, Table] = {
    "components": Table(
        "components",
        "Table 6: component ablations",
        ("static", "router-only", "reread-only", "full"),
        {},
    ),
    "route-controls": Table(
        "route-controls",
        "Table 7: routing-policy controls",
        ("static", "uniform", "shallow", "middle", "deep", "independent", "current"),
        {"static": "original static interface"},
    ),
    "route-controls-supp": Table(
        "route-controls-supp",
        "App. Table 11: routing and component controls",
        ("static", "static-mixture", "initial", "current"),
        {"static": "original static interface"},
    ),
}


def resolve_table(table: str | None, variants: Sequence[str] = ()) -> Table:
    """The :class:`Table` of ``--table`` or of an explicit ``--variants`` list (clear errors)."""
    if variants and table:
        raise ValueError("Give either --table or --variants, not both.")
    if variants:
        unknown = [v for v in variants if v not in VARIANTS]
        if unknown:
            raise ValueError(
                f"Unknown variant(s) {', '.join(unknown)}; expected some of {', '.join(VARIANTS)}."
            )
        if len(set(variants)) != len(variants):
            raise ValueError(f"--variants lists a variant twice: {', '.join(variants)}.")
        return Table("custom", "Ablation", tuple(variants), {})
    name = table or "components"
    if name not in TABLES:
        # ``--table=static,full`` is accepted as an explicit list.
        if "," in name:
            return resolve_table(None, [v.strip() for v in name.split(",") if v.strip()])
        raise ValueError(
            f"Unknown --table={name!r}; expected one of {', '.join(TABLES)} (or --variants=a,b,...)."
        )
    return TABLES[name]


def check_routes() -> None:
    """Every variant's route is a rule of ``RoutingConfig`` (guards against a renamed rule)."""
    from lerobot_layerroute.routing.config import ROUTE_RULES

    for v in VARIANTS.values():
        if v.route not in ROUTE_RULES:
            raise ValueError(
                f"Variant {v.name!r} uses route {v.route!r}, not one of {', '.join(ROUTE_RULES)}."
            )
