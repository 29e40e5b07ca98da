"""The run's log: one JSONL metrics file and, when enabled, Weights & Biases (main process only).

:meth:`Trainer.log <lerobot_layerroute.training.trainer.Trainer.log>` is the one entry
point; it writes through the :class:`RunLog` the trainer owns. A record is one JSON line
``{"step": ..., **metrics}``. In Weights & Biases, ``eval/<name>`` keys are logged as
LeRobot's ``eval`` mode and every other key under ``train/``; images are logged as
``wandb.Image`` under their own key.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

EVAL_PREFIX = "eval/"


def drop_records_after(path: Path, step: int) -> None:
    """On resume, forget what an interrupted run logged after the checkpoint it resumes from.

    Records with ``step <= step`` are kept in order; a line cut short by a kill is dropped.
    The file is rewritten atomically (a temporary file renamed over it).
    """
    kept = []
    for line in Path(path).read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                kept.append(line)
        except json.JSONDecodeError:  # a line cut short by a kill
            continue
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in kept))
    os.replace(tmp, path)


class RunLog:
    """The JSONL metrics file and LeRobot's ``WandBLogger`` of one run; a no-op until opened."""

    def __init__(self) -> None:
        self.path: Path | None = None
        self._file = None
        self._wandb = None  # lerobot.common.wandb_utils.WandBLogger

    @property
    def wandb_enabled(self) -> bool:
        return self._wandb is not None

    def open(self, path: Path | None, *, resume_step: int = 0, wandb_config: Any | None = None) -> None:
        """Open ``path`` for appending (``resume_step > 0``: drop its records after that step first)
        and, given a ``TrainPipelineConfig``, start Weights & Biases from it."""
        if path is not None:
            self.path = Path(path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if resume_step > 0 and self.path.exists():
                drop_records_after(self.path, resume_step)
            self._file = open(self.path, "a")  # noqa: SIM115 (closed in close())
        if wandb_config is not None:
            from lerobot.common.wandb_utils import WandBLogger

            self._wandb = WandBLogger(wandb_config)

    def log(self, metrics: Mapping[str, Any], step: int, images: Mapping[str, Path] | None = None) -> None:
        metrics = {k: v for k, v in metrics.items() if k != "step"}
        if self._file is not None:
            self._file.write(json.dumps({"step": step, **metrics}, default=float) + "\n")
            self._file.flush()
        if self._wandb is None:
            return
        train = {k: v for k, v in metrics.items() if not k.startswith(EVAL_PREFIX)}
        evals = {k[len(EVAL_PREFIX) :]: v for k, v in metrics.items() if k.startswith(EVAL_PREFIX)}
        if train:
            self._wandb.log_dict(train, step=step)
        if evals:
            self._wandb.log_dict(evals, step=step, mode="eval")
        if images:
            import wandb

            wandb.log({k: wandb.Image(str(p)) for k, p in images.items()}, step=step)

    def log_checkpoint(self, checkpoint_dir: Path) -> None:
        """Upload a committed checkpoint's policy to Weights & Biases (when enabled)."""
        if self._wandb is not None:
            self._wandb.log_policy(checkpoint_dir)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._wandb is not None:
            import wandb

            self._wandb = None
            wandb.finish()
