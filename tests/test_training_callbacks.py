"""The trainer's callbacks and its run log, each on its own, against a small fake trainer (no model)."""

from __future__ import annotations

import json
import statistics
import sys
import types
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from lerobot_layerroute.training import Trainer, callbacks
from lerobot_layerroute.training import runlog as runlog_module
from lerobot_layerroute.training.callbacks import (
    Callback,
    CallbackList,
    Checkpointing,
    MetricsLogger,
    PeriodicEvaluation,
)
from lerobot_layerroute.training.runlog import RunLog


class FakeAccelerator:
    """One rank by default; ``other_rank`` makes it two, the other rank's tensors given by the test."""

    def __init__(self, is_main_process: bool = True, other_rank=None) -> None:
        self.is_main_process = is_main_process
        self.process_index = 0 if is_main_process else 1
        self.num_processes = 1 if other_rank is None else 2
        self.device = torch.device("cpu")
        self.other_rank = other_rank  # (means, elapsed) of the other rank

    def reduce(self, tensor, reduction="mean"):
        assert reduction == "mean"
        return (tensor + self.other_rank[0]) / 2

    def gather(self, tensor):
        return torch.cat([tensor, self.other_rank[1]])

    def wait_for_everyone(self):
        pass


class FakeRunLog:
    def __init__(self) -> None:
        self.checkpoints: list[Path] = []

    def log_checkpoint(self, checkpoint_dir):
        self.checkpoints.append(checkpoint_dir)


class FakeTrainer:
    """What the callbacks read from a trainer; ``log`` records its calls."""

    def __init__(self, steps: int, *, global_batch_size: int = 8, accelerator=None, callbacks=()) -> None:
        self.cfg = SimpleNamespace(steps=steps, env=None, seed=0)
        self.step = 0
        self.start_step = 0
        self.should_stop = False
        self.accelerator = accelerator or FakeAccelerator()
        self.plan = SimpleNamespace(global_batch_size=global_batch_size)
        self.loader = SimpleNamespace(epoch=0)
        self.callbacks = CallbackList(callbacks)
        self.run_log = FakeRunLog()
        self.policy, self.preprocessor, self.postprocessor = object(), object(), object()
        self.eval_dataset = None
        self.logged: list[tuple[int, dict, dict | None]] = []

    @property
    def is_main_process(self) -> bool:
        return self.accelerator.is_main_process

    def state_dict(self):
        return {"step": self.step, "marker": "state"}

    def log(self, metrics, images=None, step=None):
        self.logged.append((self.step if step is None else step, dict(metrics), images))

    # The trainer alone dispatches hooks: callbacks ask it for a checkpoint or a validation report.
    save_checkpoint = Trainer.save_checkpoint
    report_validation = Trainer.report_validation


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch) -> Clock:
    clock = Clock()
    monkeypatch.setattr(callbacks, "time", SimpleNamespace(perf_counter=clock))
    return clock


def _step_metrics(step: int) -> dict:
    return {
        "loss": torch.tensor(0.1 * step * step),
        "grad_norm": 10.0 + step,
        "update_s": 0.01 * step,
        "data_s": 0.002 * step,
        "lr/base": 1e-4 / step,
        "lr/routing": 2e-4 / step,
        "policy/mse": torch.tensor(float(step)),
        "policy/flag": 3 * step,
    }


def _run(logger: Callback, trainer: FakeTrainer, clock: Clock, steps, dt: float = 0.5) -> None:
    logger.on_fit_start(trainer)
    for step in steps:
        clock.now += dt
        trainer.step = step
        logger.on_train_batch_end(trainer, _step_metrics(step))


def test_metrics_logger_reduces_each_window_and_flushes_at_log_freq_and_the_last_step(clock):
    trainer = FakeTrainer(steps=7, global_batch_size=8)
    _run(MetricsLogger(log_freq=3), trainer, clock, range(1, 8))
    assert [step for step, _, _ in trainer.logged] == [3, 6, 7]
    for (step, record, images), window in zip(trainer.logged, [(1, 2, 3), (4, 5, 6), (7,)]):
        assert images is None and "step" not in record
        metrics = [_step_metrics(s) for s in window]
        assert record["loss"] == pytest.approx(statistics.mean(0.1 * s * s for s in window))
        assert record["update_s"] == pytest.approx(statistics.mean(0.01 * s for s in window))
        assert record["data_s"] == pytest.approx(statistics.mean(0.002 * s for s in window))
        assert record["policy/mse"] == pytest.approx(statistics.mean(window))
        assert record["policy/flag"] == pytest.approx(statistics.mean(3 * s for s in window))
        # grad norm and learning rates: the window's last step, as given
        assert record["grad_norm"] == metrics[-1]["grad_norm"] == 10.0 + step
        assert record["lr/base"] == 1e-4 / step and record["lr/routing"] == 2e-4 / step
        assert record["samples_per_s"] == pytest.approx(8 * len(window) / (0.5 * len(window)))
        assert record["epoch"] == 0 and record["mem/host_peak_rss_gb"] > 0
        assert set(record) == {
            "epoch",
            "loss",
            "update_s",
            "data_s",
            "policy/mse",
            "policy/flag",
            "grad_norm",
            "lr/base",
            "lr/routing",
            "samples_per_s",
            "mem/host_peak_rss_gb",
        }


