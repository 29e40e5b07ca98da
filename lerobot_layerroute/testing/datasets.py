"""Small LeRobot datasets for tests and the demo, written on the spot (no download).

* :func:`make_synthetic_dataset`: random images/states/actions with two tasks, any
  camera names and sizes; cheap enough for a session fixture.
* :func:`record_pusht_dataset`: scripted rollouts in ``gym_pusht/PushT-v0`` built the
  way ``lerobot-eval --env.type=pusht`` builds it (LeRobot's ``PushtEnv`` config), with
  the keys, shapes and dtypes that ``preprocess_observation`` gives a policy at eval time
  (``pixels`` -> ``observation.image`` (96, 96, 3) uint8, ``agent_pos`` ->
  ``observation.state`` (2,) float32, ``action`` (2,) float32), so a policy trained on
  it with ``lerobot-train`` evaluates with ``lerobot-eval --env.type=pusht``.
* :func:`record_gymnasium_robotics_dataset`: scripted-expert (Fetch) or random (Adroit)
  rollouts of ``--env.type=gymnasium_robotics`` (``lerobot_layerroute.envs.record``).

All write image datasets (``use_videos=False``): no video encoder or decoder is needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_IMAGES, OBS_STATE

#: Task strings of the synthetic dataset (episodes alternate between them).
SYNTHETIC_TASKS = ("Pick up the red cube.", "Place the cube in the blue bowl.")
#: Task string stored with every frame of the recorded PushT dataset.
PUSHT_TASK = "Push the T-shaped block onto the T-shaped target."

_IMAGE_NAMES = ["height", "width", "channels"]


def _vector_feature(dim: int, prefix: str, dtype: str = "float32") -> dict:
    return {"dtype": dtype, "shape": (dim,), "names": [f"{prefix}_{i}" for i in range(dim)]}


def make_synthetic_dataset(
    root: Path,
    repo_id: str = "local/synthetic",
    num_episodes: int = 2,
    frames_per_episode: int = 10,
    cameras: Sequence[str] = ("top", "wrist"),
    image_size: int = 56,
    state_dim: int = 4,
    action_dim: int = 3,
    fps: int = 10,
    seed: int = 0,
    value_scale: float = 1.0,
    value_offset: float = 0.0,
) -> LeRobotDataset:
    """Write a random image dataset at ``root`` (which must not exist yet) and return it.

    Features: ``observation.images.<cam>`` (``image_size`` x ``image_size`` x 3 uint8
    images), ``observation.state`` (``state_dim``) and ``action`` (``action_dim``),
    float32. Episode ``e`` uses task ``SYNTHETIC_TASKS[e % 2]``. States follow a smooth
    random walk and actions are the next state's first ``action_dim`` entries plus noise,
    so there is something to learn. States and actions are written as ``value * value_scale +
    value_offset`` (datasets with clearly different statistics, e.g. for mixtures).
    """
    rng = np.random.default_rng(seed)
    features: dict[str, dict] = {
        f"{OBS_IMAGES}.{cam}": {"dtype": "image", "shape": (image_size, image_size, 3), "names": _IMAGE_NAMES}
        for cam in cameras
    }
    features[OBS_STATE] = _vector_feature(state_dim, "state")
    features[ACTION] = _vector_feature(action_dim, "action")

    dataset = LeRobotDataset.create(
        repo_id=repo_id, fps=fps, features=features, root=Path(root), robot_type="synthetic", use_videos=False
    )
    for episode in range(num_episodes):
        task = SYNTHETIC_TASKS[episode % len(SYNTHETIC_TASKS)]
        state = rng.uniform(-1.0, 1.0, size=state_dim).astype(np.float32)
        for _ in range(frames_per_episode):
            next_state = (state + rng.normal(0.0, 0.1, size=state_dim)).clip(-1.0, 1.0).astype(np.float32)
            action = np.zeros(action_dim, dtype=np.float32)
            k = min(state_dim, action_dim)
            action[:k] = next_state[:k]
            action += rng.normal(0.0, 0.01, size=action_dim).astype(np.float32)
            frame = {
                f"{OBS_IMAGES}.{cam}": rng.integers(0, 256, size=(image_size, image_size, 3), dtype=np.uint8)
                for cam in cameras
            }
            frame[OBS_STATE] = (state * value_scale + value_offset).astype(np.float32)
            frame[ACTION] = (action * value_scale + value_offset).astype(np.float32)
            frame["task"] = task
            dataset.add_frame(frame)
            state = next_state
        dataset.save_episode()
    dataset.finalize()
    return dataset


def make_pusht_env(max_steps: int | None = None):
    """``gym_pusht/PushT-v0`` with exactly the kwargs of LeRobot's ``PushtEnv`` config.

    ``max_steps`` overrides ``PushtEnv.episode_length`` (``--env.episode_length``).
    """
    import gymnasium as gym
    from lerobot.envs.configs import PushtEnv

    cfg = PushtEnv() if max_steps is None else PushtEnv(episode_length=max_steps)
    if cfg.gym_id not in gym.registry:
        __import__(cfg.package_name)  # registers gym_pusht/*
    return gym.make(cfg.gym_id, disable_env_checker=cfg.disable_env_checker, **cfg.gym_kwargs)


class PushTScriptedController:
    """A noisy scripted pusher: go behind the block (away from the goal), then push.

    PushT actions are absolute target positions of the agent in [0, 512]^2; the env's PD
    controller moves the agent towards them.
    """

    def __init__(self, rng: np.random.Generator, standoff: float = 40.0, noise: float = 8.0) -> None:
        self.rng = rng
        self.standoff = standoff
        self.noise = noise

    def __call__(self, info: dict) -> np.ndarray:
        agent = np.asarray(info["pos_agent"], dtype=np.float64)
        block = np.asarray(info["block_pose"][:2], dtype=np.float64)
        goal = np.asarray(info["goal_pose"][:2], dtype=np.float64)
        to_goal = goal - block
        dist = np.linalg.norm(to_goal)
        direction = to_goal / dist if dist > 1e-6 else self.rng.normal(size=2)
        direction /= max(np.linalg.norm(direction), 1e-6)
        behind = block - self.standoff * direction
        if np.linalg.norm(agent - behind) > 0.5 * self.standoff:
            target = behind
        else:
            target = block + 0.5 * self.standoff * direction
        target = target + self.rng.normal(0.0, self.noise, size=2)
        return np.clip(target, 0.0, 512.0).astype(np.float32)


def record_pusht_dataset(
    root: Path,
    repo_id: str = "local/pusht",
    num_episodes: int = 4,
    max_steps: int = 60,
    seed: int = 0,
) -> LeRobotDataset:
    """Roll out :class:`PushTScriptedController` in PushT and write a LeRobot image dataset.

    Episode ``e`` resets the env with ``seed + e`` and runs until the env terminates
    (success) or truncates, or for ``max_steps`` steps. Frames hold the observation
    *before* the action, as LeRobot's recorders do, plus ``next.reward`` and
    ``next.success``. The task of every frame is :data:`PUSHT_TASK`.
    """
    from lerobot.envs.configs import PushtEnv

    cfg = PushtEnv(episode_length=max_steps)
    env = make_pusht_env(max_steps)
    image_shape = tuple(env.observation_space["pixels"].shape)  # (96, 96, 3), whatever the render size
    state_dim = env.observation_space["agent_pos"].shape[0]
    action_dim = env.action_space.shape[0]
    features = {
        OBS_IMAGE: {"dtype": "image", "shape": image_shape, "names": _IMAGE_NAMES},
        OBS_STATE: {"dtype": "float32", "shape": (state_dim,), "names": ["x", "y"][:state_dim]},
        ACTION: {"dtype": "float32", "shape": (action_dim,), "names": ["x", "y"][:action_dim]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=cfg.fps,
        features=features,
        root=Path(root),
        robot_type="2d pointer",
        use_videos=False,
    )
    rng = np.random.default_rng(seed)
    controller = PushTScriptedController(rng)
    try:
        for episode in range(num_episodes):
            observation, info = env.reset(seed=seed + episode)
            for _ in range(max_steps):
                action = controller(info)
                next_observation, reward, terminated, truncated, info = env.step(action)
                dataset.add_frame(
                    {
                        OBS_IMAGE: np.ascontiguousarray(observation["pixels"], dtype=np.uint8),
                        OBS_STATE: np.asarray(observation["agent_pos"], dtype=np.float32),
                        ACTION: action,
                        "next.reward": np.array([reward], dtype=np.float32),
                        "next.success": np.array([bool(info.get("is_success", False))]),
                        "task": PUSHT_TASK,
                    }
                )
                observation = next_observation
                if terminated or truncated:
                    break
            dataset.save_episode()
    finally:
        env.close()
    dataset.finalize()
    return dataset


def record_gymnasium_robotics_dataset(
    root: Path,
    task: str = "FetchReach-v4",
    repo_id: str = "local/gymnasium_robotics",
    num_episodes: int = 2,
    episode_length: int | None = None,
    expert: str | None = None,
    seed: int = 0,
    **env_fields,
) -> LeRobotDataset:
    """Record ``num_episodes`` expert episodes of a gymnasium-robotics task at ``root``.

    A thin wrapper of :func:`lerobot_layerroute.envs.record.record_dataset` (see
    ``lerobot-layerroute-record``): the scripted expert for Fetch, random actions otherwise
    (``expert`` overrides), every episode kept. ``env_fields`` are further
    ``GymnasiumRoboticsEnv`` fields (``cameras``, ``observation_height``, ...).
    """
    from lerobot_layerroute.envs import GymnasiumRoboticsEnv
    from lerobot_layerroute.envs.record import RecordConfig, record_dataset

    env = GymnasiumRoboticsEnv(task=task, episode_length=episode_length, **env_fields)
    if expert is None:
        expert = "scripted" if env.task_spec.has_scripted_expert else "random"
    cfg = RecordConfig(
        env=env,
        root=Path(root),
        repo_id=repo_id,
        num_episodes=num_episodes,
        expert=expert,
        only_successes=False,
        seed=seed,
    )
    dataset, _ = record_dataset(cfg)
    return dataset


def gymnasium_robotics_instructions() -> list[str]:
    """The instruction of every supported gymnasium-robotics task (for tiny tokenizers)."""
    from lerobot_layerroute.envs.tasks import TASKS

    return sorted({spec.instruction for spec in TASKS.values()})
