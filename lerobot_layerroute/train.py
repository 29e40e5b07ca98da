"""``lerobot-layerroute-train``: the generic trainer (:mod:`.training`) plus LayerRoute's flags.

Every flag of :mod:`lerobot_layerroute.training.cli` (``lerobot-train``'s and ``--trainer.*``)
plus ``--routing_diagnostics_freq=N``. Run directly (one process) or under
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

from lerobot_layerroute.training import cli
from lerobot_layerroute.training.callbacks import Callback
from lerobot_layerroute.training.config import TrainConfig
from lerobot_layerroute.training.errors import TrainerSetupError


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


def parse_config(args: Sequence[str]) -> LayerRouteTrainConfig:
    """Parse and validate ``lerobot-layerroute-train`` flags (see :func:`training.cli.parse_config`)."""
    return cli.parse_config(args, config_class=LayerRouteTrainConfig)


def main(argv: Sequence[str] | None = None, callbacks: Sequence[Callback] = ()) -> int:
    """Console entry point; ``callbacks`` are added after the trainer's own (for scripts and tests)."""
    return cli.main(argv, callbacks, config_class=LayerRouteTrainConfig, extra_callbacks=layerroute_callbacks)


if __name__ == "__main__":
    sys.exit(main())
