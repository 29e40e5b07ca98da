"""Internal Action-State Reread (§4.2).

At site ``s`` with sources ``I_s = {0, j_1, ..., j_k, cur}``:

    eta_{t,i} = q_A^T RMSNorm(A_{i,t}),  rho_{t,.} = softmax_i(eta_{t,.})
    a^_t      = sum_i rho_{t,i} A_{i,t}

``q_A`` is one learned vector per site shared by all tokens, so the weights are
token-specific only through the sources. Scores and softmax run in float32.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class ActionStateReread(nn.Module):
    """Token-wise reread of earlier action states at one site."""

    def __init__(self, d_action: int, eps: float = 1e-6, init_std: float = 0.0) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.zeros(d_action))
        if init_std > 0:
            nn.init.normal_(self.query, std=init_std)
        self.norm = nn.RMSNorm(d_action, eps=eps)

    def forward(self, sources: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
        """Mix ``sources`` (I tensors [B, T, D_a]); returns a^ [B, T, D_a] and rho [B, T, I]."""
        if len(sources) == 0:
            raise ValueError("Action-State Reread needs at least one source state.")
        stacked = torch.stack(list(sources), dim=2)  # [B, T, I, D]
        eta = self.norm(stacked.float()) @ self.query.float()  # [B, T, I]
        rho = torch.softmax(eta, dim=-1)
        a_hat = (stacked * rho.unsqueeze(-1).to(stacked.dtype)).sum(dim=2)
        return a_hat, rho

    def read(self, memory: ActionMemory, current: Tensor) -> tuple[Tensor, Tensor]:
        """Same as ``forward([*memory.states, current])``, reusing the memory's normalised states.

        RMSNorm's scale folds into the query, ``q^T (w * x_hat) = (q * w)^T x_hat``, so each
        earlier state is normalised once when it enters the memory, not at every site; the
        earlier and the current sources are scored and mixed without being concatenated:
        ``a^ = sum_{i < M} rho_i A_i + rho_cur * current``.
        """
        if memory.stacked is None:
            return self.forward([current])
        query = self.query.float() * self.norm.weight.float()
        eta = torch.cat(
            [memory.normed @ query, (_rms_normalize(current, self.norm.eps) @ query).unsqueeze(-1)], dim=-1
        )
        rho = torch.softmax(eta, dim=-1)  # [B, T, M + 1]
        weights = rho.to(current.dtype)
        earlier = (weights[..., :-1, None] * memory.stacked).sum(dim=2)  # [B, T, D]
        return torch.addcmul(earlier, current, weights[..., -1:]), rho


def _rms_normalize(x: Tensor, eps: float) -> Tensor:
    """x / sqrt(mean(x^2) + eps) in float32 (one fused kernel)."""
    return F.rms_norm(x.float(), (x.shape[-1],), eps=eps)


class ActionMemory:
    """The earlier reread sources of one pass (initial + retained states), stacked once each.

    ``append`` is called when a state is retained; every later site reads the stacked
    states and their RMS-normalised copies without re-stacking or re-normalising them.
    """

    def __init__(self, eps: float = 1e-6) -> None:
        self.eps = eps
        self.stacked: Tensor | None = None  # [B, T, M, D]
        self.normed: Tensor | None = None  # [B, T, M, D] float32

    def __len__(self) -> int:
        return 0 if self.stacked is None else self.stacked.shape[2]

    def snapshot(self) -> ActionMemory:
        """A view of the memory as it is now (``append`` never mutates existing tensors).

        Gradient checkpointing recomputes a layer later, when more states were appended:
        that layer must read its snapshot, not the grown memory.
        """
        view = ActionMemory(self.eps)
        view.stacked, view.normed = self.stacked, self.normed
        return view

    def append(self, state: Tensor) -> None:
        new, normed = state.unsqueeze(2), _rms_normalize(state, self.eps).unsqueeze(2)
        if self.stacked is None:
            self.stacked, self.normed = new, normed
        else:
            self.stacked = torch.cat([self.stacked, new], dim=2)
            self.normed = torch.cat([self.normed, normed], dim=2)
