"""Internal Action-State Reread (§4.2).

At site ``s`` with sources ``I_s = {0, j_1, ..., j_k, cur}``:

    eta_{t,i} = q_A^T RMSNorm(A_{i,t}),  rho_{t,.} = softmax_i(eta_{t,.})
    a^_t      = sum_i rho_{t,i} A_{i,t}

``q_A`` is one learned vector per site shared by all tokens, so the weights are
token-specific only through the sources. Scores and softmax run in float32.

RMSNorm (weight ``w``, ``eps``, width ``D``) is never applied: its scale folds into the query
and its normalisation into one division of the plain scores,

    q_A^T (w * x / sqrt(mean(x^2) + eps)) = q''^T x / sqrt(||x||^2 + D eps),  q'' = sqrt(D) q_A * w,

so a site computes one norm per source, one batched dot with ``q''`` and one division instead of
normalising every source (RMSNorm is five operators in eager mode). Every path (``forward``,
:meth:`ActionStateReread.read` with or without a buffer) uses this formula.

Inference (issue 23) computes ``q''`` once per observation for every site
(:func:`folded_queries`) and keeps the sources of a pass in one preallocated float32 buffer
(:class:`ActionMemory` with a ``capacity``) whose extra last column holds the constant
``sqrt(D eps)``: the norm of a buffer row is then ``sqrt(||x||^2 + D eps)`` itself. Each earlier
state is written into the buffer once, when it is retained; the producer of the current state
can write it into its slot directly (:meth:`ActionMemory.current_slot`). Per site a read is then
five operators whatever the number of sources (one matrix-vector product scoring every buffer row
into a preallocated scores buffer, one norm, one division, the softmax, one batched mix), plus a
copy when the current state was not written into its slot and a cast when it is not float32.
Its views of the buffer are made once per number of sources, not at every read.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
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
        eta = _scores(stacked.float(), self.folded_query(), self.norm.eps)  # [B, T, I]
        rho = torch.softmax(eta, dim=-1)
        a_hat = (stacked * rho.unsqueeze(-1).to(stacked.dtype)).sum(dim=2)
        return a_hat, rho

    def folded_query(self) -> Tensor:
        """``q'' = sqrt(D) * q * w`` [D] float32, the query every read scores the raw sources with.

        It depends on the parameters only: compute it once per observation (:func:`folded_queries`).
        """
        return folded_queries([self])[0]

    def read(
        self, memory: ActionMemory, current: Tensor, query: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Same as ``forward([*memory.states, current])``, reusing the memory's stacked states.

        A buffered memory (inference) is read with the folded ``query`` (:meth:`folded_query`,
        computed here when not given); it must share this site's RMSNorm eps: its buffer holds
        the constant ``sqrt(D eps)``. An unbuffered memory always folds the query itself.

        An unbuffered memory (training, autograd) holds each earlier state's norm, computed once
        when it enters the memory, not at every site; the earlier and the current sources are
        scored and mixed without being concatenated: ``a^ = sum_{i < M} rho_i A_i + rho_cur * current``.
        """
        if memory.buffered:
            if memory.eps != self.norm.eps:
                raise ValueError(
                    f"The memory was built for eps={memory.eps}, this reread's is {self.norm.eps}."
                )
            return memory.read(current, self.folded_query() if query is None else query)
        if memory.stacked is None:
            return self.forward([current])
        query = self.folded_query()  # from the parameters: the gradient reaches q and w
        eps, width = self.norm.eps, current.shape[-1]
        earlier_eta = (memory.stacked.float() @ query) / _hypot_eps(memory.norms, width, eps)
        current_eta = _scores(current.float(), query, eps)
        rho = torch.softmax(torch.cat([earlier_eta, current_eta.unsqueeze(-1)], dim=-1), dim=-1)
        weights = rho.to(current.dtype)  # [B, T, M + 1]
        earlier = (weights[..., :-1, None] * memory.stacked).sum(dim=2)  # [B, T, D]
        return torch.addcmul(earlier, current, weights[..., -1:]), rho


