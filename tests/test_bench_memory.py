"""``bench memory``: the planned peak (fake tensors) agrees with the peak of a real CPU training
step within 10% (tiny and small presets, gradient checkpointing on and off, both policies);
ZeRO-2 partitions the optimizer state by the world size; at full size the parameters are the
bench's parameter count times the dtype size."""

from __future__ import annotations

import json

import pytest
import torch

from lerobot_layerroute.bench.cli import main
from lerobot_layerroute.bench.memory import (
    MemoryPlan,
    largest_micro_batch,
    measure_training,
    plan_inference,
    plan_training,
    required_device_bytes,
    zero2_partitions,
)
from lerobot_layerroute.bench.params import param_overhead

#: Micro-batches at which the activations outweigh weights, gradients and optimizer state
#: (small preset, no checkpointing).
SMALL_BATCH = {"pi05": 8, "starvla": 16}


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the real steps share a busy 2-core machine
    yield
    torch.set_num_threads(threads)


def _agreement(
    policy: str, preset: str, micro_batch: int, checkpointing: bool, **settings
) -> tuple[MemoryPlan, MemoryPlan]:
    kw = {"micro_batch": micro_batch, "gradient_checkpointing": checkpointing, **settings}
    planned = plan_training(policy, preset, world_size=kw.pop("world_size", 1), **kw)
    measured = measure_training(policy, preset, world_size=planned.world_size, **kw)
    ratio = planned.peak / measured.peak
    print(
        f"\n{policy} {preset} batch {micro_batch} ckpt {'on' if checkpointing else 'off'} "
        f"{planned.strategy} x{planned.world_size}: planned {planned.peak / 2**20:.2f} MiB, "
        f"measured {measured.peak / 2**20:.2f} MiB ({100 * (ratio - 1):+.2f}%), peak in {measured.peak_phase}"
    )
    assert measured.measured and not planned.measured
    assert abs(ratio - 1) <= 0.10, (planned, measured)
    return planned, measured


@pytest.mark.parametrize("checkpointing", [False, True], ids=["ckpt-off", "ckpt-on"])
@pytest.mark.parametrize("policy", ["pi05", "starvla"])
def test_plan_agrees_with_a_real_step_tiny(policy, checkpointing, capsys):
    with capsys.disabled():
        planned, _ = _agreement(policy, "tiny", 2, checkpointing)
    parts = planned.parameters + planned.buffers + planned.gradients + planned.optimizer
    assert parts + planned.activations + planned.communication == planned.peak


@pytest.mark.slow
@pytest.mark.parametrize("checkpointing", [False, True], ids=["ckpt-off", "ckpt-on"])
@pytest.mark.parametrize("policy", ["pi05", "starvla"])
def test_plan_agrees_with_a_real_step_small(policy, checkpointing, capsys):
    with capsys.disabled():
        planned, _ = _agreement(policy, "small", SMALL_BATCH[policy], checkpointing)
    if not checkpointing:  # the size where activations dominate
        assert planned.activations > planned.parameters + planned.gradients + planned.optimizer


def test_zero2_partitions_the_optimizer_state(capsys):
    zero = {
        n: plan_training(
            "pi05", "tiny", micro_batch=2, world_size=n, strategy="zero2", reduce_bucket_size=10**5
        )
        for n in (1, 4)
    }
    assert zero[4].optimizer == pytest.approx(zero[1].optimizer / 4, rel=0.01)
    assert zero[4].parameters == zero[1].parameters  # ZeRO-2 keeps every parameter
    assert zero[4].gradients < zero[1].gradients
    assert zero[1].communication == 2 * 10**5 * 2  # two bf16 reduce buckets (overlap_comm)
    with capsys.disabled():
        _agreement("starvla", "tiny", 2, False, world_size=2, strategy="zero2", reduce_bucket_size=10**5)


def test_zero2_partitions_follow_deepspeed():
    sizes, kept = zero2_partitions([[10, 30, 20], [6]], world_size=2)
    assert sizes == [30, 4]  # 60 -> 2 x 30; 6 padded to 8 -> 2 x 4
    assert kept == 30 + 20 + 6  # rank 1 holds the boundary parameter whole, and group 2's


def _linear_plan(policy, preset, *, micro_batch, **settings) -> MemoryPlan:
    fixed, per_sample = 10 * 2**30, 3 * 2**30
    return MemoryPlan(
        policy, preset, "ddp", 8, micro_batch, "bf16", False, 2, 200,
        parameters=fixed, buffers=0, gradients=0, optimizer=0, activations=per_sample * micro_batch,
        communication=0, peak=fixed + per_sample * micro_batch, peak_phase="backward",
    )  # fmt: skip


