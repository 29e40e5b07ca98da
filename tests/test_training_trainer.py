"""Single-process runs of the trainer on the tiny pi05_layerroute (CPU, offline, in-process).

One module fixture trains the same 6-step configuration several ways (about 30 s in all):
with seed 7, with seed 8 (with wandb offline), and once stopped after step 3 and resumed;
a second fixture trains seed 7 again for the (``slow``) rerun check. Losses are compared bit
for bit.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from training_utils import LossRecorder, tiny_train_args

from lerobot_layerroute.training import Callback, Trainer
from lerobot_layerroute.training.checkpoint import MANIFEST, checkpoint_problems, read_callback_states
from lerobot_layerroute.training.cli import parse_config, prepare_resume_args

STEPS = 6


def tiny_args(tokenizer_dir: Path, dataset, output_dir: Path, *, seed: int = 7, extra=()) -> list[str]:
    return tiny_train_args(
        tokenizer_dir,
        dataset,
        output_dir,
        steps=STEPS,
        seed=seed,
        extra=['--policy.optimizer_group_lrs={"routing": 1e-4}', "--trainer.keep_last_checkpoints=2", *extra],
    )


def fit(args: list[str]) -> tuple[Trainer, dict[int, float]]:
    recorder = LossRecorder()
    trainer = Trainer(parse_config(prepare_resume_args(list(args))), callbacks=[recorder])
    trainer.fit()
    return trainer, recorder.losses


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@dataclass
class Runs:
    a: Trainer
    a_losses: dict[int, float]
    c_losses: dict[int, float]
    c_dir: Path
    stopped_losses: dict[int, float]
    resumed: Trainer
    resumed_losses: dict[int, float]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny_tokenizer_dir, synthetic_dataset) -> Runs:
    tmp = tmp_path_factory.mktemp("trainer_runs")
    a, a_losses = fit(tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp / "a"))
    wandb = ["--wandb.enable=true", "--wandb.mode=offline", "--wandb.project=layerroute-tests"]
    _, c_losses = fit(tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp / "c", seed=8, extra=wandb))
    stopped, stopped_losses = fit(
        tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp / "d", extra=["--trainer.steps_per_run=3"])
    )
    assert stopped.step == 3
    resumed, resumed_losses = fit(["--resume=true", f"--output_dir={tmp / 'd'}"])
    return Runs(a, a_losses, c_losses, tmp / "c", stopped_losses, resumed, resumed_losses)


@pytest.fixture(scope="module")
def b_losses(tmp_path_factory, tiny_tokenizer_dir, synthetic_dataset) -> dict[int, float]:
    """Run ``a`` again (seed 7): only the slow rerun check below needs it."""
    _, losses = fit(
        tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp_path_factory.mktemp("trainer_b") / "b")
    )
    return losses


@pytest.mark.slow
def test_same_seed_gives_bit_identical_losses_and_another_seed_differs(runs, b_losses):
    assert sorted(runs.a_losses) == list(range(1, STEPS + 1))
    assert runs.a_losses == b_losses  # exact float equality, every step
    assert all(runs.a_losses[s] != runs.c_losses[s] for s in runs.a_losses)
    logged = {r["step"]: r["loss"] for r in read_jsonl(Path(runs.a.cfg.output_dir) / "metrics.jsonl")}
    assert logged == runs.a_losses  # the JSONL carries the exact values


def test_stop_at_k_then_resume_continues_the_same_loss_curve(runs):
    assert runs.stopped_losses == {s: runs.a_losses[s] for s in (1, 2, 3)}
    assert runs.resumed.start_step == 3 and runs.resumed.step == STEPS
    assert runs.resumed_losses == {s: runs.a_losses[s] for s in (4, 5, 6)}
    out = Path(runs.resumed.cfg.output_dir)
    assert [r["step"] for r in read_jsonl(out / "metrics.jsonl")] == list(range(1, STEPS + 1))
    records = sorted((out / "runtime").glob("runtime_step*.json"))
    assert [p.name for p in records] == ["runtime_step000000.json", "runtime_step000003.json"]
    assert json.loads(records[1].read_text())["resumed_from"].endswith("checkpoints/000003")
    # The resumed run ends with the same weights as the uninterrupted one.
    a_state, r_state = runs.a.unwrapped_policy.state_dict(), runs.resumed.unwrapped_policy.state_dict()
    assert all(torch.equal(a_state[k], r_state[k]) for k in a_state)


def test_checkpoints_are_complete_keep_last_k_and_last_points_at_the_newest(runs):
    root = Path(runs.a.cfg.output_dir) / "checkpoints"
    assert sorted(p.name for p in root.iterdir()) == ["000004", "000006", "last"]  # keep_last=2
    assert (root / "last").is_symlink() and (root / "last").resolve() == root / "000006"
    for ckpt in ("000004", "000006"):
        assert checkpoint_problems(root / ckpt) == []
        assert json.loads((root / ckpt / MANIFEST).read_text())["step"] == int(ckpt)
    state = json.loads((root / "last" / "trainer_state.json").read_text())
    assert state["step"] == STEPS and state["world_size"] == 1 and state["rank_seeds"] == [7]
    assert state["data"] == {"epoch": 0, "batch_in_epoch": STEPS}
    files = {p.name for p in (root / "last" / "training_state").iterdir()}
    assert {"optimizer.bin", "scheduler.bin", "random_states_0.pkl", "custom_checkpoint_0.pkl"} <= files


def test_logged_per_group_learning_rates_and_metrics(runs):
    records = read_jsonl(Path(runs.a.cfg.output_dir) / "metrics.jsonl")
    # --steps=6 scales the 5K/30K warmup to 1 step: factor 1/2 at step 1, then the policy's rates.
    assert records[0]["lr/base"] == pytest.approx(2.5e-5) and records[0]["lr/routing"] == pytest.approx(5e-5)
    for r in records[1:]:
        assert r["lr/base"] == pytest.approx(5e-5) and r["lr/routing"] == pytest.approx(1e-4)
    for r in records:
        assert r["grad_norm"] > 0 and r["samples_per_s"] > 0 and r["mem/host_peak_rss_gb"] > 0
        assert r["epoch"] == 0 and r["update_s"] > 0


def test_wandb_offline_run_is_written(runs):
    assert list((runs.c_dir / "wandb").glob("offline-run-*")), sorted(p.name for p in runs.c_dir.iterdir())


def test_runtime_record(runs):
    record = json.loads((Path(runs.a.cfg.output_dir) / "runtime" / "runtime_step000000.json").read_text())
    for key in (
        "linux_distribution",
        "python",
        "torch",
        "torch_cuda_build",
        "cudnn",
        "nccl",
        "nvidia_driver",
        "gpus",
    ):
        assert key in record
    assert record["torch"] == torch.__version__
    assert record["packages"]["lerobot"] == "0.6.1" and "accelerate" in record["packages"]
    assert record["git"] is None or len(record["git"]["commit"] or "") in (0, 40)
    assert record["seeds"] == {"seed": 7, "per_rank": [7], "rank_seeding": True}
    assert record["strategy"]["strategy"] == "single" and record["engine"]["num_processes"] == 1


def test_pretrained_model_loads_the_way_lerobot_eval_loads_it(runs, synthetic_dataset):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies import make_pre_post_processors
    from lerobot.policies.factory import get_policy_class

    path = Path(runs.a.cfg.output_dir) / "checkpoints" / "last" / "pretrained_model"
    cfg = PreTrainedConfig.from_pretrained(path)  # what `--policy.path` does
    assert cfg.type == "pi05_layerroute" and cfg.preset == "tiny"
    cfg.pretrained_path = path
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    trained = runs.a.unwrapped_policy.state_dict()
    assert all(torch.equal(v, trained[k]) for k, v in policy.state_dict().items())
    pre, post = make_pre_post_processors(policy_cfg=cfg, pretrained_path=str(path))

    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset(synthetic_dataset.repo_id, root=synthetic_dataset.root)
    item = ds[0]
    batch = {k: (v.unsqueeze(0) if isinstance(v, torch.Tensor) else [v]) for k, v in item.items()}
    with torch.no_grad():
        action = post(policy.select_action(pre(batch)))
    assert action.shape == (1, synthetic_dataset.action_dim) and torch.isfinite(action).all()


@pytest.mark.slow
def test_periodic_heldout_evaluation_is_logged(tmp_path, tiny_tokenizer_dir):
    from types import SimpleNamespace

    from lerobot_layerroute.fixtures.datasets import make_synthetic_dataset

    root = tmp_path / "four_episodes"
    make_synthetic_dataset(root, repo_id="local/four", num_episodes=4, frames_per_episode=8)
    dataset = SimpleNamespace(repo_id="local/four", root=root)
    extra = ["--steps=2", "--dataset.eval_split=0.5", "--eval_steps=2", "--save_checkpoint=false"]
    trainer, _ = fit(tiny_args(tiny_tokenizer_dir, dataset, tmp_path / "out", extra=extra))
    assert trainer.eval_dataset is not None and trainer.eval_dataset.num_episodes == 2
    records = read_jsonl(tmp_path / "out" / "metrics.jsonl")
    evals = [r for r in records if "eval/loss" in r]
    assert [r["step"] for r in evals] == [2] and evals[0]["eval/loss"] > 0
    assert not (tmp_path / "out" / "checkpoints").exists()


@pytest.mark.slow
def test_checkpoint_evaluates_with_lerobot_eval_on_pusht(tmp_path, tiny_tokenizer_dir):
    """The saved pretrained_model runs under the unmodified ``lerobot-eval --policy.path``."""
    from types import SimpleNamespace

    from lerobot_layerroute.fixtures import lerobot_eval_command, run_streaming, subprocess_env
    from lerobot_layerroute.fixtures.datasets import record_pusht_dataset

    record_pusht_dataset(tmp_path / "pusht", repo_id="local/pusht", num_episodes=2, max_steps=20, seed=0)
    dataset = SimpleNamespace(repo_id="local/pusht", root=tmp_path / "pusht")
    fit(tiny_args(tiny_tokenizer_dir, dataset, tmp_path / "train", extra=["--steps=2"]))
    cmd = lerobot_eval_command(
        policy_path=tmp_path / "train" / "checkpoints" / "last" / "pretrained_model",
        output_dir=tmp_path / "eval",
        n_episodes=1,
        episode_length=10,
    )
    rc, output = run_streaming(cmd, env=subprocess_env(), timeout=300, echo=False)
    assert rc == 0, output[-4000:]
    overall = json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 1


class StepCounter(Callback):
    """A callback with state of its own: the steps it has seen, over every launch of a run."""

    def __init__(self) -> None:
        self.seen: list[int] = []
        self.loaded: dict | None = None

    def state_dict(self):
        return {"seen": list(self.seen)}

    def load_state_dict(self, state):
        self.loaded = dict(state)
        self.seen = list(state["seen"])

    def on_train_batch_end(self, trainer, metrics):
        self.seen.append(trainer.step)


def test_a_stopped_run_saves_without_default_callbacks_and_callback_state_is_resumed(
    tmp_path, tiny_tokenizer_dir, synthetic_dataset
):
    """The trainer owns the checkpoint on stop (``--trainer.steps_per_run``), whatever the
    callbacks; a callback's ``state_dict`` is saved with it and handed back on resume."""
    out = tmp_path / "run"
    args = tiny_train_args(
        tiny_tokenizer_dir,
        synthetic_dataset,
        out,
        steps=3,
        save_freq=100,
        extra=["--trainer.steps_per_run=2"],
    )
    counter = StepCounter()
    trainer = Trainer(parse_config(args), callbacks=[counter], use_default_callbacks=False)
    result = trainer.fit()
    assert result.step == 2 and result.stopped_early
    last = out / "checkpoints" / "last"
    assert result.last_checkpoint == last.resolve() and checkpoint_problems(last) == []
    assert json.loads((last / "trainer_state.json").read_text())["step"] == 2
    assert read_callback_states(last) == {"StepCounter": {"seen": [1, 2]}}

    resumed_counter = StepCounter()
    resumed = Trainer(
        parse_config(prepare_resume_args(["--resume=true", f"--output_dir={out}"])),
        callbacks=[resumed_counter],
        use_default_callbacks=False,
    )
    resumed.fit()
    assert resumed.start_step == 2 and resumed.step == 3
    assert resumed_counter.loaded == {"seen": [1, 2]} and resumed_counter.seen == [1, 2, 3]
    # A run that reached --steps is saved by the Checkpointing callback only (none here).
    assert os.readlink(out / "checkpoints" / "last") == "000002"


