"""Trainer command lines and callbacks shared by the training tests (tiny pi05, CPU, offline)."""

from __future__ import annotations

import json
import os
import signal
import socket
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


def free_ports(n: int, avoid: Sequence[int] = ()) -> list[int]:
    """``n`` distinct free TCP ports of this host, none in ``avoid`` (ports handed out earlier):
    one ``--main_process_port`` per launch, so launches can run side by side (the recipes leave
    Accelerate's default, 29500)."""
    held: list[socket.socket] = []  # all bound until every port is chosen: no port twice
    ports: list[int] = []
    try:
        while len(ports) < n:
            held.append(socket.socket())
            held[-1].bind(("127.0.0.1", 0))
            if (port := held[-1].getsockname()[1]) not in avoid:
                ports.append(port)
        return ports
    finally:
        for s in held:
            s.close()


class BackgroundRun:
    """``cmd`` started now, in the background (its stdout and stderr in files beside ``log``):
    :meth:`finish` waits for it, writes stdout then stderr to ``log`` (what ``subprocess.run``
    would have captured) and returns ``(returncode, output)``; :meth:`stop` ends it if it runs."""

    def __init__(self, cmd: Sequence[str], log: Path, env: dict[str, str]) -> None:
        self.cmd = list(cmd)
        self.log = log
        self._streams = log.with_name(log.name + ".stdout"), log.with_name(log.name + ".stderr")
        with open(self._streams[0], "w") as out, open(self._streams[1], "w") as err:
            self.proc = subprocess.Popen(self.cmd, cwd=REPO, env=env, stdout=out, stderr=err)
        self.output: str | None = None

    def finish(self, timeout: float) -> tuple[int, str]:
        if self.output is None:
            try:
                self.proc.wait(timeout=timeout)
            finally:
                self.stop()
            self.output = "".join(path.read_text() for path in self._streams)
            self.log.write_text(self.output)
        return self.proc.returncode, self.output

    def stop(self) -> None:
        """SIGTERM (the launcher's agent then ends its ranks), SIGKILL after 30 s."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
