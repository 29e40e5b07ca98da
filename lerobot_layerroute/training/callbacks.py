"""Callbacks: every cross-cutting concern of training, each on its own (Lightning-style).

Hooks run on every rank, in list order; collective work (metric reduction, checkpoints,
evaluation) therefore happens on all ranks alike, and writing is left to the main process.
The trainer alone dispatches hooks: a callback asks the trainer (``trainer.save_checkpoint()``,
``trainer.report_validation(results)``), which calls every callback's hook; no callback looks up
another or calls its hooks. A callback logs through ``trainer.log(metrics, images=..., step=...)``
(the trainer's :class:`~.runlog.RunLog`: the JSONL metrics file and, with ``--wandb.enable=true``,
``--wandb.mode=offline`` too, Weights & Biases). A callback with state of its own returns it from
``state_dict()`` (tensors, numbers, strings, lists and dicts of them); the trainer saves the main
process's with every checkpoint and hands it back to ``load_state_dict()`` on resume, under the
callback's ``state_key``.

* :class:`ProgressBar`: tqdm on the main process.
* :class:`MetricsLogger`: rank-reduced training metrics every ``log_freq`` steps.
* :class:`Checkpointing`: every ``save_freq`` steps and at the end (a run that stops early is
  saved by the trainer itself).
* :class:`PeriodicEvaluation`: held-out loss every ``eval_steps`` (``--dataset.eval_split``)
  and environment rollouts every ``env_eval_freq`` steps when ``--env.type`` is set.
* :class:`HubPush`: ``--policy.push_to_hub=true`` pushes the final policy, as ``lerobot-train``.
"""

from __future__ import annotations

import logging
import math
import resource
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

#: What every hook receives: the :class:`~.trainer.Trainer` (not imported here: it imports this module).
Trainer = Any


class Callback:
    """Base class; override the hooks you need (every hook is called on every rank)."""

    @property
    def state_key(self) -> str:
        """The name this callback's state is saved under (its class; :class:`CallbackList`
        numbers repeats)."""
        return type(self).__qualname__

    def state_dict(self) -> dict[str, Any]:
        """This callback's own state, saved with every checkpoint (empty: nothing saved)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned (on resume, before ``on_fit_start``)."""

    def on_fit_start(self, trainer: Trainer) -> None:
        """Everything is built, prepared and (on resume) restored; no step has run yet."""

    def on_train_batch_start(self, trainer: Trainer, batch: Mapping[str, Any], micro_step: int) -> None:
        """A collated batch as the loader gave it (before the preprocessor)."""

    def on_train_batch_end(self, trainer: Trainer, metrics: dict[str, Any]) -> None:
        """After optimization step ``trainer.step`` (1-based); ``metrics`` are this rank's."""

    def on_validation_end(self, trainer: Trainer, metrics: dict[str, Any]) -> None:
        """After a periodic evaluation; ``metrics`` are reduced over ranks."""

    def on_save_checkpoint(self, trainer: Trainer, checkpoint_dir: Path) -> None:
        """The checkpoint is written to its temporary directory, not committed yet (add files here)."""

    def on_save(self, trainer: Trainer, checkpoint_dir: Path) -> None:
        """The checkpoint is committed and ``last`` points at it."""

    def on_fit_end(self, trainer: Trainer) -> None:
        """The loop ended (``trainer.step`` steps done)."""

    def on_exception(self, trainer: Trainer, exception: BaseException) -> None:
        """The fit raised; called before the exception propagates."""


