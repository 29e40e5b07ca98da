"""``lerobot-layerroute-train`` plus :class:`~.digests.BatchDigests`: the study's training entry point.

``python -m lerobot_layerroute.ablate.trainer_entry FLAGS`` is exactly ``lerobot-layerroute-train
FLAGS`` (same parser, trainer and callbacks; also under ``accelerate launch -m``), with one
callback more that writes ``<output_dir>/batch_digests.rank<r>.jsonl``. ``--batch_digests=false``
makes the study run ``lerobot_layerroute.train`` itself.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lerobot_layerroute.training.callbacks import Callback

from .digests import FILE_PATTERN, digest_indices


class BatchDigests(Callback):
    """Appends one line per optimisation step with the digest of its frame indices (every rank)."""

    def __init__(self, key: str = "index") -> None:
        self.key = key
        self._parts: list[Any] = []
        self._path: Path | None = None

    def on_fit_start(self, trainer):
        rank = trainer.accelerator.process_index
        self._path = Path(trainer.cfg.output_dir) / FILE_PATTERN.format(rank=rank)

    def on_train_batch_start(self, trainer, batch: Mapping[str, Any], micro_step: int):
        if micro_step == 0:
            self._parts = []
        if self.key not in batch:
            raise KeyError(
                f"The training batch has no {self.key!r} column to hash (keys: {', '.join(sorted(batch))})."
            )
        value = batch[self.key]
        self._parts.append(value.detach().cpu().reshape(-1) if hasattr(value, "detach") else value)

    def on_train_batch_end(self, trainer, metrics):
        if self._path is None or not self._parts:
            return
        import numpy as np

        flat = np.concatenate([np.asarray(p, dtype=np.int64).reshape(-1) for p in self._parts])
        line = {"step": int(trainer.step), "digest": digest_indices(flat), "frames": int(flat.size)}
        with open(self._path, "a") as f:
            f.write(json.dumps(line) + "\n")
        self._parts = []


def main(argv: Sequence[str] | None = None) -> int:
    from lerobot_layerroute.train import main as train_main

    return train_main(argv, callbacks=[BatchDigests()])


if __name__ == "__main__":
    sys.exit(main())
