"""Router bins, depth groups and slot labels of the routing diagnostics.

App. "Routing Diagnostics": the 18 cross-attention router sites of StarVLA-pi, keyed by
their **zero-based DiT block index**, fall into six bins of three consecutive sites,
E1..L2; adjacent bins merge into the early / middle / late groups of the MDS.

pi0.5 routes at each of its 18 expert layers (sites 0..17), and its *online causal* memory
gives each site its own candidate count ``K_s`` (one candidate at layer 0, six at layer 17).
Distributions of different supports cannot be averaged index by index, so every site's
weights are first mapped onto the six memory slots V1..V6 (:func:`to_slots`, with the
per-site slot label of each candidate from :func:`lerobot_layerroute.routing.boundary_slot`):
the weights of candidates sharing a slot add up and slots a site cannot read get 0. The
slot distributions, all of length 6, are then averaged as for StarVLA.

Because of the causal memory an early pi0.5 bin is concentrated on the first slots even
under uniform routing, so the reports measure each bin against
:meth:`BinLayout.uniform_dist` (uniform routing over the candidates available in it, the
bin at initialisation) rather than against uniform over all six slots.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lerobot_layerroute.routing.memory import boundary_slot, online_causal_boundaries

from .stats import as_array

#: Names of the six router bins, in network order.
BIN_NAMES: tuple[str, ...] = ("E1", "E2", "M1", "M2", "L1", "L2")

#: Early / middle / late groups of adjacent bins (§6, MDS).
GROUPS: dict[str, tuple[str, ...]] = {
    "early": ("E1", "E2"),
    "middle": ("M1", "M2"),
    "late": ("L1", "L2"),
}

#: Number of VLM memory slots V1..V6.
NUM_SLOTS = 6

#: Row labels of the slots.
SLOT_NAMES: tuple[str, ...] = tuple(f"V{n}" for n in range(1, NUM_SLOTS + 1))

#: StarVLA-pi router bins by zero-based DiT block index (App. "Routing Diagnostics").
STARVLA_BINS: dict[str, tuple[int, ...]] = {
    "E1": (0, 2, 4),
    "E2": (6, 8, 10),
    "M1": (12, 14, 16),
    "M2": (18, 20, 22),
    "L1": (24, 26, 28),
    "L2": (30, 32, 34),
}


@dataclass(frozen=True)
class BinLayout:
    """Which router sites form each bin, how bins group, and how candidates map to slots.

    ``slots[site]`` lists the zero-based slot (V1 = 0) of each of that site's candidates, in
    candidate order. Sites without an entry must have exactly ``num_slots`` candidates,
    read as V1..V6 in order (StarVLA: every site reads the same six-state bank).
    """

    bins: dict[str, tuple[int, ...]]
    groups: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(GROUPS))
    slots: dict[int, tuple[int, ...]] = field(default_factory=dict)
    num_slots: int = NUM_SLOTS
    name: str = ""

    def __post_init__(self) -> None:
        seen: dict[int, str] = {}
        for b, sites in self.bins.items():
            if len(sites) == 0:
                raise ValueError(f"Bin {b!r} has no sites.")
            for s in sites:
                if s in seen:
                    raise ValueError(f"Site {s} is in both bins {seen[s]!r} and {b!r}.")
                seen[s] = b
        for g, members in self.groups.items():
            missing = [b for b in members if b not in self.bins]
            if missing:
                raise ValueError(f"Group {g!r} names unknown bins {missing}.")
        for s, labels in self.slots.items():
            bad = [k for k in labels if not 0 <= k < self.num_slots]
            if bad:
                raise ValueError(f"Site {s} has slot labels {bad} outside 0..{self.num_slots - 1}.")

    @property
    def bin_names(self) -> list[str]:
        return list(self.bins)

    @property
    def sites(self) -> list[int]:
        return [s for sites in self.bins.values() for s in sites]

    @property
    def slot_names(self) -> list[str]:
        return [f"V{n}" for n in range(1, self.num_slots + 1)]

    def site_slots(self, site: int, num_candidates: int) -> tuple[int, ...]:
        """Slot label of each candidate of ``site`` (identity when the layout has none)."""
        if site in self.slots:
            labels = self.slots[site]
            if len(labels) != num_candidates:
                raise ValueError(
                    f"Site {site} has {num_candidates} candidates but {len(labels)} slot labels."
                )
            return labels
        if num_candidates != self.num_slots:
            raise ValueError(
                f"Site {site} has {num_candidates} candidates, not {self.num_slots}; give its slot "
                "labels (BinLayout.slots or aggregate_routing(slots=...)) to map it onto V1..V6."
            )
        return tuple(range(self.num_slots))

    def bin_support(self, bin_name: str) -> list[int]:
        """Slots readable by at least one site of the bin (all slots for unlabelled sites)."""
        support: set[int] = set()
        for s in self.bins[bin_name]:
            if s in self.slots:
                support.update(self.slots[s])
            else:
                support.update(range(self.num_slots))
        return sorted(support)

    def availability(self) -> np.ndarray:
        """``[slots, bins]`` booleans: whether some site of the bin can read the slot.

        False cells are structurally unavailable (pi0.5's online causal memory: V2..V6 are not
        yet written when E1 routes), not measured zeros; heatmaps mark them ``n/a`` (issue 22).
        """
        out = np.zeros((self.num_slots, len(self.bins)), dtype=bool)
        for j, b in enumerate(self.bins):
            out[self.bin_support(b), j] = True
        return out

    def uniform_dist(self, bin_name: str, num_candidates: Mapping[int, int] | None = None) -> np.ndarray:
        """The bin's slot distribution when every site routes uniformly over its candidates.

        This is the bin at initialisation (the routers' queries start at zero): site ``s``
        gives ``1 / K_s`` to each of its ``K_s`` candidates, mapped onto the slots as in
        :func:`to_slots`, and the bin averages its sites as the report does. ``K_s`` is the
        number of slot labels of the site (``num_slots`` for unlabelled sites) unless
        ``num_candidates`` gives it. Every StarVLA bin gives uniform over V1..V6; a pi0.5
        bin mixes its sites' causal memories (E1 of the paper's layout: all mass on V1).
        """
        counts = dict(num_candidates or {})
        dists = []
        for s in self.bins[bin_name]:
            k = counts.get(s, len(self.slots[s]) if s in self.slots else self.num_slots)
            dists.append(to_slots(np.full(k, 1.0 / k), self.site_slots(s, k), self.num_slots))
        mean = np.mean(dists, axis=0)
        return mean / mean.sum()

    def with_slots(self, slots: Mapping[int, Sequence[int]] | None) -> BinLayout:
        """A copy whose slot labels are updated by ``slots`` (``None`` keeps them)."""
        if not slots:
            return self
        merged = {**self.slots, **{int(s): tuple(int(k) for k in v) for s, v in slots.items()}}
        return BinLayout(self.bins, dict(self.groups), merged, self.num_slots, self.name)


def as_layout(
    bins: BinLayout | Mapping[str, Sequence[int]], slots: Mapping[int, Sequence[int]] | None = None
) -> BinLayout:
    """A :class:`BinLayout` from a layout or a plain ``{bin: sites}`` mapping.

    A plain mapping keeps the default early/middle/late groups when it has the bins E1..L2,
    and no groups (no JS/MDS) otherwise.
    """
    if isinstance(bins, BinLayout):
        return bins.with_slots(slots)
    plain = {str(b): tuple(int(s) for s in sites) for b, sites in bins.items()}
    groups = dict(GROUPS) if all(b in plain for g in GROUPS.values() for b in g) else {}
    return BinLayout(plain, groups).with_slots(slots)


def starvla_layout() -> BinLayout:
    """StarVLA-pi: 18 cross-attention sites (even DiT blocks 0..34), six slots each."""
    return BinLayout(dict(STARVLA_BINS), dict(GROUPS), {}, NUM_SLOTS, "starvla")


def consecutive_bins(sites: Sequence[int], names: Sequence[str] = BIN_NAMES) -> dict[str, tuple[int, ...]]:
    """Split ``sites`` (in network order) into ``len(names)`` equal consecutive bins."""
    sites = list(sites)
    if len(sites) % len(names):
        raise ValueError(f"{len(sites)} sites do not split into {len(names)} equal bins.")
    per = len(sites) // len(names)
    return {n: tuple(sites[i * per : (i + 1) * per]) for i, n in enumerate(names)}


def pi05_site_slots(stored_layers: Sequence[int], depth: int) -> dict[int, tuple[int, ...]]:
    """Slot label of every candidate of every pi0.5 expert layer (online causal memory).

    Uses the same candidate rule and slot labels as the policy
    (:func:`online_causal_boundaries`, :func:`boundary_slot`), so candidate ``i`` of site
    ``s`` here is candidate ``i`` of the recorded ``alpha[s]``.
    """
    return {
        s: tuple(boundary_slot(stored_layers, h) for h in online_causal_boundaries(stored_layers, s))
        for s in range(depth)
    }


def pi05_layout(stored_layers: Sequence[int], depth: int) -> BinLayout:
    """pi0.5: expert layers ``0..depth-1`` in six consecutive bins ({0,1,2}, {3,4,5}, ... for 18).

    Sites carry their online-memory slot labels (:func:`pi05_site_slots`); early sites see
    only the first slots, so early bins are structurally concentrated (see
    :meth:`BinLayout.bin_support` and ``RoutingReport.bin_support``).
    """
    if len(stored_layers) != NUM_SLOTS:
        raise ValueError(f"pi0.5 diagnostics need {NUM_SLOTS} stored VLM layers, got {len(stored_layers)}.")
    return BinLayout(
        consecutive_bins(range(depth)), dict(GROUPS), pi05_site_slots(stored_layers, depth), NUM_SLOTS, "pi05"
    )


def layout_from_routing(routing: Any) -> BinLayout:
    """The bins of a policy's ``routing_layout()`` (a :class:`~lerobot_layerroute.routing.RoutingLayout`).

    With six memory slots and a site count divisible by six, the router sites in network
    order form the paper's six bins E1..L2 (StarVLA-pi's 18 sites give :data:`STARVLA_BINS`,
    pi0.5's 18 layers {0,1,2}, {3,4,5}, ...); otherwise every site is its own bin (no groups).
    Each site keeps its candidates' slot labels.
    """
    sites = routing.router_sites
    if not sites:
        raise ValueError(f"The {routing.policy_type} configuration has no router sites to bin.")
    slots = {s.index: tuple(s.slots) for s in routing.routers}
    name = routing.policy_type.removesuffix("_layerroute")
    if routing.num_slots == NUM_SLOTS and len(sites) % len(BIN_NAMES) == 0:
        return BinLayout(consecutive_bins(sites), dict(GROUPS), slots, NUM_SLOTS, name)
    return BinLayout({f"S{s}": (s,) for s in sites}, {}, slots, routing.num_slots, name)


def to_slots(weights: Any, labels: Sequence[int], num_slots: int = NUM_SLOTS) -> np.ndarray:
    """Map weights ``[..., K_s]`` over a site's candidates onto ``[..., num_slots]`` slots.

    Candidate ``i`` adds its weight to slot ``labels[i]``; slots no candidate maps to get 0.
    Total mass is preserved, so a distribution stays a distribution.
    """
    arr = as_array(weights)
    labels = [int(k) for k in labels]
    if arr.shape[-1] != len(labels):
        raise ValueError(f"Got {arr.shape[-1]} candidates but {len(labels)} slot labels.")
    if any(not 0 <= k < num_slots for k in labels):
        raise ValueError(f"Slot labels {labels} outside 0..{num_slots - 1}.")
    out = np.zeros((*arr.shape[:-1], num_slots), dtype=np.float64)
    for i, k in enumerate(labels):
        out[..., k] += arr[..., i]
    return out
