"""Count the compute operators an eager forward dispatches (a proxy for kernel launches).

At batch 1 a policy's latency is set less by its FLOPs than by how many small kernels
it runs: each costs a launch on a GPU and a dispatch on a CPU. :class:`OpCounterMode`
counts, at the ATen level, every operator that produces new data; views and aliases
(``view``, ``transpose``, ``slice``, ``detach``, ...) and bare allocations (``empty``)
launch no kernel and are not counted. It runs on ``meta`` tensors, so full-size models
are counted without weights, on any machine.

The count is of eager execution as dispatched on ``meta``: a composite operator counts as
its decomposition (``rms_norm`` as five operators, as it runs on the CPU), except the
functions in :data:`FUSED_FUNCTIONS`, one fused kernel on the CPU and CUDA that ``meta``
runs decomposed, which count once. Their outputs take the memory layout the fused kernels
give (:func:`fused_layout`), so that what follows them counts as it runs on a device.
``torch.compile`` fuses pointwise operators, so a compiled step launches fewer kernels than
counted here.
"""

from __future__ import annotations

from collections import Counter

import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

#: Functions that run as one fused kernel on the CPU and CUDA (``meta`` decomposes them).
FUSED_FUNCTIONS = {F.scaled_dot_product_attention: "scaled_dot_product_attention"}

#: Operators that allocate without writing (no kernel) and metadata-only operators.
_NO_KERNEL = frozenset(
    {
        torch.ops.aten.empty.memory_format,
        torch.ops.aten.empty_strided.default,
        torch.ops.aten.empty_like.default,
        torch.ops.aten.new_empty.default,
        torch.ops.aten.new_empty_strided.default,
        torch.ops.aten._unsafe_view.default,  # a view whose schema does not say so
        torch.ops.aten.sym_size.int,
        torch.ops.aten.sym_stride.int,
        torch.ops.aten.sym_numel.default,
        torch.ops.aten.sym_storage_offset.default,
    }
)


def launches_kernel(func: torch._ops.OpOverload) -> bool:
    """False for views/aliases (every output aliases an input, none written) and allocations."""
    if func in _NO_KERNEL:
        return False
    returns = func._schema.returns
    aliases = [r.alias_info for r in returns]
    return not (returns and all(a is not None and not a.is_write for a in aliases))


class OpCounterMode(TorchDispatchMode):
    """Counts the kernel-launching ATen operators run inside the ``with`` block, by name."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: Counter[str] = Counter()
        self._inside_fused = 0
        self._functions = _FusedFunctionCounter(self)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def __enter__(self):
        self._functions.__enter__()
        return super().__enter__()

    def __exit__(self, *exc):
        try:
            return super().__exit__(*exc)
        finally:
            self._functions.__exit__(*exc)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not self._inside_fused and launches_kernel(func):
            self.counts[func.overloadpacket.__name__] += 1
        return func(*args, **(kwargs or {}))


def fused_layout(name: str, args: tuple, result):
    """``result`` in the memory layout the fused kernel gives (computed while not counted).

    The CPU's and CUDA's fused attention kernels write their output [B, H, T, d] in the
    query's layout: for the usual ``q = x.view(B, T, H, d).transpose(1, 2)``, as [B, T, H, d],
    so the output's ``transpose(1, 2).reshape(B, T, H d)`` is a view. ``meta``'s decomposition
    returns it contiguous, where that reshape would count a copy no device makes.
    """
    query = args[0] if args else None
    if (
        name == "scaled_dot_product_attention"
        and isinstance(result, torch.Tensor)
        and isinstance(query, torch.Tensor)
        and result.dim() == 4
        and query.shape[:-1] == result.shape[:-1]
        and query.transpose(1, 2).is_contiguous()
        and not result.transpose(1, 2).is_contiguous()
    ):
        return result.transpose(1, 2).contiguous().transpose(1, 2)
    return result


class _FusedFunctionCounter(TorchFunctionMode):
    """Counts each call of a :data:`FUSED_FUNCTIONS` entry once, not the operators inside it."""

    def __init__(self, counter: OpCounterMode) -> None:
        super().__init__()
        self.counter = counter

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = FUSED_FUNCTIONS.get(func)
        if name is None or self.counter._inside_fused:
            return func(*args, **(kwargs or {}))
        self.counter.counts[name] += 1
        self.counter._inside_fused += 1
        try:
            return fused_layout(name, args, func(*args, **(kwargs or {})))
        finally:
            self.counter._inside_fused -= 1
