"""gymnasium-robotics environments for ``lerobot-eval`` and offline dataset recording.

Importing this package registers ``--env.type=gymnasium_robotics``
(:class:`~.configs.GymnasiumRoboticsEnv`) with LeRobot's ``EnvConfig`` registry.

* :mod:`.tasks`: the supported task ids, their instructions and feature sizes;
* :mod:`.wrapper`: one environment in the observation format of ``lerobot-eval``;
* :mod:`.configs`: the ``EnvConfig`` (vectorised envs, checkpoint feature check);
* :mod:`.features`: policy-vs-env feature comparison;
* :mod:`.experts`: scripted Fetch experts;
* :mod:`.record`: ``lerobot-layerroute-record``, expert rollouts into a LeRobotDataset v3.
"""

from .configs import ENV_TYPE, GymnasiumRoboticsEnv
from .features import FeatureMismatchError, check_policy_fits_env, checkpoint_features
from .tasks import TASKS, TaskSpec, get_task, supported_tasks

__all__ = [
    "ENV_TYPE",
    "TASKS",
    "FeatureMismatchError",
    "GymnasiumRoboticsEnv",
    "TaskSpec",
    "check_policy_fits_env",
    "checkpoint_features",
    "get_task",
    "supported_tasks",
]
