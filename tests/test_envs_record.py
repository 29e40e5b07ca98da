"""``lerobot-layerroute-record``: the recorded LeRobotDataset v3 loads and trains with ``lerobot-train``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset

from lerobot_layerroute.envs import get_task
from lerobot_layerroute.envs.record import main
from lerobot_layerroute.fixtures import lerobot_train_command, run_streaming, subprocess_env

TASK = "FetchPickAndPlace-v4"
REPO_ID = "local/fetch_pick"
CAMERAS = ("external_camera_0", "gripper_camera_rgb")

pytestmark = pytest.mark.timeout(400)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("record") / "pick"
    argv = [
        f"--env.task={TASK}",
        f"--env.cameras={','.join(CAMERAS)}",
        "--env.observation_height=48",
        "--env.observation_width=48",
        f"--root={root}",
        f"--repo_id={REPO_ID}",
        "--num_episodes=2",
        "--seed=0",
    ]
    assert main(argv) == 0
    return root


def test_recorded_dataset_loads_with_lerobot_dataset(recorded: Path):
    dataset = LeRobotDataset(REPO_ID, root=recorded)
    meta = dataset.meta
    assert meta.total_episodes == 2 and meta.fps == 25
    assert json.loads((recorded / "meta" / "info.json").read_text())["codebase_version"].startswith("v3")
    for cam in CAMERAS:
        assert meta.features[f"observation.images.{cam}"]["dtype"] == "image"
        assert tuple(meta.features[f"observation.images.{cam}"]["shape"]) == (48, 48, 3)
    assert tuple(meta.features["observation.state"]["shape"]) == (31,)
    assert tuple(meta.features["action"]["shape"]) == (4,)

    frame = dataset[0]
    assert frame["observation.images.external_camera_0"].shape == (3, 48, 48)
    assert (
        0.0
        <= frame["observation.images.gripper_camera_rgb"].min()
        <= frame["observation.images.gripper_camera_rgb"].max()
        <= 1.0
    )
    assert frame["observation.state"].shape == (31,) and frame["action"].shape == (4,)
    assert frame["task"] == get_task(TASK).instruction

    success = torch.stack([dataset[i]["next.success"] for i in range(len(dataset))]).squeeze(-1)
    episodes = torch.stack([dataset[i]["episode_index"] for i in range(len(dataset))])
    for episode in (0, 1):  # the scripted expert's episodes are kept only when they succeed
        assert success[episodes == episode].any()

    # Stats over all frames: the goal (constant within an episode) keeps its spread.
    goal = meta.stats["observation.state"]
    assert np.all(np.asarray(goal["q99"])[25:28] > np.asarray(goal["q01"])[25:28])


@pytest.mark.slow
def test_recorded_dataset_trains_with_lerobot_train(
    recorded: Path, tmp_path: Path, fetch_tokenizer_dir: Path
):
    cmd = lerobot_train_command(
        dataset_root=recorded,
        tokenizer_dir=fetch_tokenizer_dir,
        output_dir=tmp_path / "train",
        steps=3,
        batch_size=2,
        repo_id=REPO_ID,
        chunk_size=5,
        n_action_steps=5,
        tokenizer_max_length=64,
        log_freq=1,
    )
    rc, output = run_streaming(cmd, env=subprocess_env(), timeout=300, echo=False)
    assert rc == 0, output[-4000:]
    config = json.loads(
        (tmp_path / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text()
    )
    assert config["type"] == "pi05_layerroute"
    inputs = {k: tuple(v["shape"]) for k, v in config["input_features"].items()}
    assert inputs == {
        "observation.images.external_camera_0": (3, 48, 48),
        "observation.images.gripper_camera_rgb": (3, 48, 48),
        "observation.state": (31,),
    }


def test_random_expert_records_adroit(tmp_path: Path):
    root = tmp_path / "door"
    argv = ["--env.task=AdroitHandDoor-v1", "--expert=random", "--env.episode_length=3", "--num_episodes=1"]
    assert main([*argv, f"--root={root}", "--repo_id=local/door"]) == 0
    dataset = LeRobotDataset("local/door", root=root)
    assert dataset.meta.total_frames == 3 and dataset.meta.fps == 100
    assert dataset[0]["observation.state"].shape == (39,) and dataset[0]["action"].shape == (28,)
    assert dataset[0]["observation.images.vil_camera"].shape == (3, 64, 64)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--env.task=AdroitHandDoor-v1"], "No scripted expert for AdroitHandDoor-v1"),
        (["--env.task=FetchJump-v4"], "supported tasks: FetchReach-v4"),
        (["--env.task=FetchReach-v4", "--env.cameras=lidar"], "lidar not available"),
        (["--expert=teleop"], "choose scripted or random"),
    ],
)
def test_record_bad_input(tmp_path: Path, argv, message):
    with pytest.raises(SystemExit, match=message):
        main([*argv, f"--root={tmp_path / 'never'}"])
    assert not (tmp_path / "never").exists()


def test_scripted_expert_without_velocities(tmp_path: Path):
    """``--env.state_velocities=false``: 11-value Fetch Reach state, and the expert still succeeds."""
    root = tmp_path / "reach"
    argv = [
        "--env.task=FetchReach-v4",
        "--env.state_velocities=false",
        "--num_episodes=3",
        "--max_attempts_factor=1",
    ]
    assert main([*argv, "--env.observation_height=16", "--env.observation_width=16", f"--root={root}"]) == 0
    dataset = LeRobotDataset("local/recording", root=root)
    assert dataset.meta.total_episodes == 3  # three attempts, three successes
    assert dataset[0]["observation.state"].shape == (11,)


def test_task_list_records_every_task_with_its_instruction_into_one_dataset(tmp_path: Path, capsys):
    """``--env.task=A,B``: one dataset, each task's instruction, states zero-padded to the largest."""
    root = tmp_path / "fetch2"
    argv = [
        "--env.task=FetchReach-v4,FetchPush-v4",
        "--env.observation_height=16",
        "--env.observation_width=16",
        "--num_episodes=1",
        f"--root={root}",
        "--repo_id=local/fetch2",
    ]
    assert main(argv) == 0
    assert "expert success rate: 100.0% (2/2)" in capsys.readouterr().out
    dataset = LeRobotDataset("local/fetch2", root=root)
    assert dataset.meta.total_episodes == 2
    assert tuple(dataset.meta.features["observation.state"]["shape"]) == (31,)
    first, last = dataset[0], dataset[len(dataset) - 1]
    assert first["task"] == get_task("FetchReach-v4").instruction
    assert last["task"] == get_task("FetchPush-v4").instruction
    reach = torch.stack(
        [dataset[i]["observation.state"] for i in range(len(dataset)) if dataset[i]["episode_index"] == 0]
    )
    assert torch.all(reach[:, 16:] == 0) and torch.any(reach[:, :16] != 0)  # Reach's 16 values, then zeros