def test_metrics_logger_means_over_ranks_and_paces_by_the_slowest(clock):
    # Keys are reduced in sorted order: data_s, loss, update_s (no policy/* here).
    other_means = torch.tensor([1.0, 3.0, 5.0], dtype=torch.float64)
    acc = FakeAccelerator(other_rank=(other_means, torch.tensor([4.0], dtype=torch.float64)))
    trainer = FakeTrainer(steps=2, global_batch_size=6, accelerator=acc)
    logger = MetricsLogger(log_freq=2)
    logger.on_fit_start(trainer)
    for step, loss in ((1, 0.2), (2, 0.6)):
        clock.now += 0.5
        trainer.step = step
        logger.on_train_batch_end(trainer, {"loss": loss, "update_s": 0.1, "data_s": 0.3})
    ((step, record, _),) = trainer.logged
    assert step == 2
    assert record["loss"] == pytest.approx((0.4 + 3.0) / 2)
    assert record["update_s"] == pytest.approx((0.1 + 5.0) / 2)
    assert record["data_s"] == pytest.approx((0.3 + 1.0) / 2)
    assert record["samples_per_s"] == pytest.approx(6 * 2 / 4.0)  # this rank took 1 s, the other 4 s
    assert "grad_norm" not in record


def test_metrics_logger_flushes_what_is_left_at_fit_end_and_only_logs_on_the_main_process(clock):
    trainer = FakeTrainer(steps=10)
    logger = MetricsLogger(log_freq=4)
    _run(logger, trainer, clock, range(1, 7))  # stopped early after step 6
    logger.on_fit_end(trainer)
    assert [step for step, _, _ in trainer.logged] == [4, 6]
    assert trainer.logged[1][1]["loss"] == pytest.approx(statistics.mean([0.1 * 25, 0.1 * 36]))
    assert "grad_norm" not in trainer.logged[1][1]  # the last window has no step metrics left
    logger.on_fit_end(trainer)
    assert len(trainer.logged) == 2  # nothing left to flush

    other = FakeTrainer(steps=4, accelerator=FakeAccelerator(is_main_process=False))
    logger = MetricsLogger(log_freq=2)
    _run(logger, other, clock, range(1, 5))
    logger.on_save(other, Path("ckpt"))
    assert other.logged == [] and other.run_log.checkpoints == []
    assert logger._count == 0  # the window was still reduced and reset (collective)

    off = FakeTrainer(steps=4)
    _run(MetricsLogger(log_freq=0), off, clock, range(1, 5))
    assert off.logged == []


def test_metrics_logger_sends_committed_checkpoints_to_the_run_log():
    trainer = FakeTrainer(steps=4)
    MetricsLogger(log_freq=1).on_save(trainer, Path("run/checkpoints/000002"))
    assert trainer.run_log.checkpoints == [Path("run/checkpoints/000002")]


class FakeCheckpointManager:
    def __init__(self) -> None:
        self.saves: list[dict] = []

    def save(self, step, accelerator, policy, *, before_commit=None, **kwargs):
        self.saves.append(dict(step=step, accelerator=accelerator, policy=policy, **kwargs))
        if before_commit is not None:
            before_commit(Path(f"tmp-{step}"))
        return Path(f"ckpt-{step}")


class HookRecorder(Callback):
    def __init__(self) -> None:
        self.calls: list[tuple[str, int, Path]] = []

    def on_save_checkpoint(self, trainer, checkpoint_dir):
        self.calls.append(("on_save_checkpoint", trainer.step, checkpoint_dir))

    def on_save(self, trainer, checkpoint_dir):
        self.calls.append(("on_save", trainer.step, checkpoint_dir))


