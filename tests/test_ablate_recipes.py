"""``recipes/ablations/*.sh --dry-run``: Tables 6 and 7 on LIBERO at the paper's budget, both policies.

The dry run resolves every command on this machine (no dataset, no GPU, nothing written):
8-GPU training recipes, seeds 7 / 42 / 41, 30K steps of global batch 256 with a checkpoint
every 5K (each analysed for the routed rows), and ``lerobot-eval --env.type=libero`` on the
four suites with 50 episodes per task.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SUITES = {"libero_spatial", "libero_object", "libero_goal", "libero_10"}
#: script -> (recipe, commands): per seed a train and 4 evals per row, plus 6 analyses per routed row.
SCRIPTS = {
    "components_pi05_layerroute.sh": ("ddp_8gpu.yaml", 3 * (4 * 5 + 2 * 6)),
    "components_starvla_layerroute.sh": ("deepspeed_zero2_8gpu.yaml", 3 * (4 * 5 + 2 * 6)),
    "route_controls_pi05_layerroute.sh": ("ddp_8gpu.yaml", 3 * (7 * 5 + 6 * 6)),
    "route_controls_starvla_layerroute.sh": ("deepspeed_zero2_8gpu.yaml", 3 * (7 * 5 + 6 * 6)),
}


def _dry_run(script: str, out: Path, *extra: str) -> str:
    env = {**os.environ, "PYTHON": sys.executable, "OUTPUT_ROOT": str(out), "HF_HUB_OFFLINE": "1"}
    env.pop("DATASET_ROOT", None)
    proc = subprocess.run(
        ["bash", str(REPO / "recipes" / "ablations" / script), "--dry-run", *extra],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_paper_ablation_dry_run_resolves(script, tmp_path):
    recipe, expected = SCRIPTS[script]
    policy = script.split("_", 1)[1].removeprefix("controls_").removesuffix(".sh")
    out = _dry_run(script, tmp_path)
    cmds = [line[2:].split() for line in out.splitlines() if line.startswith("$ ")]
    assert len(cmds) == expected, out[-2000:]
    trains = [c for c in cmds if "launch" in c]
    evals = [c for c in cmds if c[0].endswith("lerobot-eval")]
    analyses = [c for c in cmds if c[0].endswith("lerobot-layerroute-analyze")]
    assert len(trains) + len(evals) + len(analyses) == expected
    rows = 4 if script.startswith("components") else 7
    assert len(trains) == 3 * rows and len(evals) == 4 * 3 * rows
    for cmd in trains:
        assert cmd[cmd.index("--config_file") + 1] == str(REPO / "recipes" / "accelerate" / recipe)
        for flag in (
            "--steps=30000",
            "--batch_size=32",
            "--save_freq=5000",
            "--trainer.global_batch_size=256",
        ):
            assert flag in cmd
        assert f"--policy.type={policy}" in cmd and "--dataset.repo_id=HuggingFaceVLA/libero" in cmd
        if policy == "pi05_layerroute":
            assert "--policy.pretrained_path=lerobot/pi05_base" in cmd
    assert {a for c in trains for a in c if a.startswith("--seed=")} == {"--seed=7", "--seed=42", "--seed=41"}
    assert {a.split("=", 1)[1] for c in evals for a in c if a.startswith("--env.task=")} == SUITES
    assert all("--env.type=libero" in c and "--eval.n_episodes=50" in c for c in evals)
    assert {a.rsplit("/", 2)[-1] for c in analyses for a in c if a.startswith("--output-dir=")} == {
        f"{s:06d}" for s in range(5000, 30001, 5000)
    }
    assert not (tmp_path / f"libero_{policy}").exists()  # a dry run writes nothing


@pytest.mark.slow
def test_both_tables_of_a_policy_share_the_static_and_full_runs(tmp_path):
    """Table 7's current-state route is Table 6's full run (same directory), so it is trained once."""

    def train_dirs(script):
        out = _dry_run(script, tmp_path, "--seeds=7")
        return {
            a
            for line in out.splitlines()
            if "launch" in line
            for a in line.split()
            if a.startswith("--output_dir=")
        }

    components = train_dirs("components_starvla_layerroute.sh")
    controls = train_dirs("route_controls_starvla_layerroute.sh")
    shared = {d.split("/runs/")[1] for d in components & controls}
    assert shared == {"static/seed7/train", "full/seed7/train"}
