"""``recipes/slurm/multinode.sbatch``: what a node resolves from SLURM's variables, and a
simulated 2-machine run through it.

The dry run reads the machine rank, main address and port from SLURM-style variables (no
``scontrol`` here: the node list's first name). The simulated run starts the sbatch script
itself twice on this host, as srun would on two nodes (``SLURM_NODEID`` 0 and 1, node list
``127.0.0.1``), with a tiny run script that goes through ``recipes/launch.sh``'s
``layerroute_launch`` and the 2-machine ZeRO-2 CPU recipe: it trains 2 of 4 steps
(``--trainer.steps_per_run=2``), stops with a checkpoint, and the same submission again
resumes by itself (``--resume=true`` added because ``checkpoints/last`` exists) and ends
with the same losses and weights as an uninterrupted 2-machine run.
"""

from __future__ import annotations

import json
import os
import shlex
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from training_utils import tiny_train_args

REPO = Path(__file__).resolve().parents[1]
SBATCH = REPO / "recipes" / "slurm" / "multinode.sbatch"
RUN_SCRIPT = REPO / "recipes" / "runs" / "libero" / "starvla_layerroute_seed7.sh"
CPU_RECIPE = "accelerate/cpu_zero2_2machines.yaml"
LAUNCH_TIMEOUT_S = 420


def _base_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "MASTER_", "MAIN_PROCESS_"))}
    env.pop("ACCELERATE_USE_CPU", None)
    env.pop("RECIPE", None)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(extra)
    return env


def dry_run(tmp_path: Path, *args: str, **env: str) -> dict[str, str]:
    proc = subprocess.run(
        ["bash", str(SBATCH), "--dry-run", str(RUN_SCRIPT), *args],
        env=_base_env(OUTPUT_ROOT=str(tmp_path / "paper"), **env),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    return dict(line.split("=", 1) for line in proc.stdout.splitlines() if "=" in line)


def test_dry_run_resolves_rank_main_address_and_port_from_slurm(tmp_path):
    slurm = {"SLURM_JOB_ID": "4242", "SLURM_NNODES": "2", "SLURM_JOB_NODELIST": "gpu-a17,gpu-b03"}
    resolved = dry_run(tmp_path, "--steps=10", SLURM_NODEID="1", SLURM_PROCID="1", **slurm)
    assert resolved["MACHINE_RANK"] == "1" and resolved["NUM_MACHINES"] == "2"
    assert resolved["MAIN_PROCESS_IP"] == "gpu-a17" and resolved["MAIN_PROCESS_PORT"] == str(20000 + 4242)
    assert resolved["RESUME"] == "false"
    cmd = shlex.split(resolved["COMMAND"])
    recipe = str(REPO / "recipes" / "accelerate" / "deepspeed_zero2_multinode.yaml")
    assert cmd[:3] == ["lerobot-layerroute-launch", "--config_file", recipe]
    assert cmd[3:9] == [
        "--machine_rank",
        "1",
        "--main_process_ip",
        "gpu-a17",
        "--main_process_port",
        "24242",
    ]
    assert cmd[9:11] == ["-m", "lerobot_layerroute.train"] and f"--trainer.recipe={recipe}" in cmd
    assert cmd[-1] == "--steps=10" and "--resume=true" not in cmd

    # rank 0 of a bracketed list, an explicit address and port, and the automatic resume
    out = tmp_path / "paper" / "libero_starvla_layerroute_seed7"
    (out / "checkpoints" / "000100").mkdir(parents=True)
    (out / "checkpoints" / "last").symlink_to("000100")
    resolved = dry_run(tmp_path, SLURM_NODEID="0", **{**slurm, "SLURM_JOB_NODELIST": "node[07-08]"})
    assert resolved["MACHINE_RANK"] == "0" and resolved["MAIN_PROCESS_IP"] == "node07"
    assert resolved["RESUME"] == "true" and resolved["OUTPUT_DIR"] == str(out)
    assert shlex.split(resolved["COMMAND"])[-1] == "--resume=true"
    resolved = dry_run(
        tmp_path, "--resume=false", MAIN_PROCESS_IP="10.0.0.9", MAIN_PROCESS_PORT="29511", **slurm
    )
    assert resolved["MAIN_PROCESS_IP"] == "10.0.0.9" and resolved["MAIN_PROCESS_PORT"] == "29511"
    assert resolved["RESUME"] == "false"  # an explicit --resume wins


def test_a_node_count_the_recipe_does_not_have_is_an_error(tmp_path):
    proc = subprocess.run(
        ["bash", str(SBATCH), "--dry-run", str(RUN_SCRIPT)],
        env=_base_env(SLURM_NNODES="3", SLURM_NODEID="0", SLURM_JOB_NODELIST="a,b,c"),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "num_machines: 2" in proc.stderr


# ------------------------------------------------------- simulated 2 machines


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tiny_run_script(tmp: Path, tokenizer_dir: Path, dataset) -> Path:
    """A run script like recipes/runs/*: layerroute_launch "$RECIPE" with tiny-pi05 flags, ARGs last."""
    args = tiny_train_args(tokenizer_dir, dataset, tmp / "unused", steps=4, save_freq=2)
    args = [a for a in args if not a.startswith("--output_dir=")]
    script = tmp / "tiny_run.sh"
    script.write_text(
        "#!/usr/bin/env bash\nset -euo pipefail\n"
        f"source {shlex.quote(str(REPO / 'recipes' / 'launch.sh'))}\n"
        f'layerroute_launch "$RECIPE" {" ".join(shlex.quote(a) for a in args)} "$@"\n'
    )
    return script


def submit(tmp: Path, name: str, script: Path, args: list[str]) -> list[str]:
    """The sbatch script once per simulated node, at the same time, as srun starts it."""
    port = str(_free_port())
    procs = []
    for node in (0, 1):
        env = _base_env(
            SLURM_JOB_ID="777",
            SLURM_NNODES="2",
            SLURM_JOB_NODELIST="127.0.0.1",
            SLURM_NODEID=str(node),
            SLURM_PROCID=str(node),
            LAYERROUTE_NODE_TASK="1",
            MAIN_PROCESS_PORT=port,
            RECIPE=CPU_RECIPE,
            HF_HUB_OFFLINE="1",
            HF_DATASETS_OFFLINE="1",
            TOKENIZERS_PARALLELISM="false",
            OMP_NUM_THREADS="1",
            DS_ACCELERATOR="cpu",
            TORCH_EXTENSIONS_DIR=str(REPO / ".torch_extensions"),
            WANDB_MODE="disabled",
        )
        log = (tmp / f"{name}_node{node}.log").open("w")
        procs.append(
            (
                subprocess.Popen(
                    ["bash", str(SBATCH), str(script), *args],
                    cwd=REPO,
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    text=True,
                ),
                log,
            )
        )
    logs = []
    for proc, log in procs:
        try:
            proc.wait(timeout=LAUNCH_TIMEOUT_S)
        finally:
            if proc.poll() is None:
                proc.kill()
            log.close()
        text = Path(log.name).read_text()
        logs.append(text)
        assert proc.returncode == 0, f"{name} node failed ({proc.returncode}):\n{text[-6000:]}"
    return logs


def _losses(out: Path) -> list[tuple[int, float]]:
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["loss"]) for r in rows if "loss" in r]


