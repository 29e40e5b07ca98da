"""Routing statistics of §6 "Routing Diagnostics" (plain numpy).

Every function takes distributions along the **last axis** (any leading batch shape) as a
numpy array, a nested sequence or a torch tensor (converted with ``detach().cpu()``; torch
itself is never imported here). Inputs must be non-negative and sum to one along the last
axis (tolerance ``1e-3``); they are not renormalised silently, so passing logits fails
loudly. Use :func:`normalize` first where a sum is only approximately one.

Logarithms are **natural** throughout: entropies and Jensen-Shannon divergences are in nats,
``0 log 0 = 0``. The paper does not state a base; the quantities it reports are base-free
(normalised entropy ``H / log K`` and its deficit) or consistent with either base (MDS is the
plain mean of the three pairwise JS values: ``(0.163 + 0.248 + 0.205) / 3 = 0.205``), so
natural log is the choice here. Divide a JS value by ``log 2`` to get bits (bounded by 1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

#: Tolerance on ``sum(p) == 1`` accepted by the statistics.
SUM_TOL = 1e-3

#: A reference distribution with at most this entropy (nats) has a single entry: no choice.
NO_CHOICE_ENTROPY = 1e-12

#: Zero-based slot indices of the paper's depth groups over the six-slot memory V1..V6.
SHALLOW_SLOTS: tuple[int, ...] = (0, 1)  # V1, V2
MIDDLE_SLOTS: tuple[int, ...] = (2, 3)  # V3, V4
DEEP_SLOTS: tuple[int, ...] = (4, 5)  # V5, V6


def as_array(x: Any) -> np.ndarray:
    """``x`` as a float64 numpy array (torch tensors are detached and moved to the CPU)."""
    if hasattr(x, "detach"):  # torch.Tensor without importing torch
        x = x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def normalize(p: Any, axis: int = -1) -> np.ndarray:
    """Rescale non-negative weights to sum to one along ``axis``."""
    arr = as_array(p)
    if np.any(arr < 0):
        raise ValueError("normalize() got negative weights.")
    total = arr.sum(axis=axis, keepdims=True)
    if np.any(total <= 0):
        raise ValueError("normalize() got an all-zero distribution.")
    return arr / total


def check_distribution(p: Any) -> np.ndarray:
    """``p`` as an array, checked to be a distribution along the last axis."""
    arr = as_array(p)
    if arr.ndim == 0 or arr.shape[-1] == 0:
        raise ValueError(f"Expected distributions along the last axis, got shape {arr.shape}.")
    if np.any(~np.isfinite(arr)):
        raise ValueError("Distribution contains NaN or inf.")
    if np.any(arr < -1e-12):
        raise ValueError("Distribution has negative entries (logits instead of probabilities?).")
    sums = arr.sum(axis=-1)
    if np.any(np.abs(sums - 1.0) > SUM_TOL):
        raise ValueError(
            f"Distribution does not sum to 1 along the last axis (sums in [{sums.min():.4g}, "
            f"{sums.max():.4g}]); call normalize() first if that is intended."
        )
    return np.clip(arr, 0.0, None)


def _xlogy(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``x * log(y)`` with ``0 * log(anything) = 0``."""
    out = np.zeros(np.broadcast(x, y).shape)
    x, y = np.broadcast_arrays(x, y)
    mask = x > 0
    out[mask] = x[mask] * np.log(y[mask])
    return out


def _scalar(x: np.ndarray) -> float | np.ndarray:
    return float(x) if np.ndim(x) == 0 else x


def entropy(p: Any) -> float | np.ndarray:
    """Shannon entropy ``H(p) = -sum_n p_n log p_n`` in **nats** (natural log).

    Ranges over ``[0, log K]`` for ``K = p.shape[-1]`` candidates. Returns a float for one
    distribution and an array of the leading shape for a batch.
    """
    arr = check_distribution(p)
    return _scalar(-_xlogy(arr, arr).sum(axis=-1))


def normalized_entropy(p: Any, reference: Any | None = None) -> float | np.ndarray:
    """``H(p) / log K`` with ``K = p.shape[-1]``, or ``H(p) / H(reference)``: 1 for uniform, 0 for one-hot.

    Without ``reference`` this is the paper's ``H / log K``: ``K`` is the number of
    candidates of *this* distribution, so sites with different candidate counts are each
    normalised by their own maximum (the log base cancels). A single-candidate
    distribution (``K = 1``) has no choice to make and is defined as normalised entropy 1
    (deficit 0, no selectivity).

    With ``reference`` (a distribution of the same length, or a batch broadcasting against
    ``p``), the entropy is measured against that of the reference: the routing reports pass
    the distribution that uniform routing over the available candidates gives (the value
    at initialisation), so a bin reads 1 at initialisation whatever its candidates. For
    ``reference`` uniform over all ``K`` entries this is ``H / log K`` again. Where the
    reference has no entropy (all its mass on one entry: nothing to choose) the result is
    1. The ratio can exceed 1 when ``p`` is more spread than ``reference``.
    """
    arr = check_distribution(p)
    if reference is None:
        k = arr.shape[-1]
        if k == 1:
            return _scalar(np.ones(arr.shape[:-1]))
        return _scalar(-_xlogy(arr, arr).sum(axis=-1) / math.log(k))
    ref = check_distribution(reference)
    if ref.shape[-1] != arr.shape[-1]:
        raise ValueError(f"reference has K={ref.shape[-1]} entries, p has K={arr.shape[-1]}.")
    h = -_xlogy(arr, arr).sum(axis=-1)
    h_ref = np.broadcast_to(-_xlogy(ref, ref).sum(axis=-1), h.shape)
    choice = h_ref > NO_CHOICE_ENTROPY
    out = np.ones(h.shape)
    out[choice] = h[choice] / h_ref[choice]
    return _scalar(out)


