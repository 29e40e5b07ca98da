"""Mask-aware mean pooling over token positions (§4.1, Pool)."""

from __future__ import annotations

import torch
from torch import Tensor


def masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of ``x`` [B, ..., T, D] over the valid positions of ``mask`` [B, T], in float32.

    Padding positions (``mask == False``) contribute nothing; a sample with no valid
    position pools to the zero vector. Leading dimensions after B (e.g. K stacked
    candidates [B, K, T, D] -> [B, K, D]) share the sample's mask.
    """
    x = x.float()
    if mask is None:
        return x.mean(dim=-2)
    if mask.shape != (x.shape[0], x.shape[-2]):
        raise ValueError(f"mask shape {tuple(mask.shape)} does not match tokens {(x.shape[0], x.shape[-2])}.")
    m = mask.to(torch.float32).view(mask.shape[0], *[1] * (x.dim() - 3), mask.shape[1], 1)
    return (x * m).sum(dim=-2) / m.sum(dim=-2).clamp_min(1.0)
