"""The inference path's denoising steps with their per-observation work done once (issue 23).

LeRobot's pi0.5 sampling loop repeats at every Euler step work that depends only on the
observation or on the step's time: the time MLP and every adaRMS modulation ``dense(cond)``
(two per expert layer and the final norm), the suffix masks, the positions and their rotary
tables, and the concatenation of the prefix KV cache with the step's keys and values. Here:

* :func:`prepare_suffix_attention`, once per observation: one key and one value buffer per
  expert layer holding the prefix cache and room for the suffix, the attention mask, the
  rotary tables and each layer's weights;
* :func:`step_conditionings`, once per sampling call: the time MLP and every modulation of
  all the Euler steps in one batched product per norm;
* :func:`suffix_layer`, per step and layer: adaRMS as four operators, rotary embedding as
  three (``x cos + roll(x) sin'``, the sign of ``rotate_half`` folded into ``sin'``), the
  step's keys written into the buffer by the rotary product itself, one fused attention with
  grouped keys (no ``repeat_kv`` copies), and gated residuals as one ``addcmul`` each (the
  post-attention one written straight into the reread's buffer where a reread follows).

Static and routed policies share it. It computes LeRobot's step (App. "Cross-attention
adapter" for the routed additions) up to float rounding: adaRMS
``x rsqrt(mean(x^2) + eps) (1 + s) + b`` is evaluated as
``b + x (sqrt(D) (1 + s)) / hypot(||x||, sqrt(D eps))``, the same number.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from lerobot.policies.common.vla_utils import create_sinusoidal_pos_embedding, make_att_2d_masks
from torch import Tensor, nn

from lerobot_layerroute.routing import all_visible, write_into

from .layerroute_pi05 import PI05LayerRoute, PI05RouteSite, RouteState


def euler_times(num_steps: int) -> list[float]:
    """The step times of LeRobot's ``euler_integrate``: ``1 + step * dt``, ``dt = -1 / num_steps``."""
    dt = -1.0 / num_steps
    return [1.0 + step * dt for step in range(num_steps)]


@dataclass(frozen=True)
class NormModulation:
    """One adaRMS norm's modulation at one step: ``sqrt(D) (1 + scale)``, ``shift`` (float32), ``gate``."""

    scale: Tensor  # [B, 1, D] float32, sqrt(D) (1 + scale)
    shift: Tensor  # [B, 1, D] float32
    gate: Tensor  # [B, 1, D] in the activations' dtype


@dataclass(frozen=True)
class StepConditioning:
    """Every modulation of one Euler step: per expert layer (input norm, post-attention norm), final norm."""

    layers: tuple[tuple[NormModulation, NormModulation], ...]
    final: NormModulation


@dataclass(frozen=True)
class LayerWeights:
    """The tensors of one expert layer a step reads (taken from the modules once per observation)."""

    q: Tensor
    k: Tensor
    v: Tensor
    o: Tensor
    gate: Tensor
    up: Tensor
    down: Tensor
    activation: nn.Module
    head_dim: int
    scaling: float


@dataclass
class SuffixAttention:
    """One observation's suffix-attention state, shared by every Euler step."""

    #: Per expert layer, [B, H_kv, T_p + T_s, d]: the prefix cache, then the step's keys/values.
    keys: list[Tensor]
    values: list[Tensor]
    #: Views [B, T_s, H_kv, d] of the buffers' suffix part, where each step writes.
    key_tails: list[Tensor]
    value_tails: list[Tensor]
    mask: Tensor | None  # [B, 1, T_s, T_p + T_s] bool, None where every position is visible
    cos: Tensor  # [B, T_s, 1, d]
    sin: Tensor  # [B, T_s, 1, d], rotate_half's sign folded in
    weights: list[LayerWeights]
    norm_eps_term: Tensor  # sqrt(D eps), 0-dim float32
    eps: float


def _layer_weights(layer: nn.Module) -> LayerWeights:
    attention, mlp = layer.self_attn, layer.mlp
    projections = (attention.q_proj, attention.k_proj, attention.v_proj, attention.o_proj)
    projections += (mlp.gate_proj, mlp.up_proj, mlp.down_proj)
    if any(p.bias is not None for p in projections):
        raise ValueError("The pi0.5 expert's projections are bias-free; this checkpoint's are not.")
    return LayerWeights(
        *(p.weight for p in projections),
        activation=mlp.act_fn,
        head_dim=attention.head_dim,
        scaling=attention.scaling,
    )


