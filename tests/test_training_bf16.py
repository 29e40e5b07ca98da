"""bf16 that trains (issue 20): both policies under DeepSpeed ZeRO-2 bf16 (the StarVLA recipe:
DeepSpeed holds bf16 weights) and DDP with bf16 autocast (the pi05 recipe), on 2 CPU ranks.

Each run trains the tiny policy for a few steps on the 20-frame synthetic dataset with a
micro-batch of 10 (2 ranks: every step sees the whole dataset, so the loss curve is not data
noise) and a high learning rate, so the loss falls within the run. World sizes are read from
the run's own records. Plus one stop-and-resume under ZeRO-2 bf16, and bf16 inference in one
process. About 40-60 s per launch on 2 cores.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from training_utils import launch_train, logged_losses, tiny_policy_train_args

REPO = Path(__file__).resolve().parents[1]
RECIPES = REPO / "recipes" / "accelerate"
ENGINES = {"zero2": RECIPES / "cpu_zero2_2proc.yaml", "ddp": RECIPES / "cpu_ddp_bf16_2proc.yaml"}
POLICIES = ("pi05_layerroute", "starvla_layerroute")
STEPS, SAVE_FREQ, MICRO_BATCH, LR = 6, 3, 10, 3e-3
#: Per policy: the learning rate of every group (no warmup), and StarVLA's repeated diffusion
#: steps (4 noise draws per sample steady its loss).
POLICY_FLAGS = {
    "pi05_layerroute": [f"--policy.optimizer_lr={LR}"],
    "starvla_layerroute": [
        f'--policy.optimizer_group_lrs={{"vlm": {LR}, "action": {LR}, "routing": {LR}}}',
        "--policy.scheduler_warmup_steps=0",
        "--policy.repeated_diffusion_steps=4",
    ],
}


@dataclass
class Run:
    out: Path
    log: str


def bf16_args(policy: str, engine: str, tokenizers: dict[str, Path], dataset, out: Path) -> list[str]:
    recipe = ENGINES[engine]
    extra = [
        f"--trainer.recipe={recipe}",
        "--trainer.mixed_precision=bf16",
        f"--batch_size={MICRO_BATCH}",  # last: replaces the helper's
        *POLICY_FLAGS[policy],
    ]
    return tiny_policy_train_args(
        policy, tokenizers[policy], dataset, out, steps=STEPS, save_freq=SAVE_FREQ, extra=extra
    )


@pytest.fixture(scope="module")
def tokenizers(tiny_tokenizer_dir, tiny_qwen_vl_dir) -> dict[str, Path]:
    return {"pi05_layerroute": tiny_tokenizer_dir, "starvla_layerroute": tiny_qwen_vl_dir}


@pytest.fixture(scope="module")
def bf16_runs(tmp_path_factory, tokenizers, synthetic_dataset):
    """``runs(policy, engine)``: one uninterrupted bf16 run per pair, launched once per module."""
    tmp = tmp_path_factory.mktemp("bf16")
    done: dict[tuple[str, str], Run] = {}

    def runs(policy: str, engine: str) -> Run:
        if (policy, engine) not in done:
            out = tmp / f"{policy}_{engine}"
            args = bf16_args(policy, engine, tokenizers, synthetic_dataset, out)
            log = launch_train(ENGINES[engine], args, tmp / f"{policy}_{engine}.log")
            done[policy, engine] = Run(out, log)
        return done[policy, engine]

    return runs


@pytest.mark.slow
@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("policy", POLICIES)
def test_bf16_trains_on_two_cpu_ranks(bf16_runs, policy, engine):
    run = bf16_runs(policy, engine)
    state = json.loads((run.out / "checkpoints" / "last" / "trainer_state.json").read_text())
    assert state["world_size"] == 2 and state["mixed_precision"] == "bf16"
    assert state["strategy"] == ("deepspeed" if engine == "zero2" else "ddp")
    (record,) = (json.loads(p.read_text()) for p in (run.out / "runtime").glob("runtime_step*.json"))
    info = record["engine"]
    assert info["num_processes"] == info["process_group_world_size"] == 2 and info["backend"] == "gloo"
    if engine == "zero2":  # DeepSpeed holds the weights in bf16 (the crash of issue 20)
        assert info["distributed_type"] == "DEEPSPEED" and info["zero_stage"] == 2
        assert info["deepspeed_bf16"] is True
        weights = load_file(run.out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
        assert {t.dtype for t in weights.values() if t.is_floating_point()} == {torch.bfloat16}
    else:  # DDP: float32 weights, bf16 autocast
        assert info["distributed_type"] == "MULTI_CPU" and info["mixed_precision"] == "bf16"
    losses = logged_losses(run.out)
    assert len(losses) == STEPS and all(math.isfinite(v) for v in losses), losses
    assert sum(losses[-3:]) / 3 < 0.9 * losses[0], f"the loss does not fall: {losses}"
    assert state["skipped_steps"] == 0  # no step was skipped for a non-finite loss or gradient


@pytest.mark.slow
def test_zero2_bf16_stop_and_resume_continues_the_same_run(
    bf16_runs, tmp_path, tokenizers, synthetic_dataset
):
    """StarVLA's recipe (ZeRO-2 bf16): 3 steps, stop, resume for 3 more == 6 uninterrupted steps,
    exactly (CPU kernels are deterministic, and the bf16 weights are recast from DeepSpeed's
    restored float32 master weights)."""
    policy, engine = "starvla_layerroute", "zero2"
    full = bf16_runs(policy, engine)
    out = tmp_path / "split"
    args = bf16_args(policy, engine, tokenizers, synthetic_dataset, out)
    launch_train(ENGINES[engine], [*args, f"--trainer.steps_per_run={SAVE_FREQ}"], tmp_path / "first.log")
    assert logged_losses(out) == logged_losses(full.out)[:SAVE_FREQ]
    resumed = launch_train(
        ENGINES[engine], ["--resume=true", f"--output_dir={out}"], tmp_path / "resumed.log"
    )
    assert f"at step {SAVE_FREQ}" in resumed
    assert logged_losses(out) == logged_losses(full.out)  # appended: steps 1-3, then 4-6
    model = Path("checkpoints") / f"{STEPS:06d}" / "pretrained_model" / "model.safetensors"
    a, b = load_file(full.out / model), load_file(out / model)
    assert a.keys() == b.keys()
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    assert not differ, f"{len(differ)} tensors differ after the resume, e.g. {differ[:4]}"


def _pi05():
    import pi05_utils

    policy = pi05_utils.tiny_policy()
    pi05_utils.randomize_routing(policy)
    return policy, pi05_utils.make_batch()


def _starvla(processor_dir: Path):
    import starvla_utils

    policy = starvla_utils.tiny_policy(processor_dir)
    starvla_utils.randomize_routing(policy)
    return policy, starvla_utils.make_batch()


@pytest.mark.parametrize("policy_type", POLICIES)
def test_bf16_weights_train_in_float32_loss_and_act(policy_type, tiny_qwen_vl_dir):
    """A model whose weights are all bf16 (as DeepSpeed holds them): float32 inputs are cast at
    the boundary, the loss is float32, and ``select_action`` gives float32 actions close to
    the float32 model's for the same noise."""
    policy, batch = _pi05() if policy_type == "pi05_layerroute" else _starvla(tiny_qwen_vl_dir)
    obs = {k: v for k, v in batch.items() if k != "action"}
    chunk = policy.config.chunk_size
    noise = torch.randn(2, chunk, policy.config.max_action_dim or batch["action"].shape[-1])
    with torch.no_grad():
        reference = policy.predict_action_chunk(obs, noise=noise)
    policy.to(torch.bfloat16).train()
    loss, _ = policy.forward(batch)
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    assert grads and all(g.dtype == torch.bfloat16 and torch.isfinite(g).all() for g in grads)

    policy.eval()
    policy.reset()
    action = policy.select_action(obs)
    assert action.dtype == torch.float32 and action.shape == (2, batch["action"].shape[-1])
    assert torch.isfinite(action).all()
    with torch.no_grad():
        actions = policy.predict_action_chunk(obs, noise=noise)
    assert actions.dtype == torch.float32 and actions.shape == reference.shape
    torch.testing.assert_close(actions, reference, atol=2e-2, rtol=0)  # measured: 5e-3 (pi05), 7e-4
