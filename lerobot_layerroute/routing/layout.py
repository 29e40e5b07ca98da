"""Where a routed backbone routes and rereads: the one description both policies give.

A policy's ``routing_layout()`` answers with a :class:`RoutingLayout`; diagnostics, bench
and the demo read it instead of a policy's modules. Site indices are the keys the
:class:`~.recorder.RoutingRecorder` records under (pi0.5: expert layer; StarVLA-pi: DiT
block). VLM states are named by boundary, the Hugging Face way (:mod:`.memory`).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RouterSite:
    """One router site (§4.1): the VLM states it mixes, in candidate order."""

    index: int
    #: Boundary ``h`` (``hidden_states[h]``) of each candidate.
    boundaries: tuple[int, ...]
    #: Memory slot (V1 = 0) of each candidate; the forced routes and the bins use them.
    slots: tuple[int, ...]


@dataclass(frozen=True)
class RereadSite:
    """One Action-State Reread site (§4.2): initial state, these retained layers, current state."""

    index: int
    retained_layers: tuple[int, ...]


@dataclass(frozen=True)
class RoutingLayout:
    """Every router and reread site of a routed policy and the VLM memory they read."""

    policy_type: str
    #: VLM layers ("after layer n") whose outputs form the memory slots V1, V2, ...
    vlm_layers: tuple[int, ...]
    routers: tuple[RouterSite, ...]
    rereads: tuple[RereadSite, ...]

    @property
    def num_slots(self) -> int:
        return len(self.vlm_layers)

    @property
    def router_sites(self) -> list[int]:
        return [site.index for site in self.routers]

    @property
    def reread_sites(self) -> list[int]:
        return [site.index for site in self.rereads]
