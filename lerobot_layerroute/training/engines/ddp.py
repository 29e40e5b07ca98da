"""One process, or DDP through Accelerate (gloo on CPU-only hosts, NCCL on GPUs).

Accelerate's default path does the whole step; what is DDP's own are the
:class:`torch.nn.parallel.DistributedDataParallel` options: ``--trainer.ddp_find_unused_parameters``
and ``--trainer.ddp_gradient_as_bucket_view`` (gradients as views into the all-reduce buckets:
one copy of the gradients less, issue 23's 80 GB fit).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .base import Engine

if TYPE_CHECKING:
    from ..strategy import StrategyPlan


class DDPEngine(Engine):
    strategies = ("single", "ddp")
    distributed_types = ("NO", "MULTI_GPU", "MULTI_CPU", "MULTI_XPU", "MULTI_NPU", "MULTI_MLU", "MULTI_HPU")

    @classmethod
    def accelerator_options(cls, plan: StrategyPlan, trainer_cfg: Any) -> dict[str, Any]:
        from accelerate.utils import DistributedDataParallelKwargs

        options = super().accelerator_options(plan, trainer_cfg)
        options["kwargs_handlers"].append(
            DistributedDataParallelKwargs(
                find_unused_parameters=trainer_cfg.ddp_find_unused_parameters,
                gradient_as_bucket_view=trainer_cfg.ddp_gradient_as_bucket_view,
            )
        )
        return options

    def check_world(self) -> None:
        super().check_world()
        dtype = str(self.accelerator.distributed_type).split(".")[-1]
        if (self.plan.strategy == "single") != (dtype == "NO"):
            from ..errors import RecipeError

            raise RecipeError(f"Planned strategy {self.plan.strategy} but Accelerate set up {dtype}.")
