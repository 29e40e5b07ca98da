"""The engine interface, with Accelerate's default path (what single-process and DDP runs use).

An engine owns the parts of one optimisation step that differ between engines: the backward
pass (:meth:`Engine.backward`), the gradient norm and clipping (:meth:`Engine.clip_gradients`),
whether the update was applied (:meth:`Engine.check_applied`), the optimizer and schedule step
(:meth:`Engine.step`) and a skipped step (:meth:`Engine.skip_step`); and its own set-up: the
:class:`accelerate.Accelerator` options (:meth:`Engine.accelerator_options`), the check of the
launched world (:meth:`Engine.check_world`) and the facts it records (:meth:`Engine.describe`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any

import torch

from ..errors import RecipeError

if TYPE_CHECKING:
    from accelerate import Accelerator

    from ..strategy import StrategyPlan


def broadcast_module_(module: torch.nn.Module) -> None:
    """Copy rank 0's parameters and buffers to every rank (identical start, whatever the seeds)."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return
    with torch.no_grad():
        for tensor in [*module.parameters(), *module.buffers()]:
            dist.broadcast(tensor.data, src=0)


def _as_float(norm: Any) -> float | None:
    if norm is None:
        return None
    return float(norm.item() if isinstance(norm, torch.Tensor) else norm)


class Engine:
    """What the loop asks of an engine; the defaults are Accelerate's own path."""

    #: The strategy names of :class:`~..strategy.StrategyPlan` this engine runs.
    strategies: tuple[str, ...] = ()
    #: Accelerate's ``distributed_type`` names this engine may run under.
    distributed_types: tuple[str, ...] = ()

    def __init__(self, plan: StrategyPlan, accelerator: Accelerator) -> None:
        self.plan = plan
        self.accelerator = accelerator

    # ------------------------------------------------------------- set-up
    @classmethod
    def accelerator_options(cls, plan: StrategyPlan, trainer_cfg: Any) -> dict[str, Any]:
        """Keyword arguments of :class:`accelerate.Accelerator` besides precision and accumulation."""
        return {"kwargs_handlers": [], "cpu": plan.cpu}

    @classmethod
    def create(cls, plan: StrategyPlan, trainer_cfg: Any) -> Engine:
        """Build the :class:`accelerate.Accelerator` that realises ``plan``, and the engine on it."""
        from accelerate import Accelerator

        accelerator = Accelerator(
            mixed_precision=plan.mixed_precision,
            gradient_accumulation_steps=plan.gradient_accumulation_steps,
            step_scheduler_with_optimizer=False,
            **cls.accelerator_options(plan, trainer_cfg),
        )
        return cls(plan, accelerator)

    def check_world(self) -> None:
        """Assert that the launched world is the one the plan was resolved for."""
        import torch.distributed as dist

        plan, acc = self.plan, self.accelerator
        actual = acc.num_processes
        group = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
        if group != actual:
            raise RecipeError(
                f"Accelerate reports {actual} process(es) but the process group has {group}: the strategy "
                f"({plan.strategy}) was not set up for this launcher."
            )
        if actual != plan.world_size:
            raise RecipeError(
                f"The recipe ({plan.recipe}) expects {plan.world_size} process(es) but {actual} were launched. "
                f"Launch with `accelerate launch --config_file {plan.recipe} ...` (note: `accelerate launch --cpu` "
                "always starts a single process)."
            )
        dtype = str(acc.distributed_type).split(".")[-1]
        if dtype not in self.distributed_types:
            raise RecipeError(f"Planned strategy {plan.strategy} but Accelerate set up {dtype}.")

    def describe(self, model: Any, optimizer: Any) -> dict[str, Any]:
        """Facts about the running engine (for the log and the runtime record)."""
        import torch.distributed as dist

        acc = self.accelerator
        return {
            "distributed_type": str(acc.distributed_type).split(".")[-1],
            "num_processes": acc.num_processes,
            "process_group_world_size": dist.get_world_size() if dist.is_initialized() else 1,
            "backend": dist.get_backend() if dist.is_initialized() else None,
            "mixed_precision": acc.mixed_precision,
            "model_numel": sum(p.numel() for p in acc.unwrap_model(model).parameters()),
            "optimizer": type(getattr(optimizer, "optimizer", optimizer)).__name__,
        }

    # --------------------------------------------------------------- step
    def backward(self, loss: torch.Tensor, will_skip: Callable[[], bool]) -> None:
        """``accelerator.backward(loss)``; ``will_skip()`` says whether this rank already knows
        the step must be skipped (asked only by engines that step inside backward)."""
        self.accelerator.backward(loss)

    def clip_gradients(self, parameters: Iterable[torch.nn.Parameter]) -> float | None:
        """Clip to the plan's ``grad_clip_norm`` (0: no clipping) and return the gradient norm."""
        clip = self.plan.grad_clip_norm
        if clip > 0:
            return _as_float(self.accelerator.clip_grad_norm_(parameters, clip))
        return self._unclipped_norm(parameters)

    def _unclipped_norm(self, parameters: Iterable[torch.nn.Parameter]) -> float | None:
        acc = self.accelerator
        if getattr(acc, "scaler", None) is not None:
            acc.unscale_gradients()  # read the true norm (and record the scaler's inf checks)
        return _as_float(torch.nn.utils.clip_grad_norm_(parameters, float("inf")))

    def applied(self) -> bool:
        """Whether this rank's engine already applied the update (engines that step inside backward)."""
        return True

    def verify_skip(self, counts: Sequence[int], applied: bool, reasons: str, step: int) -> None:
        """Called once the ranks agreed on ``counts`` (see :mod:`..nonfinite`), ``reasons`` their
        description; raises where the engine applied an update the ranks decided to skip."""

    def step(self, optimizer: Any, scheduler: Any | None) -> None:
        """The optimizer step, then the schedule's."""
        optimizer.step()
        if scheduler is not None:
            scheduler.step()

    def skip_step(self) -> None:
        """No optimizer, schedule or EMA step (the caller zeroes the gradients); a GradScaler's
        scale is updated as usual (the inf checks of this step's unscale_ lower it)."""
        scaler = getattr(self.accelerator, "scaler", None)
        if scaler is not None and scaler.is_enabled():
            scaler.update()
