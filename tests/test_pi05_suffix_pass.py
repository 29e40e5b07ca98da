"""Issue 23: the inference path's per-observation work done once equals LeRobot's per-step work."""

from __future__ import annotations

import pytest
import torch
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.pi_gemma import PiGemmaRMSNorm
from pi05_utils import lerobot_reference, make_batch, model_inputs, randomize_routing, tiny_policy
from transformers.models.gemma import modeling_gemma

from lerobot_layerroute.policies.pi05_layerroute.suffix_pass import (
    NormModulation,
    _rotary,
    ada_rms_norm,
    euler_times,
    step_conditionings,
)

NATIVE = {"router": False, "reread": False}


def _randomize_time_conditioning(policy, std: float = 0.3, seed: int = 7) -> None:
    """adaRMS ``dense`` weights start at zero (the time would not matter): move them."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in policy.model.paligemma_with_expert.gemma_expert.modules():
            if isinstance(module, PiGemmaRMSNorm) and module.dense is not None:
                module.dense.weight.add_(torch.randn(module.dense.weight.shape, generator=g) * std)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_ada_rms_norm_equals_pi_gemma_rms_norm(dtype):
    torch.manual_seed(0)
    norm = PiGemmaRMSNorm(32, eps=1e-6, cond_dim=16)
    torch.nn.init.normal_(norm.dense.weight, std=0.5)
    x, cond = (torch.randn(2, 5, 32) * 3).to(dtype), torch.randn(2, 16)
    expected, gate = norm(x, cond=cond)
    scale, shift, gate_ours = norm.dense(cond).unsqueeze(1).chunk(3, dim=-1)
    modulation = NormModulation((1 + scale) * 32**0.5, shift, gate_ours.to(dtype))
    ours = ada_rms_norm(x, modulation, torch.tensor((32 * 1e-6) ** 0.5))
    assert ours.dtype == expected.dtype == dtype
    tol = {"rtol": 1e-5, "atol": 1e-5} if dtype == torch.float32 else {"rtol": 0.02, "atol": 0.05}
    torch.testing.assert_close(ours, expected, **tol)
    torch.testing.assert_close(modulation.gate, gate)


def test_rotary_with_the_sign_in_sin_equals_transformers():
    torch.manual_seed(0)
    q, k = torch.randn(2, 8, 5, 16), torch.randn(2, 1, 5, 16)
    cos, sin = torch.randn(2, 5, 16), torch.randn(2, 5, 16)
    cos, sin = torch.cat([cos[..., :8]] * 2, -1), torch.cat([sin[..., :8]] * 2, -1)  # HF's duplicated halves
    q_ref, k_ref = modeling_gemma.apply_rotary_pos_emb(q, k, cos, sin, unsqueeze_dim=1)
    sign = torch.cat([-torch.ones(8), torch.ones(8)])
    for x, ref in ((q, q_ref), (k, k_ref)):
        ours = _rotary(x.transpose(1, 2), cos.unsqueeze(2), (sin * sign).unsqueeze(2)).transpose(1, 2)
        torch.testing.assert_close(ours, ref, rtol=1e-6, atol=1e-6)


def test_euler_times_are_lerobot_s():
    seen = []
    euler_integrate(lambda x, t: seen.append(t[0].item()) or torch.zeros_like(x), torch.zeros(1, 2), 10)
    assert seen == torch.tensor(euler_times(10), dtype=torch.float32).tolist()


def test_time_conditioned_sampling_equals_lerobot_pi05():
    """With non-zero adaRMS weights the time matters at every step and every norm."""
    policy = tiny_policy(**NATIVE)
    _randomize_time_conditioning(policy)
    reference = lerobot_reference(policy)
    inputs = model_inputs(policy, make_batch(pad_tokens=4))
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim)
    with torch.no_grad():
        ours = policy.model.sample_actions(*inputs, noise=noise.clone())
        theirs = reference.model.sample_actions(*inputs, noise=noise.clone())
        zero_time = policy.model.sample_actions(*inputs, noise=noise.clone(), num_steps=1)
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)
    assert (ours - zero_time).abs().max() > 1e-3  # guard: the steps differ


def test_batched_step_conditionings_equal_each_step_s_own():
    """Precomputed for all steps (``integrate``) = computed by each step from its time."""
    policy = tiny_policy()
    randomize_routing(policy)
    _randomize_time_conditioning(policy)
    model = policy.model
    inputs = model_inputs(policy, make_batch())
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim)
    with torch.no_grad():
        batched = model.sample_actions(*inputs, noise=noise.clone())
        context = model.encode_context(*inputs)
        steps = policy.config.num_inference_steps
        own = euler_integrate(lambda x, t: model.denoise_step_routed(context, x, t), noise.clone(), steps)
        times = torch.tensor(euler_times(steps))[:, None].expand(steps, 2)
        conditionings = step_conditionings(model, times, torch.float32)
    assert len(conditionings) == steps and len(conditionings[0].layers) == len(model.layerroute.sites)
    assert not torch.equal(conditionings[0].final.scale, conditionings[-1].final.scale)
    torch.testing.assert_close(batched, own, rtol=1e-5, atol=1e-6)


def test_bfloat16_sampling_equals_lerobot_pi05_in_bfloat16():
    policy = tiny_policy(**NATIVE)
    _randomize_time_conditioning(policy)
    policy.config.dtype = "bfloat16"
    policy.model.paligemma_with_expert.to_bfloat16_for_selected_params("bfloat16")
    reference = lerobot_reference(policy)
    inputs = model_inputs(policy, make_batch())
    noise = torch.randn(2, policy.config.chunk_size, policy.config.max_action_dim)
    with torch.no_grad():
        ours = policy.model.sample_actions(*inputs, noise=noise.clone())
        theirs = reference.model.sample_actions(*inputs, noise=noise.clone())
    assert ours.dtype == theirs.dtype == torch.float32
    assert policy.model._stream_dtype() == torch.bfloat16
    torch.testing.assert_close(ours, theirs, rtol=0.01, atol=0.02)  # bf16 vs float32 differ by ~0.01 here