class InitialWeights(Callback):
    def on_fit_start(self, trainer):
        self.state = {k: v.detach().clone() for k, v in trainer.unwrapped_policy.state_dict().items()}


#: The flag of ``torch.optim.AdamW`` each ``--trainer.adamw_implementation`` sets.
ADAMW_FLAGS = {"foreach": ("foreach", True), "for_loop": ("foreach", False), "fused": ("fused", True)}


@pytest.mark.slow
def test_adamw_implementations_train_to_the_same_parameters(tmp_path, tiny_tokenizer_dir, synthetic_dataset):
    """``--trainer.adamw_implementation`` changes how AdamW runs, not the weights (issue 23)."""
    initial = InitialWeights()

    def trained(implementation: str) -> dict[str, torch.Tensor]:
        extra = ["--save_checkpoint=false", f"--trainer.adamw_implementation={implementation}"]
        args = tiny_train_args(
            tiny_tokenizer_dir, synthetic_dataset, tmp_path / implementation, steps=2, extra=extra
        )
        trainer = Trainer(parse_config(args), callbacks=[initial], use_default_callbacks=False)
        trainer.fit()
        optimizer = getattr(trainer.optimizer, "optimizer", trainer.optimizer)
        flag, value = ADAMW_FLAGS[implementation]
        assert type(optimizer) is torch.optim.AdamW and optimizer.defaults[flag] is value
        return {k: v.detach().clone() for k, v in trainer.unwrapped_policy.state_dict().items()}

    default = trained("foreach")
    assert any(not torch.equal(default[k], initial.state[k]) for k in default)  # the steps moved the weights
    for_loop, fused = trained("for_loop"), trained("fused")
    assert all(torch.equal(default[k], for_loop[k]) for k in default)
    assert all(torch.allclose(default[k], fused[k], atol=1e-6, rtol=0) for k in default)
