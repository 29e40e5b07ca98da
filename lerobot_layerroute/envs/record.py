"""``lerobot-layerroute-record``: roll out an expert in any LeRobot env and write a LeRobotDataset v3.

::

    lerobot-layerroute-record --env.task=FetchPickAndPlace-v4 --root=data/fetch_pick \\
        --repo_id=local/fetch_pick --num_episodes=50
    lerobot-layerroute-record --env.task=FetchReach-v4,FetchPush-v4,FetchPickAndPlace-v4 \\
        --root=data/fetch3 --repo_id=local/fetch3 --num_episodes=20     # 20 per task, one dataset
    lerobot-layerroute-record --env.type=metaworld --env.task=reach-v3 --root=data/mw_reach \\
        --repo_id=local/mw_reach --num_episodes=10
    lerobot-layerroute-record --env.type=libero --env.task=libero_spatial --expert=random ...

``--env.*`` are the flags of ``lerobot-eval --env.type=...`` (without ``--env.type`` the
gymnasium-robotics tasks of this package), and the recorder drives the env through the same
path as ``lerobot-eval``'s rollout: ``make_env``, LeRobot's ``preprocess_observation``, then
the env's own processor (LIBERO's image flips and 8-D state). So the recorded frames are the
ones a policy trained on them will be given at evaluation. A task list (``--env.task=A,B``)
records ``--num_episodes`` episodes of each task, each with its own instruction, into one
dataset. Each frame holds the observation *before* the action, the expert's ``action``,
``next.reward`` / ``next.success`` / ``next.done`` and the instruction as ``task``.

Experts (``--expert``): ``scripted`` is the Fetch experts of :mod:`.experts` for
``gymnasium_robotics`` and MetaWorld's own scripted policies for ``metaworld``; ``random``
records uniform random actions for any env (LIBERO and Adroit smoke tests). The executed
action is the expert's plus Gaussian noise of std ``--noise`` (clipped to the action box); the
recorded ``action`` is the expert's own, so the data shows corrections from perturbed states
(DART-style). An episode ends ``--post_success_steps`` steps after the first success (or at the
first success where the env ends episodes there, as MetaWorld's does) or at the episode limit;
with ``--only_successes=true`` (the default for a scripted expert) failed episodes are dropped
and new seeds are tried, at most ``--max_attempts_factor`` times the requested number.

Storage (``--image_format``): ``auto`` writes MP4 video when a camera frame has more than
:data:`VIDEO_MIN_PIXELS` pixels and PNG images otherwise. LeRobot's reader decodes an image
column once for every delta index it loads, so at 480x480 with a 50-step action chunk an image
dataset loads about 20x slower than a video one (``scripts/record_format_throughput.py``);
small frames decode fast either way and need no video encoder.

Statistics: LeRobot aggregates per-episode quantiles by averaging them, which collapses a
value that is constant within each episode (the Fetch goal) to a single point and squeezes
the action range; pi0.5 normalises state and action by those quantiles. After recording,
the stats of ``observation.state``, ``action`` and ``next.reward`` are therefore recomputed
over all frames at once (``meta/stats.json``).
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.envs.configs import EnvConfig

from .configs import ENV_TYPE, GymnasiumRoboticsEnv
from .experts import FetchExpert, FetchStateExpert, MetaWorldExpert, RandomExpert

_IMAGE_NAMES = ["height", "width", "channels"]
#: ``--image_format=auto`` stores video above this many pixels per frame (128 x 128).
VIDEO_MIN_PIXELS = 128 * 128
IMAGE_FORMATS = ("auto", "video", "image")
#: Env types with a scripted expert.
SCRIPTED_ENV_TYPES = (ENV_TYPE, "metaworld")


@dataclass
class RecordConfig:
    #: Any LeRobot env (``--env.type``; default: this package's ``gymnasium_robotics``).
    env: EnvConfig = field(default_factory=GymnasiumRoboticsEnv)
    #: Dataset directory (must not exist yet).
    root: Path | None = None
    repo_id: str = "local/recording"
    #: Episodes kept per task.
    num_episodes: int = 10
    #: ``scripted`` (Fetch, MetaWorld) or ``random`` (any env).
    expert: str = "scripted"
    #: Std of the Gaussian noise added to the executed actions.
    noise: float = 0.1
    #: Bound on the scripted Fetch expert's motion commands (1.0: full speed, 5 cm per step).
    max_speed: float = 1.0
    #: Steps recorded after the first success before the episode ends.
    post_success_steps: int = 5
    #: Keep only successful episodes (``None``: true for a scripted expert, false for random).
    only_successes: bool | None = None
    max_attempts_factor: int = 3
    #: Episode ``i`` of a task resets the env with ``seed + i`` (attempts count up, failures included).
    seed: int = 0
    #: ``auto`` (video above VIDEO_MIN_PIXELS = 128x128 per frame: LeRobot's reader decodes an
    #: image column once per delta index, ~20x slower at 480x480 with a 50-step chunk),
    #: ``video`` (MP4) or ``image`` (PNG frames).
    image_format: str = "auto"

    def __post_init__(self) -> None:
        if self.expert not in ("scripted", "random"):
            raise ValueError(f"--expert={self.expert!r}; choose scripted or random.")
        if self.expert == "scripted":
            if self.env.type not in SCRIPTED_ENV_TYPES:
                raise ValueError(
                    f"No scripted expert for --env.type={self.env.type} (scripted: "
                    f"{', '.join(SCRIPTED_ENV_TYPES)}); use --expert=random to record random actions."
                )
            if isinstance(self.env, GymnasiumRoboticsEnv):
                missing = [s.task_id for s in self.env.task_specs if not s.has_scripted_expert]
                if missing:
                    raise ValueError(
                        f"No scripted expert for {', '.join(missing)}: only the Fetch tasks have one; "
                        "use --expert=random to record random actions."
                    )
        if self.image_format not in IMAGE_FORMATS:
            raise ValueError(f"--image_format={self.image_format!r}; choose {', '.join(IMAGE_FORMATS)}.")
        if self.only_successes is None:
            self.only_successes = self.expert == "scripted"
        for name in ("num_episodes", "max_attempts_factor"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}.")
        if self.noise < 0 or self.post_success_steps < 0:
            raise ValueError("--noise and --post_success_steps must be >= 0.")


@dataclass
class TaskSummary:
    task: str
    episodes: int
    attempts: int
    successes: int

    @property
    def success_rate(self) -> float:
        return self.successes / self.attempts if self.attempts else 0.0


@dataclass
class RecordSummary:
    root: Path
    episodes: int
    frames: int
    attempts: int
    successes: int
    seconds: float
    image_format: str = "image"
    tasks: list[TaskSummary] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        """The expert's success rate over every attempt."""
        return self.successes / self.attempts if self.attempts else 0.0

    def __str__(self) -> str:
        text = (
            f"{self.episodes} episodes, {self.frames} frames in {self.root} as {self.image_format} "
            f"({self.successes}/{self.attempts} attempts succeeded, {self.seconds:.1f} s)"
        )
        if len(self.tasks) > 1:
            text += "; " + ", ".join(
                f"{t.task}: {t.episodes} kept, {t.successes}/{t.attempts} succeeded" for t in self.tasks
            )
        return text


