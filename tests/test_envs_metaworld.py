"""MetaWorld end to end through LeRobot's own env: record expert episodes, ``lerobot-train``, ``lerobot-eval``.

The recorder drives ``--env.type=metaworld`` (LeRobot's wrapper, 480x480 ``corner2`` camera,
4-D state) with MetaWorld's scripted policy; the recording is stored as video (``auto``:
the frames exceed 128x128) and must hold what ``lerobot-eval`` gives a policy. Slow: every
MetaWorld step renders 480x480 in software EGL (about 0.2-0.4 s here).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from lerobot.datasets import LeRobotDataset

from lerobot_layerroute.envs.record import main as record_main
from lerobot_layerroute.fixtures import (
    lerobot_eval_command,
    lerobot_train_command,
    run_streaming,
    subprocess_env,
)

TASK = "metaworld-reach-v3"
REPO_ID = "local/metaworld_reach"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]


def test_record_train_and_eval_one_metaworld_task(tmp_path: Path, capsys, tiny_tokenizer_dir: Path):
    root = tmp_path / "data"
    argv = ["--env.type=metaworld", f"--env.task={TASK}", f"--root={root}", f"--repo_id={REPO_ID}"]
    assert record_main([*argv, "--num_episodes=2", "--seed=0"]) == 0
    printed = capsys.readouterr().out
    rate = re.search(r"expert success rate: ([\d.]+)% \((\d+)/(\d+)\)", printed)
    assert rate, printed
    assert float(rate.group(1)) >= 50.0 and int(rate.group(2)) == 2  # two kept episodes, both successes

    dataset = LeRobotDataset(REPO_ID, root=root)
    features = dataset.meta.features
    assert features["observation.image"]["dtype"] == "video"
    assert tuple(features["observation.image"]["shape"]) == (480, 480, 3)
    assert tuple(features["observation.state"]["shape"]) == (4,) and tuple(features["action"]["shape"]) == (
        4,
    )
    frame = dataset[0]
    assert frame["observation.image"].shape == (3, 480, 480) and frame["task"] == "Reach a goal position"
    assert dataset[len(dataset) - 1]["next.success"].item()

    train = tmp_path / "train"
    cmd = lerobot_train_command(
        dataset_root=root,
        tokenizer_dir=tiny_tokenizer_dir,
        output_dir=train,
        steps=2,
        batch_size=2,
        repo_id=REPO_ID,
        chunk_size=10,
        n_action_steps=10,
        log_freq=1,
    )
    rc, output = run_streaming(cmd, env=subprocess_env(), timeout=600, echo=False)
    assert rc == 0, output[-4000:]
    assert "Traceback" not in output
    checkpoint = train / "checkpoints" / "last" / "pretrained_model"

    out = tmp_path / "eval"
    cmd = lerobot_eval_command(
        policy_path=checkpoint,
        output_dir=out,
        n_episodes=1,
        env_type="metaworld",
        env_args=[f"--env.task={TASK}"],
    )
    rc, output = run_streaming(cmd, env=subprocess_env(), timeout=1200, echo=False)
    assert rc == 0, output[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
