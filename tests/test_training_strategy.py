"""Recipes -> strategy plans: parsing, batch arithmetic, and the errors for recipes that disagree."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from lerobot.configs.default import DatasetConfig
from lerobot.optim import AdamWConfig

from lerobot_layerroute.training.config import TrainConfig, TrainerConfig
from lerobot_layerroute.training.errors import RecipeError
from lerobot_layerroute.training.strategy import Recipe, resolve_plan

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
ACCELERATE_RECIPES = sorted((RECIPES / "accelerate").glob("*.yaml"))


def _cfg(recipe: Path | None, batch_size: int = 32, **trainer) -> TrainConfig:
    """A config without a policy: resolve_plan only reads the batch, optimizer and trainer fields."""
    cfg = TrainConfig(dataset=DatasetConfig(repo_id="local/x"), batch_size=batch_size)
    cfg.optimizer = AdamWConfig(lr=5e-5, betas=(0.9, 0.95), eps=1e-8, weight_decay=1e-8, grad_clip_norm=1.0)
    cfg.trainer = TrainerConfig(recipe=str(recipe) if recipe else None, **trainer)
    return cfg


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_every_accelerate_recipe_parses():
    assert {p.name for p in ACCELERATE_RECIPES} >= {
        "single_gpu.yaml",
        "ddp_8gpu.yaml",
        "deepspeed_zero2_8gpu.yaml",
        "deepspeed_zero2_multinode.yaml",
        "cpu_ddp_2proc.yaml",
        "cpu_zero2_2proc.yaml",
    }
    for path in ACCELERATE_RECIPES:
        recipe = Recipe.from_yaml(path)
        assert recipe.num_processes >= 1, path
        if recipe.strategy == "deepspeed":
            assert recipe.deepspeed_config["zero_optimization"]["stage"] == 2, path


def test_paper_zero2_recipe_resolves_to_the_papers_numbers():
    plan = resolve_plan(_cfg(RECIPES / "accelerate" / "deepspeed_zero2_8gpu.yaml", batch_size=32))
    assert (plan.strategy, plan.world_size, plan.micro_batch_size) == ("deepspeed", 8, 32)
    assert (plan.gradient_accumulation_steps, plan.global_batch_size) == (1, 256)
    assert plan.mixed_precision == "bf16" and plan.grad_clip_norm == 1.0
    ds = plan.deepspeed_config
    zero = ds["zero_optimization"]
    assert zero["stage"] == 2 and zero["overlap_comm"] and zero["contiguous_gradients"]
    assert zero["reduce_bucket_size"] == zero["allgather_bucket_size"] == 500_000_000
    assert ds["bf16"]["enabled"] is True and ds["fp16"]["enabled"] is False
    assert (ds["train_micro_batch_size_per_gpu"], ds["train_batch_size"], ds["gradient_clipping"]) == (
        32,
        256,
        1.0,
    )

    from accelerate.utils import DeepSpeedPlugin

    plugin = DeepSpeedPlugin(hf_ds_config=json.loads(json.dumps(ds)))  # Accelerate accepts the merged config
    assert plugin.zero_stage == 2


def test_ddp_single_and_multinode_recipes():
    ddp = resolve_plan(_cfg(RECIPES / "accelerate" / "ddp_8gpu.yaml", global_batch_size=256))
    assert (ddp.strategy, ddp.world_size, ddp.global_batch_size, ddp.mixed_precision) == (
        "ddp",
        8,
        256,
        "bf16",
    )
    single = resolve_plan(_cfg(RECIPES / "accelerate" / "single_gpu.yaml"))
    assert (single.strategy, single.world_size, single.global_batch_size) == ("single", 1, 32)
    multi = resolve_plan(_cfg(RECIPES / "accelerate" / "deepspeed_zero2_multinode.yaml"))
    assert (multi.world_size, multi.num_machines, multi.global_batch_size) == (16, 2, 512)
    assert multi.deepspeed_config["train_batch_size"] == 512  # "auto" filled in
    cpu = resolve_plan(_cfg(RECIPES / "accelerate" / "cpu_zero2_2proc.yaml", batch_size=2))
    assert cpu.deepspeed_config["train_micro_batch_size_per_gpu"] == 2
    assert cpu.deepspeed_config["train_batch_size"] == 4
    assert cpu.mixed_precision in ("no", "bf16")  # "auto": what the hardware has


def test_no_recipe_means_the_launcher_environment():
    plan = resolve_plan(_cfg(None, batch_size=4), env={})
    assert (plan.strategy, plan.world_size, plan.global_batch_size) == ("single", 1, 4)
    plan = resolve_plan(_cfg(None, batch_size=4), env={"WORLD_SIZE": "2"})
    assert (plan.strategy, plan.world_size, plan.global_batch_size) == ("ddp", 2, 8)


# ------------------------------------------------------------------------ bad recipes
def test_batch_size_disagreeing_with_the_deepspeed_micro_batch(tmp_path):
    with pytest.raises(RecipeError, match=r"train_micro_batch_size_per_gpu=32 but --batch_size=16"):
        resolve_plan(_cfg(RECIPES / "accelerate" / "deepspeed_zero2_8gpu.yaml", batch_size=16))


def test_world_size_disagreeing_with_the_global_batch(tmp_path):
    ds = json.loads((RECIPES / "deepspeed" / "zero2_bf16_8gpu.json").read_text())
    _write(tmp_path, "ds.json", json.dumps(ds))
    recipe = _write(
        tmp_path,
        "zero2_4gpu.yaml",
        "distributed_type: DEEPSPEED\nnum_processes: 4\ndeepspeed_config:\n  deepspeed_config_file: "
        f"{tmp_path / 'ds.json'}\n",
    )
    with pytest.raises(
        RecipeError, match=r"train_batch_size=256, but --batch_size=32 x .* world size 4 = 128"
    ):
        resolve_plan(_cfg(recipe))


def test_expected_global_batch_disagreeing_with_the_world(tmp_path):
    with pytest.raises(RecipeError, match=r"global_batch_size=256, but --batch_size=32 .* world size 1"):
        resolve_plan(_cfg(RECIPES / "accelerate" / "single_gpu.yaml", global_batch_size=256))


def test_other_recipe_mistakes(tmp_path):
    cases = {
        "distributed_type: MULTI_GPU\nnum_processes: 2\nuse_cpu: true\n": "start ONE process",
        "distributed_type: NO\nnum_processes: 4\n": "runs one process",
        "distributed_type: MULTI_GPU\nnum_processes: 1\n": "needs num_processes >= 2",
        "distributed_type: MULTI_GPU\nnum_processes: 6\nnum_machines: 4\n": "not a multiple",
        "distributed_type: TPU_POD\nnum_processes: 8\n": "not supported",
        "distributed_type: DEEPSPEED\nnum_processes: 2\ndeepspeed_config:\n  deepspeed_config_file: nope.json\n": "does not exist",
    }
    for i, (text, message) in enumerate(cases.items()):
        with pytest.raises(RecipeError, match=message):
            resolve_plan(_cfg(_write(tmp_path, f"r{i}.yaml", text)))
    with pytest.raises(RecipeError, match="does not exist"):
        resolve_plan(_cfg(tmp_path / "missing.yaml"))
    clip = _write(
        tmp_path,
        "clip.yaml",
        "distributed_type: DEEPSPEED\nnum_processes: 2\ndeepspeed_config:\n  zero_stage: 2\n"
        "  gradient_clipping: 0.5\n",
    )
    with pytest.raises(
        RecipeError, match=re.escape("gradient_clipping=0.5 but the optimizer's grad_clip_norm is 1.0")
    ):
        resolve_plan(_cfg(clip, batch_size=2))
    with pytest.raises(RecipeError, match=re.escape("--trainer.strategy=deepspeed but")):
        resolve_plan(_cfg(RECIPES / "accelerate" / "ddp_8gpu.yaml", strategy="deepspeed"))
    with pytest.raises(RecipeError, match=re.escape("--trainer.mixed_precision=fp16 but")):
        resolve_plan(_cfg(RECIPES / "accelerate" / "ddp_8gpu.yaml", mixed_precision="fp16"))
