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

The engine (:mod:`.engines`: one class per engine, DDP / DeepSpeed / FSDP) owns backward,
clipping, the optimizer step and the skipped step; the loop has no engine branches. The
trainer alone dispatches the callbacks' hooks, and it owns the checkpoint: the callbacks ask
for one (:meth:`Trainer.save_checkpoint`), a run that stops early (``--trainer.steps_per_run``,
``should_stop``) saves whatever the callbacks are, and each callback's ``state_dict()`` is
saved with the checkpoint and handed back to ``load_state_dict()`` on resume.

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

from .callbacks import Callback, CallbackList, default_callbacks
from .checkpoint import CheckpointManager, read_callback_states, read_trainer_state, resolve_resume_checkpoint
from .config import TrainConfig
from .data import build_loader, build_sampler, check_dataset_available, data_seed, make_datasets
from .engines import Engine, broadcast_module_, build_engine
from .errors import DatasetUnavailableError, NonFiniteTrainingError, ResumeError, TrainerSetupError
from .exit_status import ExitStatus, exit_with_on_sigterm
from .nonfinite import REASONS, StepHealth, agree, format_sample
from .optim import build_optimizer, build_scheduler, group_learning_rates
from .runlog import RunLog
from .runtime import write_runtime_record
from .seeding import SeedRecord, seed_everything
from .strategy import StrategyPlan, resolve_plan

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
        #: Built in :meth:`setup`, once every rank agrees on ``output_dir``.
        self.checkpoints: CheckpointManager | None = None
        #: The step of the last checkpoint this launch wrote (None: none yet).
        self.last_saved_step: int | None = None
        self.step = 0
        self.start_step = 0
        self.should_stop = False
        self.accelerator = None
        self.engine: Engine | None = None
        self.plan: StrategyPlan | None = None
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
            if hasattr(e, "exit_status"):  # a documented stop: keep its status if the launcher ends us
                exit_with_on_sigterm(e.exit_status)
            # Errors every rank raises at the same point (the ranks agreed first) may meet once more.
            failed = not getattr(e, "collective", False)
            raise
        finally:
            self.teardown(synchronize=not failed)
        last = self.checkpoints.last if self.checkpoints is not None else None
        return FitResult(self.step, self.step < self.cfg.steps, Path(self.cfg.output_dir), last)

    def setup(self) -> None:
        cfg = self.cfg
        self.plan = resolve_plan(cfg)
        self.engine = build_engine(self.plan, cfg.trainer)
        self.accelerator = acc = self.engine.accelerator
        self.engine.check_world()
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
        _check_dataset(cfg)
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
        broadcast_module_(policy)  # identical start on every rank
        self.preprocessor, self.postprocessor = self._build_processors(policy)
        optimizer = build_optimizer(policy, cfg.optimizer, cfg.trainer.adamw_implementation)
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
        self.engine_info = self.engine.describe(self.policy, self.optimizer)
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
        from .data import check_resume_data  # the data state too, before anything is built

        check_resume_data(cfg, state.get("data"))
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
        then state that it normalises per source: a step that is a
        :class:`~lerobot_layerroute.batch_contract.PerSourceNormalizer`.
        """
        from lerobot.policies import make_pre_post_processors

        from ..batch_contract import meta_sources, per_source_normalizers

        cfg = self.cfg
        if meta_sources(self.dataset.meta) is not None:
            pre, post = make_pre_post_processors(
                policy_cfg=cfg.policy, dataset_stats=self.dataset.meta.stats, dataset_meta=self.dataset.meta
            )
            if not per_source_normalizers(pre.steps):
                raise TrainerSetupError(
                    f"--dataset.mixture: the processors of policy type {cfg.policy.type} keep one set of "
                    "statistics; a mixture needs a per-source normaliser (a processor step subclassing "
                    "lerobot_layerroute.batch_contract.PerSourceNormalizer, built from "
                    "`dataset_meta.source_stats`)."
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
        self.callbacks.load_state_dict(read_callback_states(ckpt))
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
                self.should_stop = True
            self.callbacks.on_train_batch_end(self, metrics)
        if self.should_stop and cfg.save_checkpoint and self.last_saved_step != self.step:
            self.save_checkpoint()  # a stopped run resumes from here, whatever the callbacks

    def save_checkpoint(self) -> Path:
        """Write the checkpoint of the current step (collective: every rank calls it).

        The one way a checkpoint is written: the trainer dispatches ``on_save_checkpoint`` (files
        written, not committed) and ``on_save`` (committed), and saves every callback's
        ``state_dict()`` with it (``callback_states``, restored on resume).
        """
        path = self.checkpoints.save(
            self.step,
            self.accelerator,
            self.policy,
            train_config=self.cfg,
            preprocessor=self.preprocessor,
            postprocessor=self.postprocessor,
            trainer_state=self.state_dict(),
            callback_states=self.callbacks.state_dict(),
            before_commit=lambda tmp: self.callbacks.on_save_checkpoint(self, tmp),
        )
        self.last_saved_step = self.step
        if self.is_main_process:
            logger.info("Saved checkpoint %s", path)
        self.callbacks.on_save(self, path)
        return path

    def report_validation(self, results: Mapping[str, Any]) -> None:
        """Log evaluation ``results`` (as ``eval/<name>``) and dispatch ``on_validation_end``."""
        self.log({f"eval/{k}": v for k, v in results.items()}, step=self.step)
        self.callbacks.on_validation_end(self, dict(results))

    def preprocess(self, batch: dict[str, Any]) -> dict[str, Any]:
        """uint8 camera frames to [0, 1] floats (as ``lerobot-train``), then the policy's preprocessor;
        the batch contract's passthrough keys (a mixture's ``source_index``, ``action_dim_mask``,
        which LeRobot's converters do not carry) are re-attached after it."""
        from ..batch_contract import attach_passthrough

        batch = dict(batch)
        for key in self.dataset.meta.camera_keys:
            if key in batch and isinstance(batch[key], torch.Tensor) and batch[key].dtype == torch.uint8:
                batch[key] = batch[key].to(dtype=torch.float32) / 255.0
        return attach_passthrough(self.preprocessor(batch), batch, self.accelerator.device)

    def training_step(self, batches: Iterator[dict[str, Any]]) -> dict[str, Any]:
        """One optimization step over ``gradient_accumulation_steps`` micro-batches.

        Bad data never reaches the weights (:mod:`.nonfinite`): a non-finite floating tensor in
        a preprocessed micro-batch, a non-finite loss or gradient norm, on any rank, skips the
        whole step on every rank (``metrics["skipped"]``); it is logged, and
        ``--trainer.max_consecutive_skips`` skipped steps in a row raise
        :class:`~.errors.NonFiniteTrainingError`.
        """
        acc, engine, policy, optimizer = self.accelerator, self.engine, self.policy, self.optimizer
        policy.train()
        start = time.perf_counter()
        data_s = 0.0
        losses = []
        outputs: Mapping[str, Any] | None = None
        grad_norm = None
        skipped_on: list[int] = [0] * len(REASONS)
        health = StepHealth()
        source_names = getattr(self.dataset, "source_names", None)
        # The rates this update uses (read first: an engine may step the schedule inside backward()).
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
                engine.backward(loss, will_skip=lambda: health.data_bad or health.loss_bad(losses))
                if acc.sync_gradients:
                    grad_norm = engine.clip_gradients(policy.parameters())
                    skipped_on = self._agree_on_skip(health, losses, grad_norm)
                    if any(skipped_on):
                        engine.skip_step()
                    else:
                        engine.step(optimizer, self.scheduler)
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
        applied = self.engine.applied()
        local = [health.data_bad, health.loss_bad(losses), health.grad_bad(grad_norm), not applied]
        counts = agree(self.accelerator, local)
        self.engine.verify_skip(counts, applied, self._reasons(counts), self.step + 1)
        return counts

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

    def teardown(self, synchronize: bool = True) -> None:
        """End training on this rank: close the run log, meet the other ranks (``synchronize``;
        skipped after a failure only this rank may have seen: the others may be gone) and destroy
        the process group (every rank, also after a failure, so that no rank exits with a live
        group: gloo aborts such a process), then reset Accelerate's state."""
        try:
            self.run_log.close()
            if self.accelerator is not None and synchronize:
                self.accelerator.wait_for_everyone()
        finally:
            if self.accelerator is not None:
                _destroy_process_group()
                from accelerate.state import AcceleratorState, GradientState

                # Let a later Trainer in the same process start from a clean Accelerate state.
                AcceleratorState._reset_state(reset_partial_state=True)
                GradientState._reset_state()


def _destroy_process_group() -> None:
    """``torch.distributed.destroy_process_group()`` where one is live (what ``end_training`` does)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _check_dataset(cfg: TrainConfig) -> None:
    """The pre-flight dataset check; a dataset on disk that would not train is ``DATASET_INVALID``
    (the status a dry run gives it), one only unavailable offline a set-up error."""
    try:
        check_dataset_available(cfg)
    except DatasetUnavailableError:
        raise
    except TrainerSetupError as e:
        e.exit_status = ExitStatus.DATASET_INVALID
        raise
