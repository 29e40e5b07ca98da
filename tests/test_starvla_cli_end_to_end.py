"""The unmodified LeRobot CLIs on ``starvla_layerroute``: train 20 steps on PushT, evaluate."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

STEPS = 20
BIN = Path(sys.executable).parent


def _run(cmd: list[str], timeout: int) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "MUJOCO_GL": "egl"}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_lerobot_train_then_eval_starvla_on_pusht(tmp_path: Path, tiny_qwen_vl_dir: Path):
    from lerobot_layerroute.fixtures.datasets import record_pusht_dataset

    dataset = tmp_path / "pusht"
    record_pusht_dataset(dataset, repo_id="local/pusht", num_episodes=2, max_steps=30, seed=0)
    train_dir = tmp_path / "train"
    train = _run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=starvla_layerroute",
            "--policy.preset=tiny",
            f"--policy.tokenizer_name={tiny_qwen_vl_dir}",
            "--policy.chunk_size=8",
            "--policy.n_action_steps=8",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--wandb.enable=false",
            "--dataset.repo_id=local/pusht",
            f"--dataset.root={dataset}",
            f"--steps={STEPS}",
            "--batch_size=4",
            f"--save_freq={STEPS}",
            "--log_freq=5",
            "--num_workers=0",
            f"--output_dir={train_dir}",
        ],
        timeout=300,
    )
    output = train.stdout + train.stderr
    assert train.returncode == 0, output[-5000:]
    losses = [float(v) for v in re.findall(r"\bloss:([0-9.eE+-]+)", output)]
    assert len(losses) >= STEPS // 5 and all(math.isfinite(v) for v in losses), losses
    model_dir = train_dir / "checkpoints" / f"{STEPS:06d}" / "pretrained_model"
    assert json.loads((model_dir / "config.json").read_text())["type"] == "starvla_layerroute"

    eval_dir = tmp_path / "eval"
    evaluation = _run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={model_dir}",
            "--env.type=pusht",
            "--env.episode_length=16",
            "--eval.n_episodes=2",
            "--eval.batch_size=1",
            "--policy.device=cpu",
            f"--output_dir={eval_dir}",
        ],
        timeout=240,
    )
    assert evaluation.returncode == 0, (evaluation.stdout + evaluation.stderr)[-5000:]
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 2 and 0.0 <= overall["pc_success"] <= 100.0
