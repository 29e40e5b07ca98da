"""Does what an env (or a client) delivers fit a policy? One check, before the first action.

LeRobot's ``lerobot-eval`` compares only image keys: a checkpoint whose cameras match an env's
but whose state or action size differs goes on to fail inside the normaliser (a broadcast
error) or to run wrongly. Two checks close that gap for every ``--env.type`` and for the
policy server, and cost nothing after their first call:

* :class:`FeatureCheckProcessorStep`, the first step after batching in both policies'
  preprocessors (saved with every checkpoint), compares the first observation with the
  features the policy was trained on: every image key and its channels, the state size and
  the presence of a task string. It runs before normalisation. Image height and width may
  differ: both policies resize every frame to their own resolution (LeRobot's LIBERO env
  renders 360x360, its training set holds 256x256 frames, and that is the standard path).
* :meth:`ActionFeatureCheck.check_action_features` (both policies, at their first
  ``select_action`` / ``predict_action_chunk``) compares the action size the env declared
  (``lerobot-eval`` sets ``output_features`` from the env) with the checkpoint's.

Each raises one :class:`FeatureMismatchError` naming every mismatching key with both shapes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import ProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_IMAGES

#: Registry name of :class:`FeatureCheckProcessorStep` (in saved processor files).
FEATURE_CHECK_STEP = "layerroute_feature_check"
#: Cameras pi0.5 adds by itself (``empty_cameras``); an env never provides them.
EMPTY_CAMERA_PREFIX = f"{OBS_IMAGES}.empty_camera_"
#: Advice appended to a mismatch line, by feature type.
HINTS = {
    "VISUAL": "the checkpoint was trained on images with another number of channels",
    "missing_camera": "choose the checkpoint's cameras, or map them with --rename_map",
    "STATE": "the checkpoint was trained on another robot's or task's state",
    "ACTION": "the checkpoint was trained on another action space",
}


class FeatureMismatchError(ValueError):
    """A policy's features do not fit an environment's; ``mismatches`` holds one line per key."""

    def __init__(self, message: str, mismatches: list[str]) -> None:
        super().__init__(message)
        self.mismatches = mismatches


def as_feature(value: Any) -> PolicyFeature:
    """A :class:`PolicyFeature` from one, or from its JSON form ``{"type": ..., "shape": ...}``."""
    if isinstance(value, PolicyFeature):
        return value
    return PolicyFeature(type=FeatureType(value["type"]), shape=tuple(value["shape"]))


def _same_shape(want: PolicyFeature, have: PolicyFeature, image_size: bool) -> bool:
    if want.type is FeatureType.VISUAL and not image_size:
        return len(have.shape) == 3 and have.shape[0] == want.shape[0]
    return tuple(have.shape) == tuple(want.shape)


def feature_mismatches(
    expected: Mapping[str, Any],
    provided: Mapping[str, Any],
    hints: Mapping[str, str] | None = None,
    *,
    image_size: bool = True,
) -> list[str]:
    """One line per key of ``expected`` (a policy's features) that ``provided`` lacks or shapes differently.

    Visual features are compared channel-first, as policies store them; with
    ``image_size=False`` only their channels (for a policy that resizes every frame itself).
    Keys only ``provided`` has are fine (a policy may use a subset of the cameras). ``hints``
    maps a feature type name (``"VISUAL"``, ``"STATE"``, ``"ACTION"``, ``"missing_camera"``) to
    advice appended to its lines.
    """
    hints = dict(hints or {})
    expected = {k: as_feature(v) for k, v in expected.items() if not k.startswith(EMPTY_CAMERA_PREFIX)}
    provided = {k: as_feature(v) for k, v in provided.items()}
    lines = []
    for key, want in expected.items():
        have = provided.get(key)
        if have is None:
            same_type = sorted(k for k, v in provided.items() if v.type is want.type)
            line = f"{key}: the checkpoint expects {tuple(want.shape)}, the env has no such key"
            line += f" (its {want.type.name} keys: {', '.join(same_type) or 'none'})"
            hint = hints.get("missing_camera" if want.type is FeatureType.VISUAL else want.type.name)
            lines.append(f"{line}; {hint}" if hint else line)
        elif not _same_shape(want, have, image_size):
            line = f"{key}: the checkpoint expects {tuple(want.shape)}, the env gives {tuple(have.shape)}"
            hint = hints.get(want.type.name)
            lines.append(f"{line}; {hint}" if hint else line)
    return lines


def mismatch_error(source: str, lines: list[str]) -> FeatureMismatchError:
    return FeatureMismatchError(f"{source} does not fit its input:\n  " + "\n  ".join(lines), lines)


def observation_features(observation: Mapping[str, Any]) -> dict[str, PolicyFeature]:
    """The features of one batched observation: each tensor's shape without the batch dimension."""
    features = {}
    for key, value in observation.items():
        shape = getattr(value, "shape", None)
        if shape is None or len(shape) < 2:
            continue
        is_image = key.startswith(f"{OBS_IMAGES}.") or key == OBS_IMAGE
        kind = FeatureType.VISUAL if is_image else FeatureType.STATE
        features[key] = PolicyFeature(type=kind, shape=tuple(shape[1:]))
    return features


@ProcessorStepRegistry.register(name=FEATURE_CHECK_STEP)
@dataclass
class FeatureCheckProcessorStep(ProcessorStep):
    """Checks the first observation against the policy's input features, then passes through.

    ``features`` are the policy's input features in their JSON form (saved with the
    processor); ``policy_type`` names the policy in the error.
    """

    features: dict[str, dict[str, Any]] = field(default_factory=dict)
    policy_type: str = "the policy"
    _checked: bool = field(default=False, init=False, repr=False)

    @classmethod
    def from_features(
        cls, features: Mapping[str, PolicyFeature], policy_type: str
    ) -> FeatureCheckProcessorStep:
        return cls(
            features={k: {"type": f.type.value, "shape": list(f.shape)} for k, f in features.items()},
            policy_type=policy_type,
        )

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        if not self._checked:
            self.check(transition)
            self._checked = True
        return transition

    def check(self, transition: EnvTransition) -> None:
        """Raise :class:`FeatureMismatchError` when ``transition``'s observation does not fit."""
        observation = transition.get(TransitionKey.OBSERVATION) or {}
        expected = {k: v for k, v in self.features.items() if as_feature(v).type is not FeatureType.ACTION}
        lines = feature_mismatches(expected, observation_features(observation), HINTS, image_size=False)
        data = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        task = data.get("task")
        if task is None or (isinstance(task, (list, tuple)) and not all(isinstance(t, str) for t in task)):
            lines.append(f"task: {self.policy_type} is prompted with a task string, the env gives none")
        if lines:
            raise mismatch_error(f"This {self.policy_type} checkpoint", lines)

    def reset(self) -> None:
        pass

    def get_config(self) -> dict[str, Any]:
        return {"features": self.features, "policy_type": self.policy_type}

    def transform_features(self, features):
        return features


class ActionFeatureCheck:
    """Mixin: compares the declared action feature with the checkpoint's at the first inference."""

    #: The checkpoint's own output features (set by ``from_pretrained`` for this package's checkpoints).
    checkpoint_output_features: dict[str, PolicyFeature] | None = None
    _action_features_checked: bool = False

    def check_action_features(self) -> None:
        if self._action_features_checked:
            return
        self._action_features_checked = True
        trained = self.checkpoint_output_features
        if not trained:
            return
        declared = self.config.output_features  # lerobot-eval: the env's action feature
        lines = feature_mismatches({ACTION: trained[ACTION]} if ACTION in trained else {}, declared, HINTS)
        if lines:
            raise mismatch_error(f"This {self.config.type} checkpoint", lines)