class CallbackList(Callback):
    def __init__(self, callbacks: Iterable[Callback] = ()) -> None:
        self.callbacks = list(callbacks)

    def __iter__(self):
        return iter(self.callbacks)

    def _call(self, hook: str, *args: Any) -> None:
        for cb in self.callbacks:
            getattr(cb, hook)(*args)

    def _keyed(self) -> list[tuple[str, Callback]]:
        seen: dict[str, int] = {}
        keyed = []
        for cb in self.callbacks:
            key = cb.state_key
            seen[key] = seen.get(key, 0) + 1
            keyed.append((key if seen[key] == 1 else f"{key}#{seen[key]}", cb))
        return keyed

    def state_dict(self) -> dict[str, Any]:
        """``{state_key: state}`` of every callback with a non-empty state."""
        return {key: state for key, cb in self._keyed() if (state := cb.state_dict())}

    def load_state_dict(self, states: Mapping[str, Any]) -> None:
        """Hand every callback its saved state; a callback without one keeps its own."""
        for key, cb in self._keyed():
            if key in states:
                cb.load_state_dict(states[key])

    def on_fit_start(self, trainer):
        self._call("on_fit_start", trainer)

    def on_train_batch_start(self, trainer, batch, micro_step):
        self._call("on_train_batch_start", trainer, batch, micro_step)

    def on_train_batch_end(self, trainer, metrics):
        self._call("on_train_batch_end", trainer, metrics)

    def on_validation_end(self, trainer, metrics):
        self._call("on_validation_end", trainer, metrics)

    def on_save_checkpoint(self, trainer, checkpoint_dir):
        self._call("on_save_checkpoint", trainer, checkpoint_dir)

    def on_save(self, trainer, checkpoint_dir):
        self._call("on_save", trainer, checkpoint_dir)

    def on_fit_end(self, trainer):
        self._call("on_fit_end", trainer)

    def on_exception(self, trainer, exception):
        self._call("on_exception", trainer, exception)


def _scalar(value: Any) -> float | None:
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, int | float):
        return float(value)
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        return float(value.detach().float().item())
    return None