def prepare_suffix_attention(
    expert: nn.Module,
    prefix_kv: Sequence[tuple[Tensor, Tensor]],
    prefix_pad_masks: Tensor,
    suffix_len: int,
    dtype: torch.dtype,
) -> SuffixAttention:
    """Buffers, mask, rotary tables and weights of the suffix pass (once per observation).

    ``expert`` is the action expert's ``GemmaModel``; ``prefix_kv`` the prefix pass's keys and
    values per layer; ``dtype`` the suffix stream's. The mask is LeRobot's (``make_att_2d_masks``
    over the valid prefix and the suffix's ``[1, 0, ..., 0]`` pattern).
    """
    batch, prefix_len = prefix_pad_masks.shape
    device = prefix_pad_masks.device
    suffix_pad = torch.ones(batch, suffix_len, dtype=torch.bool, device=device)
    att = torch.zeros(batch, suffix_len, dtype=torch.bool, device=device)
    att[:, 0] = True
    prefix_2d = prefix_pad_masks[:, None, :].expand(batch, suffix_len, prefix_len)
    mask = torch.cat([prefix_2d, make_att_2d_masks(suffix_pad, att)], dim=2)[:, None]
    if all_visible(mask):
        mask = None
    positions = prefix_pad_masks.sum(dim=-1)[:, None] + torch.arange(suffix_len, device=device)
    cos, sin = expert.rotary_emb(torch.empty(0, device=device, dtype=dtype), positions)
    half = cos.shape[-1] // 2
    sign = torch.ones(cos.shape[-1], dtype=sin.dtype, device=device)
    sign[:half] = -1
    keys, values, key_tails, value_tails, weights = [], [], [], [], []
    for layer, (prefix_keys, prefix_values) in zip(expert.layers, prefix_kv, strict=True):
        buffer_dtype = layer.self_attn.k_proj.weight.dtype
        shape = (*prefix_keys.shape[:2], prefix_len + suffix_len, prefix_keys.shape[-1])
        k, v = (torch.empty(shape, dtype=buffer_dtype, device=device) for _ in range(2))
        k[:, :, :prefix_len].copy_(prefix_keys)
        v[:, :, :prefix_len].copy_(prefix_values)
        keys.append(k)
        values.append(v)
        key_tails.append(k[:, :, prefix_len:].transpose(1, 2))
        value_tails.append(v[:, :, prefix_len:].transpose(1, 2))
        weights.append(_layer_weights(layer))
    width, eps = expert.norm.dim, expert.norm.eps
    norms = [n for layer in expert.layers for n in (layer.input_layernorm, layer.post_attention_layernorm)]
    if any((n.dim, n.eps) != (width, eps) for n in norms):
        raise ValueError(
            "The expert's adaRMS norms differ in width or eps; the suffix pass assumes one of each."
        )
    return SuffixAttention(
        keys=keys,
        values=values,
        key_tails=key_tails,
        value_tails=value_tails,
        mask=mask,
        cos=cos.unsqueeze(2),
        sin=(sin * sign).unsqueeze(2),
        weights=weights,
        norm_eps_term=torch.tensor(math.sqrt(width * eps), device=device),
        eps=eps,
    )


def _modulations(norm: nn.Module, cond: Tensor, dtype: torch.dtype) -> list[NormModulation]:
    """An adaRMS norm's modulations for conditions ``cond`` [N, B, D_c]: N of them, [B, 1, D] each."""
    scale, shift, gate = norm.dense(cond).unsqueeze(2).chunk(3, dim=-1)
    scale = torch.add(scale.float(), 1.0).mul_(math.sqrt(norm.dim))
    shift, gate = shift.float(), gate.to(dtype)
    return [NormModulation(scale[n], shift[n], gate[n]) for n in range(cond.shape[0])]


