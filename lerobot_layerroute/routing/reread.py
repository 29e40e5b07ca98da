"""Internal Action-State Reread (§4.2).

At site ``s`` with sources ``I_s = {0, j_1, ..., j_k, cur}``:

    eta_{t,i} = q_A^T RMSNorm(A_{i,t}),  rho_{t,.} = softmax_i(eta_{t,.})
    a^_t      = sum_i rho_{t,i} A_{i,t}

``q_A`` is one learned vector per site shared by all tokens, so the weights are
token-specific only through the sources. Scores and softmax run in float32.

Inference (issue 23) keeps the sources in one preallocated float32 buffer
(:class:`ActionMemory` with a ``capacity``) and folds RMSNorm's scale into the query once per
observation, ``q' = q * w`` (``q^T (w * x_hat) = q'^T x_hat``), so a site scores and mixes all
its sources in five operators (write the current state, one RMSNorm, one batched dot, the
softmax, one batched mix), whatever their number, with the unbuffered path's formula.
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

    def folded_query(self) -> Tensor:
        """``q' = q * w`` [D] float32, the query of a buffered memory's read.

        It depends on the parameters only: compute it once per observation (:func:`folded_queries`).
        """
        return folded_queries([self])[0]

    def read(
        self, memory: ActionMemory, current: Tensor, query: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Same as ``forward([*memory.states, current])``, reusing the memory's normalised states.

        A buffered memory (inference) is read with the folded ``query`` (:meth:`folded_query`,
        computed here when not given); it must share this site's RMSNorm eps.

        RMSNorm's scale folds into the query, ``q^T (w * x_hat) = (q * w)^T x_hat``, so each
        earlier state is normalised once when it enters the memory, not at every site; the
        earlier and the current sources are scored and mixed without being concatenated:
        ``a^ = sum_{i < M} rho_i A_i + rho_cur * current``.
        """
        if memory.buffered:
            if memory.eps != self.norm.eps:
                raise ValueError(
                    f"The memory was built for eps={memory.eps}, this reread's is {self.norm.eps}."
                )
            return memory.read(current, self.folded_query() if query is None else query)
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


def folded_queries(rereads: Sequence[ActionStateReread]) -> Tensor:
    """The folded queries ``q * w`` of several sites at once, [S, D] float32."""
    queries = torch.stack([r.query for r in rereads]).float()
    return queries.mul_(torch.stack([r.norm.weight for r in rereads]).float())


class ActionMemory:
    """The earlier reread sources of one pass (initial + retained states), stacked once each.

    ``append`` is called when a state is retained; every later site reads the stacked
    states and their RMS-normalised copies without re-stacking or re-normalising them.

    With ``capacity`` (the number of states the pass appends, inference only: the buffer is
    written in place, which autograd cannot differentiate) the states go into one
    preallocated float32 buffer [B, T, capacity + 1, D] (the last slot is the current
    state's), and nothing is concatenated per state.
    """

    def __init__(self, eps: float = 1e-6, capacity: int | None = None) -> None:
        self.eps = eps
        self.capacity = capacity
        self._stacked: Tensor | None = None  # [B, T, M, D]
        self._normed: Tensor | None = None  # [B, T, M, D] float32
        self._buffer: Tensor | None = None  # [B, T, capacity + 1, D] float32 (buffered)
        self._length = 0

    @property
    def buffered(self) -> bool:
        return self.capacity is not None

    def __len__(self) -> int:
        if self.buffered:
            return self._length
        return 0 if self._stacked is None else self._stacked.shape[2]

    @property
    def stacked(self) -> Tensor | None:
        """The earlier states [B, T, M, D] (float32 views of the buffer when buffered)."""
        if self.buffered:
            return None if self._length == 0 else self._buffer[:, :, : self._length]
        return self._stacked

    @property
    def normed(self) -> Tensor | None:
        """Their RMS-normalised copies [B, T, M, D] float32."""
        if self.buffered:
            stacked = self.stacked
            return None if stacked is None else _rms_normalize(stacked, self.eps)
        return self._normed

    def snapshot(self) -> ActionMemory:
        """A view of the memory as it is now (``append`` never mutates existing tensors).

        Gradient checkpointing recomputes a layer later, when more states were appended:
        that layer must read its snapshot, not the grown memory. (A buffered memory only
        serves inference, where nothing is recomputed.)
        """
        if self.buffered:
            raise RuntimeError(
                "A buffered ActionMemory (inference) has no snapshots; build one without capacity."
            )
        view = ActionMemory(self.eps)
        view._stacked, view._normed = self._stacked, self._normed
        return view

    def append(self, state: Tensor) -> None:
        if self.buffered:
            self._append_buffered(state)
            return
        new, normed = state.unsqueeze(2), _rms_normalize(state, self.eps).unsqueeze(2)
        if self._stacked is None:
            self._stacked, self._normed = new, normed
        else:
            self._stacked = torch.cat([self._stacked, new], dim=2)
            self._normed = torch.cat([self._normed, normed], dim=2)

    def _append_buffered(self, state: Tensor) -> None:
        if self._buffer is None:
            b, t, d = state.shape
            self._buffer = torch.empty((b, t, self.capacity + 1, d), device=state.device)
        if self._length >= self.capacity:
            raise ValueError(f"This ActionMemory holds {self.capacity} states; one more was appended.")
        self._buffer[:, :, self._length].copy_(state)
        self._length += 1

    def read(self, current: Tensor, query: Tensor) -> tuple[Tensor, Tensor]:
        """a^ [B, T, D] (``current``'s dtype) and rho [B, T, M + 1] from a buffered memory.

        ``query`` is the site's folded query [D] (:func:`folded_queries`).
        """
        b, t, _ = current.shape
        if self._buffer is None:  # no earlier source: rho = 1 on the current state
            return current, torch.ones(b, t, 1, device=current.device)
        m = self._length
        self._buffer[:, :, m].copy_(current)
        sources = self._buffer[:, :, : m + 1]  # [B, T, M + 1, D]
        eta = _rms_normalize(sources, self.eps) @ query  # [B, T, M + 1], as the unbuffered read
        rho = torch.softmax(eta, dim=-1)
        a_hat = (rho.unsqueeze(-2) @ sources).squeeze(-2)  # [B, T, D]
        return a_hat.to(current.dtype), rho
