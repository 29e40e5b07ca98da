"""CrossAttentionAdapter against an explicit per-head re-computation of App. Eq. supp-pi05-cross-attn."""

from __future__ import annotations

import math

import pytest
import torch

from lerobot_layerroute.routing import CrossAttentionAdapter

B, T_A, T_V, D_A, D_V, H = 2, 3, 6, 16, 12, 4
ATOL = 1e-5


def ref_adapter(m: CrossAttentionAdapter, A, V, vlm_mask):
    Wq, Wk, Wv, Wo = m.q_proj.weight, m.k_proj.weight, m.v_proj.weight, m.o_proj.weight
    n_heads = m.num_heads
    d_h = A.shape[-1] // n_heads
    out = torch.empty_like(A)
    for b in range(A.shape[0]):
        Q, K, U = A[b] @ Wq.T, V[b] @ Wk.T, V[b] @ Wv.T
        M = torch.zeros(V.shape[1])
        if vlm_mask is not None:
            M[~vlm_mask[b]] = -math.inf
        heads = []
        for h in range(n_heads):
            sl = slice(h * d_h, (h + 1) * d_h)
            S = Q[:, sl] @ K[:, sl].T / math.sqrt(d_h) + M
            heads.append(torch.softmax(S, dim=-1) @ U[:, sl])
        C = torch.cat(heads, dim=-1) @ Wo.T
        out[b] = A[b] + C
    return out


def make(num_heads: int = H):
    torch.manual_seed(0)
    return CrossAttentionAdapter(D_A, D_V, num_heads=num_heads)


def inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, T_A, D_A, generator=g)
    V = torch.randn(B, T_V, D_V, generator=g) * 2.0
    mask = torch.ones(B, T_V, dtype=torch.bool)
    mask[0, 4:] = False
    mask[1, 1:3] = False  # padding need not be at the end
    return A, V, mask


@pytest.mark.parametrize("use_mask", (True, False))
def test_matches_reference(use_mask):
    m = make()
    A, V, mask = inputs()
    mask = mask if use_mask else None
    with torch.no_grad():
        out = m(A, V, mask)
        ref = ref_adapter(m, A, V, mask)
    assert out.shape == (B, T_A, D_A)
    torch.testing.assert_close(out, ref, atol=ATOL, rtol=ATOL)
    assert (out - A).abs().max() > 1e-2  # the update C is not trivially zero


def test_default_eight_heads_matches_reference():
    torch.manual_seed(0)
    m = CrossAttentionAdapter(D_A, D_V)
    assert m.num_heads == 8
    assert m.head_dim == D_A // 8
    A, V, mask = inputs()
    with torch.no_grad():
        torch.testing.assert_close(m(A, V, mask), ref_adapter(m, A, V, mask), atol=ATOL, rtol=ATOL)


def test_head_split_matters():
    """The reference with another head count disagrees, so the per-head check is meaningful."""
    m = make()
    A, V, mask = inputs()
    with torch.no_grad():
        out = m(A, V, mask)
        other = make(num_heads=2)
        other.load_state_dict(m.state_dict())
        assert (other(A, V, mask) - out).abs().max() > 1e-3


