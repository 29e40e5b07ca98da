"""Learning-rate schedules of the paper, as LeRobot scheduler configs."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from lerobot.optim.schedulers import LRSchedulerConfig
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR


def scaled_warmup(num_warmup_steps: int, reference_steps: int, num_training_steps: int) -> int:
    """Warmup length for a run of ``num_training_steps`` (scaled down like LeRobot's presets)."""
    if reference_steps > 0 and num_training_steps < reference_steps:
        return int(num_warmup_steps * num_training_steps / reference_steps)
    return num_warmup_steps


def warmup_factor(step: int, warmup: int) -> float:
    """Linear warmup from 1/(w+1) at step 0 to 1 at step w (LeRobot's pi0 warmup shape)."""
    if warmup <= 0 or step >= warmup:
        return 1.0
    start = 1.0 / (warmup + 1)
    return start + (1.0 - start) * step / warmup


@LRSchedulerConfig.register_subclass("layerroute_warmup_constant")
@dataclass
class ScaledWarmupConstantSchedulerConfig(LRSchedulerConfig):
    """Linear warmup then constant (the paper's pi0.5 schedule: 5K warmup at 30K steps).

    Shorter runs scale the warmup by ``num_training_steps / reference_steps``. Applies
    the same factor to every parameter group, so per-group learning rates keep their ratio.
    """

    num_warmup_steps: int = 5_000
    reference_steps: int = 30_000

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LambdaLR:
        warmup = scaled_warmup(self.num_warmup_steps, self.reference_steps, num_training_steps)
        return LambdaLR(optimizer, lambda step: warmup_factor(step, warmup), -1)


def warmup_cosine_factor(
    step: int, warmup: int, num_training_steps: int, base_lr: float, min_lr: float
) -> float:
    """Multiplier of ``base_lr`` at ``step``: linear warmup from 0, then cosine to ``min_lr``.

    ``lr(t) = base_lr * t / W`` for ``t < W``; afterwards
    ``lr(t) = min_lr + (base_lr - min_lr) * (1 + cos(pi * (t - W) / (T - W))) / 2``, held at
    ``min_lr`` from ``t = T`` on (``W`` warmup steps, ``T`` training steps).
    """
    if warmup > 0 and step < warmup:
        return step / warmup
    if base_lr <= 0.0:
        return 1.0
    progress = min(1.0, (step - warmup) / max(1, num_training_steps - warmup))
    floor = min_lr / base_lr
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


@LRSchedulerConfig.register_subclass("layerroute_warmup_cosine")
@dataclass
class ScaledWarmupCosineSchedulerConfig(LRSchedulerConfig):
    """Linear warmup then cosine decay to ``min_lr`` (the paper's StarVLA schedule).

    5K warmup steps, then a half cosine from every group's own learning rate down to the
    absolute ``min_lr`` (1e-7) at the last step (§5.1, App. "Optimization details"). Each
    parameter group decays to the same floor, so the groups' ratio is kept during warmup and
    closes towards 1 at the end. Shorter runs scale the warmup by
    ``num_training_steps / reference_steps``, like :class:`ScaledWarmupConstantSchedulerConfig`.
    """

    num_warmup_steps: int = 5_000
    reference_steps: int = 30_000
    min_lr: float = 1e-7

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LambdaLR:
        warmup = scaled_warmup(self.num_warmup_steps, self.reference_steps, num_training_steps)
        lambdas = [
            functools.partial(
                warmup_cosine_factor,
                warmup=warmup,
                num_training_steps=num_training_steps,
                base_lr=group.get("initial_lr", group["lr"]),
                min_lr=self.min_lr,
            )
            for group in optimizer.param_groups
        ]
        return LambdaLR(optimizer, lambdas, -1)
