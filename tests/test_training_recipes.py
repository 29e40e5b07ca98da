"""Every paper-run launch script resolves with ``--dry-run`` to the paper's numbers.

Each script's exact command is read back from bash (``LAYERROUTE_PRINT_CMD=1``) and its
arguments resolved in-process with the CLI's ``--dry-run``; one script also runs its dry
run end to end as a subprocess. The 8-GPU world sizes come from the recipes, so no GPU is
needed. The dry run's full-size memory plan (about 30 s per policy type; no check here reads
it, and a failed plan is only a warning) is left out of the default cases: the ``slow`` ones
plan it for each policy type and check it is reported (``test_training_memory_dry_run``
checks the plans themselves).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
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
def test_script_dry_run_resolves(benchmark, policy, seed, tmp_path, capsys, monkeypatch):
    """The paper's numbers; the dry run plans no memory here (see the module docstring)."""
    import lerobot_layerroute.train

    monkeypatch.setattr(lerobot_layerroute.train, "plan_memory", lambda cfg, plan: None)
    report = _check_dry_run(benchmark, policy, seed, tmp_path, capsys)
    assert report["memory"] is None


@pytest.mark.slow
@pytest.mark.parametrize("policy", POLICIES)
def test_script_dry_run_resolves_with_the_full_size_memory_plan(policy, tmp_path, capsys):
    report = _check_dry_run("libero", policy, 7, tmp_path, capsys)
    planned = report["memory"]["planned"]
    assert planned["strategy"] == ("ddp" if policy == "pi05" else "zero2") and planned["preset"] == "full"
    assert (planned["world_size"], planned["micro_batch"]) == (8, 32)
    assert 0 < planned["peak_bytes"] <= planned["required_device_bytes"]


def _check_dry_run(benchmark: str, policy: str, seed: int, tmp_path: Path, capsys) -> dict:
    """Check ``benchmark``'s paper-run script of ``policy`` and ``seed``; its dry-run report."""
    policy_type = f"{policy}_layerroute"
    if not _registered(policy_type):
        pytest.skip(f"policy type {policy_type} is not registered in this checkout yet")
    script = RUNS / benchmark / f"{policy_type}_seed{seed}.sh"

    launch = printed_command(script, tmp_path)
    recipe = next(a.split("=", 1)[1] for a in launch if a.startswith("--trainer.recipe="))
    assert launch[:3] == ["lerobot-layerroute-launch", "--config_file", recipe]
    assert launch[3:5] == ["-m", "lerobot_layerroute.train"]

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
    # The benchmark's spaces (issues 20, 21): set by the scripts alone.
    pol = cfg["policy"]
    assert pol["use_state"] is (benchmark != "simplerenv")  # StarVLA's SimplerEnv models take no state
    if benchmark == "robocasa_gr1":
        gr1 = {"slices": [[0, 7], [22, 29], [7, 13], [29, 35], [41, 44]]}
        assert pol["action_transforms"] == ["layerroute_action_select"]
        assert pol["action_transform_args"] == {"layerroute_action_select": gr1}
        if policy == "pi05":
            assert pol["observation_transforms"] == ["layerroute_state_select"]
            assert pol["observation_transform_args"] == {"layerroute_state_select": gr1}
        else:
            assert pol["observation_transforms"] == ["layerroute_state_select", "layerroute_joint_sincos"]
            assert pol["observation_transform_args"] == {
                "layerroute_state_select": gr1,
                "layerroute_joint_sincos": {"groups": [7, 7, 6, 6, 3]},
            }
            assert pol["normalization_mapping"]["STATE"] == "IDENTITY" and pol["max_action_dim"] == 29
    else:
        assert pol["action_transforms"] == [] and pol["observation_transforms"] == []
    if policy == "starvla":
        zero = plan["deepspeed_config"]["zero_optimization"]
        assert zero["stage"] == 2 and zero["overlap_comm"] and zero["contiguous_gradients"]
        assert plan["deepspeed_config"]["train_batch_size"] == 256
    else:
        assert report["scheduler"]["type"] == "layerroute_warmup_constant"
        assert report["scheduler"]["num_warmup_steps"] == 5_000 and opt["lr"] == 5e-5
        # the 80 GB fit (issue 23): DDP's buckets hold the gradients, AdamW runs fused
        trainer = cfg["trainer"]
        assert trainer["ddp_gradient_as_bucket_view"] is True and trainer["adamw_implementation"] == "fused"
    return report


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
    assert cmd[2].endswith("recipes/accelerate/deepspeed_zero2_multinode.yaml")
    assert cmd[3:7] == ["--machine_rank", "1", "--main_process_ip", "10.1.2.3"]
    assert "--dataset.repo_id=local/mine" in cmd and "--dataset.root=/data/mine" in cmd
    assert cmd[-1] == "--steps=10"  # extra flags come last, so they win


