"""Trainer command lines and callbacks shared by the training tests (tiny pi05, CPU, offline)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from lerobot_layerroute.training import Callback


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
