"""``lerobot-layerroute-record``: roll out a scripted expert and write a LeRobotDataset v3.

::

    lerobot-layerroute-record --env.task=FetchPickAndPlace-v4 --root=data/fetch_pick \\
        --repo_id=local/fetch_pick --num_episodes=50

The ``--env.*`` flags are those of ``lerobot-eval --env.type=gymnasium_robotics`` (task,
cameras, image size, episode length, instruction), so a policy trained on the recording
evaluates on the same observations. Each frame holds the observation *before* the action
(``observation.images.<camera>`` images, ``observation.state``), the expert's ``action``,
``next.reward`` / ``next.success`` / ``next.done`` and the instruction as ``task``.

The executed action is the expert's plus Gaussian noise of std ``--noise`` (clipped to
[-1, 1]); the recorded ``action`` is the expert's own, so the data shows corrections from
perturbed states (DART-style). An episode ends ``--post_success_steps`` steps after the
first success or at the episode limit; with ``--only_successes=true`` (the default for the
scripted expert) failed episodes are dropped and new seeds are tried, at most
``--max_attempts_factor`` times the requested number of episodes. ``--expert=random``
records uniform random actions for any task (Adroit has no scripted expert).

Statistics: LeRobot aggregates per-episode quantiles by averaging them, which collapses a
value that is constant within each episode (the Fetch goal) to a single point and squeezes
the action range; pi0.5 normalises state and action by those quantiles. After recording,
the stats of ``observation.state``, ``action`` and ``next.reward`` are therefore recomputed
over all frames at once (``meta/stats.json``).
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .configs import GymnasiumRoboticsEnv
from .experts import FetchExpert, RandomExpert
from .wrapper import make_robotics_env

_IMAGE_NAMES = ["height", "width", "channels"]


@dataclass
class RecordConfig:
    env: GymnasiumRoboticsEnv = field(default_factory=GymnasiumRoboticsEnv)
    #: Dataset directory (must not exist yet).
    root: Path | None = None
    repo_id: str = "local/gymnasium_robotics"
    num_episodes: int = 10
    #: ``scripted`` (Fetch) or ``random`` (any task).
    expert: str = "scripted"
    #: Std of the Gaussian noise added to the executed actions.
    noise: float = 0.1
    #: Bound on the scripted expert's motion commands (1.0: full speed, 5 cm per step).
    max_speed: float = 1.0
    #: Steps recorded after the first success before the episode ends.
    post_success_steps: int = 5
    #: Keep only successful episodes (``None``: true for the scripted expert, false for random).
    only_successes: bool | None = None
    max_attempts_factor: int = 3
    #: Episode ``i`` resets the env with ``seed + i`` (attempts count up, failures included).
    seed: int = 0
    #: Store images as MP4 (needs a video encoder) instead of PNG frames.
    use_videos: bool = False

    def __post_init__(self) -> None:
        if self.expert not in ("scripted", "random"):
            raise ValueError(f"--expert={self.expert!r}; choose scripted or random.")
        if self.expert == "scripted" and not self.env.task_spec.has_scripted_expert:
            raise ValueError(
                f"No scripted expert for {self.env.task}: only the Fetch tasks have one; "
                "use --expert=random to record random actions."
            )
        if self.only_successes is None:
            self.only_successes = self.expert == "scripted"
        for name in ("num_episodes", "max_attempts_factor"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}.")
        if self.noise < 0 or self.post_success_steps < 0:
            raise ValueError("--noise and --post_success_steps must be >= 0.")


@dataclass
class RecordSummary:
    root: Path
    episodes: int
    frames: int
    attempts: int
    successes: int
    seconds: float

    def __str__(self) -> str:
        return (
            f"{self.episodes} episodes, {self.frames} frames in {self.root} "
            f"({self.successes}/{self.attempts} attempts succeeded, {self.seconds:.1f} s)"
        )


def dataset_features(env_cfg: GymnasiumRoboticsEnv, use_videos: bool = False) -> dict:
    """The LeRobotDataset features of a recording with ``env_cfg``."""
    from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

    spec = env_cfg.task_spec
    image_shape = (env_cfg.observation_height, env_cfg.observation_width, 3)
    features: dict = {
        f"{OBS_IMAGES}.{cam}": {
            "dtype": "video" if use_videos else "image",
            "shape": image_shape,
            "names": _IMAGE_NAMES,
        }
        for cam in env_cfg.camera_names
    }
    action_names = ["dx", "dy", "dz", "gripper"] if spec.family == "fetch" else None
    features[OBS_STATE] = {
        "dtype": "float32",
        "shape": (env_cfg.state_dim,),
        "names": [f"state_{i}" for i in range(env_cfg.state_dim)],
    }
    features[ACTION] = {
        "dtype": "float32",
        "shape": (spec.action_dim,),
        "names": action_names or [f"action_{i}" for i in range(spec.action_dim)],
    }
    features["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    features["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    features["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    return features


def record_dataset(cfg: RecordConfig):
    """Record ``cfg.num_episodes`` episodes; returns ``(LeRobotDataset, RecordSummary)``."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

    if cfg.root is None:
        raise ValueError("--root is required (the dataset directory to create).")
    t0 = time.monotonic()
    env_cfg = cfg.env
    spec = env_cfg.task_spec
    rng = np.random.default_rng(cfg.seed)
    if cfg.expert == "scripted":
        expert = FetchExpert(spec, max_speed=cfg.max_speed, state_velocities=env_cfg.state_velocities)
    else:
        expert = RandomExpert(spec, rng)
    env = make_robotics_env(**{**env_cfg.gym_kwargs, "terminate_on_success": False})
    dataset = LeRobotDataset.create(
        repo_id=cfg.repo_id,
        fps=int(env_cfg.fps),
        features=dataset_features(env_cfg, cfg.use_videos),
        root=Path(cfg.root),
        robot_type=spec.family,
        use_videos=cfg.use_videos,
    )
    task = env_cfg.task_description
    attempts = successes = kept = 0
    try:
        while kept < cfg.num_episodes and attempts < cfg.num_episodes * cfg.max_attempts_factor:
            observation, _ = env.reset(seed=cfg.seed + attempts)
            attempts += 1
            expert.reset()
            success_at: int | None = None
            for step in range(env_cfg.max_episode_steps):
                action = expert(observation["agent_pos"])
                executed = np.clip(action + rng.normal(0.0, cfg.noise, size=action.shape), -1.0, 1.0)
                next_observation, reward, terminated, truncated, info = env.step(executed.astype(np.float32))
                success = bool(info["is_success"])
                if success and success_at is None:
                    success_at = step
                done = (
                    terminated
                    or truncated
                    or (success_at is not None and step - success_at >= cfg.post_success_steps)
                )
                frame = {f"{OBS_IMAGES}.{cam}": img for cam, img in observation["pixels"].items()}
                frame[OBS_STATE] = observation["agent_pos"]
                frame[ACTION] = np.asarray(action, dtype=np.float32)
                frame["next.reward"] = np.array([reward], dtype=np.float32)
                frame["next.success"] = np.array([success])
                frame["next.done"] = np.array([done])
                frame["task"] = task
                dataset.add_frame(frame)
                observation = next_observation
                if done:
                    break
            successes += success_at is not None
            if cfg.only_successes and success_at is None:
                dataset.clear_episode_buffer()
                continue
            dataset.save_episode()
            kept += 1
    finally:
        env.close()
        dataset.finalize()
    if kept:
        write_exact_stats(dataset, [OBS_STATE, ACTION, "next.reward"])
    if kept < cfg.num_episodes:
        logging.warning(
            "Recorded %d of %d episodes: the expert succeeded in %d of %d attempts.",
            kept,
            cfg.num_episodes,
            successes,
            attempts,
        )
    summary = RecordSummary(
        root=Path(cfg.root),
        episodes=dataset.meta.total_episodes,
        frames=dataset.meta.total_frames,
        attempts=attempts,
        successes=successes,
        seconds=time.monotonic() - t0,
    )
    return dataset, summary


