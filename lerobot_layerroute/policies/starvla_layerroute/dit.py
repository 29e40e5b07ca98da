"""Action DiT of StarVLA-pi (QwenPI's layer-wise flow-matching head, after GR00T N1.5).

The action sequence is ``[state token, future tokens, noised action chunk]``. Each of the
``num_blocks`` blocks is ``a + Attn(AdaLN(a, temb), context)`` followed by
``h + FFN(LN(h))`` (GELU-tanh, 4x width). **The interleave rule**: even blocks
cross-attend to a VLM context, odd blocks self-attend over the action tokens
(:func:`is_cross_block`). Timesteps are discretised into ``timestep_buckets`` and enter
every block through adaLN. Training samples ``t = s (1 - u)``, ``u ~ Beta(1.5, 1)``,
``x_t = (1 - t) noise + t a`` and regresses the velocity ``a - noise``; inference runs a
few forward-Euler steps from noise at ``t = 0`` to ``t = 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_layerroute.routing import write_into

from .presets import StarVLABackboneSpec


def is_cross_block(index: int) -> bool:
    """Even blocks cross-attend to the VLM, odd blocks self-attend (zero-based)."""
    return index % 2 == 0


def cross_block_indices(num_blocks: int) -> list[int]:
    return [b for b in range(num_blocks) if is_cross_block(b)]


@dataclass(frozen=True)
class DiTSpec:
    """Sizes of the action head. ``width`` follows the VLM unless a projection is configured."""

    num_blocks: int
    width: int
    head_dim: int
    context_dim: int
    num_future_tokens: int
    encoder_hidden: int  # hidden width of the state encoder and action decoder MLPs
    max_seq_len: int = 1024
    timestep_buckets: int = 1000
    dropout: float = 0.0

    @classmethod
    def from_backbone(cls, spec: StarVLABackboneSpec, width: int) -> DiTSpec:
        """The DiT of a preset at ``width``, reading a context of the same width."""
        if width % spec.head_dim:
            raise ValueError(f"The DiT width {width} is not a multiple of the head width {spec.head_dim}.")
        return cls(
            num_blocks=spec.num_blocks,
            width=width,
            head_dim=spec.head_dim,
            context_dim=width,
            num_future_tokens=spec.num_future_tokens,
            encoder_hidden=spec.encoder_hidden,
        )

    @property
    def num_heads(self) -> int:
        return self.width // self.head_dim


def sinusoidal_timestep_embedding(timesteps: Tensor, dim: int = 256) -> Tensor:
    """[cos | sin] embedding of integer timesteps (diffusers ``Timesteps(flip_sin_to_cos=True, shift=1)``)."""
    half = dim // 2
    exponent = -math.log(10_000) * torch.arange(half, dtype=torch.float32, device=timesteps.device)
    freqs = torch.exp(exponent / (half - 1))
    args = timesteps.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def sinusoidal_positions(length: int, dim: int, device: torch.device) -> Tensor:
    """Fixed [T, D] sine/cosine position table (interleaved sin/cos)."""
    position = torch.arange(length, dtype=torch.float32, device=device)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32, device=device) * (-math.log(10_000.0) / dim))
    table = torch.zeros(length, dim, device=device)
    table[:, 0::2] = torch.sin(position * div)
    table[:, 1::2] = torch.cos(position * div)
    return table


class TimestepEncoder(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.linear_1 = nn.Linear(256, width)
        self.linear_2 = nn.Linear(width, width)

    def forward(self, timesteps: Tensor) -> Tensor:
        x = sinusoidal_timestep_embedding(timesteps).to(self.linear_1.weight.dtype)
        return self.linear_2(F.silu(self.linear_1(x)))


class AdaLayerNorm(nn.Module):
    """LayerNorm without affine, scaled and shifted from the timestep embedding."""

    def __init__(self, width: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.linear = nn.Linear(width, 2 * width)
        self.norm = nn.LayerNorm(width, eps=eps, elementwise_affine=False)

    def forward(self, x: Tensor, temb: Tensor) -> Tensor:
        scale, shift = self.linear(F.silu(temb)).chunk(2, dim=-1)
        return self.norm(x) * (1 + scale[:, None]) + shift[:, None]


class Attention(nn.Module):
    """Multi-head attention with biases; keys/values from ``context`` (cross) or ``x`` (self)."""

    def __init__(
        self, width: int, num_heads: int, context_dim: int | None = None, dropout: float = 0.0
    ) -> None:
        super().__init__()
        kv_dim = width if context_dim is None else context_dim
        self.num_heads = num_heads
        self.dropout = dropout
        self.to_q = nn.Linear(width, width)
        self.to_k = nn.Linear(kv_dim, width)
        self.to_v = nn.Linear(kv_dim, width)
        self.to_out = nn.Linear(width, width)

    def _heads(self, x: Tensor) -> Tensor:
        b, t, _ = x.shape
        return x.view(b, t, self.num_heads, -1).transpose(1, 2)

    def forward(self, x: Tensor, context: Tensor | None = None, context_mask: Tensor | None = None) -> Tensor:
        source = x if context is None else context
        mask = None if context_mask is None else context_mask[:, None, None, :].to(torch.bool)
        out = F.scaled_dot_product_attention(
            self._heads(self.to_q(x)),
            self._heads(self.to_k(source)),
            self._heads(self.to_v(source)),
            attn_mask=mask,
            dropout_p=self.dropout if self.training else 0.0,
        )
        b, _, t, _ = out.shape
        return self.to_out(out.transpose(1, 2).reshape(b, t, -1))


class FeedForward(nn.Module):
    def __init__(self, width: int, mult: int = 4, dropout: float = 0.0) -> None:
        super().__init__()
        self.proj_in = nn.Linear(width, mult * width)
        self.proj_out = nn.Linear(mult * width, width)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.proj_out(F.gelu(self.proj_in(x), approximate="tanh")))


class DiTBlock(nn.Module):
    """One block; split in two so that LayerRoute can act between attention and FFN."""

    def __init__(self, spec: DiTSpec, cross: bool) -> None:
        super().__init__()
        self.cross = cross
        self.norm1 = AdaLayerNorm(spec.width)
        self.attn = Attention(
            spec.width, spec.num_heads, context_dim=spec.context_dim if cross else None, dropout=spec.dropout
        )
        self.norm3 = nn.LayerNorm(spec.width, elementwise_affine=False)
        self.ff = FeedForward(spec.width, dropout=spec.dropout)

    def attention_residual(
        self,
        a: Tensor,
        temb: Tensor,
        context: Tensor | None = None,
        context_mask: Tensor | None = None,
        out: Tensor | None = None,
    ) -> Tensor:
        """Post-attention-residual state ``a + Attn(AdaLN(a) + PE, context)``.

        ``out`` (inference): a tensor the sum is written into and returned, e.g. the current
        state's slot of a buffered reread memory (``ActionMemory.current_slot``), which then
        reads it without a copy.
        """
        if self.cross and context is None:
            raise ValueError("A cross-attention block needs a VLM context.")
        h = self.norm1(a, temb)
        h = h + sinusoidal_positions(h.shape[1], h.shape[2], h.device).to(h.dtype)
        attended = self.attn(h, context if self.cross else None, context_mask if self.cross else None)
        return write_into(out, torch.add, a, attended)

    def ffn_residual(self, h: Tensor) -> Tensor:
        return h + self.ff(self.norm3(h))

    def forward(self, a, temb, context=None, context_mask=None) -> Tensor:
        return self.ffn_residual(self.attention_residual(a, temb, context, context_mask))


class MLP(nn.Module):
    def __init__(self, in_dim: int, hidden: int, out_dim: int) -> None:
        super().__init__()
        self.layer1 = nn.Linear(in_dim, hidden)
        self.layer2 = nn.Linear(hidden, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.layer2(F.relu(self.layer1(x)))


class ActionEncoder(nn.Module):
    """Noised actions + sinusoidal timestep -> tokens (GR00T's W1, W2 swish, W3)."""

    def __init__(self, action_dim: int, width: int) -> None:
        super().__init__()
        self.layer1 = nn.Linear(action_dim, width)
        self.layer2 = nn.Linear(2 * width, width)
        self.layer3 = nn.Linear(width, width)
        self.width = width

    def forward(self, actions: Tensor, timesteps: Tensor) -> Tensor:
        b, t, _ = actions.shape
        tau = sinusoidal_positions_for(timesteps, self.width).to(actions.dtype)  # [B, D]
        x = torch.cat([self.layer1(actions), tau[:, None].expand(b, t, -1)], dim=-1)
        return self.layer3(F.silu(self.layer2(x)))


def sinusoidal_positions_for(values: Tensor, dim: int) -> Tensor:
    """Sine/cosine encoding [B, dim] of one scalar per sample (GR00T's action-time encoding)."""
    half = dim // 2
    exponent = -torch.arange(half, dtype=torch.float32, device=values.device) * (math.log(10_000.0) / half)
    args = values.float()[:, None] * torch.exp(exponent)[None]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class StarVLAActionHead(nn.Module):
    """Embedding of the action sequence, the DiT blocks and the velocity decoder."""

    def __init__(self, spec: DiTSpec, action_dim: int, state_dim: int | None) -> None:
        super().__init__()
        self.spec = spec
        self.action_dim = action_dim
        self.state_encoder = MLP(state_dim, spec.encoder_hidden, spec.width) if state_dim else None
        self.action_encoder = ActionEncoder(action_dim, spec.width)
        self.future_tokens = nn.Embedding(spec.num_future_tokens, spec.width)
        self.position_embedding = nn.Embedding(spec.max_seq_len, spec.width)
        nn.init.normal_(self.future_tokens.weight, std=0.02)
        nn.init.normal_(self.position_embedding.weight, std=0.02)
        self.timestep_encoder = TimestepEncoder(spec.width)
        self.blocks = nn.ModuleList(DiTBlock(spec, is_cross_block(b)) for b in range(spec.num_blocks))
        self.action_decoder = MLP(spec.width, spec.encoder_hidden, action_dim)

    def discretize(self, t: Tensor) -> Tensor:
        return (t * self.spec.timestep_buckets).long()

    def embed(self, x_t: Tensor, t_discrete: Tensor, state: Tensor | None) -> tuple[Tensor, Tensor]:
        """Initial action sequence [B, 1 + F + H, D] and the timestep embedding [B, D].

        The float32 noised actions (and the state, below) are cast to the dtype the head's weights
        hold: bf16 under DeepSpeed (issue 20), a no-op in float32 and under autocast.
        """
        actions = self.action_encoder(x_t.to(self.action_encoder.layer1.weight.dtype), t_discrete)
        positions = torch.arange(actions.shape[1], device=actions.device)
        actions = actions + self.position_embedding(positions)[None].to(actions.dtype)
        batch = x_t.shape[0]
        parts = [self.future_tokens.weight[None].expand(batch, -1, -1).to(actions.dtype), actions]
        if self.state_encoder is not None:
            if state is None:
                raise ValueError("This action head was built with a state encoder: pass the state.")
            parts.insert(0, self.state_encoder(state.reshape(batch, 1, -1).to(actions.dtype)))
        return torch.cat(parts, dim=1), self.timestep_encoder(t_discrete)

    def decode(self, a: Tensor, horizon: int) -> Tensor:
        """Velocity of the action tokens (the last ``horizon`` positions)."""
        return self.action_decoder(a[:, -horizon:])