def _is_image(key: str) -> bool:
    from lerobot.utils.constants import OBS_IMAGE, OBS_IMAGES

    return key == OBS_IMAGE or key.startswith(f"{OBS_IMAGES}.")


def frame_from_observation(observation: dict[str, Any]) -> dict[str, np.ndarray]:
    """A dataset frame from one processed ``lerobot-eval`` observation (batch of one).

    Images ``[1, C, H, W]`` in [0, 1] become ``H x W x C`` uint8 (exact: they came from uint8),
    every other tensor a float32 vector; ``task`` is left out.
    """
    import torch

    frame = {}
    for key, value in observation.items():
        if not isinstance(value, torch.Tensor):
            continue
        if _is_image(key):
            pixels = (value[0].permute(1, 2, 0) * 255.0).round().clamp(0, 255)
            frame[key] = pixels.to(torch.uint8).numpy()
        else:
            frame[key] = value[0].to(torch.float32).reshape(-1).numpy()
    return frame


def batch_of_one(observation: Any) -> Any:
    """A single env's raw observation as a vector env's batch of one (every array gains a leading
    axis, nested maps included), the shape ``preprocess_observation`` and the env processors expect
    (LIBERO's ``robot_state`` quaternions are ``(B, 4)``)."""
    if isinstance(observation, dict):
        return {key: batch_of_one(value) for key, value in observation.items()}
    if isinstance(observation, np.ndarray):
        return observation[None]
    return observation


def choose_image_format(requested: str, frame: dict[str, np.ndarray]) -> str:
    """``video`` or ``image`` for ``requested`` (``auto``: video above :data:`VIDEO_MIN_PIXELS`)."""
    if requested != "auto":
        return requested
    largest = max((v.shape[0] * v.shape[1] for k, v in frame.items() if _is_image(k)), default=0)
    return "video" if largest > VIDEO_MIN_PIXELS else "image"