def test_masked_vlm_tokens_change_nothing():
    m = make()
    A, V, mask = inputs()
    garbage = V.clone()
    garbage[~mask] = 1e3 * torch.randn(garbage[~mask].shape, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        out = m(A, V, mask)
        out_g = m(A, garbage, mask)
        out_nomask = m(A, garbage, None)
    torch.testing.assert_close(out_g, out, atol=ATOL, rtol=ATOL)
    assert (out_nomask - out).abs().max() > 1e-2  # the check above can fail


def test_masked_tokens_equal_dropping_them():
    m = make()
    A, V, mask = inputs()
    with torch.no_grad():
        out = m(A, V, mask)
        for b in range(B):
            kept = V[b : b + 1, mask[b]]
            torch.testing.assert_close(out[b : b + 1], m(A[b : b + 1], kept), atol=ATOL, rtol=ATOL)


def test_non_causal_over_action_tokens():
    """Each action token attends independently to the VLM context (no mixing across action tokens)."""
    m = make()
    A, V, mask = inputs()
    with torch.no_grad():
        out = m(A, V, mask)
        A2 = A.clone()
        A2[:, 0] += 5.0
        out2 = m(A2, V, mask)
    torch.testing.assert_close(out2[:, 1:], out[:, 1:], atol=ATOL, rtol=ATOL)


def test_exactly_four_bias_free_matrices():
    m = make()
    params = dict(m.named_parameters())
    assert set(params) == {"q_proj.weight", "k_proj.weight", "v_proj.weight", "o_proj.weight"}
    assert len(list(m.parameters())) == 4
    for name in ("q_proj", "k_proj", "v_proj", "o_proj"):
        assert getattr(m, name).bias is None
    assert params["q_proj.weight"].shape == (D_A, D_A)
    assert params["o_proj.weight"].shape == (D_A, D_A)
    assert params["k_proj.weight"].shape == (D_A, D_V)
    assert params["v_proj.weight"].shape == (D_A, D_V)


def test_zero_output_projection_is_identity():
    m = make()
    A, V, mask = inputs()
    with torch.no_grad():
        m.o_proj.weight.zero_()
        torch.testing.assert_close(m(A, V, mask), A, atol=0, rtol=0)


def test_gradients_reach_all_matrices_and_inputs():
    m = make()
    A, V, mask = inputs()
    A.requires_grad_()
    V.requires_grad_()
    out = m(A, V, mask)
    (out * torch.randn(out.shape, generator=torch.Generator().manual_seed(4))).sum().backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and p.grad.abs().max() > 1e-6, name
    assert A.grad.abs().max() > 0
    assert V.grad[mask].abs().max() > 0
    torch.testing.assert_close(V.grad[~mask], torch.zeros_like(V.grad[~mask]), atol=0, rtol=0)


def test_bfloat16_inputs_keep_action_dtype():
    m = make()
    A, V, mask = inputs()
    with torch.no_grad():
        out = m(A.to(torch.bfloat16), V.to(torch.bfloat16), mask)
        ref = ref_adapter(m, A.to(torch.bfloat16).float(), V.to(torch.bfloat16).float(), mask)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out.float(), ref, atol=0.05, rtol=0.02)


def test_indivisible_width_raises():
    with pytest.raises(ValueError, match="divisible"):
        CrossAttentionAdapter(12, D_V)  # 12 % 8 != 0
    with pytest.raises(ValueError):
        CrossAttentionAdapter(D_A, D_V, num_heads=3)


@pytest.mark.parametrize("use_mask", (True, False))
def test_cached_head_layout_path_matches_reference(use_mask):
    """project_context_heads + attend_residual (the inference cache) = the equations."""
    from lerobot_layerroute.routing import attention_mask

    m = make()
    A, V, mask = inputs()
    mask = mask if use_mask else None
    with torch.no_grad():
        kv = m.project_context_heads(V)
        assert kv.shape == (B, 2, H, T_V, D_A // H)
        out = m.attend_residual(A, kv, attention_mask(mask))
        ref = ref_adapter(m, A, V, mask)
    torch.testing.assert_close(out, ref, atol=ATOL, rtol=ATOL)


def test_head_layout_projection_of_stacked_candidates_is_per_candidate():
    m = make()
    _, V, _ = inputs()
    stacked = torch.stack([V, 2 * V + 1, -V], dim=1)  # [B, K, T_v, D_v]
    with torch.no_grad():
        together = m.project_context_heads(stacked)
        for n in range(3):
            torch.testing.assert_close(together[:, n], m.project_context_heads(stacked[:, n]))


def test_attention_mask_is_none_only_when_every_token_is_valid():
    from lerobot_layerroute.routing import attention_mask

    _, _, mask = inputs()
    assert attention_mask(None) is None
    assert attention_mask(torch.ones(B, T_V, dtype=torch.bool)) is None
    out = attention_mask(mask)
    assert out.shape == (B, 1, 1, T_V) and out.dtype == torch.bool
    assert torch.equal(out[:, 0, 0], mask)


def test_cached_path_keeps_the_action_dtype_under_a_bfloat16_adapter():
    m = make().to(torch.bfloat16)
    A, V, mask = inputs()
    with torch.no_grad():
        out = m.attend_residual(A, m.project_context_heads(V), mask[:, None, None, :])
        direct = m(A, V, mask)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, direct, atol=1e-2, rtol=1e-2)
