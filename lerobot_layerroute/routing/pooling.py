"""Mask-aware mean pooling over token positions (§4.1, Pool)."""

from __future__ import annotations

import torch
from torch import Tensor


def masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of ``x`` [B, T, D] over the valid positions of ``mask`` [B, T], in float32.

    Padding positions (``mask == False``) contribute nothing; a sample with no valid
    position pools to the zero vector.
    """
    x = x.float()
    if mask is None:
        return x.mean(dim=1)
    if mask.shape != x.shape[:2]:
        raise ValueError(f"mask shape {tuple(mask.shape)} does not match tokens {tuple(x.shape[:2])}.")
    m = mask.to(torch.float32).unsqueeze(-1)
    return (x * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)


def masked_mean_stacked(x: Tensor, mask: Tensor | None) -> Tensor:
    """:func:`masked_mean` of every candidate of a stack ``x`` [B, K, T, D] at once -> [B, K, D]."""
    x = x.float()
    if mask is None:
        return x.mean(dim=2)
    if mask.shape != (x.shape[0], x.shape[2]):
        raise ValueError(f"mask shape {tuple(mask.shape)} does not match tokens {(x.shape[0], x.shape[2])}.")
    m = mask.to(torch.float32)[:, None, :, None]
    return (x * m).sum(dim=2) / m.sum(dim=2).clamp_min(1.0)
