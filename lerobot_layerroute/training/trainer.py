"""The training loop: orchestration only, no policy-specific code.

:class:`Trainer` assembles components that each do one job (strategy, seeding, data,
optimizer, checkpoints, callbacks) and runs::

    setup:  plan + Accelerator -> world check -> pre-flight -> seed + rank -> dataset ->
            sampler/loader -> policy (broadcast from rank 0) -> processors -> optimizer,
            schedule -> accelerator.prepare -> resume (weights, optimizer, schedule, RNGs,
            data position)
    loop:   per step, ``gradient_accumulation_steps`` micro-batches of
            forward -> backward, then clip -> optimizer step -> schedule step -> policy.update();
            a non-finite batch, loss or gradient norm on any rank skips the step everywhere
            (:mod:`.nonfinite`), and too many skips in a row stop the run

A policy takes part through LeRobot's policy interface only:

* ``forward(batch) -> (loss, outputs)``: the loss and a dict of logged values;
* ``get_optim_params()`` (optional): parameter groups with their learning rates;
* ``update()`` (optional): called after every optimization step (e.g. EMA targets).

Callbacks (and scripts) log through :meth:`Trainer.log`: one JSON line per call in the
``--trainer.metrics_file`` and, with ``--wandb.enable=true``, Weights & Biases (main process).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from . import strategy as strategy_lib
from .callbacks import Callback, CallbackList, default_callbacks
from .checkpoint import CheckpointManager, read_trainer_state, resolve_resume_checkpoint
from .config import TrainConfig
from .data import build_loader, build_sampler, check_dataset_available, data_seed, make_datasets
from .errors import NonFiniteTrainingError, ResumeError, TrainerSetupError
from .nonfinite import REASONS, StepHealth, agree, format_sample
from .optim import build_optimizer, build_scheduler, group_learning_rates
from .runlog import RunLog
from .runtime import write_runtime_record
from .seeding import SeedRecord, seed_everything

logger = logging.getLogger(__name__)


@dataclass
class FitResult:
    step: int
    stopped_early: bool
    output_dir: Path
    last_checkpoint: Path | None


def _outputs_to_metrics(outputs: Mapping[str, Any] | None) -> dict[str, Any]:
    metrics = {}
    for key, value in (outputs or {}).items():
        if key == "loss":
            continue
        if isinstance(value, int | float) and not isinstance(value, bool):
            metrics[f"policy/{key}"] = float(value)
        elif isinstance(value, torch.Tensor) and value.numel() == 1:
            metrics[f"policy/{key}"] = value.detach()
    return metrics


class Trainer:
    """Fits a LeRobot policy described by a validated :class:`TrainConfig`."""

    def __init__(
        self,
        cfg: TrainConfig,
        callbacks: Sequence[Callback] = (),
        *,
        use_default_callbacks: bool = True,
    ) -> None:
        self.cfg = cfg
        defaults = default_callbacks(cfg) if use_default_callbacks else []
        self.callbacks = CallbackList([*defaults, *callbacks])
        self.checkpoints = CheckpointManager(
            Path(cfg.output_dir), cfg.steps, cfg.trainer.keep_last_checkpoints
        )
        self.step = 0
        self.start_step = 0
        self.should_stop = False
        self.accelerator = None
        self.plan: strategy_lib.StrategyPlan | None = None
        self.seeds: SeedRecord | None = None
        self.dataset = None
        self.eval_dataset = None
        self.policy = None
        self.preprocessor = None
        self.postprocessor = None
        self.optimizer = None
        self.scheduler = None
        self.loader = None
        self.engine_info: dict[str, Any] = {}
        self.resumed_from: Path | None = None
        #: Optimisation steps skipped for non-finite data, loss or gradients: in all, and in a row.
        self.skipped_steps = 0
        self.consecutive_skips = 0
        #: Where :meth:`log` writes; opened at the end of :meth:`setup` on the main process.
        self.run_log = RunLog()

    # ------------------------------------------------------------------ views
    @property
    def is_main_process(self) -> bool:
        return self.accelerator is None or self.accelerator.is_main_process

    @property
    def rank(self) -> int:
        return 0 if self.accelerator is None else self.accelerator.process_index

    @property
    def world_size(self) -> int:
        return 1 if self.accelerator is None else self.accelerator.num_processes

    @property
    def unwrapped_policy(self) -> torch.nn.Module:
        return self.accelerator.unwrap_model(self.policy)

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint records about the run besides the tensors (``trainer_state.json``)."""
        assert self.plan is not None and self.seeds is not None and self.loader is not None
        return {
            "step": self.step,
            "total_steps": self.cfg.steps,
            "data": self.loader.state_dict(),
            "batches_per_epoch": self.loader.batches_per_epoch,
            "world_size": self.world_size,
            "strategy": self.plan.strategy,
            "micro_batch_size": self.plan.micro_batch_size,
            "gradient_accumulation_steps": self.plan.gradient_accumulation_steps,
            "global_batch_size": self.plan.global_batch_size,
            "mixed_precision": self.plan.mixed_precision,
            "seed": self.seeds.seed,
            "rank_seeds": self.seeds.per_rank,
            "rank_seeding": self.seeds.rank_seeding,
            "skipped_steps": self.skipped_steps,
            "consecutive_skips": self.consecutive_skips,
            "data_seed": data_seed(self.cfg),
        }

    def log(
        self, metrics: Mapping[str, Any], images: Mapping[str, Path] | None = None, step: int | None = None
    ) -> None:
        """Log ``metrics`` (and ``images``, PNG paths) at ``step`` (default: the current step).

        On the main process: one record ``{"step": step, **metrics}`` appended to the JSONL
        metrics file and, when enabled, the same to Weights & Biases (images as
        ``wandb.Image``). Elsewhere nothing happens, so callbacks may call it on every rank.
        """
        if not self.is_main_process:
            return
        self.run_log.log(metrics, step=self.step if step is None else step, images=images)

    # ------------------------------------------------------------------- fit
    def fit(self) -> FitResult:
        failed = True
        try:
            self.setup()
            self.callbacks.on_fit_start(self)
            self.run_loop()
            self.callbacks.on_fit_end(self)
            failed = False
        except BaseException as e:
            self.callbacks.on_exception(self, e)
            raise
        finally:
            self.teardown(synchronize=not failed)
        return FitResult(
            self.step, self.step < self.cfg.steps, Path(self.cfg.output_dir), self.checkpoints.last
        )

    def setup(self) -> None:
        cfg = self.cfg
        self.plan = strategy_lib.resolve_plan(cfg)
        self.accelerator = acc = strategy_lib.build_accelerator(self.plan, cfg)
        strategy_lib.check_world(self.plan, acc)
        if not acc.is_main_process:
            logging.getLogger().setLevel(logging.WARNING)
        if acc.num_processes > 1:
            # A default output_dir is time-stamped per process: make every rank use rank 0's.
            from accelerate.utils import broadcast_object_list

            shared = broadcast_object_list([str(cfg.output_dir)], from_process=0)
            cfg.output_dir = Path(shared[0])
            self.checkpoints = CheckpointManager(
                Path(cfg.output_dir), cfg.steps, cfg.trainer.keep_last_checkpoints
            )

        # Pre-flight, before anything expensive is built.
        check_dataset_available(cfg)
        resume_state = self._check_resume() if cfg.resume else None
        if acc.is_main_process:
            self.checkpoints.remove_stale()
        if cfg.trainer.deterministic:
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # required by deterministic cuBLAS
            torch.use_deterministic_algorithms(True, warn_only=False)
            torch.backends.cudnn.deterministic = True
            torch.backends.cudnn.benchmark = False

        # Seed + rank before the model is built (App. "Randomness control").
        seed = cfg.seed if cfg.seed is not None else 0
        self.seeds = seed_everything(seed, acc.process_index, acc.num_processes, cfg.trainer.rank_seeding)

        if acc.is_main_process:  # the main process downloads / caches first
            self.dataset, self.eval_dataset = make_datasets(cfg)
        acc.wait_for_everyone()
        if not acc.is_main_process:
            self.dataset, self.eval_dataset = make_datasets(cfg)
        sampler = build_sampler(cfg, self.dataset, acc.process_index, acc.num_processes)
        self.loader = build_loader(cfg, self.dataset, sampler, acc.process_index, acc.device)

        policy = self._build_policy()
        strategy_lib.broadcast_module_(policy)  # identical start on every rank
        self.preprocessor, self.postprocessor = self._build_processors(policy)
        optimizer = build_optimizer(policy, cfg.optimizer)
        scheduler = build_scheduler(optimizer, cfg.scheduler, cfg.steps)

        acc.wait_for_everyone()
        if scheduler is not None:
            self.policy, self.optimizer, self.scheduler = acc.prepare(policy, optimizer, scheduler)
        else:
            self.policy, self.optimizer = acc.prepare(policy, optimizer)
        # Weights live in pretrained_model/ (loaded by make_policy); Accelerate's state keeps the rest.
        acc.register_save_state_pre_hook(lambda models, weights, _dir: weights.clear())
        acc.register_load_state_pre_hook(lambda models, _dir: models.clear())
        acc.register_for_checkpointing(self.loader)

        if resume_state is not None:
            self._restore(resume_state)
        self.start_step = self.step
        self.engine_info = strategy_lib.describe_engine(acc, self.policy, self.optimizer)
        self._write_runtime_record()
        if acc.is_main_process:
            self._open_run_log()
            logger.info(
                "strategy %s: %d process(es) x batch %d x accumulation %d = global batch %d, precision %s; %s",
                self.plan.strategy,
                acc.num_processes,
                self.plan.micro_batch_size,
                self.plan.gradient_accumulation_steps,
                self.plan.global_batch_size,
                self.plan.mixed_precision,
                self.engine_info,
            )

    def _open_run_log(self) -> None:
        cfg = self.cfg
        filename = cfg.trainer.metrics_file
        self.run_log.open(
            Path(cfg.output_dir) / filename if filename else None,
            resume_step=self.start_step,
            wandb_config=cfg if cfg.wandb.enable and cfg.wandb.project else None,
        )

    def _check_resume(self) -> dict[str, Any]:
        cfg = self.cfg
        if cfg.checkpoint_path is None:
            raise ResumeError("--resume=true needs a checkpoint: pass --output_dir=RUN or --config_path=...")
        ckpt = resolve_resume_checkpoint(Path(cfg.checkpoint_path))
        state = read_trainer_state(ckpt)
        plan = self.plan
        mismatches = [
            f"{name}: checkpoint {state[name]}, now {now}"
            for name, now in (
                ("world_size", plan.world_size),
                ("micro_batch_size", plan.micro_batch_size),
                ("gradient_accumulation_steps", plan.gradient_accumulation_steps),
                ("strategy", plan.strategy),
                ("data_seed", data_seed(cfg)),
            )
            if state.get(name, now) != now
        ]
        if mismatches:
            raise ResumeError(
                f"Cannot resume {ckpt} exactly: {'; '.join(mismatches)}. Resume with the recipe and batch "
                "flags of the run that wrote it."
            )
        if state["step"] >= cfg.steps:
            raise ResumeError(
                f"{ckpt} is at step {state['step']}, already >= --steps={cfg.steps}; nothing to do."
            )
        state["path"] = ckpt
        return state

    def _build_policy(self) -> torch.nn.Module:
        from lerobot.policies import make_policy

        if self.is_main_process:
            logger.info("Creating policy %s", self.cfg.policy.type)
        return make_policy(cfg=self.cfg.policy, ds_meta=self.dataset.meta, rename_map=self.cfg.rename_map)

    def _build_processors(self, policy: torch.nn.Module):
        """LeRobot's processor pipelines, exactly as ``lerobot-train`` builds them.

        A mixture's are always built from the policy config and the mixture's metadata
        (``dataset_meta``: every source's statistics); the policy's processor factory must
        then return a normaliser that keeps them per source (a step with ``source_names``).
        """
        from lerobot.policies import make_pre_post_processors

        cfg = self.cfg
        if getattr(self.dataset, "source_names", None) is not None:
            pre, post = make_pre_post_processors(
                policy_cfg=cfg.policy, dataset_stats=self.dataset.meta.stats, dataset_meta=self.dataset.meta
            )
            if not any(getattr(step, "source_names", None) for step in pre.steps):
                raise TrainerSetupError(
                    f"--dataset.mixture: the processors of policy type {cfg.policy.type} keep one set of "
                    "statistics; a mixture needs a per-source normaliser (a processor step with "
                    "`source_names`, built from `dataset_meta.source_stats`)."
                )
            return pre, post
        pretrained = cfg.policy.pretrained_path
        kwargs: dict[str, Any] = {}
        if not pretrained or not cfg.resume:
            kwargs["dataset_stats"] = self.dataset.meta.stats
        if pretrained is not None:
            pre = {
                "device_processor": {"device": self.accelerator.device.type},
                "normalizer_processor": {
                    "features": {**policy.config.input_features, **policy.config.output_features},
                    "norm_map": policy.config.normalization_mapping,
                },
                "rename_observations_processor": {"rename_map": cfg.rename_map},
            }
            post = {
                "unnormalizer_processor": {
                    "features": policy.config.output_features,
                    "norm_map": policy.config.normalization_mapping,
                }
            }
            if not cfg.resume:
                pre["normalizer_processor"]["stats"] = self.dataset.meta.stats
                post["unnormalizer_processor"]["stats"] = self.dataset.meta.stats
            kwargs["preprocessor_overrides"] = pre
            kwargs["postprocessor_overrides"] = post
        return make_pre_post_processors(
            policy_cfg=cfg.policy,
            pretrained_path=pretrained,
            pretrained_revision=getattr(cfg.policy, "pretrained_revision", None),
            **kwargs,
        )

    def _restore(self, state: dict[str, Any]) -> None:
        ckpt: Path = state["path"]
        from lerobot.utils.constants import TRAINING_STATE_DIR

        self.accelerator.load_state(str(ckpt / TRAINING_STATE_DIR))
        self.step = int(state["step"])
        self.skipped_steps = int(state.get("skipped_steps", 0))
        self.consecutive_skips = int(state.get("consecutive_skips", 0))
        self.resumed_from = ckpt
        if self.is_main_process:
            logger.info(
                "Resumed from %s at step %d (data position %s)", ckpt, self.step, self.loader.state_dict()
            )

    def _write_runtime_record(self) -> None:
        from accelerate.utils import gather_object

        hosts = gather_object([__import__("socket").gethostname()]) if self.world_size > 1 else None
        if not self.is_main_process:
            return
        path = Path(self.cfg.output_dir) / "runtime" / f"runtime_step{self.step:06d}.json"
        write_runtime_record(
            path,
            {
                "seeds": {
                    "seed": self.seeds.seed,
                    "per_rank": self.seeds.per_rank,
                    "rank_seeding": self.seeds.rank_seeding,
                },
                "strategy": self.plan.to_dict(),
                "engine": self.engine_info,
                "rank_hosts": hosts,
                "resumed_from": str(self.resumed_from) if self.resumed_from else None,
                "start_step": self.step,
            },
        )

    # ------------------------------------------------------------------ loop
    def run_loop(self) -> None:
        cfg = self.cfg
        batches = iter(self.loader)
        per_run = cfg.trainer.steps_per_run
        while self.step < cfg.steps and not self.should_stop:
            metrics = self.training_step(batches)
            self.step += 1
            if per_run and self.step - self.start_step >= per_run and self.step < cfg.steps:
                self.should_stop = True  # Checkpointing saves before the loop ends
            self.callbacks.on_train_batch_end(self, metrics)

    def preprocess(self, batch: dict[str, Any]) -> dict[str, Any]:
        """uint8 camera frames to [0, 1] floats (as ``lerobot-train``), then the policy's preprocessor."""
        batch = dict(batch)
        for key in self.dataset.meta.camera_keys:
            if key in batch and isinstance(batch[key], torch.Tensor) and batch[key].dtype == torch.uint8:
                batch[key] = batch[key].to(dtype=torch.float32) / 255.0
        out = self.preprocessor(batch)
        # Keys LeRobot's converters do not carry (a mixture's source_index, action_dim_mask).
        for key in getattr(self.dataset, "passthrough_keys", ()):
            if key in batch and key not in out:
                value = batch[key]
                out[key] = value.to(self.accelerator.device) if isinstance(value, torch.Tensor) else value
        return out

    def training_step(self, batches: Iterator[dict[str, Any]]) -> dict[str, Any]:
        """One optimization step over ``gradient_accumulation_steps`` micro-batches.

        Bad data never reaches the weights (:mod:`.nonfinite`): a non-finite floating tensor in
        a preprocessed micro-batch, a non-finite loss or gradient norm, on any rank, skips the
        whole step on every rank (``metrics["skipped"]``); it is logged, and
        ``--trainer.max_consecutive_skips`` skipped steps in a row raise
        :class:`~.errors.NonFiniteTrainingError`.
        """
        acc, policy, optimizer = self.accelerator, self.policy, self.optimizer
        policy.train()
        start = time.perf_counter()
        data_s = 0.0
        losses = []
        outputs: Mapping[str, Any] | None = None
        grad_norm = None
        skipped_on: list[int] = [0] * len(REASONS)
        health = StepHealth()
        deepspeed = self.plan.strategy == "deepspeed"
        source_names = getattr(self.dataset, "source_names", None)
        # The rates this update uses (DeepSpeed steps the schedule inside backward()).
        lrs = group_learning_rates(optimizer.param_groups)
        for micro in range(self.plan.gradient_accumulation_steps):
            t = time.perf_counter()
            raw = next(batches)
            self.callbacks.on_train_batch_start(self, raw, micro)
            batch = health.screen(self.preprocess(raw), raw, micro, source_names)  # zeros for NaN/inf
            data_s += time.perf_counter() - t
            with acc.accumulate(policy):
                with acc.autocast():
                    loss, outputs = policy.forward(batch)
                losses.append(loss.detach())
                if deepspeed and acc.sync_gradients and (health.data_bad or health.loss_bad(losses)):
                    # DeepSpeed steps inside this backward(): a NaN loss makes its overflow check
                    # (a global gradient norm) skip the update on every rank.
                    loss = loss * float("nan")
                acc.backward(loss)
                if acc.sync_gradients:
                    grad_norm = self._clip_gradients()
                    skipped_on = self._agree_on_skip(health, losses, grad_norm)
                    if any(skipped_on):
                        self._skip_update()
                    else:
                        optimizer.step()
                        if self.scheduler is not None:
                            self.scheduler.step()
                    optimizer.zero_grad(set_to_none=True)
        skipped = any(skipped_on)
        if skipped:
            self._report_skip(health, skipped_on)
        else:
            self.consecutive_skips = 0
            unwrapped = self.unwrapped_policy
            if callable(getattr(unwrapped, "update", None)):
                unwrapped.update()
        metrics: dict[str, Any] = {
            "loss": torch.stack(losses).float().mean(),
            "grad_norm": grad_norm,
            "update_s": time.perf_counter() - start - data_s,
            "data_s": data_s,
            "skipped": skipped,
            **lrs,
            **_outputs_to_metrics(outputs),
        }
        return metrics

    def _agree_on_skip(
        self, health: StepHealth, losses: Sequence[torch.Tensor], grad_norm: float | None
    ) -> list[int]:
        """On how many ranks each reason in :data:`~.nonfinite.REASONS` holds (all ranks agree)."""
        applied = True
        wrapped = getattr(self.accelerator, "deepspeed_engine_wrapped", None)
        if wrapped is not None:
            applied = bool(wrapped.engine.was_step_applied())
        local = [health.data_bad, health.loss_bad(losses), health.grad_bad(grad_norm), not applied]
        counts = agree(self.accelerator, local)
        if wrapped is not None and applied and any(counts):
            # Cannot happen while DeepSpeed honours its overflow check (see _skip_update).
            raise NonFiniteTrainingError(
                f"step {self.step + 1}: {self._reasons(counts)} but DeepSpeed applied the update; "
                "enable its overflow check (bf16.check_grad_overflow) so such steps are skipped."
            )
        return counts

    def _skip_update(self) -> None:
        """No optimizer, schedule or EMA step; the caller zeroes the gradients. Under DeepSpeed
        the engine already skipped (and cleared) inside backward()."""
        scaler = getattr(self.accelerator, "scaler", None)
        if scaler is not None and scaler.is_enabled():
            scaler.update()  # the inf checks of this step's unscale_ lower the scale as usual

    def _reasons(self, counts: Sequence[int]) -> str:
        world = self.world_size
        return "; ".join(
            f"{reason} (on {n} of {world} ranks)" if world > 1 else reason
            for reason, n in zip(REASONS, counts, strict=True)
            if n
        )

    def _report_skip(self, health: StepHealth, counts: Sequence[int]) -> None:
        """Warn and log a skipped step (collective); raise after too many in a row."""
        step = self.step + 1
        self.skipped_steps += 1
        self.consecutive_skips += 1
        samples = [{**s, "rank": self.rank} for s in health.bad_samples]
        keys = list(health.bad_keys)
        if self.world_size > 1:
            from accelerate.utils import gather_object

            samples = gather_object(samples)
            keys = sorted(set(gather_object(keys)))
        reasons = [reason for reason, n in zip(REASONS, counts, strict=True) if n]
        limit = self.cfg.trainer.max_consecutive_skips
        blamed = ", ".join(format_sample(s) for s in samples[:8]) + (" ..." if len(samples) > 8 else "")
        if self.is_main_process:
            logger.warning(
                "step %d skipped, no update: %s%s%s; %d skipped in a row (limit %d), %d in all",
                step,
                self._reasons(counts),
                f"; keys {keys}" if keys else "",
                f"; samples: {blamed}" if samples else "",
                self.consecutive_skips,
                limit,
                self.skipped_steps,
            )
        self.log(
            {
                "skipped_steps": self.skipped_steps,
                "skipped_in_a_row": self.consecutive_skips,
                "skip_reasons": reasons,
                "bad_keys": keys,
                "bad_samples": samples,
            },
            step=step,
        )
        if self.consecutive_skips >= limit:
            last = self.checkpoints.last
            raise NonFiniteTrainingError(
                f"{self.consecutive_skips} optimisation steps in a row were skipped (steps "
                f"{step - self.consecutive_skips + 1}-{step}; the last: {self._reasons(counts)}"
                f"{f'; samples: {blamed}' if samples else ''}). The weights were not updated by any of them; "
                f"the last checkpoint is {last if last is not None else 'none (no checkpoint was written yet)'}. "
                "Fix the data (or raise --trainer.max_consecutive_skips) and resume with --resume=true."
            )

    def _clip_gradients(self) -> float | None:
        acc = self.accelerator
        clip = self.plan.grad_clip_norm
        if self.plan.strategy == "deepspeed":
            norm = acc.clip_grad_norm_(self.policy.parameters(), clip)  # DeepSpeed clips; this reads the norm
        elif clip > 0:
            norm = acc.clip_grad_norm_(self.policy.parameters(), clip)
        else:
            if getattr(acc, "scaler", None) is not None:
                acc.unscale_gradients()  # read the true norm (and record the scaler's inf checks)
            norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), float("inf"))
        if norm is None:
            return None
        return float(norm.item() if isinstance(norm, torch.Tensor) else norm)

    def teardown(self, synchronize: bool = True) -> None:
        """End training; after a failure, skip the barrier (other ranks may be gone)."""
        if self.accelerator is None:
            self.run_log.close()
            return
        try:
            self.run_log.close()
            if synchronize:
                self.accelerator.wait_for_everyone()
                self.accelerator.end_training()
        finally:
            from accelerate.state import AcceleratorState, GradientState

            # Let a later Trainer in the same process start from a clean Accelerate state.
            AcceleratorState._reset_state(reset_partial_state=True)
            GradientState._reset_state()
