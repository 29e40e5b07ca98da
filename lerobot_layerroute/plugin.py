"""Registers everything this package adds to LeRobot (imported by the discovery shim).

``envs``: ``EnvConfig.register_subclass`` (``--env.type=gymnasium_robotics``);
``policies``: ``PreTrainedConfig.register_subclass`` for both policy types;
``logs``: one-line messages where LeRobot would print a screen of traceback.

Tools that load checkpoints call :func:`register_plugins` once: it registers this
package's types and every other installed ``lerobot_policy_*`` / ``lerobot_env_*`` plugin,
as LeRobot's own CLIs do.
"""

import functools

from . import envs, policies  # noqa: F401
from .logs import install_log_filters

install_log_filters()  # LeRobot's torchcodec fallback warning in one line


@functools.cache
def register_plugins() -> None:
    """This package's policy and env types (imported above), then every installed LeRobot plugin."""
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
