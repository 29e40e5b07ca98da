"""The dry run's memory check: a planned per-GPU peak against the device, and what would fit.

The trainer plans no policy's memory itself. A tool passes a *memory planner*
(``training.cli.main(memory_planner=...)``): ``planner(cfg, plan) -> dict | None`` for a
parsed config and a :class:`~.strategy.StrategyPlan`, returning at least ``peak_bytes``
(one training step's per-GPU peak) and ``required_device_bytes`` (the smallest device that
holds it with the planner's headroom), or None where it has no plan. When the device is
known (``--trainer.device_memory_gib``, else the GPU's) and too small, the settings a run
can change without changing what it optimises are planned too, and the warning names those
that fit: ``--policy.gradient_checkpointing=true`` (LeRobot policies with that flag),
DeepSpeed ZeRO-2, a smaller micro-batch with gradient accumulation keeping the global batch
(first alone, then together).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from .strategy import StrategyPlan

MemoryPlanner = Callable[[Any, StrategyPlan], "dict[str, Any] | None"]
GiB = 2**30
#: How a warning names ZeRO-2 (the recipe that the paper's StarVLA-pi runs use).
ZERO2_SETTING = (
    "DeepSpeed ZeRO-2 (--trainer.recipe=an accelerate recipe with distributed_type: DEEPSPEED, "
    "zero_stage 2, e.g. recipes/accelerate/deepspeed_zero2_8gpu.yaml)"
)
#: The micro-batch search stops once halving the micro-batch saves less than this share.
MIN_SAVING = 0.02


@dataclass(frozen=True)
class Candidate:
    """A changed setting and its plan."""

    setting: str
    planned: dict[str, Any]

    def fits(self, device_bytes: int) -> bool:
        return self.planned["required_device_bytes"] <= device_bytes

    def to_dict(self, device_bytes: int) -> dict[str, Any]:
        return {
            "setting": self.setting,
            "peak_bytes": self.planned["peak_bytes"],
            "fits": self.fits(device_bytes),
        }


def device_memory(cfg: Any) -> tuple[int | None, str]:
    """(bytes, where from) of one device: ``--trainer.device_memory_gib``, else the GPU's."""
    gib = cfg.trainer.device_memory_gib
    if gib is not None:
        return int(gib * GiB), f"--trainer.device_memory_gib={gib:g}"
    import torch

    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(torch.cuda.current_device())
        return int(props.total_memory), f"GPU {props.name}"
    return None, "unknown (no GPU; set --trainer.device_memory_gib to check)"


def _with_checkpointing(cfg: Any) -> Any | None:
    if getattr(cfg.policy, "gradient_checkpointing", None) is not False:
        return None
    changed = copy.deepcopy(cfg)
    changed.policy.gradient_checkpointing = True
    return changed


def _with_zero2(plan: StrategyPlan) -> StrategyPlan | None:
    if plan.strategy not in ("single", "ddp") or plan.world_size < 2:
        return None
    ds = {
        "zero_optimization": {"stage": 2, "overlap_comm": True, "contiguous_gradients": True},
        "bf16": {"enabled": plan.mixed_precision == "bf16"},
        "fp16": {"enabled": plan.mixed_precision == "fp16"},
    }
    return dataclasses.replace(plan, strategy="deepspeed", deepspeed_config=ds)


def _smaller_micro_batches(cfg: Any, plan: StrategyPlan) -> Iterator[tuple[str, Any, StrategyPlan]]:
    """Halvings of the micro-batch whose accumulation keeps the global batch, largest first."""
    micro = plan.micro_batch_size // 2
    while micro >= 1:
        per_step = micro * plan.world_size
        if plan.global_batch_size % per_step == 0:
            accum = plan.global_batch_size // per_step
            changed = copy.deepcopy(cfg)
            changed.batch_size = micro
            setting = f"--batch_size={micro} --trainer.gradient_accumulation_steps={accum}"
            if plan.strategy == "deepspeed":
                setting += " (and the same in the DeepSpeed config)"
            yield (
                setting,
                changed,
                dataclasses.replace(plan, micro_batch_size=micro, gradient_accumulation_steps=accum),
            )
        micro //= 2


