"""FLOPs and operator counts of one inference and one training step, on the ``meta`` device.

``torch.utils.flop_counter.FlopCounterMode`` counts the matmul/attention FLOPs of the
real forward code on meta tensors (no weights allocated), with the matrix-vector products
(``mv``, ``addmv``) it leaves out added (:data:`MATRIX_VECTOR_FLOPS`), so the figures are
machine-independent and cheap enough for CI. The same runs count the kernel-launching
operators (:class:`~lerobot_layerroute.bench.op_count.OpCounterMode`), a proxy for
latency at batch 1, where each small kernel costs a launch. Each policy's workload (its
``benchmark.flop_workload``) states its protocol: pi0.5, two 224x224 cameras, a 200-token
prompt, 10 Euler steps; StarVLA-pi, the VLM decoder then the action head with LayerRoute,
4 Euler steps; batch 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.utils.flop_counter import FlopCounterMode

from .op_count import OpCounterMode
from .policies import benchmark_module, routing_config


@dataclass(frozen=True)
class FlopCount:
    variant: str
    inference: int
    train_step: int
    extra: dict[str, int]
    inference_ops: int  # kernel-launching ATen operators of one eager inference
    train_step_ops: int


def _mv_flops(matrix_shape, vector_shape, *args, **kwargs) -> int:
    """``2 n m`` for a [n, m] matrix times an [m] vector."""
    n, m = matrix_shape
    return 2 * n * m


def _addmv_flops(self_shape, matrix_shape, vector_shape, *args, **kwargs) -> int:
    return _mv_flops(matrix_shape, vector_shape)


#: Products ``FlopCounterMode`` does not count by itself (the reread scores with ``mv``).
MATRIX_VECTOR_FLOPS = {torch.ops.aten.mv: _mv_flops, torch.ops.aten.addmv: _addmv_flops}


def _count(fn) -> tuple[int, int]:
    """(FLOPs, kernel-launching operators) of one call of ``fn``."""
    flops = FlopCounterMode(display=False, custom_mapping=MATRIX_VECTOR_FLOPS)
    ops = OpCounterMode()
    with flops, ops:
        fn()
    return flops.get_total_flops(), ops.total


def _flop_count(variant: str, inference, train_step, extra: dict[str, int]) -> FlopCount:
    (inference_flops, inference_ops), (train_flops, train_ops) = _count(inference), _count(train_step)
    return FlopCount(variant, inference_flops, train_flops, extra, inference_ops, train_ops)


def count_flops(policy: str, variant: str, inference_cache: bool = True) -> FlopCount:
    """FLOPs and operators of ``policy``'s benchmark workload in a Table 6 ``variant`` (full size)."""
    workloads = benchmark_module(policy)
    model = workloads.meta_model(routing_config(variant), inference_cache=inference_cache)
    inference, train_step, extra = workloads.flop_workload(model)
    return _flop_count(variant, inference, train_step, extra)
