"""Optimizer and learning-rate schedule from the policy's own parameter groups.

The policy decides the groups (``get_optim_params()``: a list of ``{"params", "lr",
"name", ...}`` dicts, or plain parameters for one group); the optimizer config
(``--optimizer.*``, the policy preset by default: AdamW (0.9, 0.95), eps 1e-8, weight
decay 1e-8, clip 1.0 for both paper policies) supplies everything a group does not set.
The schedule multiplies every group's own rate, so the groups keep the policy's learning
rates once warmup ends (``layerroute_warmup_constant`` for pi0.5,
``layerroute_warmup_cosine`` for StarVLA, see :mod:`lerobot_layerroute.policies.lr_schedules`).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch
from lerobot.optim import LRSchedulerConfig, OptimizerConfig

from .errors import TrainerSetupError


def policy_param_groups(policy: torch.nn.Module) -> list[dict[str, Any]]:
    """The policy's parameter groups, each named, every trainable parameter in exactly one."""
    raw = policy.get_optim_params() if hasattr(policy, "get_optim_params") else policy.parameters()
    if isinstance(raw, dict):
        raise TrainerSetupError(
            f"{type(policy).__name__}.get_optim_params() returned a dict (several optimizers or "
            "name-based groups); lerobot-layerroute-train expects a list of parameter groups."
        )
    items = list(raw)
    if items and not isinstance(items[0], dict):
        items = [{"params": items}]
    groups: list[dict[str, Any]] = []
    seen: dict[int, str] = {}
    for i, group in enumerate(items):
        group = dict(group)
        group["params"] = [p for p in group["params"] if p.requires_grad]
        group.setdefault("name", f"group{i}")
        for p in group["params"]:
            if id(p) in seen:
                raise TrainerSetupError(
                    f"A parameter is in both groups {seen[id(p)]!r} and {group['name']!r} of "
                    f"{type(policy).__name__}.get_optim_params()."
                )
            seen[id(p)] = group["name"]
        groups.append(group)
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and id(p) not in seen]
    if missing:
        raise TrainerSetupError(
            f"{len(missing)} trainable parameter(s) of {type(policy).__name__} are in no parameter group "
            f"(first: {missing[:3]}); get_optim_params() must cover every trainable parameter."
        )
    return [g for g in groups if g["params"]]


def build_optimizer(policy: torch.nn.Module, optimizer_cfg: OptimizerConfig) -> torch.optim.Optimizer:
    optimizer = optimizer_cfg.build(policy_param_groups(policy))
    if isinstance(optimizer, dict):
        raise TrainerSetupError(
            f"optimizer type {optimizer_cfg.type!r} builds several optimizers; use a single-optimizer config."
        )
    return optimizer


def build_scheduler(
    optimizer: torch.optim.Optimizer, scheduler_cfg: LRSchedulerConfig | None, num_training_steps: int
) -> torch.optim.lr_scheduler.LRScheduler | None:
    return None if scheduler_cfg is None else scheduler_cfg.build(optimizer, num_training_steps)


def group_learning_rates(param_groups: Iterable[dict[str, Any]]) -> dict[str, float]:
    """``{"lr/<group name>": lr}`` for every group (what is logged each step)."""
    return {f"lr/{g.get('name', f'group{i}')}": float(g["lr"]) for i, g in enumerate(param_groups)}
