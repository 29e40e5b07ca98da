"""Batch digests: a hash of every training step's frame indices, to compare the batches of two runs.

:class:`~.trainer_entry.BatchDigests` is a trainer callback (``lerobot_layerroute.training.Callback``): at each
optimisation step it hashes the ``index`` column (the dataset's global frame index) of every
micro-batch the loader handed out, in order, and appends one JSON line per step to
``<output_dir>/batch_digests.rank<r>.jsonl``: ``{"step": 12, "digest": "9f3c...", "frames": 32}``.
Two runs saw the same batches in the same order exactly when their digests agree step by step.
A resumed run appends the steps it re-runs; :func:`read_digests` keeps the last line per step.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

FILE_PATTERN = "batch_digests.rank{rank}.jsonl"


def digest_indices(indices: Any) -> str:
    """The sha256 (first 16 hex digits) of a sequence of integer frame indices."""
    import numpy as np

    if hasattr(indices, "detach"):
        indices = indices.detach().cpu().numpy()
    arr = np.asarray(indices, dtype=np.int64).reshape(-1)
    return hashlib.sha256(arr.tobytes()).hexdigest()[:16]


def read_digests(train_dir: Path, rank: int = 0) -> dict[int, str]:
    """``{step: digest}`` of one rank of a run (the last line of a step wins); {} when absent."""
    path = Path(train_dir) / FILE_PATTERN.format(rank=rank)
    out: dict[int, str] = {}
    if not path.is_file():
        return out
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            record = json.loads(line)
            out[int(record["step"])] = str(record["digest"])
        except (ValueError, KeyError):
            continue  # a line cut by a kill
    return dict(sorted(out.items()))


def compare(digests: Mapping[str, Mapping[int, str]]) -> dict[str, Any]:
    """Whether the runs named in ``digests`` saw identical batches on every step they all ran.

    Returns ``{"identical": bool | None, "steps": n, "first_difference": step | None,
    "same_length": bool, "runs": [...]}``: ``identical`` compares the ``steps`` steps every run
    has; it is None when fewer than two runs have digests.
    """
    have = {name: d for name, d in digests.items() if d}
    result: dict[str, Any] = {"runs": sorted(have), "steps": 0, "identical": None, "first_difference": None}
    if len(have) < 2:
        return result
    common = sorted(set.intersection(*(set(d) for d in have.values())))
    lengths = {len(d) for d in have.values()}
    result["steps"] = len(common)
    for step in common:
        if len({d[step] for d in have.values()}) > 1:
            result["identical"] = False
            result["first_difference"] = step
            return result
    result["identical"] = bool(common)
    result["same_length"] = len(lengths) == 1
    return result