def _weights(out: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"))


@pytest.mark.slow  # three 2-process DeepSpeed launches: minutes on 2 shared cores
@pytest.mark.timeout(1800)
def test_simulated_two_machine_run_stops_and_resumes_exactly(tmp_path, tiny_tokenizer_dir, synthetic_dataset):
    script = _tiny_run_script(tmp_path, tiny_tokenizer_dir, synthetic_dataset)
    full, split = tmp_path / "full", tmp_path / "split"
    submit(tmp_path, "full", script, [f"--output_dir={full}"])
    first = submit(tmp_path, "first", script, [f"--output_dir={split}", "--trainer.steps_per_run=2"])
    assert all("resume=false" in log for log in first)
    state = json.loads((split / "checkpoints" / "last" / "trainer_state.json").read_text())
    assert state["step"] == 2
    again = submit(tmp_path, "again", script, [f"--output_dir={split}", "--trainer.steps_per_run=2"])
    assert all("resume=true" in log for log in again)  # the requeued job found checkpoints/last

    for out in (full, split):
        state = json.loads((out / "checkpoints" / "last" / "trainer_state.json").read_text())
        assert state["world_size"] == 2 and state["step"] == 4
        engine = {
            p.name for p in (out / "checkpoints" / "last" / "training_state" / "pytorch_model").iterdir()
        }
        assert {
            "zero_pp_rank_0_mp_rank_00_optim_states.pt",
            "zero_pp_rank_1_mp_rank_00_optim_states.pt",
        } <= engine  # ZeRO-2: each machine's rank holds its optimizer partition
    assert _losses(split) == _losses(full) and [s for s, _ in _losses(full)] == [1, 2, 3, 4]
    a, b = _weights(full), _weights(split)
    assert a.keys() == b.keys()
    different = [k for k in a if not bool((a[k] == b[k]).all())]
    assert not different, different[:5]


@pytest.fixture(autouse=True)
def _no_stray_slurm(monkeypatch):
    for key in list(os.environ):
        if key.startswith("SLURM_"):
            monkeypatch.delenv(key)
