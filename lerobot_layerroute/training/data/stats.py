"""Statistics groups of a mixture (issue 21): the sources of one ``stats_group`` share one set of
statistics, merged from theirs by the mixture's ``stats_merge`` rule.

StarVLA keys its statistics by embodiment (all 24 RoboCasa-GR1 tasks share ``gr1``) and merges
a tag's datasets in ``LeRobotMixtureDataset.compute_overall_statistics``
(``starVLA/dataloader/gr00t_lerobot/datasets.py``, github.com/starVLA/starVLA at 0ed0aad):
with the sources' sampling weights ``w`` normalised to sum to 1,

* ``mean = sum w_i mean_i``; ``std = sqrt(sum w_i (std_i^2 + mean_i^2) - mean^2)`` (pooled);
* ``min`` / ``max``: the elementwise min / max;
* ``q01`` / ``q99`` by its ``percentile_mixing_method``: ``min_max`` (its default: the smallest
  q01, the largest q99) or ``weighted_average`` (``sum w_i q_i``).

``stats_merge`` picks one of :data:`STATS_MERGE`: those two, or ``frames``, LeRobot's
``aggregate_stats`` (weights = the sources' frame counts, ``total_frames`` of their
``meta/info.json``, quantiles averaged with them: the group's frames as one dataset). Other quantiles (LeRobot's q10 / q50 / q90)
follow the rule's side: under ``min_max`` those below the median take the min, those above the
max, q50 the weighted average. Differences from StarVLA: the weights are the group's own
(StarVLA passes every dataset's weight, so with several tags a tag's weights do not sum to 1 and
its mean / std shrink), and a negative pooled variance (rounding) is clamped at 0.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np

#: The merge rules of ``stats_merge`` (the first is the default: StarVLA's).
STATS_MERGE = ("min_max", "weighted_average", "frames")
_QUANTILE = re.compile(r"^q(\d\d)$")


def _merge_quantile(name: str, values: np.ndarray, weights: np.ndarray, rule: str) -> np.ndarray:
    level = int(_QUANTILE.match(name).group(1))
    if rule == "min_max" and level < 50:
        return values.min(axis=0)
    if rule == "min_max" and level > 50:
        return values.max(axis=0)
    return np.tensordot(weights, values, axes=1)


def merge_feature_stats(
    stats: Sequence[Mapping[str, np.ndarray]], weights: Sequence[float], rule: str
) -> dict[str, np.ndarray]:
    """One feature's statistics of several sources merged by ``rule`` (see the module docstring);
    only the statistics every source has are merged."""
    if rule not in STATS_MERGE:
        raise ValueError(f"stats_merge={rule!r} is not one of {', '.join(STATS_MERGE)}.")
    if len(stats) == 1:
        return {k: np.asarray(v) for k, v in stats[0].items()}
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    common = [k for k in stats[0] if all(k in s for s in stats[1:])]
    stack = {k: np.stack([np.asarray(s[k], dtype=np.float64) for s in stats]) for k in common}
    out: dict[str, np.ndarray] = {}
    if "mean" in stack:
        mean = np.tensordot(w, stack["mean"], axes=1)
        out["mean"] = mean
        if "std" in stack:
            second = np.tensordot(w, stack["std"] ** 2 + stack["mean"] ** 2, axes=1)
            out["std"] = np.sqrt(np.maximum(second - mean**2, 0.0))
    if "min" in stack:
        out["min"] = stack["min"].min(axis=0)
    if "max" in stack:
        out["max"] = stack["max"].max(axis=0)
    if "count" in stack:
        out["count"] = stack["count"].sum(axis=0)
    for key in common:
        if _QUANTILE.match(key):
            out[key] = _merge_quantile(key, stack[key], w, rule)
    dtypes = {k: np.asarray(stats[0][k]).dtype for k in out}
    return {k: v.astype(dtypes[k]) if np.issubdtype(dtypes[k], np.floating) else v for k, v in out.items()}


def merge_stats(
    stats: Sequence[Mapping[str, Mapping[str, np.ndarray]]],
    sampling_weights: Sequence[float],
    frames: Sequence[int],
    rule: str,
) -> dict[str, dict[str, np.ndarray]]:
    """The group's statistics from its sources' (``{feature: {stat: array}}`` each): merged by
    ``rule`` with the sampling weights (``frames``: the frame counts)."""
    weights = frames if rule == "frames" else sampling_weights
    keys = [k for k in stats[0] if all(k in s for s in stats[1:])]
    return {k: merge_feature_stats([s[k] for s in stats], weights, rule) for k in keys}
