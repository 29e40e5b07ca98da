"""The unmodified LeRobot CLIs on ``pi05_layerroute``: record PushT, train, evaluate.

One module fixture records a small scripted PushT dataset, trains the ``tiny`` preset
for 20 steps with ``lerobot-train`` and evaluates the checkpoint with
``lerobot-eval --env.type=pusht`` (2 episodes of 20 steps), all as subprocesses, offline
on CPU (about a minute on 2 cores).
"""

from __future__ import annotations

import json
import math
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from lerobot_layerroute.fixtures import (
    lerobot_eval_command,
    lerobot_train_command,
    parse_losses,
    run_streaming,
    subprocess_env,
)

STEPS = 20
EVAL_EPISODES = 2
TRAIN_TIMEOUT_S = 240
EVAL_TIMEOUT_S = 180

pytestmark = pytest.mark.timeout(TRAIN_TIMEOUT_S + EVAL_TIMEOUT_S + 120)


@dataclass
class Run:
    tmp: Path
    dataset_root: Path
    train_dir: Path
    eval_dir: Path
    train_cmd: list[str]
    train_rc: int
    train_output: str
    eval_cmd: list[str] | None = None
    eval_rc: int | None = None
    eval_output: str = ""


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory: pytest.TempPathFactory, tiny_tokenizer_dir: Path) -> Run:
    from lerobot_layerroute.fixtures.datasets import record_pusht_dataset

    tmp = tmp_path_factory.mktemp("cli_e2e")
    dataset_root = tmp / "pusht"
    record_pusht_dataset(dataset_root, repo_id="local/pusht", num_episodes=2, max_steps=30, seed=0)

    env = subprocess_env()
    train_dir = tmp / "train"
    train_cmd = lerobot_train_command(
        dataset_root=dataset_root,
        tokenizer_dir=tiny_tokenizer_dir,
        output_dir=train_dir,
        steps=STEPS,
        batch_size=4,
        log_freq=5,
    )
    try:
        train_rc, train_output = run_streaming(
            train_cmd, env=env, timeout=TRAIN_TIMEOUT_S, log_path=tmp / "train.log", echo=False
        )
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"lerobot-train timed out after {TRAIN_TIMEOUT_S}s:\n{(e.output or '')[-4000:]}")
    run = Run(tmp, dataset_root, train_dir, tmp / "eval", train_cmd, train_rc, train_output)
    if train_rc != 0:
        return run

    run.eval_cmd = lerobot_eval_command(
        policy_path=train_dir / "checkpoints" / f"{STEPS:06d}" / "pretrained_model",
        output_dir=run.eval_dir,
        n_episodes=EVAL_EPISODES,
        episode_length=20,
    )
    try:
        run.eval_rc, run.eval_output = run_streaming(
            run.eval_cmd, env=env, timeout=EVAL_TIMEOUT_S, log_path=tmp / "eval.log", echo=False
        )
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"lerobot-eval timed out after {EVAL_TIMEOUT_S}s:\n{(e.output or '')[-4000:]}")
    return run


def _tail(text: str, n: int = 6000) -> str:
    return text[-n:]


def test_lerobot_train_then_eval_pusht(cli_run: Run):
    run = cli_run
    assert run.train_rc == 0, f"lerobot-train failed ({run.train_rc}):\n{_tail(run.train_output)}"

    losses = parse_losses(run.train_output)
    assert len(losses) >= STEPS // 5, f"expected a loss every 5 steps, got {losses}"
    assert all(math.isfinite(v) for v in losses), losses

    model_dir = run.train_dir / "checkpoints" / f"{STEPS:06d}" / "pretrained_model"
    config = json.loads((model_dir / "config.json").read_text())
    assert config["type"] == "pi05_layerroute"
    assert config["preset"] == "tiny"
    assert set(config["input_features"]) == {"observation.image", "observation.state"}
    assert (model_dir / "model.safetensors").stat().st_size > 0

    assert run.eval_rc == 0, f"lerobot-eval failed ({run.eval_rc}):\n{_tail(run.eval_output)}"
    eval_info = json.loads((run.eval_dir / "eval_info.json").read_text())
    overall = eval_info["overall"]
    assert overall["n_episodes"] == EVAL_EPISODES
    assert 0.0 <= overall["pc_success"] <= 100.0
    assert math.isfinite(overall["avg_sum_reward"])
