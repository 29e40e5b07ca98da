"""The unmodified ``lerobot-eval --env.type=gymnasium_robotics`` on two Fetch tasks and one Adroit task.

A module fixture saves a tiny (untrained) ``pi05_layerroute`` checkpoint per task with the
normalisation of two recorded episodes (FetchReach: the session's ``fetch_reach_dataset``,
the others recorded here, 8 steps at most); each test then runs
``lerobot-eval`` as a subprocess (2 episodes of 6 steps, 2 vectorised envs) and reads
``eval_info.json``. Bad input: a checkpoint of another task, through the CLI and in-process
(unknown task ids are covered in ``test_envs_gymnasium_robotics.py``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from lerobot_layerroute.fixtures import (
    lerobot_eval_command,
    run_streaming,
    save_initial_checkpoint,
    subprocess_env,
)

#: task -> extra policy config (Adroit's 39-value state exceeds pi0.5's default max_state_dim 32).
TASKS = {
    "FetchReach-v4": {},
    "FetchPickAndPlace-v4": {},
    "AdroitHandDoor-v1": {"max_state_dim": 48},
}
EVAL_TIMEOUT_S = 240

pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def checkpoints(
    tmp_path_factory: pytest.TempPathFactory, fetch_tokenizer_dir: Path, fetch_reach_dataset
) -> dict[str, Path]:
    """One config for the three tasks (not the session's ``fetch_reach_checkpoint``): chunk 4 and
    a 72-token prompt, which Adroit's 39-value state needs."""
    from lerobot_layerroute.fixtures.datasets import record_gymnasium_robotics_dataset

    tmp = tmp_path_factory.mktemp("envs_eval")
    out = {}
    for task, extra in TASKS.items():
        if task == fetch_reach_dataset.task:
            root, repo_id = fetch_reach_dataset.root, fetch_reach_dataset.repo_id
        else:
            root, repo_id = tmp / f"data_{task}", f"local/{task.lower()}"
            record_gymnasium_robotics_dataset(
                root, task=task, repo_id=repo_id, num_episodes=2, episode_length=8
            )
        out[task] = save_initial_checkpoint(
            tmp / f"checkpoint_{task}",
            dataset_root=root,
            repo_id=repo_id,
            tokenizer_dir=fetch_tokenizer_dir,
            chunk_size=4,
            n_action_steps=4,
            tokenizer_max_length=72,
            **extra,
        )
    return out


def _eval(checkpoint: Path, out: Path, task: str) -> tuple[int, str]:
    cmd = lerobot_eval_command(
        policy_path=checkpoint,
        output_dir=out,
        n_episodes=2,
        episode_length=6,
        env_type="gymnasium_robotics",
        env_args=[f"--env.task={task}"],
        batch_size=2,
    )
    return run_streaming(cmd, env=subprocess_env(), timeout=EVAL_TIMEOUT_S, echo=False)


#: Each task runs in `make test-all` (the shorter lerobot-eval checks of this file stay in `make test`).
EVAL_TASKS = [pytest.param(t, marks=pytest.mark.slow) for t in TASKS]


@pytest.mark.parametrize("task", EVAL_TASKS)
def test_lerobot_eval_writes_eval_info(checkpoints, tmp_path, task):
    rc, output = _eval(checkpoints[task], tmp_path / "eval", task)
    assert rc == 0, output[-6000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2
    assert 0.0 <= overall["pc_success"] <= 100.0 and math.isfinite(overall["avg_sum_reward"])
    assert set(info["per_group"]) == {task}
    assert len(info["per_task"][0]["metrics"]["successes"]) == 2
    assert all(Path(p).is_file() for p in overall["video_paths"])  # rendered from our cameras


def test_checkpoint_of_another_task_is_refused_with_keys_and_shapes(checkpoints, tmp_path):
    rc, output = _eval(checkpoints["FetchReach-v4"], tmp_path / "eval", "FetchPush-v4")
    assert rc != 0
    assert "does not fit --env.type=gymnasium_robotics --env.task=FetchPush-v4" in output
    assert "observation.state: the checkpoint expects (16,), the env gives (31,)" in output
    assert not (tmp_path / "eval" / "eval_info.json").exists()


def test_create_envs_checks_the_cli_checkpoint(checkpoints, monkeypatch):
    """The same check in-process: lerobot-eval's make_env -> create_envs reads --policy.path."""
    import sys

    from lerobot_layerroute.envs import FeatureMismatchError, GymnasiumRoboticsEnv

    argv = [
        "lerobot-eval",
        f"--policy.path={checkpoints['AdroitHandDoor-v1']}",
        "--env.type=gymnasium_robotics",
    ]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(FeatureMismatchError) as info:
        GymnasiumRoboticsEnv(task="FetchReach-v4").create_envs(n_envs=1)
    assert "observation.state: the checkpoint expects (39,), the env gives (16,)" in str(info.value)
    assert "action: the checkpoint expects (28,), the env gives (4,)" in str(info.value)
    assert "observation.images.vil_camera" in str(info.value)
    envs = GymnasiumRoboticsEnv(task="FetchReach-v4", check_checkpoint_features=False).create_envs(n_envs=1)
    envs["FetchReach-v4"][0].close()
    monkeypatch.setattr(sys, "argv", [*argv, "--rename_map={}"])  # renamed keys: not checked
    GymnasiumRoboticsEnv(task="FetchReach-v4").create_envs(n_envs=1)["FetchReach-v4"][0].close()
