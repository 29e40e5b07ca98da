"""Checkpoints survive ``kill -9`` mid-save; broken or missing resume targets are clear errors."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from training_utils import LossRecorder, tiny_train_args

from lerobot_layerroute.training import ResumeError, Trainer
from lerobot_layerroute.training.checkpoint import MANIFEST, checkpoint_problems, resolve_resume_checkpoint
from lerobot_layerroute.training.cli import parse_config, prepare_resume_args

REPO = Path(__file__).resolve().parents[1]

HANG_DRIVER = r'''
import os, sys, time
from pathlib import Path

from lerobot_layerroute.training import Callback
from lerobot_layerroute.training.cli import main


class HangInSave(Callback):
    """Stops inside the save of step HANG_AT_STEP: every file written, nothing committed yet."""

    def on_save_checkpoint(self, trainer, checkpoint_dir):
        if trainer.step == int(os.environ["HANG_AT_STEP"]):
            Path(os.environ["HANG_MARKER"]).write_text(str(checkpoint_dir))
            time.sleep(600)


sys.exit(main(sys.argv[1:], callbacks=[HangInSave()]))
'''


def tiny_args(tokenizer_dir: Path, dataset, output_dir: Path) -> list[str]:
    return tiny_train_args(tokenizer_dir, dataset, output_dir, extra=["--trainer.keep_last_checkpoints=2"])


@pytest.mark.slow
def test_kill_9_during_a_save_leaves_the_previous_checkpoint_loadable(
    tmp_path, tiny_tokenizer_dir, synthetic_dataset
):
    out, marker = tmp_path / "run", tmp_path / "hanging"
    driver = tmp_path / "hang_driver.py"
    driver.write_text(HANG_DRIVER)
    env = dict(
        os.environ, HF_HUB_OFFLINE="1", HANG_AT_STEP="4", HANG_MARKER=str(marker), WANDB_MODE="disabled"
    )
    log = open(tmp_path / "run.log", "w")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, str(driver), *tiny_args(tiny_tokenizer_dir, synthetic_dataset, out)],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 240
        while not marker.exists():
            assert proc.poll() is None, (tmp_path / "run.log").read_text()[-4000:]
            assert time.monotonic() < deadline, "the run never reached the save of step 4"
            time.sleep(0.2)
        proc.kill()  # SIGKILL, mid-save
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        log.close()
    assert proc.returncode == -9

    root = out / "checkpoints"
    assert Path(marker.read_text()) == root / ".tmp-000004"  # the half-done save
    assert (root / ".tmp-000004").is_dir() and not (root / "000004").exists()
    assert (root / "last").resolve() == root / "000002"
    assert checkpoint_problems(root / "000002") == []
    assert resolve_resume_checkpoint(out) == root / "000002"
    before_kill = {
        r["step"]: r["loss"] for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())
    }
    assert sorted(before_kill) == [1, 2, 3, 4]

    # The previous checkpoint loads and the run continues from it along the same curve.
    recorder = LossRecorder()
    trainer = Trainer(parse_config(prepare_resume_args(["--resume=true", f"--output_dir={out}"])), [recorder])
    trainer.fit()
    assert trainer.start_step == 2 and trainer.step == 6
    assert {s: recorder.losses[s] for s in (3, 4)} == {s: before_kill[s] for s in (3, 4)}
    assert sorted(p.name for p in root.iterdir()) == ["000004", "000006", "last"]  # stale temp dir removed
    logged = [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert logged == [1, 2, 3, 4, 5, 6]  # the killed run's steps 3-4 were replaced, not duplicated


def _fake_checkpoint(path: Path, drop: str | None = None) -> Path:
    files = {
        "pretrained_model/config.json": "{}",
        "trainer_state.json": "{}",
        "training_state/optimizer.bin": "x",
    }
    for rel, text in files.items():
        (path / rel).parent.mkdir(parents=True, exist_ok=True)
        (path / rel).write_text(text)
    (path / MANIFEST).write_text(json.dumps({"step": 2, "files": {k: len(v) for k, v in files.items()}}))
    if drop:
        (path / drop).unlink()
    return path


def test_resume_targets_that_are_missing_or_incomplete(tmp_path):
    with pytest.raises(ResumeError, match="does not exist"):
        resolve_resume_checkpoint(tmp_path / "nowhere")

    run = tmp_path / "run"
    (run / "checkpoints" / ".tmp-000002").mkdir(parents=True)
    with pytest.raises(ResumeError, match=r"no complete checkpoint .*interrupted saves: \.tmp-000002"):
        resolve_resume_checkpoint(run)

    ckpt = _fake_checkpoint(run / "checkpoints" / "000002")
    (run / "checkpoints" / "last").symlink_to("000002")
    assert resolve_resume_checkpoint(run) == ckpt
    assert resolve_resume_checkpoint(ckpt / "pretrained_model" / "train_config.json") == ckpt

    (ckpt / "training_state" / "optimizer.bin").unlink()
    with pytest.raises(ResumeError, match=re.escape("incomplete: training_state/optimizer.bin is missing")):
        resolve_resume_checkpoint(run)
    (ckpt / MANIFEST).unlink()
    with pytest.raises(ResumeError, match=f"incomplete: {MANIFEST} is missing"):
        resolve_resume_checkpoint(ckpt)
    truncated = _fake_checkpoint(tmp_path / "other")
    (truncated / "trainer_state.json").write_text("{ }")
    with pytest.raises(ResumeError, match=re.escape("trainer_state.json has 3 bytes, the manifest says 2")):
        resolve_resume_checkpoint(truncated)
