"""The trainer's configuration: LeRobot's ``TrainPipelineConfig`` plus a ``trainer`` group.

Every ``lerobot-train`` flag keeps its meaning (``--dataset.*``, ``--policy.*``, ``--steps``,
``--batch_size``, ``--output_dir``, ``--seed``, ``--wandb.*``, ``--log_freq``,
``--save_freq``, ``--num_workers``, ``--resume``, ...); ``--trainer.*`` adds what
``lerobot-train`` lacks: the distributed strategy and its recipe, rank-seeded randomness,
keep-last-k checkpoints and time-sliced runs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig

from .errors import TrainerSetupError

STRATEGIES = ("auto", "single", "ddp", "deepspeed", "fsdp")
MIXED_PRECISIONS = ("auto", "no", "bf16", "fp16")


@dataclass
class TrainerConfig:
    #: Accelerate config YAML the run is launched with (``accelerate launch --config_file``).
    #: The trainer reads the same file to resolve the strategy, check the batch arithmetic
    #: and assert the live world size. None: take what ``accelerate launch`` put in the env.
    recipe: str | None = None
    #: ``auto`` (from the recipe / launcher), ``single``, ``ddp``, ``deepspeed`` or ``fsdp``.
    strategy: str = "auto"
    #: ``auto``: the recipe's, else bf16 where the GPU supports it, else none.
    mixed_precision: str = "auto"
    #: Micro-batches per optimization step; None: the recipe's (DeepSpeed config), else 1.
    gradient_accumulation_steps: int | None = None
    #: Expected global batch (batch_size x world size x accumulation), checked at start-up;
    #: None: not checked.
    global_batch_size: int | None = None
    #: Checkpoints kept on disk (the newest k; 0 keeps all). ``last`` always points at one.
    keep_last_checkpoints: int = 3
    #: Stop after this many optimization steps in this launch (a checkpoint is written), so
    #: a run can be time-sliced and resumed with ``--resume=true``. 0: no limit.
    steps_per_run: int = 0
    #: Seed every rank with ``seed + rank`` (the paper); False seeds every rank alike.
    rank_seeding: bool = True
    #: Seed of the data order (sampler permutation, per-sample draws, workers); None: ``--seed``.
    #: Fix it to train several model seeds on one data order (ablation studies).
    data_seed: int | None = None
    #: ``torch.use_deterministic_algorithms(True)`` and deterministic cuDNN.
    deterministic: bool = False
    ddp_find_unused_parameters: bool = True
    #: DDP's ``gradient_as_bucket_view``: gradients are views into the all-reduce buckets (one
    #: copy of the gradients less; issue 23). The update is the same.
    ddp_gradient_as_bucket_view: bool = False
    #: How AdamW runs (``training.optim``): ``foreach`` (grouped kernels), ``fused`` (one kernel;
    #: the device must have a fused AdamW) or ``for_loop`` (one parameter at a time, the least
    #: temporary memory; issue 23). The update is the same.
    adamw_implementation: str = "foreach"
    #: JSONL metrics file, relative to ``output_dir``.
    metrics_file: str = "metrics.jsonl"
    progress_bar: bool = True
    #: Print the resolved configuration and strategy, then exit (also ``--dry-run``).
    dry_run: bool = False
    #: Memory of one device (GiB) that a dry run checks the planned per-GPU peak against;
    #: None: the GPU's own (``torch.cuda.get_device_properties``), no check without a GPU.
    device_memory_gib: float | None = None
    #: A step whose batch (after the preprocessor), loss or gradient norm is not finite is
    #: skipped on every rank (no update; see ``training.nonfinite``); after this many skipped
    #: steps in a row the run stops with an error (exit status 5, ``NON_FINITE``), ``checkpoints/last``
    #: intact.
    max_consecutive_skips: int = 10

    def validate(self) -> None:
        if self.strategy not in STRATEGIES:
            raise TrainerSetupError(
                f"trainer.strategy={self.strategy!r} is not one of {', '.join(STRATEGIES)}."
            )
        if self.mixed_precision not in MIXED_PRECISIONS:
            raise TrainerSetupError(
                f"trainer.mixed_precision={self.mixed_precision!r} is not one of {', '.join(MIXED_PRECISIONS)}."
            )
        if self.gradient_accumulation_steps is not None and self.gradient_accumulation_steps < 1:
            raise TrainerSetupError(
                f"trainer.gradient_accumulation_steps must be >= 1, got {self.gradient_accumulation_steps}."
            )
        if self.keep_last_checkpoints < 0:
            raise TrainerSetupError(
                f"trainer.keep_last_checkpoints must be >= 0 (0 keeps all), got {self.keep_last_checkpoints}."
            )
        if self.steps_per_run < 0:
            raise TrainerSetupError(f"trainer.steps_per_run must be >= 0, got {self.steps_per_run}.")
        if self.global_batch_size is not None and self.global_batch_size < 1:
            raise TrainerSetupError(f"trainer.global_batch_size must be >= 1, got {self.global_batch_size}.")
        if self.device_memory_gib is not None and not self.device_memory_gib > 0:
            raise TrainerSetupError(
                f"trainer.device_memory_gib must be a positive number of GiB (or unset), got {self.device_memory_gib}."
            )
        from .optim import ADAMW_IMPLEMENTATIONS

        if self.adamw_implementation not in ADAMW_IMPLEMENTATIONS:
            raise TrainerSetupError(
                f"trainer.adamw_implementation={self.adamw_implementation!r} is not one of "
                f"{', '.join(ADAMW_IMPLEMENTATIONS)}."
            )
        if self.max_consecutive_skips < 1:
            raise TrainerSetupError(
                f"trainer.max_consecutive_skips must be >= 1 (skipped steps in a row before the run stops), "
                f"got {self.max_consecutive_skips}."
            )


@dataclass
class TrainDatasetConfig(DatasetConfig):
    """LeRobot's ``--dataset.*`` group plus ``--dataset.mixture``.

    Either ``--dataset.repo_id`` (one dataset, exactly as ``lerobot-train``) or
    ``--dataset.mixture=FILE`` (a multi-source mixture, :mod:`.data`); with a mixture,
    ``--dataset.root`` is the base directory of its sources.
    """

    repo_id: str | None = None
    #: A mixture file (YAML: ``stats_merge`` and sources with repo_id / root / name / weight /
    #: cameras / rename_map / episodes / task_from / stats_group; :mod:`.data.spec`).
    mixture: str | None = None

    def validate(self) -> None:
        if (self.repo_id is None) == (self.mixture is None):
            raise TrainerSetupError(
                "Give exactly one of --dataset.repo_id=ID (one dataset) and --dataset.mixture=FILE "
                f"(a multi-source mixture); got repo_id={self.repo_id!r}, mixture={self.mixture!r}."
            )
        if self.mixture is None:
            return
        from pathlib import Path

        path = Path(self.mixture)
        if not path.is_file():
            raise TrainerSetupError(f"--dataset.mixture={self.mixture}: no such file.")
        self.mixture = str(path.resolve())  # a resumed run finds it from any directory
        unsupported = {
            "--dataset.streaming=true": self.streaming,
            "--dataset.eval_split > 0": self.eval_split > 0,
            "--dataset.episodes (give `episodes:` per source)": self.episodes is not None,
        }
        used = [name for name, on in unsupported.items() if on]
        if used:
            raise TrainerSetupError(f"--dataset.mixture does not support {', '.join(used)}.")


@dataclass
class TrainConfig(TrainPipelineConfig):
    """``TrainPipelineConfig`` (every ``lerobot-train`` flag) plus ``--trainer.*``.

    Subclass it to add a tool's own top-level flags (``lerobot_layerroute.train`` does) and
    pass the subclass to ``training.cli.main(config_class=...)``.
    """

    dataset: TrainDatasetConfig
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    def validate(self) -> None:
        self.trainer.validate()
        if isinstance(self.dataset, TrainDatasetConfig):
            self.dataset.validate()
            if self.dataset.mixture is not None and self.rename_map:
                raise TrainerSetupError(
                    "--rename_map does not apply to --dataset.mixture; give each source its own rename_map."
                )
        unsupported = {
            "--reward_model.*": self.reward_model is not None,
            "--peft.*": self.peft is not None,
            "--sample_weighting.*": self.sample_weighting is not None,
            "--job.target (HF Jobs)": self.job.is_remote,
            "--save_checkpoint_to_hub=true": self.save_checkpoint_to_hub,
        }
        used = [name for name, on in unsupported.items() if on]
        if used:
            raise TrainerSetupError(
                f"lerobot-layerroute-train does not support {', '.join(used)}; use lerobot-train for those."
            )
        if self.steps < 1:
            raise TrainerSetupError(f"--steps must be >= 1, got {self.steps}.")
        if self.batch_size < 1:
            raise TrainerSetupError(f"--batch_size must be >= 1, got {self.batch_size}.")
        super().validate()