def test_padded_state_matches_the_env_it_is_evaluated_on():
    """Evaluating one task of the list needs the recording's --env.state_pad_to; too small is refused."""
    from lerobot_layerroute.envs import GymnasiumRoboticsEnv

    env = GymnasiumRoboticsEnv(task="FetchReach-v4", state_pad_to=31)
    assert env.features["agent_pos"].shape == (31,)
    vec = env.create_envs(n_envs=1)["FetchReach-v4"][0]
    try:
        observation, _ = vec.reset(seed=0)
        assert observation["agent_pos"].shape == (1, 31)
    finally:
        vec.close()
    with pytest.raises(ValueError, match="smaller than the state"):
        GymnasiumRoboticsEnv(task="FetchPush-v4", state_pad_to=16)
    with pytest.raises(ValueError, match="not available for AdroitHandDoor-v1"):
        GymnasiumRoboticsEnv(task="FetchReach-v4,AdroitHandDoor-v1")  # no camera in common
    with pytest.raises(ValueError, match="action sizes differ"):
        GymnasiumRoboticsEnv(task="AdroitHandDoor-v1,AdroitHandPen-v1")


def test_auto_format_stores_large_frames_as_video():
    from lerobot_layerroute.envs.record import VIDEO_MIN_PIXELS, choose_image_format

    small = {"observation.images.cam": np.zeros((64, 64, 3), np.uint8), "observation.state": np.zeros(3)}
    large = {"observation.image": np.zeros((480, 480, 3), np.uint8)}
    assert 64 * 64 <= VIDEO_MIN_PIXELS < 480 * 480
    assert choose_image_format("auto", small) == "image"
    assert choose_image_format("auto", large) == "video"
    assert choose_image_format("image", large) == "image"
    assert choose_image_format("video", small) == "video"
