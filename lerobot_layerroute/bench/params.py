"""Parameter overhead of LayerRoute at full size, on the ``meta`` device (no weights allocated).

Table 10 reports +3.45% (router-only) and +3.87% (full) for pi0.5 and +0.27% / +0.31% for
StarVLA-pi. "Base" is the whole backbone (pi0.5: PaliGemma incl. SigLIP and the
257,152-token embedding, the Gemma expert and the action/time projections; StarVLA-pi:
Qwen3-VL-4B and the action DiT); "added" is every parameter LayerRoute adds, by component
(``model.routing_parameter_counts()``).
"""

from __future__ import annotations

from dataclasses import dataclass

from .policies import benchmark_module, routing_config


@dataclass(frozen=True)
class ParamOverhead:
    variant: str
    base: int
    added: int
    by_module: dict[str, int]

    @property
    def percent(self) -> float:
        return 100.0 * self.added / self.base


def param_overhead(policy: str, variant: str, preset: str = "full") -> ParamOverhead:
    """Base and added parameters of ``policy`` (e.g. ``pi05``) in a Table 6 ``variant``."""
    model = benchmark_module(policy).meta_model(routing_config(variant), preset=preset)
    by_module = model.routing_parameter_counts()
    added = sum(by_module.values())
    base = sum(p.numel() for p in model.parameters()) - added
    return ParamOverhead(variant, base, added, by_module)