def memory_metrics(device: torch.device) -> dict[str, float]:
    """Peak memory since the last call: GPU allocated (CUDA), else the host's peak RSS."""
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) / 2**30
        torch.cuda.reset_peak_memory_stats(device)
        return {"mem/gpu_max_allocated_gb": peak}
    return {"mem/host_peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


class ProgressBar(Callback):
    """A tqdm bar on the main process (steps, with the latest local loss)."""

    def __init__(self, enable: bool = True) -> None:
        self.enable = enable
        self.bar = None

    def on_fit_start(self, trainer):
        if not (self.enable and trainer.is_main_process):
            return
        from lerobot.utils.utils import inside_slurm
        from tqdm import tqdm

        self.bar = tqdm(
            total=trainer.cfg.steps,
            initial=trainer.step,
            desc="Training",
            unit="step",
            disable=inside_slurm(),
            dynamic_ncols=True,
        )

    def on_train_batch_end(self, trainer, metrics):
        if self.bar is not None:
            loss = _scalar(metrics.get("loss"))
            if loss is not None:
                self.bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
            self.bar.update(1)

    def on_fit_end(self, trainer):
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def on_exception(self, trainer, exception):
        self.on_fit_end(trainer)


class MetricsLogger(Callback):
    """Rank-reduced training metrics every ``log_freq`` steps (and after the last), via ``trainer.log``.

    Steps the trainer skipped (non-finite data, loss or gradients: ``metrics["skipped"]``) are
    left out of the window; the trainer logs them itself. Logged: ``loss`` (mean over ranks
    and the window), ``grad_norm``, every group's
    learning rate (``lr/<group>``), ``samples_per_s`` (global samples per second of the
    slowest rank), ``update_s`` / ``data_s``, peak memory, ``epoch``, and the policy's own
    scalar outputs (``policy/<name>``), and with a mixture each source's share of the frames
    seen so far (``data/share/<source>``). Committed checkpoints go to Weights & Biases.
    """

    def __init__(self, log_freq: int) -> None:
        self.log_freq = log_freq
        self._sums: dict[str, float] = {}
        self._count = 0
        self._window_start = time.perf_counter()

    def on_fit_start(self, trainer):
        self._window_start = time.perf_counter()

    def on_train_batch_end(self, trainer, metrics):
        if metrics.get("skipped"):  # logged by the trainer; its loss and norm are not the run's
            metrics = {k: v for k, v in metrics.items() if k.startswith("lr/")}
        else:
            for key in ("loss", "update_s", "data_s"):
                value = _scalar(metrics.get(key))
                if value is not None:
                    self._sums[key] = self._sums.get(key, 0.0) + value
            for key, value in metrics.items():
                if key.startswith("policy/"):
                    value = _scalar(value)
                    if value is not None:
                        self._sums[key] = self._sums.get(key, 0.0) + value
            self._count += 1
        due = self.log_freq > 0 and (trainer.step % self.log_freq == 0 or trainer.step == trainer.cfg.steps)
        if due and self._count:  # every rank skips the same steps: the same count everywhere
            self._flush(trainer, metrics)

    def _flush(self, trainer: Trainer, metrics: dict[str, Any]) -> None:
        acc = trainer.accelerator
        keys = sorted(self._sums)
        means = torch.tensor(
            [self._sums[k] / self._count for k in keys], dtype=torch.float64, device=acc.device
        )
        elapsed = torch.tensor(
            [time.perf_counter() - self._window_start], dtype=torch.float64, device=acc.device
        )
        if acc.num_processes > 1:
            means = acc.reduce(means, reduction="mean")
            elapsed = acc.gather(elapsed).max()  # the slowest rank sets the pace
        record: dict[str, Any] = {"epoch": trainer.loader.epoch}
        record.update({k: float(v) for k, v in zip(keys, means.tolist())})
        grad_norm = _scalar(metrics.get("grad_norm"))
        if grad_norm is not None:
            record["grad_norm"] = grad_norm
        record.update({k: v for k, v in metrics.items() if k.startswith("lr/")})
        window = float(elapsed.item())
        record["samples_per_s"] = (
            trainer.plan.global_batch_size * self._count / window if window > 0 else math.nan
        )
        record.update(memory_metrics(acc.device))
        record.update(getattr(trainer.loader, "metrics", dict)())  # mixtures: data/share/<source>
        self._sums, self._count = {}, 0
        self._window_start = time.perf_counter()
        if not trainer.is_main_process:
            return
        lrs = " ".join(f"{k}={v:.2e}" for k, v in record.items() if k.startswith("lr/"))
        logging.info(
            "step %d | loss %.4f | grad_norm %s | %s | %.1f samples/s",
            trainer.step,
            record.get("loss", math.nan),
            f"{grad_norm:.3f}" if grad_norm is not None else "n/a",
            lrs,
            record["samples_per_s"],
        )
        trainer.log(record, step=trainer.step)

    def on_save(self, trainer, checkpoint_dir):
        if trainer.is_main_process:
            trainer.run_log.log_checkpoint(checkpoint_dir)

    def on_fit_end(self, trainer):
        if self._count:
            self._flush(trainer, {})


class Checkpointing(Callback):
    """Asks the trainer for a checkpoint every ``save_freq`` steps and after the last step.

    A run that stops early (``--trainer.steps_per_run``, ``trainer.should_stop``) is saved by
    the trainer itself; ``on_fit_end`` saves a step that ran and is not saved yet.
    """

    def __init__(self, save_freq: int, enable: bool = True) -> None:
        self.save_freq = save_freq
        self.enable = enable
        self.last_saved_step: int | None = None

    def on_train_batch_end(self, trainer, metrics):
        if not self.enable:
            return
        from lerobot.common.train_utils import should_save_checkpoint

        if should_save_checkpoint(trainer.step, self.save_freq, trainer.cfg.steps):
            self.save(trainer)

    def on_fit_end(self, trainer):
        if self.enable and self.last_saved_step != trainer.step and trainer.step > trainer.start_step:
            self.save(trainer)

    def on_save(self, trainer, checkpoint_dir):
        self.last_saved_step = trainer.step  # whoever asked for it

    def save(self, trainer: Trainer) -> Path:
        return trainer.save_checkpoint()


class PeriodicEvaluation(Callback):
    """Held-out loss every ``eval_steps`` and env rollouts every ``env_eval_freq`` steps."""

    def __init__(self, eval_steps: int = 0, env_eval_freq: int = 0) -> None:
        self.eval_steps = eval_steps
        self.env_eval_freq = env_eval_freq
        self._loader = None

    def on_train_batch_end(self, trainer, metrics):
        results: dict[str, Any] = {}
        if self.eval_steps > 0 and trainer.eval_dataset is not None and trainer.step % self.eval_steps == 0:
            results["loss"] = self.heldout_loss(trainer)
        cfg = trainer.cfg
        if cfg.env is not None and self.env_eval_freq > 0 and trainer.step % self.env_eval_freq == 0:
            results.update(self.rollouts(trainer))
        if results:
            trainer.report_validation(results)

    def heldout_loss(self, trainer: Trainer) -> float:
        """Mean policy loss over this rank's share of the held-out split, averaged over ranks."""
        acc = trainer.accelerator
        if self._loader is None:
            from lerobot.utils.collate import lerobot_collate_fn

            ds = trainer.eval_dataset
            shard = torch.utils.data.Subset(ds, list(range(acc.process_index, len(ds), acc.num_processes)))
            self._loader = torch.utils.data.DataLoader(
                shard,
                batch_size=trainer.cfg.batch_size,
                shuffle=False,
                num_workers=0,
                collate_fn=lerobot_collate_fn if ds.meta.has_language_columns else None,
            )
        trainer.policy.eval()
        total, count = 0.0, 0
        # The policy's loss draws noise: evaluate under a fixed seed without moving the training streams.
        with torch.random.fork_rng(devices=[]), torch.no_grad(), acc.autocast():
            torch.manual_seed(trainer.cfg.seed or 0)
            for batch in self._loader:
                loss, _ = trainer.policy.forward(trainer.preprocess(batch))
                total += float(loss) * len(next(iter(batch.values())))
                count += len(next(iter(batch.values())))
        trainer.policy.train()
        stats = torch.tensor([total, count], dtype=torch.float64, device=acc.device)
        if acc.num_processes > 1:
            stats = acc.reduce(stats, reduction="sum")
        return float(stats[0] / stats[1]) if stats[1] > 0 else math.nan

    def rollouts(self, trainer: Trainer) -> dict[str, Any]:
        """LeRobot's ``eval_policy_all`` on the main process (``--env.*``, ``--eval.*``)."""
        acc = trainer.accelerator
        results: dict[str, Any] = {}
        if acc.is_main_process:
            from lerobot.envs import close_envs, make_env, make_env_pre_post_processors
            from lerobot.scripts.lerobot_eval import eval_policy_all

            cfg = trainer.cfg
            env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=cfg.policy)
            envs = make_env(cfg.env, n_envs=cfg.eval.batch_size, use_async_envs=cfg.eval.use_async_envs)
            policy = acc.unwrap_model(trainer.policy)
            policy.eval()
            try:
                with torch.no_grad(), acc.autocast():
                    info = eval_policy_all(
                        envs=envs,
                        policy=policy,
                        env_preprocessor=env_pre,
                        env_postprocessor=env_post,
                        preprocessor=trainer.preprocessor,
                        postprocessor=trainer.postprocessor,
                        n_episodes=cfg.eval.n_episodes,
                        videos_dir=Path(cfg.output_dir) / "eval" / f"videos_step_{trainer.step:06d}",
                        max_episodes_rendered=4,
                        start_seed=cfg.seed,
                        max_parallel_tasks=cfg.env.max_parallel_tasks,
                    )
            finally:
                close_envs(envs)
                policy.train()
            overall = info["overall"]
            results = {
                k: overall[k] for k in ("pc_success", "avg_sum_reward", "avg_max_reward") if k in overall
            }
        acc.wait_for_everyone()
        return results