def _hypot_eps(norms: Tensor, width: int, eps: float) -> Tensor:
    """``sqrt(norms^2 + D eps)`` (one operator)."""
    return torch.hypot(norms, norms.new_tensor(math.sqrt(width * eps)))


def _scores(x: Tensor, query: Tensor, eps: float) -> Tensor:
    """``eta = q''^T x / sqrt(||x||^2 + D eps)`` over the last dim of float32 ``x``."""
    return (x @ query) / _hypot_eps(torch.linalg.vector_norm(x, dim=-1), x.shape[-1], eps)


def folded_queries(rereads: Sequence[ActionStateReread]) -> Tensor:
    """The folded queries ``q'' = sqrt(D) * q * w`` of several sites at once, [S, D] float32."""
    queries = torch.stack([r.query for r in rereads]).float()
    weights = torch.stack([r.norm.weight for r in rereads]).float()
    return queries.mul_(weights).mul_(math.sqrt(queries.shape[-1]))


def write_into(out: Tensor | None, op: Callable[..., Tensor], *args: Tensor) -> Tensor:
    """``op(*args)``, written into ``out`` when given (a buffer view such as
    :meth:`ActionMemory.current_slot`) and returned.

    Eagerly ``op(*args, out=out)``; under ``torch.compile``, whose Dynamo takes no ``out=`` into a
    strided view, and where autograd records an argument (``out=`` has no backward),
    ``out.copy_(op(*args))``, which Inductor fuses.
    """
    if out is None:
        return op(*args)
    if torch.compiler.is_compiling() or (torch.is_grad_enabled() and any(a.requires_grad for a in args)):
        return out.copy_(op(*args))
    return op(*args, out=out)


