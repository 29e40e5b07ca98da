"""Does a checkpoint fit an environment? Compare its features with the env's, key by key.

``lerobot-eval`` builds the environment before the policy and, for a saved checkpoint, keeps
the checkpoint's ``input_features`` while taking the action feature from the env, so a
checkpoint trained on another task fails late and obscurely (a broadcast error inside the
unnormaliser, or an action of the wrong size sent to MuJoCo). :func:`check_policy_fits_env`
fails early instead, with one line per mismatched key and both shapes.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lerobot.configs import PolicyFeature

from lerobot_layerroute.policies.feature_check import FeatureMismatchError, as_feature, feature_mismatches

__all__ = ["FeatureMismatchError", "check_policy_fits_env", "checkpoint_features", "feature_mismatches"]


def checkpoint_features(path: str | Path) -> dict[str, PolicyFeature]:
    """``input_features`` and ``output_features`` of a saved policy (its ``config.json``)."""
    config_file = Path(path) / "config.json"
    if not config_file.is_file():
        raise FileNotFoundError(f"No config.json in the checkpoint directory {path}.")
    config = json.loads(config_file.read_text())
    features = {}
    for group in ("input_features", "output_features"):
        for key, value in (config.get(group) or {}).items():
            features[key] = as_feature(value)
    return features


def check_policy_fits_env(
    policy_features: Mapping[str, Any], env_cfg: Any, source: str = "the policy"
) -> None:
    """Raise :class:`FeatureMismatchError` when ``policy_features`` do not fit ``env_cfg``.

    ``policy_features`` are the policy's input and output features (e.g.
    :func:`checkpoint_features`); ``env_cfg`` any LeRobot ``EnvConfig``.
    """
    from lerobot.envs.utils import env_to_policy_features

    provided = env_to_policy_features(env_cfg)
    hints = {
        "VISUAL": "set --env.observation_height / --env.observation_width to the checkpoint's size",
        "missing_camera": "choose the checkpoint's cameras with --env.cameras",
        "STATE": "the checkpoint was trained on another task's state",
        "ACTION": "the checkpoint was trained on another task's action space",
    }
    lines = feature_mismatches(policy_features, provided, hints)
    if lines:
        task = getattr(env_cfg, "task", None)
        raise FeatureMismatchError(
            f"{source} does not fit --env.type={env_cfg.type} --env.task={task}:\n  " + "\n  ".join(lines),
            lines,
        )
