"""From a recipe to a plan: single process, DDP, DeepSpeed ZeRO, FSDP.

A *recipe* is an Accelerate config YAML (``accelerate launch --config_file RECIPE``),
optionally pointing at a DeepSpeed JSON. :func:`resolve_plan` reads it together with the
run's flags and fixes every number before anything is built: world size, micro-batch,
gradient accumulation, global batch, mixed precision, clipping, and the DeepSpeed config
with every ``"auto"`` filled in. Disagreements (say, a DeepSpeed ``train_batch_size`` that
is not ``micro x accumulation x world``) are :class:`RecipeError`\\ s. The engine the plan
names (:mod:`.engines`: one class per engine) builds the :class:`accelerate.Accelerator` and
checks the launched world against the plan.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from .errors import RecipeError

if TYPE_CHECKING:
    from .config import TrainConfig

_DISTRIBUTED_TYPES = {
    "NO": "single",
    "MULTI_GPU": "ddp",
    "MULTI_CPU": "ddp",
    "MULTI_XPU": "ddp",
    "MULTI_NPU": "ddp",
    "MULTI_MLU": "ddp",
    "MULTI_HPU": "ddp",
    "DEEPSPEED": "deepspeed",
    "FSDP": "fsdp",
}
#: Keys of an accelerate YAML's ``deepspeed_config`` that map onto the DeepSpeed JSON.
_INLINE_DS_KEYS = {
    "gradient_accumulation_steps": "gradient_accumulation_steps",
    "gradient_clipping": "gradient_clipping",
}


@dataclass(frozen=True)
class Recipe:
    """What an Accelerate config YAML (or the launcher's environment) says about the run."""

    source: str
    strategy: str
    num_processes: int
    num_machines: int = 1
    mixed_precision: str | None = None
    deepspeed_config: dict[str, Any] | None = None
    deepspeed_config_file: str | None = None
    fsdp_config: dict[str, Any] | None = None

    @classmethod
    def from_yaml(cls, path: str | Path) -> Recipe:
        import yaml

        path = Path(path)
        if not path.is_file():
            raise RecipeError(
                f"trainer.recipe={str(path)!r} does not exist (expected an accelerate config YAML)."
            )
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise RecipeError(f"Recipe {path} is not valid YAML: {e}") from e
        if not isinstance(data, dict):
            raise RecipeError(
                f"Recipe {path} must be a mapping of accelerate config keys, got {type(data).__name__}."
            )
        dtype = data.get("distributed_type", "NO")
        dtype = "NO" if dtype is False else str(dtype).upper()  # YAML 1.1 reads a bare NO as false
        if dtype not in _DISTRIBUTED_TYPES:
            raise RecipeError(
                f"Recipe {path}: distributed_type={dtype!r} is not supported; use one of {sorted(_DISTRIBUTED_TYPES)}."
            )
        strategy = _DISTRIBUTED_TYPES[dtype]
        num_processes = _positive_int(data.get("num_processes", 1), "num_processes", path)
        num_machines = _positive_int(data.get("num_machines", 1), "num_machines", path)
        if num_processes % num_machines:
            raise RecipeError(
                f"Recipe {path}: num_processes={num_processes} (the total over all machines) is not a multiple "
                f"of num_machines={num_machines}."
            )
        if strategy == "single" and num_processes != 1:
            raise RecipeError(
                f"Recipe {path}: distributed_type NO runs one process, but num_processes={num_processes}."
            )
        if strategy == "ddp" and num_processes < 2:
            raise RecipeError(
                f"Recipe {path}: distributed_type {dtype} needs num_processes >= 2, got {num_processes}."
            )
        if data.get("use_cpu") and num_processes > 1:
            raise RecipeError(
                f"Recipe {path}: use_cpu=true makes `accelerate launch` start ONE process whatever num_processes "
                f"says ({num_processes}); remove use_cpu (the trainer falls back to gloo on CPU-only hosts)."
            )
        mixed = data.get("mixed_precision")
        ds_config, ds_file = None, None
        if strategy == "deepspeed":
            ds_config, ds_file = _recipe_deepspeed_config(data.get("deepspeed_config") or {}, path)
        fsdp = dict(data.get("fsdp_config") or {}) if strategy == "fsdp" else None
        return cls(
            source=str(path),
            strategy=strategy,
            num_processes=num_processes,
            num_machines=num_machines,
            mixed_precision=None if mixed in (None, "") else str(mixed),
            deepspeed_config=ds_config,
            deepspeed_config_file=ds_file,
            fsdp_config=fsdp,
        )

    @classmethod
    def from_environment(cls, env: Mapping[str, str] | None = None) -> Recipe:
        """What ``accelerate launch`` / ``torchrun`` put in the environment (no recipe file)."""
        env = os.environ if env is None else env
        world = int(env.get("WORLD_SIZE", "1") or 1)
        mixed = env.get("ACCELERATE_MIXED_PRECISION")
        if env.get("ACCELERATE_USE_DEEPSPEED", "false").lower() == "true":
            file = env.get("ACCELERATE_DEEPSPEED_CONFIG_FILE")
            if file and file != "none":
                config = _load_json(Path(file), "ACCELERATE_DEEPSPEED_CONFIG_FILE")
            else:
                config = {
                    "zero_optimization": {"stage": int(env.get("ACCELERATE_DEEPSPEED_ZERO_STAGE", "2"))}
                }
                for name in ("gradient_accumulation_steps", "gradient_clipping"):
                    value = env.get(f"ACCELERATE_{name.upper()}")
                    if value not in (None, "", "auto"):
                        config[name] = float(value) if name == "gradient_clipping" else int(value)
            return cls("environment", "deepspeed", world, 1, mixed, config, file)
        if env.get("ACCELERATE_USE_FSDP", "false").lower() == "true":
            return cls("environment", "fsdp", world, 1, mixed, fsdp_config={})
        return cls("environment", "ddp" if world > 1 else "single", world, 1, mixed)


@dataclass
class StrategyPlan:
    """Every number of the distributed set-up, fixed before anything is built."""

    strategy: str
    world_size: int
    num_machines: int
    micro_batch_size: int
    gradient_accumulation_steps: int
    global_batch_size: int
    mixed_precision: str
    grad_clip_norm: float
    cpu: bool
    recipe: str
    deepspeed_config: dict[str, Any] | None = None
    fsdp_config: dict[str, Any] | None = field(default=None)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _positive_int(value: Any, name: str, path: Path) -> int:
    try:
        number = int(value)
    except (TypeError, ValueError):
        raise RecipeError(f"Recipe {path}: {name}={value!r} is not an integer.") from None
    if number < 1:
        raise RecipeError(f"Recipe {path}: {name} must be >= 1, got {number}.")
    return number


def _load_json(path: Path, what: str) -> dict[str, Any]:
    if not path.is_file():
        raise RecipeError(f"{what}: DeepSpeed config {path} does not exist.")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RecipeError(f"{what}: DeepSpeed config {path} is not valid JSON: {e}") from e
    if not isinstance(data, dict):
        raise RecipeError(f"{what}: DeepSpeed config {path} must be a JSON object.")
    return data


def _find_relative(name: str, recipe: Path) -> Path:
    """``name`` as given (absolute or relative to the cwd), else relative to the recipe's ancestors."""
    candidate = Path(name)
    if candidate.is_absolute() or candidate.exists():
        return candidate
    for base in recipe.resolve().parents:
        if (base / candidate).exists():
            return base / candidate
    return candidate


def _recipe_deepspeed_config(section: Mapping[str, Any], path: Path) -> tuple[dict[str, Any], str | None]:
    file = section.get("deepspeed_config_file")
    if file:
        clash = sorted(
            k for k in ("zero_stage", *_INLINE_DS_KEYS, "offload_optimizer_device") if k in section
        )
        if clash:
            raise RecipeError(
                f"Recipe {path}: deepspeed_config sets both deepspeed_config_file and {clash}; "
                "accelerate refuses that mix. Put those values in the DeepSpeed JSON."
            )
        resolved = _find_relative(str(file), path)
        return _load_json(resolved, f"Recipe {path}"), str(resolved)
    config: dict[str, Any] = {"zero_optimization": {"stage": int(section.get("zero_stage", 2))}}
    for key, ds_key in _INLINE_DS_KEYS.items():
        if key in section:
            config[ds_key] = section[key]
    device = section.get("offload_optimizer_device")
    if device and device != "none":
        config["zero_optimization"]["offload_optimizer"] = {"device": device}
    return config, None


def _ds_precision(ds: Mapping[str, Any]) -> str | None:
    """The precision a DeepSpeed config fixes, or None where it leaves it ``auto``."""
    for name in ("bf16", "fp16"):
        enabled = (ds.get(name) or {}).get("enabled")
        if enabled is True or str(enabled).lower() == "true":
            return name
    values = [(ds.get(name) or {}).get("enabled") for name in ("bf16", "fp16")]
    if any(v == "auto" for v in values) or all(v is None for v in values):
        return None
    return "no"


def hardware_mixed_precision() -> str:
    """bf16 where the GPU supports it, else full precision (the paper trains in bf16)."""
    if torch.cuda.is_available() and torch.cuda.is_bf16_supported():
        return "bf16"
    return "no"


def _is_auto(value: Any) -> bool:
    return value is None or value == "auto"


def resolve_plan(cfg: TrainConfig, env: Mapping[str, str] | None = None) -> StrategyPlan:
    """Read the recipe (or the launcher's environment) and check it against the run's flags."""
    tcfg = cfg.trainer
    recipe = Recipe.from_yaml(tcfg.recipe) if tcfg.recipe else Recipe.from_environment(env)
    where = f"recipe {recipe.source}" if tcfg.recipe else "the launcher environment"

    strategy = recipe.strategy
    if tcfg.strategy != "auto" and tcfg.strategy != strategy:
        raise RecipeError(
            f"--trainer.strategy={tcfg.strategy} but {where} sets up {strategy} "
            f"({recipe.num_processes} process(es)); drop the flag or launch with a matching recipe."
        )
    world = recipe.num_processes
    micro = cfg.batch_size
    clip = float(cfg.optimizer.grad_clip_norm) if cfg.optimizer is not None else 0.0
    ds = copy.deepcopy(recipe.deepspeed_config) if recipe.deepspeed_config is not None else None

    # Gradient accumulation: the flag, else the DeepSpeed config's, else 1.
    ds_accum = (
        None
        if ds is None or _is_auto(ds.get("gradient_accumulation_steps"))
        else int(ds["gradient_accumulation_steps"])
    )
    accum = tcfg.gradient_accumulation_steps
    if accum is not None and ds_accum is not None and accum != ds_accum:
        raise RecipeError(
            f"--trainer.gradient_accumulation_steps={accum} but {where} sets gradient_accumulation_steps={ds_accum}."
        )
    accum = accum or ds_accum or 1
    global_batch = micro * accum * world

    # Mixed precision: an explicit flag, else the recipe's, else what the hardware has.
    recipe_mp = recipe.mixed_precision
    ds_mp = _ds_precision(ds) if ds is not None else None
    if recipe_mp is not None and ds_mp is not None and recipe_mp != ds_mp:
        raise RecipeError(f"{where}: mixed_precision={recipe_mp} but its DeepSpeed config enables {ds_mp}.")
    recipe_mp = recipe_mp or ds_mp
    if tcfg.mixed_precision != "auto" and recipe_mp is not None and tcfg.mixed_precision != recipe_mp:
        raise RecipeError(f"--trainer.mixed_precision={tcfg.mixed_precision} but {where} uses {recipe_mp}.")
    mixed = (
        tcfg.mixed_precision if tcfg.mixed_precision != "auto" else (recipe_mp or hardware_mixed_precision())
    )

    if ds is not None:
        zero = ds.get("zero_optimization")
        if not isinstance(zero, dict) or "stage" not in zero:
            raise RecipeError(f"{where}: the DeepSpeed config has no zero_optimization.stage.")
        ds_micro = ds.get("train_micro_batch_size_per_gpu")
        if not _is_auto(ds_micro) and int(ds_micro) != micro:
            raise RecipeError(
                f"{where} sets train_micro_batch_size_per_gpu={ds_micro} but --batch_size={micro}; "
                f"pass --batch_size={ds_micro} (the per-device batch)."
            )
        ds_total = ds.get("train_batch_size")
        if not _is_auto(ds_total) and int(ds_total) != global_batch:
            raise RecipeError(
                f"{where} sets train_batch_size={ds_total}, but --batch_size={micro} x gradient accumulation "
                f"{accum} x world size {world} = {global_batch}. Fix the batch size, the accumulation or "
                "num_processes so that they agree."
            )
        ds_clip = ds.get("gradient_clipping")
        if not _is_auto(ds_clip) and cfg.optimizer is not None and float(ds_clip) != clip:
            raise RecipeError(
                f"{where} sets gradient_clipping={ds_clip} but the optimizer's grad_clip_norm is {clip}; "
                f"pass --optimizer.grad_clip_norm={ds_clip} or change the DeepSpeed config."
            )
        ds.update(
            train_micro_batch_size_per_gpu=micro,
            gradient_accumulation_steps=accum,
            train_batch_size=global_batch,
            gradient_clipping=float(ds_clip) if not _is_auto(ds_clip) else clip,
        )
        ds["bf16"] = {**(ds.get("bf16") or {}), "enabled": mixed == "bf16"}
        if mixed == "bf16" and str(ds["bf16"].get("check_grad_overflow", True)).lower() == "false":
            raise RecipeError(
                f"{where} sets bf16.check_grad_overflow=false; the trainer relies on DeepSpeed's overflow "
                "check to skip steps with non-finite gradients. Remove the key."
            )
        ds["fp16"] = {**(ds.get("fp16") or {}), "enabled": mixed == "fp16"}
        ds.setdefault("steps_per_print", 10**9)

    if tcfg.global_batch_size is not None and tcfg.global_batch_size != global_batch:
        raise RecipeError(
            f"--trainer.global_batch_size={tcfg.global_batch_size}, but --batch_size={micro} x gradient "
            f"accumulation {accum} x world size {world} ({where}) = {global_batch}."
        )
    return StrategyPlan(
        strategy=strategy,
        world_size=world,
        num_machines=recipe.num_machines,
        micro_batch_size=micro,
        gradient_accumulation_steps=accum,
        global_batch_size=global_batch,
        mixed_precision=mixed,
        grad_clip_norm=clip,
        cpu=not torch.cuda.is_available(),
        recipe=recipe.source,
        deepspeed_config=ds,
        fsdp_config=recipe.fsdp_config,
    )