class ActionMemory:
    """The earlier reread sources of one pass (initial + retained states), stacked once each.

    ``append`` is called when a state is retained; every later site reads the stacked states
    and their norms ``||A_i||`` without re-stacking them or recomputing the norms.

    With ``capacity`` (the number of states the pass appends, inference only: the buffer is
    written in place, which autograd cannot differentiate) the states go into one
    preallocated float32 buffer [B, T, capacity + 1, D + 1]: the slot after the appended states
    is the current state's (:meth:`current_slot`), the last column holds ``sqrt(D eps)`` so that a
    row's norm is the RMSNorm denominator ``sqrt(||A_i||^2 + D eps)``, and nothing is
    concatenated per state.
    """

    def __init__(self, eps: float = 1e-6, capacity: int | None = None) -> None:
        self.eps = eps
        self.capacity = capacity
        self._stacked: Tensor | None = None  # [B, T, M, D]
        self._norms: Tensor | None = None  # [B, T, M] float32, ||A_i|| (unbuffered)
        self._buffer: Tensor | None = None  # [B, T, capacity + 1, D + 1] float32 (buffered)
        self._slot: Tensor | None = None  # the current state's slot [B, T, D] (buffered)
        self._slot_dtype: torch.dtype | None = None
        self._rows: Tensor | None = None  # the buffer's states as one [B T (capacity + 1), D] matrix
        self._scores: Tensor | None = None  # [B, T, capacity + 1] float32, a read's scores
        self._scores_flat: Tensor | None = None
        self._views: list[tuple[Tensor, Tensor, Tensor] | None] = []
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
            return None if self._length == 0 else self._buffer[:, :, : self._length, :-1]
        return self._stacked

    @property
    def norms(self) -> Tensor | None:
        """Their norms ``||A_i||_2`` [B, T, M] float32 (unbuffered: a buffered read takes the norms
        of its buffer rows)."""
        return self._norms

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
        view._stacked, view._norms = self._stacked, self._norms
        return view

    def append(self, state: Tensor) -> None:
        if self.buffered:
            self._append_buffered(state)
            return
        new, norm = state.unsqueeze(2), torch.linalg.vector_norm(state.float(), dim=-1, keepdim=True)
        if self._stacked is None:
            self._stacked, self._norms = new, norm
        else:
            self._stacked = torch.cat([self._stacked, new], dim=2)
            self._norms = torch.cat([self._norms, norm], dim=2)

    def _allocate(self, like: Tensor) -> None:
        b, t, d = like.shape
        # zeros: the rows after the current one are scored too (one product over every row), never read
        self._buffer = torch.zeros((b, t, self.capacity + 1, d + 1), device=like.device)
        self._buffer[..., -1].fill_(math.sqrt(d * self.eps))
        self._rows = self._buffer.view(-1, d + 1)[:, :-1]  # [B T (capacity + 1), D], row stride D + 1
        self._scores = torch.empty((b, t, self.capacity + 1), device=like.device)
        self._scores_flat = self._scores.view(-1)
        self._views = [None] * (self.capacity + 1)

    def _views_at(self, length: int) -> tuple[Tensor, Tensor, Tensor]:
        """The views a read of ``length`` earlier states uses, made once per length: its rows
        with the constant column [B, T, M + 1, D + 1], the states [B T, M + 1, D] and the scores
        [B, T, M + 1] (``bmm`` takes the strided states as they are)."""
        views = self._views[length]
        if views is None:
            sources = self._buffer[:, :, : length + 1]
            views = (sources, sources[..., :-1].flatten(0, 1), self._scores[..., : length + 1])
            self._views[length] = views
        return views

    def _append_buffered(self, state: Tensor) -> None:
        if self._buffer is None:
            self._allocate(state)
        if self._length >= self.capacity:
            raise ValueError(f"This ActionMemory holds {self.capacity} states; one more was appended.")
        self._buffer[:, :, self._length, :-1].copy_(state)
        self._length += 1
        self._slot = None

    def current_slot(self, like: Tensor) -> Tensor:
        """The float32 view [B, T, D] of the buffer where the next read's current state goes.

        A producer that writes the current state there (``torch.add(a, b, out=slot)``) spares
        the read its copy; the read then returns ``a^`` in ``like``'s dtype. The slot moves on
        with every ``append``. Buffered memories only.
        """
        if not self.buffered:
            raise RuntimeError("Only a buffered ActionMemory (with a capacity) has a current slot.")
        if self._buffer is None:
            self._allocate(like)
        if self._slot is None:
            self._slot = self._buffer[:, :, self._length, :-1]
        self._slot_dtype = like.dtype
        return self._slot

    def read(self, current: Tensor, query: Tensor) -> tuple[Tensor, Tensor]:
        """a^ [B, T, D] and rho [B, T, M + 1] float32 from a buffered memory.

        ``a^`` has ``current``'s dtype, or, when ``current`` is the slot, that of the ``like``
        given to :meth:`current_slot`. Per site: one matrix-vector product of every buffer row
        with ``q''`` (the buffer as one strided matrix; the rows after the current one are zeros
        and not read), one norm of the M + 1 rows read (their last column makes it
        ``sqrt(||A_i||^2 + D eps)``), one division, the softmax and one batched mix; the earlier
        states were written once each.

        ``query`` is the site's folded query ``q''`` [D] (:func:`folded_queries`). ``current`` is
        copied into its slot unless it already is that slot (:meth:`current_slot`).
        """
        b, t, _ = current.shape
        if self._buffer is None:  # no earlier source: rho = 1 on the current state
            return current, torch.ones(b, t, 1, device=current.device)
        slot = self.current_slot(current) if self._slot is None else self._slot
        if current is slot:  # the producer wrote it there (write_into)
            dtype = self._slot_dtype
        else:
            dtype = current.dtype
            slot.copy_(current)
        sources, states, scores = self._views_at(self._length)
        # every row in one matrix-vector product, into the scores buffer; the rows after the
        # current one (zeros) are not read
        write_into(self._scores_flat, torch.mv, self._rows, query)
        rho = torch.softmax(torch.div(scores, torch.linalg.vector_norm(sources, dim=-1)), dim=-1)
        a_hat = torch.bmm(rho.view(b * t, 1, -1), states).view(b, t, -1)  # [B, T, D]
        return a_hat.to(dtype), rho
