"""Every paper-run launch script resolves with ``--dry-run`` to the paper's numbers.

Each script's exact command is read back from bash (``LAYERROUTE_PRINT_CMD=1``) and its
arguments resolved in-process with the CLI's ``--dry-run``; one script also runs its dry
run end to end as a subprocess. The 8-GPU world sizes come from the recipes, so no GPU is
needed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_layerroute.plugin import register_plugins
from lerobot_layerroute.train import main

REPO = Path(__file__).resolve().parents[1]
RUNS = REPO / "recipes" / "runs"
BENCHMARKS = {"libero": 30_000, "simplerenv": 40_000, "robocasa_gr1": 100_000}
POLICIES = {"pi05": "ddp", "starvla": "deepspeed"}
SEEDS = (7, 42, 41)
SCRIPTS = [(b, p, s) for b in BENCHMARKS for p in POLICIES for s in SEEDS]


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = dict(os.environ, OUTPUT_ROOT=str(tmp_path / "paper"), HF_HUB_OFFLINE="1", **extra)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


def printed_command(script: Path, tmp_path: Path, *args: str, **env: str) -> list[str]:
    out = subprocess.run(
        ["bash", str(script), *args],
        env=_env(tmp_path, LAYERROUTE_PRINT_CMD="1", **env),
        capture_output=True,
        text=True,
        check=True,
        timeout=30,
    ).stdout
    return out.splitlines()


def _registered(policy_type: str) -> bool:
    from lerobot.configs import PreTrainedConfig

    register_plugins()
    return policy_type in PreTrainedConfig.get_known_choices()


def test_one_script_per_paper_run():
    found = sorted(p.relative_to(RUNS).as_posix() for p in RUNS.glob("*/*.sh"))
    assert found == sorted(f"{b}/{p}_layerroute_seed{s}.sh" for b, p, s in SCRIPTS)
    assert all(os.access(RUNS / f, os.X_OK) for f in found)


@pytest.mark.parametrize(
    ("benchmark", "policy", "seed"), SCRIPTS, ids=[f"{b}-{p}-{s}" for b, p, s in SCRIPTS]
)
def test_script_dry_run_resolves(benchmark, policy, seed, tmp_path, capsys):
    policy_type = f"{policy}_layerroute"
    if not _registered(policy_type):
        pytest.skip(f"policy type {policy_type} is not registered in this checkout yet")
    script = RUNS / benchmark / f"{policy_type}_seed{seed}.sh"

    launch = printed_command(script, tmp_path)
    recipe = next(a.split("=", 1)[1] for a in launch if a.startswith("--trainer.recipe="))
    assert launch[:4] == ["accelerate", "launch", "--config_file", recipe]
    assert launch[4:6] == ["-m", "lerobot_layerroute.train"]

    dry = printed_command(script, tmp_path, "--dry-run")
    assert dry[1:3] == ["-m", "lerobot_layerroute.train"]
    assert main(dry[3:]) == 0, capsys.readouterr().err[-3000:]
    report = json.loads(capsys.readouterr().out)

    cfg, plan = report["config"], report["strategy"]
    assert report["policy_type"] == policy_type
    assert cfg["steps"] == BENCHMARKS[benchmark] and cfg["seed"] == seed and cfg["batch_size"] == 32
    assert cfg["output_dir"].endswith(f"{benchmark}_{policy_type}_seed{seed}")
    assert plan["strategy"] == POLICIES[policy] and plan["world_size"] == 8
    assert (plan["micro_batch_size"], plan["gradient_accumulation_steps"], plan["global_batch_size"]) == (
        32,
        1,
        256,
    )
    assert plan["mixed_precision"] == "bf16" and plan["grad_clip_norm"] == 1.0
    opt = report["optimizer"]
    assert opt["type"] == "adamw" and opt["betas"] == [0.9, 0.95] and opt["eps"] == 1e-8
    assert opt["weight_decay"] == 1e-8
    if policy == "starvla":
        zero = plan["deepspeed_config"]["zero_optimization"]
        assert zero["stage"] == 2 and zero["overlap_comm"] and zero["contiguous_gradients"]
        assert plan["deepspeed_config"]["train_batch_size"] == 256
    else:
        assert report["scheduler"]["type"] == "layerroute_warmup_constant"
        assert report["scheduler"]["num_warmup_steps"] == 5_000 and opt["lr"] == 5e-5


def test_overrides_reach_the_command(tmp_path):
    script = RUNS / "simplerenv" / "pi05_layerroute_seed42.sh"
    cmd = printed_command(
        script,
        tmp_path,
        "--steps=10",
        DATASET_REPO_ID="local/mine",
        DATASET_ROOT="/data/mine",
        RECIPE="accelerate/deepspeed_zero2_multinode.yaml",
        ACCELERATE_ARGS="--machine_rank 1 --main_process_ip 10.1.2.3",
    )
    assert cmd[3].endswith("recipes/accelerate/deepspeed_zero2_multinode.yaml")
    assert cmd[4:8] == ["--machine_rank", "1", "--main_process_ip", "10.1.2.3"]
    assert "--dataset.repo_id=local/mine" in cmd and "--dataset.root=/data/mine" in cmd
    assert cmd[-1] == "--steps=10"  # extra flags come last, so they win


def test_a_script_dry_run_end_to_end(tmp_path):
    proc = subprocess.run(
        ["bash", str(RUNS / "libero" / "pi05_layerroute_seed7.sh"), "--dry-run"],
        env=_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert (
        report["strategy"]["world_size"] == 8
        and report["config"]["dataset"]["repo_id"] == "HuggingFaceVLA/libero"
    )
    assert report["checks"]["dataset"].startswith("unavailable")  # offline here: reported, not trained on
    assert not (tmp_path / "paper").exists()
