"""``lerobot-layerroute-train`` on bad input: one clear ``error:`` line, exit 2, nothing built."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from lerobot_layerroute.training.cli import main
from lerobot_layerroute.training.exit_status import ExitStatus

REPO = Path(__file__).resolve().parents[1]
RECIPES = REPO / "recipes" / "accelerate"
#: Far below what building the policy and loading the data take: the errors come first.
FAST_S = 20.0


def tiny_args(tokenizer_dir: Path, dataset, output_dir: Path, *extra: str) -> list[str]:
    return [
        "--policy.type=pi05_layerroute",
        "--policy.preset=tiny",
        f"--policy.tokenizer_name={tokenizer_dir}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--wandb.enable=false",
        f"--dataset.repo_id={dataset.repo_id}",
        f"--dataset.root={dataset.root}",
        "--steps=4",
        "--batch_size=2",
        "--num_workers=0",
        f"--output_dir={output_dir}",
        "--trainer.progress_bar=false",
        *extra,
    ]


def run_cli(args: list[str], capsys) -> tuple[int, str, str, float]:
    start = time.monotonic()
    rc = main(args)
    out, err = capsys.readouterr()
    return rc, out, err, time.monotonic() - start


def _error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, err[-3000:]
    return lines[0]


def test_unknown_policy_type(tmp_path, capsys, tiny_tokenizer_dir, synthetic_dataset):
    args = tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp_path / "out")
    args[0] = "--policy.type=pi05_layerrout"
    rc, _, err, took = run_cli(args, capsys)
    line = _error_line(err)
    assert rc == 2 and took < FAST_S
    assert "--policy.type=pi05_layerrout is not a registered LeRobot policy type" in line
    assert "pi05_layerroute" in line  # lists what is registered
    assert not (tmp_path / "out").exists()


def test_recipe_batch_disagreement_fails_before_anything_is_built(
    tmp_path, capsys, tiny_tokenizer_dir, synthetic_dataset
):
    recipe = RECIPES / "deepspeed_zero2_8gpu.yaml"
    args = tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp_path / "out", f"--trainer.recipe={recipe}")
    rc, _, err, took = run_cli(args, capsys)
    line = _error_line(err)
    assert rc == 2 and took < FAST_S
    assert "train_micro_batch_size_per_gpu=32 but --batch_size=2" in line
    assert not (tmp_path / "out").exists()


def test_recipe_world_size_disagreeing_with_the_launch(
    tmp_path, capsys, tiny_tokenizer_dir, synthetic_dataset
):
    # A 2-process recipe started as one plain process (what `accelerate launch --cpu` would do).
    recipe = RECIPES / "cpu_ddp_2proc.yaml"
    args = tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp_path / "out", f"--trainer.recipe={recipe}")
    rc, _, err, took = run_cli(args, capsys)
    line = _error_line(err)
    assert rc == 2 and took < FAST_S
    assert "expects 2 process(es) but 1 were launched" in line
    assert not (tmp_path / "out" / "checkpoints").exists()


def test_dataset_not_local_while_offline(
    tmp_path, capsys, tiny_tokenizer_dir, synthetic_dataset, monkeypatch
):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "lerobot_home"))
    args = [
        a
        for a in tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp_path / "out")
        if not a.startswith(("--dataset.root", "--dataset.repo_id"))
    ]
    rc, _, err, took = run_cli([*args, "--dataset.repo_id=someone/not_downloaded"], capsys)
    line = _error_line(err)
    assert rc == 2 and took < FAST_S
    assert "--dataset.repo_id=someone/not_downloaded is not available locally" in line
    assert "HF_HUB_OFFLINE=1" in line
    assert not (tmp_path / "out" / "checkpoints").exists()


def test_resume_dir_missing_or_incomplete(tmp_path, capsys):
    rc, _, err, took = run_cli(["--resume=true", f"--output_dir={tmp_path / 'never_ran'}"], capsys)
    assert rc == ExitStatus.RESUME_REFUSED and took < FAST_S
    assert "Cannot resume: " in _error_line(err) and "does not exist" in _error_line(err)

    partial = tmp_path / "killed"
    (partial / "checkpoints" / ".tmp-000002" / "pretrained_model").mkdir(parents=True)
    rc, _, err, _ = run_cli(["--resume=true", f"--output_dir={partial}"], capsys)
    assert rc == ExitStatus.RESUME_REFUSED and "has no complete checkpoint" in _error_line(err)

    (partial / "checkpoints" / "000002").mkdir()
    (partial / "checkpoints" / "last").symlink_to("000002")
    rc, _, err, _ = run_cli(["--resume=true", f"--output_dir={partial}"], capsys)
    assert (
        rc == ExitStatus.RESUME_REFUSED
        and "the checkpoint is incomplete: checkpoint.json is missing" in _error_line(err)
    )

    rc, _, err, _ = run_cli(["--resume=true"], capsys)
    assert rc == 2 and "--resume=true needs the run to continue" in _error_line(err)


def test_dry_run_prints_the_resolved_configuration(tmp_path, capsys, tiny_tokenizer_dir, synthetic_dataset):
    args = tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp_path / "out", "--dry-run")
    rc, out, err, _ = run_cli(args, capsys)
    assert rc == 0, err[-3000:]
    report = json.loads(out)
    assert report["policy_type"] == "pi05_layerroute"
    assert report["strategy"]["strategy"] == "single" and report["strategy"]["global_batch_size"] == 2
    assert report["optimizer"]["type"] == "adamw" and report["optimizer"]["betas"] == [0.9, 0.95]
    assert report["scheduler"]["type"] == "layerroute_warmup_constant"
    assert report["checks"]["dataset"] == "ok"
    assert report["config"]["trainer"]["keep_last_checkpoints"] == 3
    assert not (tmp_path / "out").exists()  # nothing trained, nothing written


@pytest.mark.parametrize(
    "flag",
    [
        "--trainer.keep_last_checkpoints=-1",
        "--trainer.strategy=horovod",
        "--steps=0",
        "--save_checkpoint_to_hub=true",
    ],
)
def test_invalid_trainer_values(tmp_path, capsys, tiny_tokenizer_dir, synthetic_dataset, flag):
    rc, _, err, _ = run_cli(
        tiny_args(tiny_tokenizer_dir, synthetic_dataset, tmp_path / "out", flag, "--dry-run"), capsys
    )
    assert rc == 2 and _error_line(err)