def _checkpointing_run(save_freq: int, steps: int, stop_at: int | None = None, enable: bool = True):
    hooks = HookRecorder()
    checkpointing = Checkpointing(save_freq, enable=enable)
    trainer = FakeTrainer(steps=steps, callbacks=[checkpointing, hooks])
    trainer.checkpoints = FakeCheckpointManager()
    while trainer.step < steps and not trainer.should_stop:
        trainer.step += 1
        trainer.should_stop = trainer.step == stop_at
        trainer.callbacks.on_train_batch_end(trainer, {})
    trainer.callbacks.on_fit_end(trainer)
    return trainer, checkpointing, hooks


def test_checkpointing_saves_every_save_freq_steps_and_after_the_last():
    trainer, checkpointing, hooks = _checkpointing_run(save_freq=3, steps=7)
    assert [s["step"] for s in trainer.checkpoints.saves] == [3, 6, 7]  # on_fit_end: 7 already saved
    assert checkpointing.last_saved_step == 7
    save = trainer.checkpoints.saves[0]
    assert save["accelerator"] is trainer.accelerator and save["policy"] is trainer.policy
    assert save["train_config"] is trainer.cfg
    assert save["preprocessor"] is trainer.preprocessor and save["postprocessor"] is trainer.postprocessor
    assert save["trainer_state"] == {"step": 3, "marker": "state"}
    # the files are written, then (before the commit) on_save_checkpoint, then on_save with the result
    assert hooks.calls[:2] == [
        ("on_save_checkpoint", 3, Path("tmp-3")),
        ("on_save", 3, Path("ckpt-3")),
    ]
    assert [c for c in hooks.calls if c[0] == "on_save"] == [
        ("on_save", s, Path(f"ckpt-{s}")) for s in (3, 6, 7)
    ]


def test_checkpointing_saves_before_an_early_stop():
    trainer, _, _ = _checkpointing_run(save_freq=3, steps=10, stop_at=4)
    assert trainer.step == 4
    assert [s["step"] for s in trainer.checkpoints.saves] == [3, 4]


def test_checkpointing_at_fit_end_saves_only_unsaved_steps_that_ran():
    checkpointing = Checkpointing(save_freq=100)
    trainer = FakeTrainer(steps=10, callbacks=[checkpointing])
    trainer.checkpoints = FakeCheckpointManager()
    trainer.step = 4  # the loop ended at step 4 without a save (e.g. a callback stopped it)
    checkpointing.on_fit_end(trainer)
    assert [s["step"] for s in trainer.checkpoints.saves] == [4]
    checkpointing.on_fit_end(trainer)  # step 4 is saved already
    assert len(trainer.checkpoints.saves) == 1

    resumed = FakeTrainer(steps=10, callbacks=[Checkpointing(save_freq=100)])
    resumed.checkpoints = FakeCheckpointManager()
    resumed.step = resumed.start_step = 6  # no step ran in this launch
    resumed.callbacks.on_fit_end(resumed)
    assert resumed.checkpoints.saves == []

    disabled, _, _ = _checkpointing_run(save_freq=2, steps=5, enable=False)
    assert disabled.checkpoints.saves == []


def test_periodic_evaluation_logs_eval_keys_through_the_trainer(monkeypatch):
    seen: list[tuple[int, dict]] = []

    class Seen(Callback):
        def on_validation_end(self, trainer, metrics):
            seen.append((trainer.step, dict(metrics)))

    evaluation = PeriodicEvaluation(eval_steps=2)
    monkeypatch.setattr(PeriodicEvaluation, "heldout_loss", lambda self, trainer: 0.25 * trainer.step)
    trainer = FakeTrainer(steps=5, callbacks=[evaluation, Seen()])
    trainer.eval_dataset = object()
    for step in range(1, 6):
        trainer.step = step
        trainer.callbacks.on_train_batch_end(trainer, {})
    assert trainer.logged == [(2, {"eval/loss": 0.5}, None), (4, {"eval/loss": 1.0}, None)]
    assert seen == [(2, {"loss": 0.5}), (4, {"loss": 1.0})]