def dataset_features(frame: dict[str, np.ndarray], action_dim: int, image_format: str) -> dict:
    """The LeRobotDataset features of frames shaped like ``frame`` (from :func:`frame_from_observation`)."""
    from lerobot.utils.constants import ACTION

    features: dict = {}
    for key, value in frame.items():
        if _is_image(key):
            features[key] = {"dtype": image_format, "shape": tuple(value.shape), "names": _IMAGE_NAMES}
        else:
            prefix = "state" if key.endswith("state") else key.rsplit(".", 1)[-1]
            names = [f"{prefix}_{i}" for i in range(value.shape[0])]
            features[key] = {"dtype": "float32", "shape": tuple(value.shape), "names": names}
    action_names = ["dx", "dy", "dz", "gripper"] if action_dim == 4 else None
    features[ACTION] = {
        "dtype": "float32",
        "shape": (action_dim,),
        "names": action_names or [f"action_{i}" for i in range(action_dim)],
    }
    features["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    features["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    features["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    return features


def _recording_env_config(env_cfg: EnvConfig) -> EnvConfig:
    """``env_cfg`` as recorded: episodes go on after a success (``--post_success_steps``)."""
    if isinstance(env_cfg, GymnasiumRoboticsEnv):
        return dataclasses.replace(env_cfg, terminate_on_success=False, check_checkpoint_features=False)
    return env_cfg


def make_expert(cfg: RecordConfig, env: Any, rng: np.random.Generator):
    """The expert of ``cfg.expert`` for one (non-vectorised) env of ``cfg.env``."""
    if cfg.expert == "random":
        return RandomExpert(env.action_space.low, env.action_space.high, rng)
    if isinstance(cfg.env, GymnasiumRoboticsEnv):
        spec = env.task_spec
        fetch = FetchExpert(spec, max_speed=cfg.max_speed, state_velocities=cfg.env.state_velocities)
        return FetchStateExpert(fetch, env.raw_state_dim)
    return MetaWorldExpert(env)


def _max_steps(env: Any, env_cfg: EnvConfig) -> int:
    """The episode limit ``lerobot-eval``'s rollout reads (``_max_episode_steps``)."""
    try:
        return int(env.get_wrapper_attr("_max_episode_steps"))
    except AttributeError:
        return int(getattr(env_cfg, "episode_length", None) or 500)


class _Recorder:
    """Writes one dataset, created at its first frame (features come from the first observation)."""

    def __init__(self, cfg: RecordConfig, fps: int) -> None:
        self.cfg = cfg
        self.fps = fps
        self.dataset = None
        self.image_format = "image"

    def add(self, frame: dict[str, Any], action_dim: int) -> None:
        if self.dataset is None:
            from lerobot.datasets import LeRobotDataset
            from lerobot.utils.constants import OBS_STR

            observed = {k: v for k, v in frame.items() if k.startswith(f"{OBS_STR}.")}
            self.image_format = choose_image_format(self.cfg.image_format, observed)
            self.dataset = LeRobotDataset.create(
                repo_id=self.cfg.repo_id,
                fps=self.fps,
                features=dataset_features(observed, action_dim, self.image_format),
                root=Path(self.cfg.root),
                robot_type=self.cfg.env.type,
                use_videos=self.image_format == "video",
            )
        self.dataset.add_frame(frame)


def _record_task(cfg, env, env_cfg, preprocessor, recorder, rng, task_name) -> TaskSummary:
    """Record ``cfg.num_episodes`` kept episodes of one task's env."""
    import torch
    from lerobot.envs.utils import preprocess_observation
    from lerobot.utils.constants import ACTION

    expert = make_expert(cfg, env, rng)
    low, high = env.action_space.low, env.action_space.high
    action_dim = int(np.prod(env.action_space.shape))
    task = str(getattr(env, "task_description", "") or getattr(env, "task", ""))
    max_steps = _max_steps(env, env_cfg)
    summary = TaskSummary(task=task_name, episodes=0, attempts=0, successes=0)
    while (
        summary.episodes < cfg.num_episodes and summary.attempts < cfg.num_episodes * cfg.max_attempts_factor
    ):
        observation, _ = env.reset(seed=cfg.seed + summary.attempts)
        summary.attempts += 1
        expert.reset()
        success_at: int | None = None
        for step in range(max_steps):
            action = expert(observation)
            executed = np.clip(action + rng.normal(0.0, cfg.noise, size=action.shape), low, high)
            with torch.no_grad():
                processed = preprocessor(preprocess_observation(batch_of_one(observation)))
            frame = frame_from_observation(processed)
            observation, reward, terminated, truncated, info = env.step(executed.astype(np.float32))
            success = bool(info.get("is_success", False))
            if success and success_at is None:
                success_at = step
            done = (
                terminated
                or truncated
                or (success_at is not None and step - success_at >= cfg.post_success_steps)
            )
            frame[ACTION] = np.asarray(action, dtype=np.float32)
            frame["next.reward"] = np.array([reward], dtype=np.float32)
            frame["next.success"] = np.array([success])
            frame["next.done"] = np.array([done])
            frame["task"] = task
            recorder.add(frame, action_dim)
            if done:
                break
        summary.successes += success_at is not None
        if cfg.only_successes and success_at is None:
            recorder.dataset.clear_episode_buffer()
            continue
        recorder.dataset.save_episode()
        summary.episodes += 1
    return summary


def record_dataset(cfg: RecordConfig):
    """Record ``cfg.num_episodes`` episodes of each task; returns ``(LeRobotDataset, RecordSummary)``."""
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.utils.constants import ACTION, OBS_STATE

    if cfg.root is None:
        raise ValueError("--root is required (the dataset directory to create).")
    if Path(cfg.root).exists():
        raise FileExistsError(f"--root={cfg.root} exists already; the recorder writes a new dataset.")
    t0 = time.monotonic()
    env_cfg = _recording_env_config(cfg.env)
    rng = np.random.default_rng(cfg.seed)
    preprocessor, _ = make_env_pre_post_processors(env_cfg, None)
    recorder = _Recorder(cfg, fps=int(env_cfg.fps))
    tasks: list[TaskSummary] = []
    suites = make_env(env_cfg, n_envs=1, use_async_envs=False)
    try:
        for suite, by_id in suites.items():
            for task_id, vec in by_id.items():
                name = suite if len(by_id) == 1 else f"{suite}/{task_id}"
                tasks.append(_record_task(cfg, vec.envs[0], env_cfg, preprocessor, recorder, rng, name))
    finally:
        for by_id in suites.values():
            for vec in by_id.values():
                vec.close()
        if recorder.dataset is not None:
            recorder.dataset.finalize()
    dataset = recorder.dataset
    kept = sum(t.episodes for t in tasks)
    if kept:
        write_exact_stats(dataset, [k for k in (OBS_STATE, ACTION, "next.reward") if k in dataset.features])
    for t in tasks:
        if t.episodes < cfg.num_episodes:
            logging.warning(
                "%s: recorded %d of %d episodes: the expert succeeded in %d of %d attempts.",
                t.task,
                t.episodes,
                cfg.num_episodes,
                t.successes,
                t.attempts,
            )
    summary = RecordSummary(
        root=Path(cfg.root),
        episodes=dataset.meta.total_episodes if dataset is not None else 0,
        frames=dataset.meta.total_frames if dataset is not None else 0,
        attempts=sum(t.attempts for t in tasks),
        successes=sum(t.successes for t in tasks),
        seconds=time.monotonic() - t0,
        image_format=recorder.image_format,
        tasks=tasks,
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

    args = list(sys.argv[1:] if argv is None else argv)
    if not any(a.startswith("--env.type") for a in args):
        args = [f"--env.type={ENV_TYPE}", *args]
    try:
        return draccus.parse(RecordConfig, args=args)
    except draccus.utils.ParsingError as e:
        cause = e.__cause__
        while cause is not None and isinstance(cause, draccus.utils.ParsingError) and cause.__cause__:
            cause = cause.__cause__
        raise SystemExit(f"lerobot-layerroute-record: {cause or e}") from e


def main(argv: Sequence[str] | None = None) -> int:
    from lerobot_layerroute.logs import install_log_filters

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    install_log_filters()
    cfg = parse_config(argv)
    try:
        _, summary = record_dataset(cfg)
    except (ValueError, FileExistsError) as e:
        print(f"lerobot-layerroute-record: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:  # e.g. LIBERO offline: its scene assets come from the Hub
        print(
            f"lerobot-layerroute-record: --env.type={cfg.env.type} could not load a file it needs: {e}",
            file=sys.stderr,
        )
        return 2
    print(f"[record] {cfg.env.type} {cfg.env.task} ({cfg.expert} expert): {summary}")
    print(
        f"[record] expert success rate: {summary.success_rate:.1%} ({summary.successes}/{summary.attempts})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
