"""DeepSpeed ZeRO through Accelerate: the engine steps (and clips) inside ``backward()``.

The plan's DeepSpeed config (every ``"auto"`` filled in) becomes Accelerate's
``DeepSpeedPlugin``. On a CPU-only host Accelerate's DeepSpeed branch lets DeepSpeed create
the process group but, with no device backend known for CPU, leaves ``state.backend`` unset
and then reports ``num_processes=1`` on every rank (each rank believes it is the main
process); ``InitProcessGroupKwargs(backend="gloo")`` makes it initialise with gloo and report
the real world size, so ZeRO runs through Accelerate on CPU ranks as well.

A skipped step (:mod:`..nonfinite`) cannot wait for the ranks' agreement: DeepSpeed steps
inside the last micro-batch's backward. A rank that already knows the step is bad makes that
loss NaN, and DeepSpeed's own overflow check (a global gradient norm every rank shares;
``bf16.check_grad_overflow``) skips the update, clears the gradients and leaves its schedule
alone on every rank; :meth:`DeepSpeedEngine.verify_skip` then checks that it did.
"""

from __future__ import annotations

import contextlib
import copy
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

import torch

from ..errors import NonFiniteTrainingError
from .base import Engine, _as_float

if TYPE_CHECKING:
    from ..strategy import StrategyPlan


@contextlib.contextmanager
def _env_without(*names: str) -> Iterator[None]:
    saved = {n: os.environ.pop(n) for n in names if n in os.environ}
    try:
        yield
    finally:
        os.environ.update(saved)


class DeepSpeedEngine(Engine):
    strategies = ("deepspeed",)
    distributed_types = ("DEEPSPEED",)

    @classmethod
    def accelerator_options(cls, plan: StrategyPlan, trainer_cfg: Any) -> dict[str, Any]:
        from accelerate.utils import DeepSpeedPlugin, InitProcessGroupKwargs

        options = super().accelerator_options(plan, trainer_cfg)
        if plan.cpu:
            # See the module docstring: without an explicit backend Accelerate reports one process.
            options["kwargs_handlers"].append(InitProcessGroupKwargs(backend="gloo"))
            os.environ.pop("ACCELERATE_USE_CPU", None)  # it would make Accelerate drop DeepSpeed
            options["cpu"] = False
        # The plan already merged the recipe's fields into one dict; the launcher's record of
        # which fields came from the YAML would only trip accelerate's "config file + fields" check.
        with _env_without("ACCELERATE_CONFIG_DS_FIELDS"):
            options["deepspeed_plugin"] = DeepSpeedPlugin(hf_ds_config=copy.deepcopy(plan.deepspeed_config))
        return options

    @property
    def _engine(self) -> Any:
        return self.accelerator.deepspeed_engine_wrapped.engine

    def describe(self, model: Any, optimizer: Any) -> dict[str, Any]:
        info = super().describe(model, optimizer)
        info.pop("optimizer")
        engine = self._engine
        zero = engine.optimizer
        info["zero_stage"] = int(engine.zero_optimization_stage())
        info["zero_optimizer"] = type(zero).__name__
        partitions = getattr(zero, "single_partition_of_fp32_groups", None)
        if partitions is not None:
            info["optimizer_partition_numel"] = int(sum(p.numel() for p in partitions))
        info["deepspeed_bf16"] = bool(engine.bfloat16_enabled())
        return info

    def backward(self, loss: torch.Tensor, will_skip: Callable[[], bool]) -> None:
        if self.accelerator.sync_gradients and will_skip():
            # DeepSpeed steps inside this backward(): a NaN loss makes its overflow check
            # (a global gradient norm) skip the update on every rank.
            loss = loss * float("nan")
        self.accelerator.backward(loss)

    def clip_gradients(self, parameters: Iterable[torch.nn.Parameter]) -> float | None:
        """DeepSpeed clips inside its step (``gradient_clipping``); this reads the global norm."""
        return _as_float(self.accelerator.clip_grad_norm_(parameters, self.plan.grad_clip_norm))

    def applied(self) -> bool:
        return bool(self._engine.was_step_applied())

    def verify_skip(self, counts: Sequence[int], applied: bool, reasons: str, step: int) -> None:
        if applied and any(counts):
            # Cannot happen while DeepSpeed honours its overflow check (see the module docstring).
            raise NonFiniteTrainingError(
                f"step {step}: {reasons} but DeepSpeed applied the update; "
                "enable its overflow check (bf16.check_grad_overflow) so such steps are skipped."
            )

    def skip_step(self) -> None:
        """Nothing: the engine already skipped (and cleared) inside backward()."""
