"""``--env.type=gymnasium_robotics``: Fetch and Adroit tasks for the unmodified ``lerobot-eval``.

::

    lerobot-eval --policy.path=CHECKPOINT --env.type=gymnasium_robotics \\
        --env.task=FetchPickAndPlace-v4 --eval.n_episodes=10 --eval.batch_size=2

Features (``env_to_policy_features``): ``observation.images.<camera>`` (3, height, width),
``observation.state`` (see :mod:`.tasks`) and ``action``; the instruction reaches the policy
as ``batch["task"]``; success is the environment's own signal.

``--env.task`` takes one task id or a comma-separated list, as LeRobot's LIBERO and MetaWorld
envs do: ``lerobot-eval`` then reports each task apart, and ``lerobot-layerroute-record``
writes every task, each with its own instruction, into one dataset. The tasks must share the
action size; their states are zero-padded at the end to ``--env.state_pad_to`` (default: the
largest state among them), so a policy trained on Reach + Push evaluates on Reach alone with
``--env.state_pad_to=31``.

When ``lerobot-eval`` is given ``--policy.path``, :meth:`GymnasiumRoboticsEnv.create_envs`
first compares that checkpoint's features with the env's and stops with a
:class:`~.features.FeatureMismatchError` naming each mismatched key and both shapes
(``--env.check_checkpoint_features=false`` skips it, as does a ``--rename_map``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import parse_camera_names
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from .tasks import TaskSpec, get_task
from .wrapper import make_robotics_env

ENV_TYPE = "gymnasium_robotics"


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class GymnasiumRoboticsEnv(EnvConfig):
    #: A task id of :data:`~.tasks.TASKS` (Fetch*-v4, AdroitHand*-v1), or several, comma-separated.
    task: str | None = "FetchReach-v4"
    #: Control rate; ``None``: the task's (Fetch 25, Adroit 100).
    fps: int | None = None
    #: Steps per episode; ``None``: the task's registered limit (Fetch 50, Adroit 200).
    episode_length: int | None = None
    #: Comma-separated MuJoCo camera names; empty: the task's default camera.
    cameras: str = ""
    observation_height: int = 64
    observation_width: int = 64
    #: The instruction sent as ``batch["task"]``; ``None``: the task's own (one task only).
    instruction: str | None = None
    #: Zero-pad ``observation.state`` at the end to this size; ``None``: the largest state of
    #: the tasks (no padding for one task).
    state_pad_to: int | None = None
    #: End an episode at its first success (the success rate is the same; rollouts are shorter).
    terminate_on_success: bool = True
    #: Keep the velocity terms in the Fetch state (false: positions and goal only, see .tasks).
    state_velocities: bool = True
    #: Render shadows (software EGL on a CPU: about 4x slower for Adroit).
    render_shadows: bool = False
    #: Compare ``--policy.path``'s features with the env's before building anything.
    check_checkpoint_features: bool = True
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        specs = self.task_specs
        spec = specs[0]
        cameras = self.camera_names
        for each in specs:
            unknown = [c for c in cameras if c not in each.cameras]
            if unknown:
                raise ValueError(
                    f"--env.cameras={self.cameras!r}: {', '.join(unknown)} not available for "
                    f"{each.task_id}; choose from {', '.join(each.cameras)}."
                )
        if len(specs) > 1:
            ids = ", ".join(s.task_id for s in specs)
            if len({s.action_dim for s in specs}) > 1:
                raise ValueError(f"--env.task={self.task}: the tasks' action sizes differ ({ids}).")
            if len({s.fps for s in specs}) > 1:
                raise ValueError(f"--env.task={self.task}: the tasks' control rates differ ({ids}).")
            if self.instruction is not None:
                raise ValueError(
                    "--env.instruction replaces one task's instruction; with several tasks each keeps its own."
                )
        largest = max(s.state_size(self.state_velocities) for s in specs)
        if self.state_pad_to is not None and self.state_pad_to < largest:
            raise ValueError(
                f"--env.state_pad_to={self.state_pad_to} is smaller than the state of --env.task={self.task} "
                f"({largest} values)."
            )
        for name in ("observation_height", "observation_width"):
            if getattr(self, name) < 8:
                raise ValueError(f"--env.{name} must be >= 8, got {getattr(self, name)}.")
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"--env.episode_length must be >= 1, got {self.episode_length}.")
        if not self.state_velocities and any(s.velocity_slice is None for s in specs):
            raise ValueError(
                f"--env.state_velocities=false is only available for the Fetch tasks, not {self.task}."
            )
        if self.fps is None:
            self.fps = spec.fps
        self.features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(spec.action_dim,))}
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(self.state_dim,))
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        for cam in cameras:
            self.features[f"pixels/{cam}"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
            )
            self.features_map[f"pixels/{cam}"] = f"{OBS_IMAGES}.{cam}"

    @property
    def task_ids(self) -> list[str]:
        """The ids of ``--env.task`` (one, or several comma-separated)."""
        return [t.strip() for t in str(self.task).split(",") if t.strip()]

    @property
    def task_specs(self) -> list[TaskSpec]:
        return [get_task(t) for t in self.task_ids] or [get_task(self.task)]

    @property
    def task_spec(self) -> TaskSpec:
        """The first task's spec (the only one for a single task)."""
        return self.task_specs[0]

    @property
    def camera_names(self) -> list[str]:
        return parse_camera_names(self.cameras) if self.cameras.strip() else [self.task_spec.default_camera]

    @property
    def state_dim(self) -> int:
        """Size of ``observation.state`` (after padding)."""
        if self.state_pad_to is not None:
            return self.state_pad_to
        return max(s.state_size(self.state_velocities) for s in self.task_specs)

    @property
    def max_episode_steps(self) -> int:
        longest = max(s.episode_length for s in self.task_specs)
        return longest if self.episode_length is None else self.episode_length

    @property
    def task_description(self) -> str:
        return self.instruction or self.task_spec.instruction

    @property
    def package_name(self) -> str:
        return "gymnasium_robotics"

    @property
    def gym_id(self) -> str:
        return str(self.task)

    @property
    def gym_kwargs(self) -> dict:
        """Keyword arguments of :func:`~.wrapper.make_robotics_env` (the first task's environment)."""
        return self.task_kwargs(self.task_spec.task_id)

    def task_kwargs(self, task_id: str) -> dict:
        """Keyword arguments of :func:`~.wrapper.make_robotics_env` for one of the tasks."""
        spec = get_task(task_id)
        return {
            "task": task_id,
            "cameras": tuple(self.camera_names),
            "height": self.observation_height,
            "width": self.observation_width,
            "episode_length": spec.episode_length if self.episode_length is None else self.episode_length,
            "instruction": self.instruction or spec.instruction,
            "terminate_on_success": self.terminate_on_success,
            "shadows": self.render_shadows,
            "state_velocities": self.state_velocities,
            "state_pad_to": self.state_dim,
        }

    def make_env(self):
        """One wrapped (non-vectorised) environment of the first task."""
        return make_robotics_env(**self.gym_kwargs)

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """``{task_id: {0: VectorEnv}}``, each with ``n_envs`` copies (async ones in forkserver workers)."""
        if self.check_checkpoint_features:
            self.check_cli_checkpoint()
        kwargs = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
        envs = {}
        for task_id in self.task_ids:
            factory = partial(make_robotics_env, **self.task_kwargs(task_id))
            if use_async_envs and n_envs > 1:
                vec = gym.vector.AsyncVectorEnv([factory] * n_envs, context="forkserver", **kwargs)
            else:
                vec = gym.vector.SyncVectorEnv([factory] * n_envs, **kwargs)
            envs[task_id] = {0: vec}
        return envs

    def check_cli_checkpoint(self) -> None:
        """Check the ``--policy.path`` of the running command (as ``lerobot-eval`` reads it), if any."""
        from lerobot.configs import parser

        from .features import check_policy_fits_env, checkpoint_features

        path = parser.get_path_arg("policy")
        if not path or parser.parse_arg("rename_map") is not None:
            return
        try:
            features = checkpoint_features(path)
        except FileNotFoundError:  # a hub id: LeRobot resolves it later
            return
        check_policy_fits_env(features, self, source=f"The checkpoint {path}")
