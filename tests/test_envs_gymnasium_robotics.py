"""``--env.type=gymnasium_robotics``: task specs, observations, success, task strings, bad input.

In-process and short (a few steps per environment, 64x64 renders); the ``lerobot-eval``
subprocess runs are in ``test_envs_lerobot_eval.py``.
"""

from __future__ import annotations

import re

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import env_to_policy_features, preprocess_observation
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.scripts.lerobot_eval import rollout

from lerobot_layerroute.envs import (
    TASKS,
    FeatureMismatchError,
    GymnasiumRoboticsEnv,
    check_policy_fits_env,
    get_task,
)
from lerobot_layerroute.envs.experts import FetchExpert
from lerobot_layerroute.envs.wrapper import fetch_state, make_robotics_env

gym.register_envs(gymnasium_robotics)

BASE_TASKS = [
    "FetchReach-v4",
    "FetchPush-v4",
    "FetchSlide-v4",
    "FetchPickAndPlace-v4",
    "AdroitHandDoor-v1",
    "AdroitHandHammer-v1",
    "AdroitHandPen-v1",
    "AdroitHandRelocate-v1",
]


def test_registered_with_lerobot():
    assert EnvConfig.get_choice_class("gymnasium_robotics") is GymnasiumRoboticsEnv
    assert set(BASE_TASKS) <= set(TASKS)


@pytest.mark.parametrize("task", BASE_TASKS)
def test_spec_matches_the_live_environment(task):
    spec = get_task(task)
    env = make_robotics_env(task, height=32, width=40, episode_length=3)
    try:
        obs, info = env.reset(seed=0)
        inner = env.unwrapped
        assert env.action_space.shape == (spec.action_dim,) == inner.action_space.shape
        assert obs["agent_pos"].shape == (spec.state_dim,) and obs["agent_pos"].dtype == np.float32
        assert env.observation_space.contains(obs)
        frame = obs["pixels"][spec.default_camera]
        assert frame.shape == (32, 40, 3) and frame.dtype == np.uint8 and frame.std() > 0
        assert round(1.0 / inner.dt) == spec.fps
        cameras = {inner.model.camera(i).name for i in range(inner.model.ncam)}
        assert set(spec.cameras) <= cameras
        assert env.task == task and env.task_description == spec.instruction
        assert info["is_success"] is False
        for _ in range(3):
            obs, reward, terminated, truncated, info = env.step(np.zeros(spec.action_dim, np.float32))
            assert isinstance(info["is_success"], bool) and np.isfinite(reward)
        assert truncated and not terminated  # episode_length=3
        assert np.array_equal(env.render(), obs["pixels"][spec.default_camera])
    finally:
        env.close()


def test_fetch_state_layout():
    env = gym.make("FetchPush-v4")
    obs, _ = env.reset(seed=3)
    state = fetch_state(obs)
    np.testing.assert_allclose(state[:25], obs["observation"], rtol=1e-6)
    np.testing.assert_allclose(state[25:28], obs["desired_goal"], rtol=1e-6)
    np.testing.assert_allclose(state[28:], obs["desired_goal"] - obs["achieved_goal"], atol=1e-6)
    env.close()


def test_config_features_cameras_and_limits():
    cfg = GymnasiumRoboticsEnv(
        task="FetchPickAndPlace-v4",
        cameras="external_camera_0,gripper_camera_rgb",
        observation_height=48,
        observation_width=56,
    )
    features = env_to_policy_features(cfg)
    assert features == {
        "action": PolicyFeature(FeatureType.ACTION, (4,)),
        "observation.state": PolicyFeature(FeatureType.STATE, (31,)),
        "observation.images.external_camera_0": PolicyFeature(FeatureType.VISUAL, (3, 48, 56)),
        "observation.images.gripper_camera_rgb": PolicyFeature(FeatureType.VISUAL, (3, 48, 56)),
    }
    assert cfg.fps == 25 and cfg.max_episode_steps == 50
    adroit = GymnasiumRoboticsEnv(task="AdroitHandDoor-v1", episode_length=20)
    assert adroit.fps == 100 and adroit.max_episode_steps == 20 and adroit.camera_names == ["vil_camera"]


@pytest.mark.parametrize(("task", "size"), [("FetchReach-v4", 11), ("FetchSlide-v4", 20)])
def test_state_without_velocities(task, size):
    cfg = GymnasiumRoboticsEnv(task=task, state_velocities=False, observation_height=16, observation_width=16)
    assert env_to_policy_features(cfg)["observation.state"].shape == (size,)
    env = cfg.make_env()
    try:
        obs, _ = env.reset(seed=0)
        raw = env.unwrapped._get_obs()
    finally:
        env.close()
    full = fetch_state(raw)
    start, stop = get_task(task).velocity_slice
    np.testing.assert_array_equal(obs["agent_pos"], np.concatenate([full[:start], full[stop:]]))
    with pytest.raises(ValueError, match="only available for the Fetch tasks"):
        GymnasiumRoboticsEnv(task="AdroitHandPen-v1", state_velocities=False)


def test_unknown_task_lists_the_supported_ones():
    with pytest.raises(ValueError, match=re.escape("Unknown --env.task='FetchJump-v4'")) as info:
        GymnasiumRoboticsEnv(task="FetchJump-v4")
    for task in BASE_TASKS:
        assert task in str(info.value)


