"""Trainer command lines and callbacks shared by the training tests (tiny pi05, CPU, offline)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from lerobot_layerroute.training import Callback

REPO = Path(__file__).resolve().parents[1]
ACCELERATE = Path(sys.executable).parent / "accelerate"


def tiny_train_args(
    tokenizer_dir: Path,
    dataset,
    output_dir: Path,
    *,
    steps: int = 6,
    save_freq: int = 2,
    seed: int = 7,
    extra: Sequence[str] = (),
) -> list[str]:
    """``lerobot-layerroute-train`` flags for the tiny pi05_layerroute on a local dataset; ``extra`` last."""
    return [
        "--policy.type=pi05_layerroute",
        "--policy.preset=tiny",
        f"--policy.tokenizer_name={tokenizer_dir}",
        "--policy.tokenizer_max_length=48",
        "--policy.chunk_size=10",
        "--policy.n_action_steps=10",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        f"--dataset.repo_id={dataset.repo_id}",
        f"--dataset.root={dataset.root}",
        f"--steps={steps}",
        "--batch_size=2",
        f"--save_freq={save_freq}",
        "--log_freq=1",
        "--num_workers=0",
        f"--seed={seed}",
        f"--output_dir={output_dir}",
        "--trainer.progress_bar=false",
        *extra,
    ]


class LossRecorder(Callback):
    """Keeps the loss of every optimisation step, by step."""

    def __init__(self) -> None:
        self.losses: dict[int, float] = {}

    def on_train_batch_end(self, trainer, metrics):
        self.losses[trainer.step] = float(metrics["loss"])


def tiny_policy_train_args(
    policy: str, tokenizer_dir: Path, dataset, output_dir: Path, **kwargs
) -> list[str]:
    """:func:`tiny_train_args` for either policy type: ``pi05_layerroute`` reads the tiny tokenizer,
    ``starvla_layerroute`` a tiny Qwen3-VL processor directory (``tokenizer_dir``)."""
    args = tiny_train_args(tokenizer_dir, dataset, output_dir, **kwargs)
    if policy == "pi05_layerroute":
        return args
    if policy != "starvla_layerroute":
        raise ValueError(f"unknown policy type {policy!r}")
    pi05_only = ("--policy.type=", "--policy.tokenizer_max_length=")
    return [f"--policy.type={policy}", *(a for a in args if not a.startswith(pi05_only))]


def two_rank_env(**extra: str) -> dict[str, str]:
    """The environment of a 2-rank CPU launch: offline, one thread per rank, DeepSpeed's CPU
    accelerator, its op compiled into the repository's ``.torch_extensions``."""
    env = dict(os.environ)
    env.update(
        HF_HUB_OFFLINE="1",
        HF_DATASETS_OFFLINE="1",
        TOKENIZERS_PARALLELISM="false",
        OMP_NUM_THREADS="1",
        DS_ACCELERATOR="cpu",
        TORCH_EXTENSIONS_DIR=str(REPO / ".torch_extensions"),
        WANDB_MODE="disabled",
        **extra,
    )
    env.pop("ACCELERATE_USE_CPU", None)  # it would make Accelerate ignore DeepSpeed
    return env


def launch_train(recipe: Path, args: Sequence[str], log: Path, timeout: int = 420) -> str:
    """``accelerate launch --config_file RECIPE -m lerobot_layerroute.train ARGS``; the output goes
    to ``log`` and is returned; a failed launch fails the test with its tail."""
    cmd = [str(ACCELERATE), "launch", "--config_file", str(recipe), "-m", "lerobot_layerroute.train", *args]
    proc = subprocess.run(cmd, cwd=REPO, env=two_rank_env(), capture_output=True, text=True, timeout=timeout)
    output = proc.stdout + proc.stderr
    log.write_text(output)
    assert proc.returncode == 0, f"{log.stem} failed ({proc.returncode}):\n{output[-6000:]}"
    return output


def logged_losses(output_dir: Path) -> list[float]:
    """The loss of every logged step of a run (its ``metrics.jsonl``), in order."""
    lines = (output_dir / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line)["loss"] for line in lines]
