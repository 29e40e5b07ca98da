"""Action-to-VLM cross-attention adapter (App. Eq. "supp-pi05-cross-attn").

    Q = A_in W_q^T,  K = V~ W_k^T,  U = V~ W_v^T
    O_h = softmax(Q_h K_h^T / sqrt(d_h) + M) U_h,  C = Concat_h(O_h) W_o^T
    A_pre = A_in + C

Eight heads, bias-free, non-causal, no dropout; ``M`` excludes invalid VLM tokens. The
four matrices keep PyTorch's default Linear init (Kaiming-uniform, a = sqrt(5)).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class CrossAttentionAdapter(nn.Module):
    """Residual cross-attention update of the action stream from a routed VLM context."""

    def __init__(self, d_action: int, d_vlm: int, num_heads: int = 8) -> None:
        super().__init__()
        if d_action % num_heads:
            raise ValueError(f"Action width {d_action} is not divisible by {num_heads} adapter heads.")
        self.num_heads = num_heads
        self.head_dim = d_action // num_heads
        self.q_proj = nn.Linear(d_action, d_action, bias=False)
        self.k_proj = nn.Linear(d_vlm, d_action, bias=False)
        self.v_proj = nn.Linear(d_vlm, d_action, bias=False)
        self.o_proj = nn.Linear(d_action, d_action, bias=False)

    def _heads(self, x: Tensor) -> Tensor:
        b, t, _ = x.shape
        return x.view(b, t, self.num_heads, self.head_dim).transpose(1, 2)

    def project_context(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """Keys and values [B, T_v, D_a] of a VLM context (linear in the context)."""
        dtype = self.k_proj.weight.dtype
        return self.k_proj(context.to(dtype)), self.v_proj(context.to(dtype))

    def attend(self, action: Tensor, keys: Tensor, values: Tensor, vlm_mask: Tensor | None) -> Tensor:
        """The update C [B, T_a, D_a] for ``action`` given projected keys and values."""
        dtype = self.q_proj.weight.dtype
        q = self._heads(self.q_proj(action.to(dtype)))
        mask = None if vlm_mask is None else vlm_mask[:, None, None, :].to(bool)
        out = F.scaled_dot_product_attention(q, self._heads(keys), self._heads(values), attn_mask=mask)
        b, _, t, _ = out.shape
        return self.o_proj(out.transpose(1, 2).reshape(b, t, -1))

    def project_context_heads(self, context: Tensor) -> Tensor:
        """Keys and values of VLM contexts [..., T_v, D_v] in head layout [..., 2, H, T_v, d_h].

        One matrix product with ``[W_k; W_v]`` for any number of leading dimensions (a site
        projects all its stacked candidates at once), for caching. The result is a view of
        the product (memory layout [..., T_v, 2, H, d_h], no copy); :func:`~.router.mix_candidates`
        and attention read it as it is.
        """
        weight = torch.cat([self.k_proj.weight, self.v_proj.weight], dim=0)
        projected = F.linear(context.to(weight.dtype), weight)  # [..., T_v, 2 D_a]
        *lead, t, _ = projected.shape
        heads = projected.view(*lead, t, 2, self.num_heads, self.head_dim)
        return heads.movedim(-4, -2)

    def attend_residual(self, action: Tensor, kv_heads: Tensor, attn_mask: Tensor | None) -> Tensor:
        """A_pre = A_in + C from head-layout keys/values (:meth:`project_context_heads`).

        ``attn_mask`` comes from :func:`attention_mask`; the output projection and the
        residual are one fused ``addmm`` where the dtypes agree.
        """
        dtype = self.q_proj.weight.dtype
        q = self._heads(F.linear(action.to(dtype), self.q_proj.weight))
        out = F.scaled_dot_product_attention(q, kv_heads[:, 0], kv_heads[:, 1], attn_mask=attn_mask)
        b, _, t, _ = out.shape
        flat = out.transpose(1, 2).reshape(b * t, -1)  # a view: attention writes the query's layout
        if action.dtype == dtype:
            return torch.addmm(action.reshape(b * t, -1), flat, self.o_proj.weight.t()).view(action.shape)
        return action + F.linear(flat, self.o_proj.weight).view(b, t, -1).to(action.dtype)

    def forward(self, action: Tensor, context: Tensor, vlm_mask: Tensor | None = None) -> Tensor:
        """A_pre = A_in + C."""
        keys, values = self.project_context(context)
        return action + self.attend(action, keys, values, vlm_mask).to(action.dtype)


def attention_mask(vlm_mask: Tensor | None) -> Tensor | None:
    """The SDPA mask [B, 1, 1, T_v] of valid VLM tokens, or None when every token is valid.

    Prepared once per observation; None lets attention skip masking altogether (same result).
    Where the mask cannot be read (:func:`all_visible`) it is kept.
    """
    if vlm_mask is None or all_visible(vlm_mask):
        return None
    return vlm_mask[:, None, None, :].to(torch.bool)


def all_visible(mask: Tensor) -> bool:
    """Whether every position of an attention ``mask`` is visible, so attention may drop it.

    False where it cannot be read: on ``meta`` (FLOP counting), and under ``torch.compile``
    (reading it would break the graph).
    """
    return mask.device.type != "meta" and not torch.compiler.is_compiling() and bool(mask.all())
