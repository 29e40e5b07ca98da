"""The dataset statistics pi0.5's normalisation modes read, written locally (never pushed).

``NormalizationMode.QUANTILES`` (pi0.5's state and action) needs q01 and q99, ``QUANTILE10`` q10 and
q90, ``MEAN_STD`` and ``MIN_MAX`` the others. LeRobot's converter aggregates the per-episode stats
(the quantiles as a count-weighted mean of the episodes' quantiles, like
``augment_dataset_quantile_stats``, which then pushes to the Hub). Here the numeric features'
statistics are computed again over every frame of the dataset with LeRobot's ``get_feature_stats``
(one histogram over the whole range: the dataset's quantiles, not a mean of the episodes'); the
cameras keep the aggregate of their per-episode sample.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lerobot.datasets.compute_stats import DEFAULT_QUANTILES

from .columns import column_array
from .errors import PrepareError

#: Every statistic each feature must have (LeRobot's quantile keys: q01 q10 q50 q90 q99).
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in DEFAULT_QUANTILES)
REQUIRED_STATS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)
_NOT_NUMERIC = ("video", "image", "string", "language")


def _frames(root: Path, keys: list[str]) -> dict[str, np.ndarray]:
    import pyarrow.parquet as pq

    tables = [pq.read_table(path, columns=keys) for path in sorted((root / "data").glob("*/*.parquet"))]
    return {key: np.concatenate([column_array(t, key) for t in tables]) for key in keys}


def write_dataset_stats(root: Path, features: dict[str, dict]) -> dict[str, dict]:
    """Recompute the numeric features' stats of the v3.0 dataset at ``root`` over all frames, check that
    every feature has :data:`REQUIRED_STATS`, write ``meta/stats.json``; returns the stats."""
    from lerobot.datasets.compute_stats import get_feature_stats
    from lerobot.datasets.io_utils import load_stats, write_stats

    stats = load_stats(root) or {}
    numeric = [k for k, ft in features.items() if ft["dtype"] not in _NOT_NUMERIC]
    for key, values in _frames(root, numeric).items():
        stats[key] = get_feature_stats(values.astype(np.float64), axis=0, keepdims=values.ndim == 1)
    for key in features:
        missing = [s for s in REQUIRED_STATS if s not in stats.get(key, {})]
        if missing:
            raise PrepareError(
                f"{root}/meta/stats.json: feature {key!r} has no {', '.join(missing)} statistics."
            )
    write_stats(stats, root)
    return stats