def test_unknown_camera_lists_the_available_ones():
    with pytest.raises(
        ValueError, match="lidar not available for FetchReach-v4; choose from external_camera_0"
    ):
        GymnasiumRoboticsEnv(task="FetchReach-v4", cameras="lidar")


class _ExpertPolicy(torch.nn.Module):
    """Stands in for a policy inside LeRobot's rollout: records batch["task"], acts like the expert."""

    def __init__(self, task: str, n_envs: int, state_velocities: bool = True) -> None:
        super().__init__()
        self.experts = [FetchExpert(get_task(task), state_velocities=state_velocities) for _ in range(n_envs)]
        self.tasks: list[list[str]] = []

    def reset(self) -> None:
        for expert in self.experts:
            expert.reset()

    def select_action(self, batch):
        self.tasks.append(list(batch["task"]))
        state = batch["observation.state"].numpy()
        return torch.from_numpy(np.stack([e(s) for e, s in zip(self.experts, state)]))


@pytest.mark.parametrize(("task", "velocities"), [("FetchReach-v4", True), ("FetchPickAndPlace-v4", False)])
def test_lerobot_rollout_gets_task_and_env_success(task, velocities):
    """LeRobot's own rollout: batch["task"] is the instruction, success is the env's, episodes stop."""
    cfg = GymnasiumRoboticsEnv(
        task=task, observation_height=32, observation_width=32, state_velocities=velocities
    )
    vec = cfg.create_envs(n_envs=2)[task][0]
    identity = PolicyProcessorPipeline(steps=[])
    action_identity = PolicyProcessorPipeline(
        steps=[], to_transition=policy_action_to_transition, to_output=transition_to_policy_action
    )
    policy = _ExpertPolicy(task, 2, state_velocities=velocities)
    try:
        out = rollout(vec, policy, identity, identity, identity, action_identity, seeds=[0, 1])
    finally:
        vec.close()
    assert all(t == [cfg.task_description] * 2 for t in policy.tasks)
    assert out["success"].any(dim=1).all()  # the expert succeeds in both envs ...
    assert out["done"].shape[1] < cfg.max_episode_steps  # ... and the episodes end there


def test_preprocessed_observation_matches_env_features():
    cfg = GymnasiumRoboticsEnv(task="AdroitHandRelocate-v1", cameras="vil_camera,fixed", episode_length=2)
    vec = cfg.create_envs(n_envs=2)[cfg.task][0]
    try:
        obs, _ = vec.reset(seed=[0, 1])
        batch = preprocess_observation(obs)
    finally:
        vec.close()
    expected = {k: v.shape for k, v in env_to_policy_features(cfg).items() if k != "action"}
    assert {k: tuple(v.shape[1:]) for k, v in batch.items()} == expected
    assert vec.call("task_description") == (cfg.task_description,) * 2


def test_feature_mismatch_names_keys_and_shapes():
    reach = env_to_policy_features(GymnasiumRoboticsEnv(task="FetchReach-v4"))
    check_policy_fits_env(reach, GymnasiumRoboticsEnv(task="FetchReachDense-v4"))  # same features: fine
    with pytest.raises(FeatureMismatchError) as info:
        check_policy_fits_env(reach, GymnasiumRoboticsEnv(task="AdroitHandDoor-v1"))
    message = str(info.value)
    assert "observation.state: the checkpoint expects (16,), the env gives (39,)" in message
    assert "action: the checkpoint expects (4,), the env gives (28,)" in message
    assert (
        "observation.images.external_camera_0: the checkpoint expects (3, 64, 64), the env has no such key"
        in message
    )
    assert "observation.images.vil_camera" in message  # what the env has instead
    with pytest.raises(FeatureMismatchError, match=r"expects \(3, 64, 64\), the env gives \(3, 96, 96\)"):
        check_policy_fits_env(reach, GymnasiumRoboticsEnv(observation_height=96, observation_width=96))


@pytest.mark.parametrize("task", ["FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4"])
def test_scripted_fetch_experts_succeed(task):
    env = gym.make(task)
    expert = FetchExpert(get_task(task))
    successes = 0
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        expert.reset()
        for _ in range(50):
            obs, _, _, _, info = env.step(expert(fetch_state(obs)))
            if info["is_success"]:
                successes += 1
                break
    env.close()
    assert successes >= 2, f"{task}: the expert succeeded in {successes}/3 episodes"


def test_no_scripted_expert_for_adroit():
    with pytest.raises(ValueError, match="only the Fetch tasks have one"):
        FetchExpert(get_task("AdroitHandPen-v1"))


@pytest.mark.slow
def test_async_vector_env_in_worker_processes():
    cfg = GymnasiumRoboticsEnv(task="FetchPush-v4", observation_height=32, observation_width=32)
    vec = cfg.create_envs(n_envs=2, use_async_envs=True)["FetchPush-v4"][0]
    try:
        assert isinstance(vec, gym.vector.AsyncVectorEnv)
        obs, _ = vec.reset(seed=[0, 1])
        assert obs["pixels"]["external_camera_0"].shape == (2, 32, 32, 3)
        obs, _, _, _, info = vec.step(np.zeros((2, 4), np.float32))
        assert obs["agent_pos"].shape == (2, 31) and info["is_success"].shape == (2,)
        assert vec.call("task_description") == (cfg.task_description,) * 2
        assert vec.call("_max_episode_steps") == (50, 50)
    finally:
        vec.close()