def step_conditionings(model: nn.Module, times: Tensor, dtype: torch.dtype) -> list[StepConditioning]:
    """The conditionings of ``times`` [N, B] (N steps): time MLP and every adaRMS modulation, batched.

    ``model`` is the ``PI05Pytorch`` (its time MLP, ``config.min_period``/``max_period`` and
    expert); ``dtype`` the suffix stream's. LeRobot computes the same per step in ``embed_suffix``
    and in each ``PiGemmaRMSNorm``.
    """
    steps, batch = times.shape
    embedding = create_sinusoidal_pos_embedding(
        times.reshape(-1),
        model.action_in_proj.out_features,
        min_period=model.config.min_period,
        max_period=model.config.max_period,
        device=times.device,
    ).to(model.time_mlp_in.weight.dtype)
    cond = F.silu(model.time_mlp_out(F.silu(model.time_mlp_in(embedding)))).view(steps, batch, -1)
    expert = model.paligemma_with_expert.gemma_expert.model
    per_layer = [
        (
            _modulations(layer.input_layernorm, cond, dtype),
            _modulations(layer.post_attention_layernorm, cond, dtype),
        )
        for layer in expert.layers
    ]
    final = _modulations(expert.norm, cond, dtype)
    return [
        StepConditioning(tuple((pre[n], post[n]) for pre, post in per_layer), final[n]) for n in range(steps)
    ]


def ada_rms_norm(x: Tensor, modulation: NormModulation, eps_term: Tensor) -> Tensor:
    """LeRobot's adaRMS ``x rsqrt(mean(x^2) + eps) (1 + scale) + shift``, in ``x``'s dtype.

    ``sqrt(D (mean(x^2) + eps)) = hypot(||x||, sqrt(D eps))``, and ``sqrt(D)`` is folded into the
    modulation's scale: four operators.
    """
    norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True, dtype=torch.float32)
    out = torch.addcdiv(modulation.shift, x * modulation.scale, torch.hypot(norm, eps_term))
    return out.to(x.dtype)


def _rotary(x: Tensor, cos: Tensor, sin: Tensor, out: Tensor | None = None) -> Tensor:
    """``x cos + rotate_half(x) sin`` for ``x`` [B, T, H, d] (``sin`` carries rotate_half's sign),
    written into ``out`` if given (:func:`~lerobot_layerroute.routing.write_into`)."""
    return write_into(out, torch.addcmul, x * cos, torch.roll(x, x.shape[-1] // 2, dims=-1), sin)


def suffix_layer(
    suffix: Tensor,
    index: int,
    attention: SuffixAttention,
    conditioning: StepConditioning,
    route: PI05LayerRoute,
    site: PI05RouteSite,
    state: RouteState,
) -> Tensor:
    """One expert layer of one Euler step, with LayerRoute (``layerroute_pi05`` steps 1-4)."""
    suffix = route.adapt(site, suffix, state)
    weights = attention.weights[index]
    pre, post = conditioning.layers[index]
    h = ada_rms_norm(suffix, pre, attention.norm_eps_term)
    batch, length, _ = h.shape
    shape = (batch, length, -1, weights.head_dim)
    q = _rotary(F.linear(h, weights.q).view(shape), attention.cos, attention.sin)
    _rotary(F.linear(h, weights.k).view(shape), attention.cos, attention.sin, out=attention.key_tails[index])
    attention.value_tails[index].copy_(F.linear(h, weights.v).view(shape))
    att = F.scaled_dot_product_attention(
        q.transpose(1, 2),
        attention.keys[index],
        attention.values[index],
        attn_mask=attention.mask,
        scale=weights.scaling,
        enable_gqa=True,
    )
    att = att.transpose(1, 2).reshape(batch, length, -1).to(weights.o.dtype)
    slot = route.current_slot(site, suffix, state)
    mid = write_into(slot, torch.addcmul, suffix, F.linear(att, weights.o), pre.gate)  # x + y gate
    mid = route.reread(site, mid, state)
    h = ada_rms_norm(mid, post, attention.norm_eps_term)
    if weights.up.dtype == torch.bfloat16:
        h = h.to(torch.bfloat16)
    mlp = F.linear(weights.activation(F.linear(h, weights.gate)) * F.linear(h, weights.up), weights.down)
    return torch.addcmul(mid, mlp, post.gate)