# ------------------------------------------------------------------ the run log


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def test_run_log_on_resume_drops_records_after_the_step_and_a_cut_short_line(tmp_path, monkeypatch):
    path = tmp_path / "metrics.jsonl"
    records = [json.dumps({"step": s, "loss": 1.0 / s, "lr/base": 1e-4}) for s in range(1, 6)]
    eval_record = json.dumps({"step": 2, "eval/loss": 0.5})
    path.write_text("\n".join([*records[:2], eval_record, *records[2:]]) + '\n{"step": 6, "lo')
    replaced = []
    real_replace = runlog_module.os.replace

    def recording_replace(src, dst):
        replaced.append((Path(src), Path(dst), Path(src).read_text()))
        real_replace(src, dst)

    monkeypatch.setattr(runlog_module.os, "replace", recording_replace)
    log = RunLog()
    log.open(path, resume_step=3)
    # rewritten through a temporary file renamed over the original, which holds the kept lines only
    ((src, dst, text),) = replaced
    assert dst == path and src != path and not src.exists()
    assert text.splitlines() == [records[0], records[1], eval_record, records[2]]
    assert _lines(path) == [records[0], records[1], eval_record, records[2]]
    log.log({"loss": 0.125}, step=4)
    log.close()
    assert json.loads(_lines(path)[-1]) == {"step": 4, "loss": 0.125}
    assert len(_lines(path)) == 5


def test_run_log_appends_without_truncating_on_a_fresh_start(tmp_path):
    path = tmp_path / "sub" / "metrics.jsonl"
    path.parent.mkdir()
    path.write_text(json.dumps({"step": 9, "loss": 1.0}) + "\n")
    log = RunLog()
    log.open(path, resume_step=0)
    log.log({"loss": torch.tensor(0.5).item(), "step": 99}, step=1)  # a "step" in metrics is ignored
    log.close()
    assert [json.loads(line) for line in _lines(path)] == [{"step": 9, "loss": 1.0}, {"step": 1, "loss": 0.5}]
    RunLog().log({"loss": 1.0}, step=1)  # never opened: nothing happens


def test_run_log_sends_train_eval_and_images_to_wandb_and_finishes_it(tmp_path, monkeypatch):
    calls: list = []

    class FakeWandBLogger:
        def __init__(self, cfg):
            calls.append(("init", cfg))

        def log_dict(self, d, step=None, mode="train"):
            calls.append(("log_dict", dict(d), step, mode))

        def log_policy(self, checkpoint_dir):
            calls.append(("log_policy", checkpoint_dir))

    fake_wandb = types.ModuleType("wandb")
    fake_wandb.Image = lambda path: ("Image", path)
    fake_wandb.log = lambda data, step=None: calls.append(("wandb.log", data, step))
    fake_wandb.finish = lambda: calls.append(("finish",))
    monkeypatch.setitem(sys.modules, "wandb", fake_wandb)
    import lerobot.common.wandb_utils as wandb_utils

    monkeypatch.setattr(wandb_utils, "WandBLogger", FakeWandBLogger)
    log = RunLog()
    log.open(tmp_path / "m.jsonl", wandb_config="CFG")
    assert log.wandb_enabled
    log.log({"loss": 0.5, "eval/loss": 0.7}, step=3, images={"routing/heatmap": tmp_path / "h.png"})
    log.log_checkpoint(tmp_path / "ckpt")
    log.close()
    log.close()  # idempotent
    assert calls == [
        ("init", "CFG"),
        ("log_dict", {"loss": 0.5}, 3, "train"),
        ("log_dict", {"loss": 0.7}, 3, "eval"),
        ("wandb.log", {"routing/heatmap": ("Image", str(tmp_path / "h.png"))}, 3),
        ("log_policy", tmp_path / "ckpt"),
        ("finish",),
    ]
    assert [json.loads(line) for line in _lines(tmp_path / "m.jsonl")] == [
        {"step": 3, "loss": 0.5, "eval/loss": 0.7}
    ]


def test_trainer_log_writes_one_record_on_the_main_process_only(tmp_path):
    cfg = SimpleNamespace(output_dir=tmp_path, steps=10, trainer=SimpleNamespace(keep_last_checkpoints=3))
    trainer = Trainer(cfg, use_default_callbacks=False)
    trainer.run_log.open(tmp_path / "metrics.jsonl")
    trainer.step = 4
    trainer.log({"loss": 0.5, "policy/x": 2.0})  # default step: the trainer's
    trainer.log({"routing/mds": 0.1}, step=5)
    trainer.accelerator = SimpleNamespace(is_main_process=False)
    trainer.log({"loss": 9.0}, step=6)  # another rank: nothing written
    trainer.accelerator = None
    trainer.teardown()  # closes the run log
    assert [json.loads(line) for line in _lines(tmp_path / "metrics.jsonl")] == [
        {"step": 4, "loss": 0.5, "policy/x": 2.0},
        {"step": 5, "routing/mds": 0.1},
    ]
