"""``lerobot-layerroute-train``: the generic trainer (:mod:`.training`) plus LayerRoute's flags.

Every flag of :mod:`lerobot_layerroute.training.cli` (``lerobot-train``'s and ``--trainer.*``)
plus ``--routing_diagnostics_freq=N``; ``--dry-run`` also prints the planned per-GPU memory
peak (:func:`plan_memory`) and warns when it exceeds the device. Run directly (one process) or under
``accelerate launch --config_file recipes/... -m lerobot_layerroute.train``::

    lerobot-layerroute-train --policy.type=pi05_layerroute --dataset.repo_id=local/x \\
        --dataset.root=DIR --steps=30000 --batch_size=32 --seed=7 --output_dir=outputs/run \\
        [--trainer.recipe=recipes/accelerate/ddp_8gpu.yaml] [--routing_diagnostics_freq=500] [--dry-run]

The policy types are registered by LeRobot's plugin discovery (this package is installed as
the ``lerobot_policy_layerroute`` distribution).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from lerobot_layerroute.training import cli
from lerobot_layerroute.training.callbacks import Callback
from lerobot_layerroute.training.config import TrainConfig
from lerobot_layerroute.training.errors import TrainerSetupError
from lerobot_layerroute.training.strategy import StrategyPlan


@dataclass
class LayerRouteTrainConfig(TrainConfig):
    """:class:`TrainConfig` plus LayerRoute's own top-level flags."""

    #: Every N steps log routing entropy / deficit / MDS (``routing/*`` in the metrics file
    #: and Weights & Biases) and the heatmap of that step's training batch
    #: (``<output_dir>/routing/heatmap_<step>.png``); 0: off, no callback is built.
    routing_diagnostics_freq: int = 0

    def validate(self) -> None:
        if self.routing_diagnostics_freq < 0:
            raise TrainerSetupError(
                f"--routing_diagnostics_freq must be >= 0 (0: off), got {self.routing_diagnostics_freq}."
            )
        super().validate()


def layerroute_callbacks(cfg: LayerRouteTrainConfig) -> list[Callback]:
    """The callbacks ``cfg``'s LayerRoute flags ask for (none when they are off)."""
    if cfg.routing_diagnostics_freq <= 0:
        return []
    from lerobot_layerroute.diagnostics.callback import RoutingDiagnostics

    return [RoutingDiagnostics(cfg.routing_diagnostics_freq, output_dir=cfg.output_dir)]


_PLANS: dict[tuple, dict[str, Any]] = {}


def plan_memory(cfg: TrainConfig, plan: StrategyPlan) -> dict[str, Any] | None:
    """The bench's planned per-GPU peak of one training step for ``cfg`` under ``plan``
    (:func:`lerobot_layerroute.bench.memory.plan_training`); None for other policy types and
    for strategies it does not plan (FSDP, ZeRO stages other than 2). Same settings, same plan
    (kept for the process)."""
    from lerobot_layerroute.bench.memory import BREAKDOWN_FIELDS, REDUCE_BUCKET_SIZE, plan_training
    from lerobot_layerroute.bench.policies import SUFFIX, benchmark_module

    policy = cfg.policy.type
    zero = (plan.deepspeed_config or {}).get("zero_optimization") or {}
    if not policy.endswith(SUFFIX):
        return None
    if plan.strategy in ("single", "ddp"):
        strategy = "ddp"
    elif plan.strategy == "deepspeed" and int(zero.get("stage", 0)) == 2:
        strategy = "zero2"
    else:
        return None
    settings = {
        **benchmark_module(policy).memory_settings(cfg.policy),
        "micro_batch": plan.micro_batch_size,
        "world_size": plan.world_size,
        "strategy": strategy,
        "mixed_precision": plan.mixed_precision,
        "reduce_bucket_size": int(float(zero.get("reduce_bucket_size", REDUCE_BUCKET_SIZE))),
        "overlap_comm": bool(zero.get("overlap_comm", True)),
        "gradient_as_bucket_view": bool(cfg.trainer.ddp_gradient_as_bucket_view),
        "adamw_implementation": cfg.trainer.adamw_implementation,
    }
    key = (policy, *sorted(settings.items()))
    if key not in _PLANS:
        planned = plan_training(policy.removesuffix(SUFFIX), **settings)
        _PLANS[key] = {
            **planned.to_row(),
            "peak_bytes": planned.peak,
            "required_device_bytes": planned.required_device_bytes,
            "breakdown_bytes": {name: getattr(planned, name) for name in BREAKDOWN_FIELDS},
        }
    return dict(_PLANS[key])


def parse_config(args: Sequence[str]) -> LayerRouteTrainConfig:
    """Parse and validate ``lerobot-layerroute-train`` flags (see :func:`training.cli.parse_config`)."""
    return cli.parse_config(args, config_class=LayerRouteTrainConfig)


def main(argv: Sequence[str] | None = None, callbacks: Sequence[Callback] = ()) -> int:
    """Console entry point; ``callbacks`` are added after the trainer's own (for scripts and tests)."""
    return cli.main(
        argv,
        callbacks,
        config_class=LayerRouteTrainConfig,
        extra_callbacks=layerroute_callbacks,
        memory_planner=plan_memory,
    )


if __name__ == "__main__":
    sys.exit(main())
