"""``OpCounterMode`` counts the operators that launch kernels, not views or allocations."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from lerobot_layerroute.bench.op_count import OpCounterMode, launches_kernel


def test_views_and_allocations_are_not_counted():
    x = torch.randn(2, 5, 8, device="meta")
    with OpCounterMode() as mode:
        x.transpose(1, 2)[:, :1].unsqueeze(0).detach()
        x.view(10, 8).reshape(2, 40)
        torch.empty(3, 4, device="meta")
    assert mode.total == 0, mode.counts


def test_compute_in_place_and_copies_are_counted_by_name():
    x = torch.randn(2, 5, 8, device="meta")
    w = torch.randn(8, 8, device="meta")
    with OpCounterMode() as mode:
        x.transpose(1, 2).contiguous()  # a copy
        F.linear(x, w)  # mm (the flattening views are free)
        x.add_(1)  # in place
        torch.softmax(x, dim=-1)
        torch.cat([x, x], dim=0)
    assert mode.counts == {"clone": 1, "mm": 1, "add_": 1, "_softmax": 1, "cat": 1}
    assert mode.total == 5


def test_each_eager_operator_counts_once():
    x = torch.randn(2, 5, 8)
    with OpCounterMode() as mode:
        x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + 1e-6)  # RMS normalisation, unfused
    assert mode.counts == {"pow": 1, "mean": 1, "add": 1, "rsqrt": 1, "mul": 1}
    assert launches_kernel(torch.ops.aten.mm.default)
    assert not launches_kernel(torch.ops.aten.view.default)
    assert not launches_kernel(torch.ops.aten._unsafe_view.default)


def test_attention_counts_once_on_every_device():
    counts = []
    for device in ("cpu", "meta"):  # one fused kernel on the CPU; decomposed on meta
        q, k, v = (torch.randn(1, 2, n, 4, device=device) for n in (3, 5, 5))
        mask = torch.ones(1, 1, 1, 5, dtype=torch.bool, device=device)
        with OpCounterMode() as mode:
            F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
            q.mul(2)
        counts.append(dict(mode.counts))
    assert counts[0] == counts[1] == {"scaled_dot_product_attention": 1, "mul": 1}


def test_attention_output_takes_the_fused_kernels_layout():
    """After attention on a transposed query (the usual head split), merging the heads is a view
    on the CPU; the count on ``meta`` agrees (no copy counted)."""
    counts = []
    for device in ("cpu", "meta"):
        x = torch.randn(1, 6, 8, device=device)
        k, v = (torch.randn(1, 2, 5, 4, device=device) for _ in range(2))
        with OpCounterMode() as mode:
            q = x.view(1, 6, 2, 4).transpose(1, 2)
            out = F.scaled_dot_product_attention(q, k, v)
            out.transpose(1, 2).reshape(1, 6, 8)
        counts.append(dict(mode.counts))
    assert counts[0] == counts[1] == {"scaled_dot_product_attention": 1}
    # A contiguous query gives a contiguous output: merging the heads is then a copy everywhere.
    q = torch.randn(1, 2, 6, 4, device="meta")
    with OpCounterMode() as mode:
        F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(1, 6, 8)
    assert mode.counts == {"scaled_dot_product_attention": 1, "clone": 1}


def test_flop_count_includes_matrix_vector_products():
    """``FlopCounterMode`` alone skips ``mv``/``addmv`` (the reread scores with ``mv``):
    ``bench flops`` counts them, ``2 n m`` each, next to the products it counts already."""
    from torch.utils.flop_counter import FlopCounterMode

    from lerobot_layerroute.bench.flops import MATRIX_VECTOR_FLOPS

    a, v, b = (torch.randn(*s, device="meta") for s in ((6, 4), (4,), (4, 3)))
    plain, counted = (
        FlopCounterMode(display=False),
        FlopCounterMode(display=False, custom_mapping=MATRIX_VECTOR_FLOPS),
    )
    for mode in (plain, counted):
        with mode:
            torch.mv(a, v)
            torch.addmv(torch.randn(6, device="meta"), a, v)
            a @ b
    assert plain.get_total_flops() == 2 * 6 * 4 * 3
    assert counted.get_total_flops() == 2 * 6 * 4 * 3 + 2 * (2 * 6 * 4)
