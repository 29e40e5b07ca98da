"""FSDP through Accelerate: the recipe's ``fsdp_config`` becomes Accelerate's plugin.

The gradient norm comes from the sharded model (``accelerator.clip_grad_norm_`` calls FSDP's
own ``clip_grad_norm_``, a norm over every rank's shards), also when nothing is clipped: a
plain ``torch.nn.utils.clip_grad_norm_`` would see this rank's shards only.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

import torch

from .base import Engine, _as_float

if TYPE_CHECKING:
    from ..strategy import StrategyPlan


def fsdp_plugin(config: Mapping[str, Any]):
    """Accelerate's FSDP plugin from an accelerate YAML's ``fsdp_config`` (``fsdp_`` prefixes dropped)."""
    from dataclasses import fields

    from accelerate.utils import FullyShardedDataParallelPlugin

    names = {f.name for f in fields(FullyShardedDataParallelPlugin)}
    kwargs = {}
    for key, value in config.items():
        name = key.removeprefix("fsdp_")
        if name in names:
            kwargs[name] = value
    return FullyShardedDataParallelPlugin(**kwargs)


class FSDPEngine(Engine):
    strategies = ("fsdp",)
    distributed_types = ("FSDP",)

    @classmethod
    def accelerator_options(cls, plan: StrategyPlan, trainer_cfg: Any) -> dict[str, Any]:
        options = super().accelerator_options(plan, trainer_cfg)
        options["fsdp_plugin"] = fsdp_plugin(plan.fsdp_config or {})
        return options

    def _unclipped_norm(self, parameters: Iterable[torch.nn.Parameter]) -> float | None:
        return _as_float(self.accelerator.clip_grad_norm_(parameters, float("inf")))
