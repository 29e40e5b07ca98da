"""One gymnasium-robotics environment in the observation format ``lerobot-eval`` consumes.

:class:`LeRobotRoboticsEnv` wraps the original environment and returns

* ``obs["pixels"][camera]``: ``(height, width, 3)`` uint8 RGB frames rendered offscreen from
  named MuJoCo cameras (``preprocess_observation`` turns them into
  ``observation.images.<camera>``),
* ``obs["agent_pos"]``: the float32 state of :mod:`.tasks` (-> ``observation.state``),

and ``info["is_success"]`` from the environment's own success signal (Fetch:
``info["is_success"]``; Adroit: ``info["success"]``). ``task`` (the task id) and
``task_description`` (the instruction) are attributes, which is where ``lerobot-eval``'s
rollout reads ``batch["task"]`` from (``env.call("task_description")``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from .tasks import TaskSpec, get_task


def fetch_state(obs: dict[str, np.ndarray], drop: tuple[int, int] | None = None) -> np.ndarray:
    """``[observation, desired_goal, desired_goal - achieved_goal]`` as float32.

    ``drop`` removes ``observation[start:stop]`` (the velocity terms, see :mod:`.tasks`).
    """
    goal = np.asarray(obs["desired_goal"], dtype=np.float64)
    achieved = np.asarray(obs["achieved_goal"], dtype=np.float64)
    observation = np.asarray(obs["observation"], dtype=np.float64)
    if drop is not None:
        observation = np.delete(observation, np.s_[drop[0] : drop[1]])
    return np.concatenate([observation, goal, goal - achieved]).astype(np.float32)


class LeRobotRoboticsEnv(gym.Wrapper):
    """Renders named cameras, flattens the state, reports success, optionally ends on success.

    Args:
        env: a gymnasium-robotics environment from ``gym.make`` (with its ``TimeLimit``).
        spec: the task's :class:`~.tasks.TaskSpec`.
        cameras: MuJoCo camera names to render (each one of ``spec.cameras``).
        height, width: rendered image size.
        instruction: the task string given to the policy (default: ``spec.instruction``).
        terminate_on_success: end the episode (``terminated=True``) at the first success.
        shadows: render shadows (software EGL on a CPU: about 4x slower for Adroit).
        state_velocities: keep the velocity terms in the Fetch state (see :mod:`.tasks`).
        state_pad_to: zero-pad the state at the end to this size (tasks of one dataset share it).
    """

    def __init__(
        self,
        env: gym.Env,
        spec: TaskSpec,
        cameras: Sequence[str],
        height: int,
        width: int,
        instruction: str | None = None,
        terminate_on_success: bool = True,
        shadows: bool = False,
        state_velocities: bool = True,
        state_pad_to: int | None = None,
    ) -> None:
        super().__init__(env)
        if not state_velocities and spec.velocity_slice is None:
            raise ValueError(
                f"state_velocities=False is only available for the Fetch tasks, not {spec.task_id}."
            )
        self.shadows = shadows
        self.state_velocities = state_velocities
        state_dim = spec.state_size(state_velocities)
        if state_pad_to is not None and state_pad_to < state_dim:
            raise ValueError(
                f"state_pad_to={state_pad_to} is smaller than {spec.task_id}'s state ({state_dim})."
            )
        self.raw_state_dim = state_dim
        state_dim = state_dim if state_pad_to is None else int(state_pad_to)
        self.state_dim = state_dim
        self.task_spec = spec
        self.cameras = tuple(cameras)
        self.height, self.width = int(height), int(width)
        self.task = spec.task_id
        self.task_description = instruction or spec.instruction
        self.terminate_on_success = terminate_on_success
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict(
                    {
                        cam: gym.spaces.Box(0, 255, shape=(self.height, self.width, 3), dtype=np.uint8)
                        for cam in self.cameras
                    }
                ),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, shape=(state_dim,), dtype=np.float32),
            }
        )
        self.metadata = {**env.metadata, "render_modes": ["rgb_array"]}
        self._renderer: Any = None
        self._camera_ids: dict[str, int] = {}
        self._last_frame: np.ndarray | None = None

    @property
    def render_mode(self) -> str:
        return "rgb_array"

    # -- rendering -------------------------------------------------------------------------
    def _ensure_renderer(self) -> None:
        if self._renderer is not None:
            return
        import mujoco

        model = self.env.unwrapped.model
        names = [model.camera(i).name for i in range(model.ncam)]
        for cam in self.cameras:
            cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
            if cam_id < 0:
                raise ValueError(f"{self.task} has no camera {cam!r}; its cameras: {', '.join(names)}.")
            self._camera_ids[cam] = cam_id
        # The offscreen framebuffer must hold the requested frame.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
        self._renderer = mujoco.Renderer(model, height=self.height, width=self.width)

    def _render_cameras(self) -> dict[str, np.ndarray]:
        import mujoco

        self._ensure_renderer()
        base = self.env.unwrapped
        if hasattr(base, "_render_callback"):  # Fetch: moves the target marker onto the goal
            base._render_callback()
        frames = {}
        for cam, cam_id in self._camera_ids.items():
            self._renderer.update_scene(base.data, camera=cam_id)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows
            frames[cam] = np.ascontiguousarray(self._renderer.render(), dtype=np.uint8)
        self._last_frame = frames[self.cameras[0]]
        return frames

    def render(self) -> np.ndarray:
        """The first camera's latest frame (what ``lerobot-eval`` writes into its videos)."""
        if self._last_frame is None:
            self._render_cameras()
        assert self._last_frame is not None
        return self._last_frame.copy()

    # -- observations ----------------------------------------------------------------------
    def state(self, obs: Any) -> np.ndarray:
        """The task's state (:mod:`.tasks`), zero-padded at the end to ``state_dim``."""
        if self.task_spec.family == "fetch":
            state = fetch_state(obs, None if self.state_velocities else self.task_spec.velocity_slice)
        else:
            state = np.asarray(obs, dtype=np.float32).reshape(-1)
        if state.shape[0] < self.state_dim:
            state = np.concatenate([state, np.zeros(self.state_dim - state.shape[0], dtype=np.float32)])
        return state

    def _observation(self, obs: Any) -> dict[str, Any]:
        return {"pixels": self._render_cameras(), "agent_pos": self.state(obs)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        info = dict(info)
        info["is_success"] = False
        return self._observation(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(np.asarray(action, dtype=np.float32))
        info = dict(info)
        success = bool(info.get("is_success", info.get("success", False)))
        info["is_success"] = success
        if success and self.terminate_on_success:
            terminated = True
        return self._observation(obs), float(reward), bool(terminated), bool(truncated), info

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()


def default_mujoco_gl() -> None:
    """On a headless machine (no DISPLAY) render with software EGL unless the user chose a backend.

    MuJoCo picks its OpenGL backend when it is first imported, so this runs right before the
    environment (and with it MuJoCo) is made; an explicit ``MUJOCO_GL`` is always kept.
    """
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"


def make_robotics_env(
    task: str,
    cameras: Sequence[str] | None = None,
    height: int = 64,
    width: int = 64,
    episode_length: int | None = None,
    instruction: str | None = None,
    terminate_on_success: bool = True,
    shadows: bool = False,
    state_velocities: bool = True,
    state_pad_to: int | None = None,
) -> LeRobotRoboticsEnv:
    """Build one wrapped environment (module-level so that async vector envs can pickle it)."""
    default_mujoco_gl()
    import gymnasium_robotics

    spec = get_task(task)
    gym.register_envs(gymnasium_robotics)
    max_steps = spec.episode_length if episode_length is None else int(episode_length)
    env = gym.make(spec.task_id, max_episode_steps=max_steps, disable_env_checker=True)
    return LeRobotRoboticsEnv(
        env,
        spec,
        cameras=tuple(cameras) if cameras else (spec.default_camera,),
        height=height,
        width=width,
        instruction=instruction,
        terminate_on_success=terminate_on_success,
        shadows=shadows,
        state_velocities=state_velocities,
        state_pad_to=state_pad_to,
    )
