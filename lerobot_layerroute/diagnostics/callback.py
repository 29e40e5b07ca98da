"""Training callback: routing entropy / deficit / MDS and the heatmap every N steps.

On a firing step it records the router weights of that step's own training forward
(``policy.record_routing()``, main process), aggregates them (:func:`aggregate_routing`)
and logs the scalars of :func:`routing_scalars` through ``trainer.log`` (the trainer's
JSONL metrics file and Weights & Biases, with the heatmap as the image
``routing/heatmap``; offline mode works); the PNG is also written under
``<output_dir>/routing/``. Other steps cost one modulo test; without the callback nothing
runs at all (``lerobot-layerroute-train --routing_diagnostics_freq=N`` adds it, 0 does not).

The plain names are measured against initialisation (uniform routing over the candidates
available in each bin), so an untrained policy of either type logs deficit 0, normalised
entropy 1 and MDS 0; ``*_k6`` is the paper's fixed ``K = 6`` formula and ``*_raw`` /
``*_at_init`` the paper's JS/MDS of the routing and of uniform routing. For StarVLA (every
site reads all six slots) the plain names equal the paper's formula.
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

from lerobot_layerroute.training.callbacks import Callback

from .plots import plot_routing_heatmap
from .report import RoutingReport, aggregate_routing, weights_from_recorder


class RoutingDiagnostics(Callback):
    def __init__(self, every_n_steps: int, output_dir: Path | None = None, heatmap: bool = True) -> None:
        if every_n_steps < 1:
            raise ValueError(f"RoutingDiagnostics needs every_n_steps >= 1, got {every_n_steps}.")
        self.every_n_steps = every_n_steps
        self.output_dir = output_dir
        self.heatmap = heatmap
        self._context: contextlib.AbstractContextManager | None = None
        self._recorder = None
        self.history: list[dict[str, float]] = []

    def _fires(self, trainer) -> bool:
        return (trainer.step + 1) % self.every_n_steps == 0

    def on_train_batch_start(self, trainer, batch, micro_step):
        if micro_step != 0 or not trainer.is_main_process or not self._fires(trainer):
            return
        policy = trainer.unwrapped_policy
        if not hasattr(policy, "record_routing") or not getattr(policy.config.routing, "router", False):
            return
        self._context = policy.record_routing()
        self._recorder = self._context.__enter__()

    def on_train_batch_end(self, trainer, metrics):
        if self._context is None:
            return
        self._context.__exit__(None, None, None)
        recorder, self._context, self._recorder = self._recorder, None, None
        if not recorder.passes:
            return
        from .analyze import layout_for

        report = aggregate_routing(
            {"train": weights_from_recorder(recorder)}, layout_for(trainer.unwrapped_policy)
        )
        scalars = routing_scalars(report)
        self.history.append({"step": trainer.step, **scalars})
        images = None
        if self.heatmap and self.output_dir is not None:
            png = plot_routing_heatmap(
                report, Path(self.output_dir) / "routing" / f"heatmap_{trainer.step:06d}.png"
            )
            images = {"routing/heatmap": png}
        trainer.log(scalars, images=images, step=trainer.step)

    def on_exception(self, trainer, exception):
        if self._context is not None:
            self._context.__exit__(None, None, None)
            self._context = self._recorder = None


def routing_scalars(report: RoutingReport) -> dict[str, float]:
    """Flat scalars of a report (NaN-free), keyed ``routing/...``.

    * ``routing/mean_normalized_entropy``, ``routing/mean_deficit``, ``routing/deficit/<bin>``:
      ``H / H_init`` and ``1 - H / H_init``, against uniform routing over the candidates
      available in each bin (1 / 0 at initialisation; StarVLA: the paper's ``1 - H / log 6``),
      means over the bins with a choice (at least two readable slots);
    * ``routing/mean_normalized_entropy_k6``, ``routing/mean_deficit_k6``,
      ``routing/deficit_k6/<bin>``: the paper's ``H / log 6`` applied as is, every bin
      (pi0.5: also counts the causal memory's availability, nonzero at initialisation);
    * ``routing/mds``, ``routing/js/<pair>``: change from initialisation (raw - at init; 0
      at initialisation; StarVLA: the paper's MDS/JS, whose values at init are 0);
      ``routing/mds_raw``, ``routing/js_raw/<pair>``: the paper's formula on the routing;
      ``routing/mds_at_init``, ``routing/js_at_init/<pair>``: on uniform routing.
    """
    out = {
        "routing/mean_normalized_entropy": float(report.mean_normalized_entropy),
        "routing/mean_deficit": float(report.mean_deficit),
        "routing/mean_normalized_entropy_k6": float(report.mean_normalized_entropy_k6),
        "routing/mean_deficit_k6": float(report.mean_deficit_k6),
    }
    out.update({f"routing/deficit/{b}": float(v) for b, v in report.bin_deficit.items()})
    out.update({f"routing/deficit_k6/{b}": float(v) for b, v in report.bin_deficit_k6.items()})
    if report.groups and report.mds is not None:
        out["routing/mds"] = float(report.mds)
        out["routing/mds_raw"] = float(report.mds_raw)
        out["routing/mds_at_init"] = float(report.mds_at_init)
        out.update({f"routing/js/{pair}": float(v) for pair, v in report.pairwise_js.items()})
        out.update({f"routing/js_raw/{pair}": float(v) for pair, v in report.pairwise_js_raw.items()})
        out.update({f"routing/js_at_init/{pair}": float(v) for pair, v in report.pairwise_js_at_init.items()})
    return {k: v for k, v in out.items() if not math.isnan(v)}