def entropy_deficit(p: Any, reference: Any | None = None) -> float | np.ndarray:
    """Normalised entropy deficit ``Delta_H = 1 - H(p) / log K`` (0 uniform, 1 one-hot).

    ``K = p.shape[-1]`` per distribution, as in :func:`normalized_entropy`; with
    ``reference``, ``1 - H(p) / H(reference)`` (0 where the reference has no entropy).
    """
    return _scalar(1.0 - np.asarray(normalized_entropy(p, reference)))


def kl_divergence(p: Any, q: Any) -> float | np.ndarray:
    """``KL(p || q) = sum_n p_n log(p_n / q_n)`` in nats (``inf`` where ``q`` misses mass of ``p``)."""
    p_arr, q_arr = check_distribution(p), check_distribution(q)
    if p_arr.shape[-1] != q_arr.shape[-1]:
        raise ValueError(f"KL needs equal supports, got K={p_arr.shape[-1]} and K={q_arr.shape[-1]}.")
    with np.errstate(divide="ignore"):
        out = (_xlogy(p_arr, p_arr) - _xlogy(p_arr, q_arr)).sum(axis=-1)
    return _scalar(out)


def js_divergence(p: Any, q: Any) -> float | np.ndarray:
    """Jensen-Shannon divergence ``JS(p, q) = KL(p||m)/2 + KL(q||m)/2``, ``m = (p + q)/2``.

    Natural log (nats): symmetric, zero iff ``p == q``, bounded by ``log 2 ~= 0.693`` (reached
    by disjoint supports). Both inputs need the same number of candidates ``K``; map
    different supports onto common slots first (:func:`lerobot_layerroute.diagnostics.bins.to_slots`).
    """
    p_arr, q_arr = check_distribution(p), check_distribution(q)
    if p_arr.shape[-1] != q_arr.shape[-1]:
        raise ValueError(f"JS needs equal supports, got K={p_arr.shape[-1]} and K={q_arr.shape[-1]}.")
    m = 0.5 * (p_arr + q_arr)
    out = 0.5 * (_xlogy(p_arr, p_arr) - _xlogy(p_arr, m)).sum(axis=-1)
    out = out + 0.5 * (_xlogy(q_arr, q_arr) - _xlogy(q_arr, m)).sum(axis=-1)
    return _scalar(np.clip(out, 0.0, math.log(2.0)))


#: Group pairs whose JS divergences enter the MDS, in the paper's order.
GROUP_PAIRS: tuple[tuple[str, str], ...] = (("early", "middle"), ("early", "late"), ("middle", "late"))


def pairwise_js(groups: dict[str, Any], pairs: Sequence[tuple[str, str]] = GROUP_PAIRS) -> dict[str, float]:
    """JS divergence (nats) of each group pair, keyed ``"early-middle"`` etc."""
    return {f"{a}-{b}": float(js_divergence(groups[a], groups[b])) for a, b in pairs}


def mds_from_pairwise(js_values: Sequence[float]) -> float:
    """Mean distribution separation from already computed pairwise JS values (plain mean)."""
    values = [float(v) for v in js_values]
    if not values:
        raise ValueError("MDS needs at least one pairwise JS value.")
    return sum(values) / len(values)


def mean_distribution_separation(early: Any, middle: Any, late: Any) -> float:
    """``MDS = [JS(e, m) + JS(e, l) + JS(m, l)] / 3`` over the group distributions (nats).

    0 for identical group distributions, at most ``log 2``. The paper reports JS values
    0.163 / 0.248 / 0.205 and ``MDS = 0.205``.
    """
    return mds_from_pairwise(pairwise_js({"early": early, "middle": middle, "late": late}).values())


mds = mean_distribution_separation


def expected_layer_index(p: Any) -> float | np.ndarray:
    """Expected layer index ``D = sum_{n=1}^{K} n * p_n`` (one-based: 1 = V1 ... K = VK)."""
    arr = check_distribution(p)
    n = np.arange(1, arr.shape[-1] + 1, dtype=np.float64)
    return _scalar((arr * n).sum(axis=-1))


def slot_mass(p: Any, slots: Sequence[int]) -> float | np.ndarray:
    """Summed weight of the given zero-based slots (candidates) along the last axis."""
    arr = check_distribution(p)
    idx = list(slots)
    if any(not 0 <= i < arr.shape[-1] for i in idx):
        raise ValueError(f"Slots {idx} out of range for K={arr.shape[-1]} candidates.")
    return _scalar(arr[..., idx].sum(axis=-1))


def shallow_mass(p: Any) -> float | np.ndarray:
    """Mass on ``V1 + V2`` (slots 0 and 1 of the six-slot memory)."""
    return slot_mass(p, SHALLOW_SLOTS)


def middle_mass(p: Any) -> float | np.ndarray:
    """Mass on ``V3 + V4`` (slots 2 and 3 of the six-slot memory)."""
    return slot_mass(p, MIDDLE_SLOTS)


def deep_mass(p: Any) -> float | np.ndarray:
    """Mass on ``V5 + V6`` (slots 4 and 5 of the six-slot memory)."""
    return slot_mass(p, DEEP_SLOTS)
