"""One strategy class per engine, each owning backward / clip / step / skip-step (issue 22, item 4).

The plan (:mod:`..strategy`: recipe -> :class:`~..strategy.StrategyPlan`) names the engine;
:func:`build_engine` builds its :class:`accelerate.Accelerator` and returns the engine the
:class:`~..trainer.Trainer` drives. The loop calls the same methods whatever the engine:

* :mod:`.base`       :class:`Engine`: the interface, with Accelerate's default path
* :mod:`.ddp`        :class:`DDPEngine`: one process, or DDP (``find_unused_parameters``, bucket views)
* :mod:`.deepspeed`  :class:`DeepSpeedEngine`: ZeRO through Accelerate; the engine steps inside backward
* :mod:`.fsdp`       :class:`FSDPEngine`: FSDP through Accelerate; norms from the sharded model
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ..errors import RecipeError
from .base import Engine, broadcast_module_
from .ddp import DDPEngine
from .deepspeed import DeepSpeedEngine
from .fsdp import FSDPEngine

if TYPE_CHECKING:
    from ..strategy import StrategyPlan

#: The engine class of each strategy a plan can name.
ENGINES: dict[str, type[Engine]] = {
    "single": DDPEngine,
    "ddp": DDPEngine,
    "deepspeed": DeepSpeedEngine,
    "fsdp": FSDPEngine,
}


def engine_class(strategy: str) -> type[Engine]:
    try:
        return ENGINES[strategy]
    except KeyError:
        raise RecipeError(f"No engine for strategy {strategy!r}; known: {', '.join(ENGINES)}.") from None


def build_engine(plan: StrategyPlan, trainer_cfg: Any) -> Engine:
    """The engine of ``plan`` with its :class:`accelerate.Accelerator` (``trainer_cfg``: ``--trainer.*``)."""
    return engine_class(plan.strategy).create(plan, trainer_cfg)


__all__ = [
    "ENGINES",
    "DDPEngine",
    "DeepSpeedEngine",
    "Engine",
    "FSDPEngine",
    "broadcast_module_",
    "build_engine",
    "engine_class",
]
