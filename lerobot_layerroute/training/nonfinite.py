"""Bad data never reaches the weights: non-finite batches, losses and gradients skip the step.

:meth:`Trainer.training_step <lerobot_layerroute.training.trainer.Trainer.training_step>`
screens every micro-batch after the preprocessor (every floating tensor, NaN or +-inf), the
loss of every micro-batch and the gradient norm. Any of them non-finite on any rank skips the
whole optimisation step on every rank:

* single process, DDP, FSDP: the ranks all-reduce their flags after the gradient norm is
  known and before ``optimizer.step()``; a skipped step zeroes the gradients, steps neither
  the optimizer nor the schedule nor ``policy.update()`` (a GradScaler's scale is updated);
* DeepSpeed steps the engine inside ``accelerator.backward()`` of the last micro-batch, so
  the decision cannot wait: a rank that saw a bad micro-batch or loss makes the last loss NaN
  before that backward, and DeepSpeed's own overflow check (a global gradient norm that
  every rank shares; ``bf16.check_grad_overflow``) skips the update, clears the gradients
  and leaves its schedule alone on every rank; the engine then checks that it did
  (:mod:`.engines.deepspeed`).

Whatever the strategy, a skipped step consumes its micro-batches and runs its forward and
backward passes as any step does (a bad micro-batch's non-finite values are replaced by zeros
first, so nothing downstream sees them): the data position and every random stream move on
exactly as in a run where that step was skipped for any other reason. Forward-time buffer
updates (e.g. BatchNorm running statistics) of a skipped step are not rolled back.

Each skipped step is a warning and a record of :meth:`Trainer.log` (``skipped_steps``,
``skipped_in_a_row``, ``skip_reasons``, ``bad_keys``, ``bad_samples``: the frame ``index``
and, from a mixture dataset, ``source_index`` mapped to the dataset's ``source_names``).
After ``--trainer.max_consecutive_skips`` skipped steps in a row the run stops with
:class:`~.errors.NonFiniteTrainingError` (exit status 5, :mod:`.exit_status`); checkpoints are only ever written
from weights no skipped step touched, and never from non-finite weights
(:meth:`CheckpointManager.save <.checkpoint.CheckpointManager.save>` refuses those), so
``checkpoints/last`` keeps the last good state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from ..batch_contract import SOURCE_INDEX

#: Reasons a step is skipped, in the order of the flags the ranks all-reduce.
REASONS = (
    "non-finite batch values",
    "non-finite loss",
    "non-finite gradient norm",
    "engine skipped the update",
)


def _floating(value: Any) -> bool:
    return isinstance(value, torch.Tensor) and (value.is_floating_point() or value.is_complex())


def nonfinite_keys(batch: Mapping[str, Any]) -> list[str]:
    """Keys of ``batch`` whose floating tensors hold NaN or +-inf (one host sync per call)."""
    keys = [k for k, v in batch.items() if _floating(v) and v.numel()]
    if not keys:
        return []
    flags = [~torch.isfinite(batch[k]).all() for k in keys]
    device = flags[0].device
    bad = torch.stack([f.to(device) for f in flags])
    if not bool(bad.any()):
        return []
    return [k for k, b in zip(keys, bad.tolist(), strict=True) if b]


def _batch_size(raw: Mapping[str, Any], batch: Mapping[str, Any]) -> int | None:
    index = raw.get("index")
    if isinstance(index, torch.Tensor) and index.ndim >= 1:
        return int(index.shape[0])
    for value in batch.values():
        if isinstance(value, torch.Tensor) and value.ndim >= 1:
            return int(value.shape[0])
    return None


def bad_rows(batch: Mapping[str, Any], keys: Sequence[str], size: int | None) -> dict[int, list[str]]:
    """For each sample (row) with a non-finite value: the keys that have one."""
    rows: dict[int, list[str]] = {}
    if size is None:
        return rows
    for key in keys:
        value = batch[key]
        if value.ndim < 1 or value.shape[0] != size:
            continue
        mask = ~torch.isfinite(value).reshape(size, -1).all(dim=1)
        for row in torch.nonzero(mask.cpu()).flatten().tolist():
            rows.setdefault(int(row), []).append(key)
    return rows


def describe_samples(
    raw: Mapping[str, Any], rows: Mapping[int, Sequence[str]], source_names: Sequence[str] | None = None
) -> list[dict[str, Any]]:
    """The frames to blame: ``index`` (frame index within its source) and, for a mixture,
    ``source_index`` and its name from ``source_names``; ``row`` where the batch has no index."""
    index, source = raw.get("index"), raw.get(SOURCE_INDEX)
    out = []
    for row, keys in sorted(rows.items()):
        record: dict[str, Any] = {}
        if source is not None:
            s = int(source[row])
            record["source_index"] = s
            if source_names is not None and 0 <= s < len(source_names):
                record["source"] = str(source_names[s])
        if index is not None:
            record["index"] = int(index[row])
        else:
            record["row"] = row
        record["keys"] = list(keys)
        out.append(record)
    return out


def sanitize(batch: Mapping[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    """A copy of ``batch`` with the non-finite values of ``keys`` replaced by zeros."""
    out = dict(batch)
    for key in keys:
        out[key] = torch.nan_to_num(batch[key], nan=0.0, posinf=0.0, neginf=0.0)
    return out


def format_sample(sample: Mapping[str, Any]) -> str:
    where = []
    if "source" in sample:
        where.append(f"source {sample['source']!r}")
    elif "source_index" in sample:
        where.append(f"source #{sample['source_index']}")
    where.append(f"frame {sample['index']}" if "index" in sample else f"batch row {sample['row']}")
    return f"{' '.join(where)} ({', '.join(sample['keys'])})"


@dataclass
class StepHealth:
    """What one optimisation step saw on this rank."""

    bad_keys: list[str] = field(default_factory=list)
    bad_samples: list[dict[str, Any]] = field(default_factory=list)

    def screen(
        self,
        batch: dict[str, Any],
        raw: Mapping[str, Any],
        micro: int,
        source_names: Sequence[str] | None = None,
    ) -> dict[str, Any]:
        """``batch`` itself when every floating tensor is finite; else a sanitised copy, after
        recording the keys and the samples to blame."""
        keys = nonfinite_keys(batch)
        if not keys:
            return batch
        self.bad_keys.extend(k for k in keys if k not in self.bad_keys)
        rows = bad_rows(batch, keys, _batch_size(raw, batch))
        for sample in describe_samples(raw, rows, source_names):
            self.bad_samples.append({**sample, "micro_batch": micro})
        return sanitize(batch, keys)

    @property
    def data_bad(self) -> bool:
        return bool(self.bad_keys)

    @staticmethod
    def loss_bad(losses: Sequence[torch.Tensor]) -> bool:
        return bool(losses) and not bool(torch.isfinite(torch.stack([loss.float() for loss in losses])).all())

    @staticmethod
    def grad_bad(grad_norm: float | None) -> bool:
        return grad_norm is not None and not math.isfinite(grad_norm)


def agree(accelerator: Any, flags: Sequence[bool]) -> list[int]:
    """For each flag, on how many ranks it is set (an all-reduce; every rank gets the same)."""
    tensor = torch.tensor([float(f) for f in flags], dtype=torch.float32, device=accelerator.device)
    if accelerator.num_processes > 1:
        tensor = accelerator.reduce(tensor, reduction="sum")
    return [round(v) for v in tensor.tolist()]
