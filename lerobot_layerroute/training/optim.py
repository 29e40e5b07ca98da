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

#: ``torch.optim.AdamW``'s keyword arguments of each ``--trainer.adamw_implementation``
#: (issue 23): ``foreach`` (PyTorch's default on a GPU) keeps temporaries of a parameter
#: group's size during the step, ``fused`` (one kernel per group, on CUDA and the CPU) none,
#: ``for_loop`` one parameter's at a time. The update is the same.
ADAMW_IMPLEMENTATIONS: dict[str, dict[str, bool]] = {
    "foreach": {"foreach": True},
    "fused": {"fused": True},
    "for_loop": {"foreach": False},
}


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


def adamw_kwargs(implementation: str) -> dict[str, bool]:
    """The ``torch.optim.AdamW`` keyword arguments of ``implementation`` (:data:`ADAMW_IMPLEMENTATIONS`)."""
    if implementation not in ADAMW_IMPLEMENTATIONS:
        raise TrainerSetupError(
            f"--trainer.adamw_implementation={implementation!r} is not one of "
            f"{', '.join(ADAMW_IMPLEMENTATIONS)}."
        )
    return dict(ADAMW_IMPLEMENTATIONS[implementation])


def _without_implementation(options: dict[str, Any]) -> dict[str, Any]:
    # torch >= 2.9 records Adam's ``decoupled_weight_decay`` in AdamW's defaults; AdamW sets it itself.
    return {k: v for k, v in options.items() if k not in ("foreach", "fused", "decoupled_weight_decay")}


def build_optimizer(
    policy: torch.nn.Module, optimizer_cfg: OptimizerConfig, adamw_implementation: str | None = None
) -> torch.optim.Optimizer:
    """The optimizer of ``optimizer_cfg`` over the policy's groups; an AdamW in
    ``adamw_implementation`` (None: PyTorch's choice for the device)."""
    optimizer = optimizer_cfg.build(policy_param_groups(policy))
    if adamw_implementation is not None and type(optimizer) is torch.optim.AdamW:
        chosen = adamw_kwargs(adamw_implementation)  # rebuilt: AdamW checks its implementation when built
        try:
            optimizer = torch.optim.AdamW(
                [_without_implementation(g) for g in optimizer.param_groups],
                **_without_implementation(optimizer.defaults),
                **chosen,
            )
        except RuntimeError as e:  # e.g. fused=True on a device without a fused AdamW
            raise TrainerSetupError(
                f"--trainer.adamw_implementation={adamw_implementation} is not available here: {e} "
                "Use --trainer.adamw_implementation=foreach or for_loop."
            ) from e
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
