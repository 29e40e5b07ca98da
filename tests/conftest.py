"""Shared fixtures: offline tiny tokenizers, small LeRobot datasets and an untrained checkpoint.

Each is built once per session under pytest's tmp dir with :mod:`lerobot_layerroute.fixtures`;
nothing touches the Hugging Face Hub. The PushT/synthetic ones serve the policy and training
tests; the FetchReach ones (``fetch_*``) serve the env, serving and demo tests.
"""

from __future__ import annotations

import os

# Before anything imports huggingface_hub / datasets / mujoco.
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["HF_DATASETS_OFFLINE"] = "1"
os.environ["MUJOCO_GL"] = "egl"

from dataclasses import dataclass
from pathlib import Path

import pytest


@dataclass(frozen=True)
class SyntheticDatasetInfo:
    root: Path
    repo_id: str
    cameras: tuple[str, ...]
    image_size: int
    state_dim: int
    action_dim: int
    num_episodes: int
    frames_per_episode: int
    tasks: tuple[str, ...]


@dataclass(frozen=True)
class RecordedDatasetInfo:
    root: Path
    repo_id: str
    task: str


@dataclass(frozen=True)
class CheckpointInfo:
    path: Path
    dataset: RecordedDatasetInfo
    chunk_size: int
    n_action_steps: int


@pytest.fixture(scope="session")
def tiny_tokenizer_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A WordPiece tokenizer directory loadable with ``AutoTokenizer`` offline (vocab <= 1024)."""
    from lerobot_layerroute.fixtures.datasets import PUSHT_TASK, SYNTHETIC_TASKS
    from lerobot_layerroute.fixtures.tokenizer import build_tiny_tokenizer

    return build_tiny_tokenizer(
        tmp_path_factory.mktemp("tiny_tokenizer"), texts=[*SYNTHETIC_TASKS, PUSHT_TASK]
    )


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory: pytest.TempPathFactory) -> SyntheticDatasetInfo:
    """A 2-episode, 2-camera, 56x56 image dataset with two tasks (written once per session)."""
    from lerobot_layerroute.fixtures.datasets import SYNTHETIC_TASKS, make_synthetic_dataset

    info = SyntheticDatasetInfo(
        root=tmp_path_factory.mktemp("synthetic_dataset") / "local_synthetic",
        repo_id="local/synthetic",
        cameras=("top", "wrist"),
        image_size=56,
        state_dim=4,
        action_dim=3,
        num_episodes=2,
        frames_per_episode=10,
        tasks=SYNTHETIC_TASKS,
    )
    make_synthetic_dataset(
        info.root,
        repo_id=info.repo_id,
        num_episodes=info.num_episodes,
        frames_per_episode=info.frames_per_episode,
        cameras=info.cameras,
        image_size=info.image_size,
        state_dim=info.state_dim,
        action_dim=info.action_dim,
    )
    return info


@pytest.fixture(scope="session")
def tiny_qwen_vl_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A local Qwen3-VL processor (tokenizer + image processor) plus a tiny config, offline."""
    from lerobot_layerroute.fixtures.datasets import PUSHT_TASK, SYNTHETIC_TASKS
    from lerobot_layerroute.fixtures.qwen_vl import build_tiny_qwen3_vl

    return build_tiny_qwen3_vl(
        tmp_path_factory.mktemp("tiny_qwen3_vl"),
        vocab_texts=[*SYNTHETIC_TASKS, PUSHT_TASK],
        save_weights=False,
    )


@pytest.fixture(scope="session")
def fetch_tokenizer_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny tokenizer holding the words of every gymnasium-robotics task's instruction."""
    from lerobot_layerroute.fixtures import build_tiny_tokenizer
    from lerobot_layerroute.fixtures.datasets import gymnasium_robotics_instructions

    return build_tiny_tokenizer(
        tmp_path_factory.mktemp("fetch_tokenizer"), texts=gymnasium_robotics_instructions()
    )


@pytest.fixture(scope="session")
def fetch_reach_dataset(tmp_path_factory: pytest.TempPathFactory) -> RecordedDatasetInfo:
    """Two scripted-expert ``FetchReach-v4`` episodes (64x64 external camera, 16-value state)."""
    from lerobot_layerroute.fixtures.datasets import record_gymnasium_robotics_dataset

    info = RecordedDatasetInfo(
        root=tmp_path_factory.mktemp("fetch_reach") / "data", repo_id="local/reach", task="FetchReach-v4"
    )
    record_gymnasium_robotics_dataset(info.root, task=info.task, repo_id=info.repo_id, num_episodes=2)
    return info


@pytest.fixture(scope="session")
def fetch_reach_checkpoint(
    tmp_path_factory: pytest.TempPathFactory,
    fetch_reach_dataset: RecordedDatasetInfo,
    fetch_tokenizer_dir: Path,
) -> CheckpointInfo:
    """An untrained tiny ``pi05_layerroute`` for :func:`fetch_reach_dataset` (chunk 10, 5 actions executed)."""
    from lerobot_layerroute.fixtures import save_initial_checkpoint

    chunk_size, n_action_steps = 10, 5
    path = save_initial_checkpoint(
        tmp_path_factory.mktemp("fetch_reach_pi05") / "checkpoint",
        dataset_root=fetch_reach_dataset.root,
        repo_id=fetch_reach_dataset.repo_id,
        tokenizer_dir=fetch_tokenizer_dir,
        chunk_size=chunk_size,
        n_action_steps=n_action_steps,
        tokenizer_max_length=40,
    )
    return CheckpointInfo(path, fetch_reach_dataset, chunk_size, n_action_steps)


@pytest.fixture(scope="session")
def mixture_datasets(tmp_path_factory: pytest.TempPathFactory):
    """Three small LeRobot datasets of different cameras, state and action sizes and statistics,
    with an equal-weight and a weighted mixture file (``tests/mixture_utils.py``)."""
    from mixture_utils import make_mixture_datasets

    return make_mixture_datasets(tmp_path_factory.mktemp("mixture"))