@pytest.mark.slow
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


# ----------------------------------------------- the paper runs' spaces, trained for real
GR1_DIM, GR1_SELECTED = 44, 29
#: StarVLA's RoboCasa evaluator order: left_arm 0:7, right_arm 22:29, left_hand 7:13,
#: right_hand 29:35, waist 41:44 of the 44-D GR1 vector (GR00T's meta/modality.json).
EVALUATOR_ORDER = [*range(0, 7), *range(22, 29), *range(7, 13), *range(29, 35), *range(41, 44)]
GR1_CAMERA = "observation.images.ego_view"
#: One CPU process, full precision: the only recipe change a CPU run needs (RECIPE=...).
CPU_RECIPE = "compute_environment: LOCAL_MACHINE\ndistributed_type: 'NO'\nnum_machines: 1\nnum_processes: 1\nmixed_precision: 'no'\n"


def size_flags(policy: str, tokenizer: Path) -> list[str]:
    """What a CPU test adds to a paper-run script: sizes, device, and no W&B (offline)."""
    flags = [
        "--policy.preset=tiny",
        f"--policy.tokenizer_name={tokenizer}",
        "--policy.chunk_size=4",
        "--policy.n_action_steps=4",
        "--policy.device=cpu",
        "--steps=2",
        "--batch_size=2",
        "--trainer.global_batch_size=2",
        "--num_workers=0",
        "--save_freq=2",
        "--log_freq=1",
        "--wandb.enable=false",
        "--trainer.progress_bar=false",
    ]
    if policy == "pi05":
        return [*flags, "--policy.tokenizer_max_length=96"]
    return [*flags, "--policy.repeated_diffusion_steps=1"]


def train_paper_script(script: Path, tmp_path: Path, flags: list[str], **env: str) -> Path:
    """Run a paper-run script's own training command in this process; returns the last checkpoint."""
    recipe = tmp_path / "cpu_1proc.yaml"
    recipe.write_text(CPU_RECIPE)
    cmd = printed_command(script, tmp_path, *flags, RECIPE=str(recipe), PRETRAINED_PATH="", **env)
    args = cmd[cmd.index("lerobot_layerroute.train") + 1 :]
    assert f"--trainer.recipe={recipe}" in args
    assert main(args) == 0
    output_dir = Path(next(a.split("=", 1)[1] for a in args if a.startswith("--output_dir=")))
    return output_dir / "checkpoints" / "last" / "pretrained_model"


