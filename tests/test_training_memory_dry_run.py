"""``--dry-run`` prints the planned per-GPU peak of the resolved recipe and warns on stderr,
naming a setting that fits, when it exceeds ``--trainer.device_memory_gib``; JSON stays on
stdout. Fast cases use a paper script with the tiny preset at a large micro-batch; the paper
runs themselves at 80 / 141 GiB are ``slow``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_layerroute.train import main

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "recipes" / "runs" / "libero" / "pi05_layerroute_seed7.sh"
WARNING = "warning: the planned per-GPU peak"
#: pi0.5 tiny at micro-batch 64 without checkpointing: ~2 GiB planned (~3.1 GiB device needed);
#: with checkpointing ~0.6 GiB, and micro-batch 16 x accumulation 4 fits 2 GiB too.
TINY = (
    "--policy.preset=tiny",
    "--policy.gradient_checkpointing=false",
    "--batch_size=64",
    "--trainer.global_batch_size=512",
)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _dry_run_args(script: Path, tmp_path: Path, *extra: str) -> list[str]:
    """The trainer arguments of ``script --dry-run EXTRA`` (read back from bash)."""
    env = dict(os.environ, OUTPUT_ROOT=str(tmp_path / "paper"), HF_HUB_OFFLINE="1", LAYERROUTE_PRINT_CMD="1")
    out = subprocess.run(
        ["bash", str(script), "--dry-run", *extra],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=30,
    ).stdout.splitlines()
    assert out[1:3] == ["-m", "lerobot_layerroute.train"]
    return out[3:]


def _dry_run(capsys, args: list[str]) -> tuple[dict, str]:
    assert main(args) == 0
    captured = capsys.readouterr()
    return json.loads(captured.out), captured.err


@pytest.mark.slow
def test_a_plan_that_does_not_fit_warns_naming_settings_that_fit(tmp_path, capsys):
    args = _dry_run_args(SCRIPT, tmp_path, *TINY, "--trainer.device_memory_gib=2")
    report, err = _dry_run(capsys, args)
    memory = report["memory"]
    planned = memory["planned"]
    assert planned["policy"] == "pi05" and planned["preset"] == "tiny" and planned["micro_batch"] == 64
    assert (
        planned["strategy"] == "ddp" and planned["world_size"] == 8 and planned["mixed_precision"] == "bf16"
    )
    assert memory["fits"] is False and memory["device_bytes"] == 2 * 2**30
    warning = next(line for line in err.splitlines() if line.startswith(WARNING))
    fitting = [a["setting"] for a in memory["alternatives"] if a["fits"]]
    assert "--policy.gradient_checkpointing=true" in fitting
    assert "--batch_size=16 --trainer.gradient_accumulation_steps=4" in fitting
    assert all(setting in warning for setting in fitting) and "Settings that fit" in warning
    # the settings the warning names fit when they are used
    fixed = [a for a in args if a != "--policy.gradient_checkpointing=false"]
    report, err = _dry_run(capsys, [*fixed, "--policy.gradient_checkpointing=true"])
    assert report["memory"]["fits"] is True and WARNING not in err


def test_a_plan_that_fits_prints_no_warning(tmp_path, capsys):
    report, err = _dry_run(capsys, _dry_run_args(SCRIPT, tmp_path, *TINY, "--trainer.device_memory_gib=4"))
    assert report["memory"]["fits"] is True and "alternatives" not in report["memory"]
    assert WARNING not in err


def test_device_memory_must_be_positive(tmp_path, capsys):
    assert main(_dry_run_args(SCRIPT, tmp_path, *TINY, "--trainer.device_memory_gib=0")) == 2
    assert "trainer.device_memory_gib must be a positive number" in capsys.readouterr().err


#: The two DDP settings the paper's pi0.5 recipe now sets (issue 23), back at PyTorch's defaults.
WITHOUT_SAVINGS = ("--trainer.ddp_gradient_as_bucket_view=false", "--trainer.adamw_implementation=foreach")


@pytest.mark.slow
def test_paper_runs_at_80_and_141_gib(tmp_path, capsys):
    """pi05_layerroute's paper run (DDP, micro-batch 32, checkpointing on) at PyTorch's DDP and
    AdamW defaults needs more than an 80 GiB GPU; ZeRO-2 fits it; on 141 GiB it fits as it is.
    With the recipe's own settings (gradients as bucket views, fused AdamW) it fits 80 GiB."""
    args = _dry_run_args(SCRIPT, tmp_path, *WITHOUT_SAVINGS, "--trainer.device_memory_gib=80")
    report, err = _dry_run(capsys, args)
    planned = report["memory"]["planned"]
    assert planned["gradient_checkpointing"] is True and planned["micro_batch"] == 32
    assert planned["gradient_as_bucket_view"] is False and planned["adamw_implementation"] == "foreach"
    warning = next(line for line in err.splitlines() if line.startswith(WARNING))
    assert "Settings that fit: DeepSpeed ZeRO-2" in warning
    args = _dry_run_args(SCRIPT, tmp_path, *WITHOUT_SAVINGS, "--trainer.device_memory_gib=141")
    report, err = _dry_run(capsys, args)
    assert report["memory"]["fits"] is True and WARNING not in err
    # the recipe as it is: the same global batch, planned under 80 GB
    report, err = _dry_run(capsys, _dry_run_args(SCRIPT, tmp_path, "--trainer.device_memory_gib=74.5"))
    planned = report["memory"]["planned"]
    assert planned["gradient_as_bucket_view"] is True and planned["adamw_implementation"] == "fused"
    assert planned["micro_batch"] == 32 and planned["world_size"] == 8
    assert report["memory"]["fits"] is True and WARNING not in err
    assert planned["required_device_bytes"] < 80 * 10**9


@pytest.mark.slow
def test_paper_script_dry_run_end_to_end_keeps_stdout_json(tmp_path):
    env = dict(os.environ, OUTPUT_ROOT=str(tmp_path), HF_HUB_OFFLINE="1", PYTHON=sys.executable)
    proc = subprocess.run(
        [
            "bash",
            str(REPO / "recipes/runs/libero/starvla_layerroute_seed7.sh"),
            "--dry-run",
            "--trainer.device_memory_gib=80",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report["memory"]["planned"]["strategy"] == "zero2" and report["memory"]["fits"] is False
    assert "--batch_size=16 --trainer.gradient_accumulation_steps=2" in proc.stderr