def _search(
    planner: MemoryPlanner, cfg: Any, plan: StrategyPlan, planned: dict[str, Any], device: int, prefix: str
) -> list[Candidate]:
    """Plans of ever smaller micro-batches, up to the first that fits or stops helping."""
    found, last = [], planned["peak_bytes"]
    for setting, changed_cfg, changed_plan in _smaller_micro_batches(cfg, plan):
        result = planner(changed_cfg, changed_plan)
        if result is None:
            break
        found.append(Candidate(f"{prefix}{setting}", result))
        if found[-1].fits(device) or result["peak_bytes"] > last * (1 - MIN_SAVING):
            break
        last = result["peak_bytes"]
    return found


def candidates(
    planner: MemoryPlanner, cfg: Any, plan: StrategyPlan, planned: dict[str, Any], device: int
) -> list[Candidate]:
    """Planned alternatives: each change alone, then (if none fits) all of them together."""
    found: list[Candidate] = []
    ckpt, zero = _with_checkpointing(cfg), _with_zero2(plan)
    for setting, c, p in (
        ("--policy.gradient_checkpointing=true", ckpt, plan),
        (ZERO2_SETTING, cfg, zero),
    ):
        if c is not None and p is not None and (result := planner(c, p)) is not None:
            found.append(Candidate(setting, result))
    found += _search(planner, cfg, plan, planned, device, "")
    if any(c.fits(device) for c in found) or (ckpt is None and zero is None):
        return found
    both_cfg, both_plan = ckpt or cfg, zero or plan
    names = [
        s
        for s, on in (("--policy.gradient_checkpointing=true", ckpt), (ZERO2_SETTING, zero))
        if on is not None
    ]
    both = planner(both_cfg, both_plan)
    if both is not None:
        found.append(Candidate(" + ".join(names), both))
        if not found[-1].fits(device):
            found += _search(planner, both_cfg, both_plan, both, device, " + ".join(names) + " + ")
    return found


def _gib(value: int) -> str:
    return f"{value / GiB:.1f} GiB"


def _named(candidate: Candidate) -> str:
    notes = candidate.planned.get("notes") or ()
    text = f"{candidate.setting}: {_gib(candidate.planned['peak_bytes'])}"
    return text + (f" [{'; '.join(notes)}]" if notes else "")


def warning(planned: dict[str, Any], device: int, source: str, found: list[Candidate]) -> str:
    """One warning naming the planned peak, the device and the settings that fit."""
    parts = planned.get("breakdown_bytes") or {}
    detail = ", ".join(f"{name} {_gib(v)}" for name, v in parts.items())
    text = (
        f"warning: the planned per-GPU peak of one training step is {_gib(planned['peak_bytes'])}"
        f"{f' ({detail})' if detail else ''}; it needs a {_gib(planned['required_device_bytes'])} device "
        f"with headroom, more than this one's {_gib(device)} ({source})."
    )
    fitting = [c for c in found if c.fits(device)]
    if fitting:
        text += " Settings that fit: " + "; ".join(_named(c) for c in fitting) + "."
    elif found:
        best = min(found, key=lambda c: c.planned["peak_bytes"])
        text += f" No setting tried fits; the lowest is {_named(best)}."
    return text


def check(cfg: Any, plan: StrategyPlan, planner: MemoryPlanner) -> tuple[dict[str, Any] | None, str | None]:
    """(the dry run's ``memory`` report, a warning or None) of ``cfg`` under ``plan``."""
    planned = planner(cfg, plan)
    if planned is None:
        return None, None
    device, source = device_memory(cfg)
    report: dict[str, Any] = {"planned": planned, "device_bytes": device, "device": source, "fits": None}
    if device is None:
        return report, None
    report["fits"] = planned["required_device_bytes"] <= device
    if report["fits"]:
        return report, None
    found = candidates(planner, cfg, plan, planned, device)
    report["alternatives"] = [c.to_dict(device) for c in found]
    return report, warning(planned, device, source, found)