def write_exact_stats(dataset, keys: Sequence[str]) -> dict:
    """Recompute the stats of the numeric features ``keys`` over all frames; write ``meta/stats.json``."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.compute_stats import get_feature_stats
    from lerobot.datasets.io_utils import load_stats, write_stats

    root = Path(dataset.root)
    frames = LeRobotDataset(dataset.repo_id, root=root).hf_dataset.with_format("numpy")
    stats = load_stats(root) or {}
    for key in keys:
        values = np.asarray(frames[key], dtype=np.float64).reshape(len(frames), -1)
        stats[key] = get_feature_stats(values, axis=0, keepdims=False)
    write_stats(stats, root)
    dataset.meta.stats = stats
    return stats


def parse_config(argv: Sequence[str] | None = None) -> RecordConfig:
    """Parse ``lerobot-layerroute-record`` flags; invalid values raise with the cause's message."""
    import draccus

    try:
        return draccus.parse(RecordConfig, args=list(sys.argv[1:] if argv is None else argv))
    except draccus.utils.ParsingError as e:
        cause = e.__cause__
        while cause is not None and isinstance(cause, draccus.utils.ParsingError) and cause.__cause__:
            cause = cause.__cause__
        raise SystemExit(f"lerobot-layerroute-record: {cause or e}") from e


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    cfg = parse_config(argv)
    try:
        _, summary = record_dataset(cfg)
    except (ValueError, FileExistsError) as e:
        print(f"lerobot-layerroute-record: {e}", file=sys.stderr)
        return 2
    print(f"[record] {cfg.env.task} ({cfg.expert} expert): {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