class HubPush(Callback):
    """At the end, push the policy and its processors like ``lerobot-train`` (``--policy.push_to_hub``)."""

    def on_fit_end(self, trainer):
        policy_cfg = trainer.cfg.policy
        if not (getattr(policy_cfg, "push_to_hub", False) and trainer.step >= trainer.cfg.steps):
            return
        acc = trainer.accelerator
        from accelerate.utils import DistributedType

        state_dict = (
            acc.get_state_dict(trainer.policy) if acc.distributed_type == DistributedType.FSDP else None
        )
        if acc.is_main_process:
            policy = acc.unwrap_model(trainer.policy)
            policy.push_model_to_hub(trainer.cfg, state_dict=state_dict, dataset_meta=trainer.dataset.meta)
            trainer.preprocessor.push_to_hub(policy_cfg.repo_id)
            trainer.postprocessor.push_to_hub(policy_cfg.repo_id)
        acc.wait_for_everyone()


def default_callbacks(cfg: Any) -> list[Callback]:
    """The callbacks every run of ``cfg`` (a ``TrainConfig``) gets, in order."""
    return [
        MetricsLogger(cfg.log_freq),
        PeriodicEvaluation(cfg.eval_steps, cfg.env_eval_freq if cfg.env is not None else 0),
        Checkpointing(cfg.save_freq, enable=cfg.save_checkpoint),
        ProgressBar(cfg.trainer.progress_bar),
        HubPush(),
    ]