@pytest.fixture(scope="module")
def gr1_mixture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two GR1-like LeRobot v3 datasets (44-D state and action, an ego_view camera) and their mixture."""
    from lerobot_layerroute.fixtures.datasets import make_synthetic_dataset

    base = tmp_path_factory.mktemp("gr1")
    lines = ["name: gr1_test", "sources:"]
    for i, name in enumerate(("gr1_a", "gr1_b")):
        make_synthetic_dataset(
            base / name,
            repo_id=f"local/{name}",
            num_episodes=2,
            frames_per_episode=8,
            cameras=("ego_view",),
            image_size=8,
            state_dim=GR1_DIM,
            action_dim=GR1_DIM,
            seed=20 + i,
            value_scale=1.0 + i,
            value_offset=0.5 * i,
        )
        lines += [f"  - repo_id: local/{name}", f"    root: {name}", f"    name: {name}"]
    (base / "mixture.yaml").write_text("\n".join(lines) + "\n")
    return base


def _unnormalise(y: np.ndarray, stats: dict, mode: str) -> np.ndarray:
    lo, hi = (stats["q01"], stats["q99"]) if mode == "QUANTILES" else (stats["min"], stats["max"])
    return (y + 1.0) * (hi - lo) / 2.0 + lo


def _load(checkpoint: Path, norm_source: str | None):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_layerroute.policies.normalization import select_norm_source

    register_plugins()
    config = PreTrainedConfig.from_pretrained(str(checkpoint))
    policy = get_policy_class(config.type).from_pretrained(str(checkpoint), config=config)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    select_norm_source(norm_source, pre, post)
    return policy, pre, post


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["pi05", "starvla"])
def test_robocasa_gr1_script_trains_the_paper_spaces(
    policy, gr1_mixture, tmp_path, tiny_tokenizer_dir, tiny_qwen_vl_dir
):
    """The RoboCasa-GR1 paper run scripts with only size flags: 29 actions in the evaluator's order."""
    import torch
    from lerobot.datasets import LeRobotDataset

    tokenizer = tiny_tokenizer_dir if policy == "pi05" else tiny_qwen_vl_dir
    checkpoint = train_paper_script(
        RUNS / "robocasa_gr1" / f"{policy}_layerroute_seed7.sh",
        tmp_path,
        size_flags(policy, tokenizer),
        DATASET_MIXTURE=str(gr1_mixture / "mixture.yaml"),
        DATASET_ROOT=str(gr1_mixture),
    )
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["output_features"]["action"]["shape"] == [GR1_SELECTED]  # the model predicts 29
    assert saved["input_features"]["observation.state"]["shape"] == [GR1_DIM]  # what the env sends

    model, pre, post = _load(checkpoint, "gr1_a")
    state = model.config.model_input_features["observation.state"].shape
    assert state == ((GR1_SELECTED,) if policy == "pi05" else (2 * GR1_SELECTED,))  # 29 joints / 58 sin-cos
    frames = LeRobotDataset("local/gr1_a", root=gr1_mixture / "gr1_a")
    items = [frames[i] for i in (0, 5)]
    batch = {
        GR1_CAMERA: torch.stack([it[GR1_CAMERA] for it in items]),
        "observation.state": torch.stack([it["observation.state"] for it in items]),
        "task": [it["task"] for it in items],
    }
    predicted = model.select_action(pre(dict(batch)))  # the model's (normalised) 29 values
    assert predicted.shape == (2, GR1_SELECTED)
    out = post(predicted).numpy()
    assert out.shape == (2, GR1_SELECTED)
    stats = json.loads((gr1_mixture / "gr1_a" / "meta" / "stats.json").read_text())["action"]
    stats = {k: np.asarray(stats[k], dtype=np.float64)[EVALUATOR_ORDER] for k in ("min", "max", "q01", "q99")}
    mode = "QUANTILES" if policy == "pi05" else "MIN_MAX"
    expected = _unnormalise(predicted.double().numpy(), stats, mode)
    np.testing.assert_allclose(out, expected, atol=1e-5, rtol=1e-5)  # each value with its own dim's stats

    # A known prediction: the normalised training target itself comes back as the raw action,
    # left_arm first, waist last.
    raw = torch.stack([it["action"] for it in items])
    target = pre({**batch, "action": raw.clone()})["action"]
    back = post(target).numpy()
    np.testing.assert_allclose(back, raw.numpy()[:, EVALUATOR_ORDER], atol=1e-4, rtol=0)
    np.testing.assert_allclose(back[:, :7], raw.numpy()[:, 0:7], atol=1e-4, rtol=0)
    np.testing.assert_allclose(back[:, -3:], raw.numpy()[:, 41:44], atol=1e-4, rtol=0)


@pytest.mark.slow
def test_simplerenv_script_trains_without_state(mixture_datasets, tmp_path, tiny_tokenizer_dir):
    """The SimplerEnv paper run with only size flags: no state in the checkpoint, and it acts
    on an observation without one (StarVLA's SimplerEnv client sends image and text only)."""
    import torch

    checkpoint = train_paper_script(
        RUNS / "simplerenv" / "pi05_layerroute_seed7.sh",
        tmp_path,
        size_flags("pi05", tiny_tokenizer_dir),
        DATASET_MIXTURE=str(mixture_datasets.mixture),
        DATASET_ROOT=str(mixture_datasets.root),
    )
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["use_state"] is False and "observation.state" not in saved["input_features"]
    model, pre, post = _load(checkpoint, "a")  # source a: the 'front' camera, a 4-D action
    observation = {"observation.images.front": torch.rand(1, 3, 8, 8), "task": ["Pick up the red cube."]}
    action = post(model.select_action(pre(observation)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