def test_largest_micro_batch_search(monkeypatch):
    monkeypatch.setattr("lerobot_layerroute.bench.memory.plan_training", _linear_plan)
    for device_gib in (80, 141, 12, 15):
        device = device_gib * 2**30
        fitting = [b for b in range(1, 100) if _linear_plan("p", "full", micro_batch=b).fits(device)]
        assert largest_micro_batch("p", "full", device) == max(fitting, default=0)


def test_fit_keeps_headroom():
    plan = _linear_plan("p", "full", micro_batch=1)
    need = required_device_bytes(plan.peak)
    assert plan.fits(need) and not plan.fits(need - 2**20)
    assert need > plan.peak + 2**30  # the CUDA context and fragmentation stay free


def test_inference_caches(capsys):
    one, eight = (plan_inference("pi05", "tiny", batch=b) for b in (1, 8))
    for kind in ("kv_cache", "vlm_bank", "adapter_kv", "router_keys"):
        assert one.caches[kind] > 0 and eight.caches[kind] == 8 * one.caches[kind]
    starvla = plan_inference("starvla", "tiny", batch=1)
    assert starvla.caches["kv_cache"] == 0 and starvla.caches["router_keys"] > 0


def test_cli_prints_one_row_per_configuration(capsys):
    argv = ["memory", "--policy", "starvla", "--preset", "tiny", "--world-size", "1", "--micro-batch", "2"]
    assert (
        main([*argv, "--gradient-checkpointing", "on", "--inference-batch", "1", "--device-gib", "0.5"]) == 0
    )
    rows = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert [r["kind"] for r in rows] == ["training", "inference"]
    assert rows[0]["gradient_checkpointing"] is True and rows[0]["peak"] > 0 and rows[1]["batch"] == 1
    assert rows[0]["fits_80GB"] and rows[0]["fits_141GB"] and not rows[0]["fits_0.5GiB"]


@pytest.mark.slow
@pytest.mark.parametrize(("policy", "strategy", "size"), [("pi05", "ddp", 4), ("starvla", "zero2", 2)])
def test_full_size_parameters_are_the_parameter_count(policy, strategy, size, capsys):
    """The paper recipes: pi0.5 under DDP keeps float32 weights (bf16 autocast), StarVLA-pi
    under ZeRO-2 bf16 ones and 1/8 of the float32 master weights and moments."""
    o = param_overhead(policy, "full")
    plan = plan_training(policy, micro_batch=32, strategy=strategy, gradient_checkpointing=policy == "pi05")
    with capsys.disabled():
        print(
            f"\n{policy} full {strategy}: {o.base + o.added:,} parameters, planned {plan.parameters:,} bytes"
        )
    assert plan.parameters == (o.base + o.added) * size
    if strategy == "zero2":  # the peak is in the backward: no optimizer temporaries yet
        assert plan.peak_phase == "backward"
        master_and_moments = 12 * (o.base + o.added) / plan.world_size
        assert plan.optimizer == pytest.approx(master_and_moments, rel=0.01)


@pytest.mark.parametrize(
    ("policy", "bucket_view", "adamw"),
    [("pi05", True, "fused"), ("starvla", True, "for_loop")],
    ids=["pi05-view-fused", "starvla-view-for_loop"],
)
def test_plan_agrees_under_ddp_settings(policy, bucket_view, adamw, capsys):
    """DDP (2 ranks) with and without ``gradient_as_bucket_view`` and each AdamW implementation:
    the plan still agrees with a real step, and says which settings it planned (issue 23)."""
    with capsys.disabled():
        planned, _ = _agreement(
            policy,
            "tiny",
            2,
            False,
            world_size=2,
            gradient_as_bucket_view=bucket_view,
            adamw_implementation=adamw,
        )
    assert planned.gradient_as_bucket_view is bucket_view and planned.adamw_implementation == adamw


@pytest.mark.slow
def test_bucket_view_and_fused_adamw_save_what_they_hold():
    """``gradient_as_bucket_view``: DDP's buckets are the gradients, not a second copy of them;
    fused AdamW: no foreach temporaries. Where the optimizer step is the peak, each saves its
    part (a real step agrees: :func:`test_plan_agrees_under_ddp_settings`)."""
    settings = {"micro_batch": 1, "world_size": 2, "gradient_checkpointing": True}
    plans = {
        (view, adamw): plan_training(
            "pi05", "tiny", gradient_as_bucket_view=view, adamw_implementation=adamw, **settings
        )
        for view in (False, True)
        for adamw in ("foreach", "fused")
    }
    copy, view = plans[False, "foreach"], plans[True, "foreach"]
    flat = copy.communication
    assert flat > 0 and view.communication == 0
    assert view.gradients == flat >= copy.gradients  # the buckets are every trainable parameter's gradient
    assert plans[True, "fused"].peak <= view.peak and plans[False, "fused"].peak <= copy.peak
    assert plans[True, "fused"].peak < copy.peak
    if copy.peak_phase == "optimizer":  # both gradients and buckets are alive: one copy saved
        assert copy.peak - view.peak >= flat - copy.gradients
