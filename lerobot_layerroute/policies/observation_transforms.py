"""Per-benchmark observation transforms, as registered LeRobot processor steps.

The paper (App. "Cross-benchmark execution", RoboCasa-GR1) handles the GR1 state differently
for the two policies:

* the StarVLA-pi path "applies its registered 58-dimensional sine/cosine state transform"
  to the 29 joint values (:class:`JointSinCosProcessorStep`, ``layerroute_joint_sincos``);
* the pi0.5 path "concatenates the corresponding 29 raw joint values, discretizes this state
  into prefix tokens, and pads only the action target to its internal 32-dimensional width".
  Discretisation into the prompt is pi0.5's own step (already in the pi0.5 pipeline) and the
  action padding is pi0.5's ``prepare_action`` (to ``max_action_dim``); what a GR1 dataset
  needs on top is picking the 29 joints out of its wider state vector
  (:class:`StateSelectProcessorStep`, ``layerroute_state_select``). The state is *not*
  padded: the prompt holds exactly 29 state tokens.

Both steps are selected by configuration, never by code: the policy configs of
``pi05_layerroute`` and ``starvla_layerroute`` have ``observation_transforms`` (registry
names, applied in order) and ``observation_transform_args`` (constructor arguments by
registry name). They are policy flags, set on the command line: a mixture file
(``--dataset.mixture``) holds data only and cannot carry them. The paper run scripts set them
(``paper_run`` in ``recipes/launch.sh``), e.g. for StarVLA on RoboCasa-GR1::

    --policy.observation_transforms='[layerroute_state_select, layerroute_joint_sincos]'
    --policy.observation_transform_args='{layerroute_state_select: {slices: [[0, 7], [22, 29],
        [7, 13], [29, 35], [41, 44]]}, layerroute_joint_sincos: {groups: [7, 7, 6, 6, 3]}}'
    --policy.normalization_mapping='{VISUAL: IDENTITY, STATE: IDENTITY, ACTION: MIN_MAX}'

(``--dry-run`` prints, per mixture source, the state and action sizes that reach the model).
The processor factories insert the steps right after the normaliser (before pi0.5's
state-to-prompt step), so they see normalised values; since per-dimension normalisation
commutes with picking dimensions, selection after normalisation equals normalising the
selected values. The sine/cosine transform works on *raw* joint angles (StarVLA/GR00T apply
it to the unnormalised state and normalise only the actions), so it requires
``normalization_mapping["STATE"] == IDENTITY`` (checked by the config).

The model sees the transformed shapes: each step's ``transform_features`` maps the policy's
``input_features`` (the shapes the *preprocessor* receives, as a dataset or robot provides
them; serving checks raw observations against them) to ``model_input_features`` (what the
policy network receives: 29 -> 58 for the sine/cosine state).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from lerobot.configs import NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import OBS_STATE

JOINT_SINCOS = "layerroute_joint_sincos"
STATE_SELECT = "layerroute_state_select"

#: The 29 arm, hand and waist joints of the 44-value GR1 state of the GR00T / RoboCasa-GR1
#: LeRobot datasets (``meta/modality.json``: left_arm 0:7, left_hand 7:13, left_leg 13:19,
#: neck 19:22, right_arm 22:29, right_hand 29:35, right_leg 35:41, waist 41:44), in the
#: order StarVLA's ``fourier_gr1_arms_waist`` config concatenates them: left arm, right arm,
#: left hand, right hand, waist.
GR1_ARMS_WAIST_SLICES: tuple[tuple[int, int], ...] = ((0, 7), (22, 29), (7, 13), (29, 35), (41, 44))
#: Sizes of those five joint groups (the ``groups`` of the upstream per-key sine/cosine layout).
GR1_ARMS_WAIST_GROUPS: tuple[int, ...] = (7, 7, 6, 6, 3)


def _check_groups(groups: Sequence[int] | None, dim: int, what: str) -> list[int]:
    if groups is None:
        return [dim]
    groups = [int(g) for g in groups]
    if sum(groups) != dim:
        raise ValueError(f"{what}: groups {groups} sum to {sum(groups)}, but the last dimension is {dim}.")
    return groups


def joint_sincos(values: torch.Tensor, groups: Sequence[int] | None = None) -> torch.Tensor:
    """Joint angles ``[..., D]`` (radians) to ``[..., 2 D]`` sines and cosines.

    ``groups=None``: ``[sin(x_1..x_D), cos(x_1..x_D)]``: GR00T/StarVLA's
    ``StateActionSinCosTransform`` (``torch.cat([sin(state), cos(state)], dim=-1)``) on one
    state vector. With ``groups`` (sizes summing to D, e.g. :data:`GR1_ARMS_WAIST_GROUPS`):
    ``[sin(g_1), cos(g_1), sin(g_2), cos(g_2), ...]``, the layout upstream produces for
    RoboCasa-GR1, where that transform runs on each state key (left arm, right arm, left
    hand, right hand, waist) before the keys are concatenated.
    """
    groups = _check_groups(groups, values.shape[-1], "joint_sincos")
    parts = []
    for chunk in torch.split(values, groups, dim=-1):
        parts += [torch.sin(chunk), torch.cos(chunk)]
    return torch.cat(parts, dim=-1)


def joint_sincos_inverse(encoded: torch.Tensor, groups: Sequence[int] | None = None) -> torch.Tensor:
    """The angles back from :func:`joint_sincos` (``atan2(sin, cos)``, same ``groups``).

    Angles come back in ``(-pi, pi]``: equal to the input modulo ``2 pi``. The paper applies
    the transform to the state only (actions stay joint positions), so nothing in the
    pipelines calls this; it is here for analysis and for evaluators that read the state back.
    """
    if encoded.shape[-1] % 2:
        raise ValueError(f"joint_sincos_inverse: the last dimension {encoded.shape[-1]} is odd.")
    groups = _check_groups(groups, encoded.shape[-1] // 2, "joint_sincos_inverse")
    pieces = torch.split(encoded, [size for g in groups for size in (g, g)], dim=-1)
    return torch.cat([torch.atan2(s, c) for s, c in zip(pieces[::2], pieces[1::2], strict=True)], dim=-1)


def _with_last_dim(feature: PolicyFeature, dim: int) -> PolicyFeature:
    return PolicyFeature(type=feature.type, shape=(*tuple(feature.shape)[:-1], dim))


@ProcessorStepRegistry.register(name=JOINT_SINCOS)
@dataclass
class JointSinCosProcessorStep(ObservationProcessorStep):
    """``observation[key]`` (joint angles, ``[..., D]``) to its ``2 D`` sines and cosines.

    The RoboCasa-GR1 state transform of the StarVLA-pi path (App. "Cross-benchmark
    execution": "its registered 58-dimensional sine/cosine state transform"): 29 joints to
    58 values. Layout: see :func:`joint_sincos` (``groups=None``: ``[sin..., cos...]``; the
    upstream GR1 layout: ``groups=[7, 7, 6, 6, 3]``). It expects raw angles, so the state
    must not be normalised (``normalization_mapping["STATE"] = IDENTITY``).
    """

    key: str = OBS_STATE
    groups: list[int] | None = None

    #: The policy config checks that the state reaching this step is not normalised.
    requires_raw_state: ClassVar[bool] = True

    def __post_init__(self) -> None:
        if self.groups is not None:
            self.groups = [int(g) for g in self.groups]
            if not self.groups or any(g < 1 for g in self.groups):
                raise ValueError(f"{JOINT_SINCOS}: groups must be positive sizes, got {self.groups}.")

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if self.key not in observation:
            raise KeyError(f"{JOINT_SINCOS} transforms '{self.key}', which the observation lacks.")
        observation[self.key] = joint_sincos(torch.as_tensor(observation[self.key]), self.groups)
        return observation

    def inverse(self, encoded: torch.Tensor) -> torch.Tensor:
        """The joint angles of a transformed state (``atan2``), see :func:`joint_sincos_inverse`."""
        return joint_sincos_inverse(encoded, self.groups)

    def get_config(self) -> dict[str, Any]:
        return {"key": self.key, "groups": self.groups}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observation = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        if self.key in observation:
            feature = observation[self.key]
            dim = _check_groups(self.groups, feature.shape[-1], f"{JOINT_SINCOS} on '{self.key}'")
            observation[self.key] = _with_last_dim(feature, 2 * sum(dim))
        return {**features, PipelineFeatureType.OBSERVATION: observation}


@ProcessorStepRegistry.register(name=STATE_SELECT)
@dataclass
class StateSelectProcessorStep(ObservationProcessorStep):
    """``observation[key][..., start:stop]`` for each ``[start, stop]`` of ``slices``, concatenated.

    Picks the joints a benchmark uses out of a wider state vector, e.g. the 29 arm, hand and
    waist joints of the 44-value GR1 state (:data:`GR1_ARMS_WAIST_SLICES`): the pi0.5 path
    "concatenates the corresponding 29 raw joint values" before discretising them.
    """

    slices: list[list[int]] = field(default_factory=list)
    key: str = OBS_STATE

    def __post_init__(self) -> None:
        self.slices = [[int(a), int(b)] for a, b in self.slices]
        if not self.slices:
            raise ValueError(f"{STATE_SELECT} needs slices, e.g. {[list(s) for s in GR1_ARMS_WAIST_SLICES]}.")
        bad = [s for s in self.slices if not 0 <= s[0] < s[1]]
        if bad:
            raise ValueError(
                f"{STATE_SELECT}: each slice must be [start, stop) with 0 <= start < stop: {bad}."
            )

    @property
    def width(self) -> int:
        return sum(b - a for a, b in self.slices)

    def _check_dim(self, dim: int) -> None:
        stop = max(b for _, b in self.slices)
        if stop > dim:
            raise ValueError(
                f"{STATE_SELECT}: slices reach index {stop} but '{self.key}' has only {dim} values."
            )

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if self.key not in observation:
            raise KeyError(f"{STATE_SELECT} selects from '{self.key}', which the observation lacks.")
        values = torch.as_tensor(observation[self.key])
        self._check_dim(values.shape[-1])
        observation[self.key] = torch.cat([values[..., a:b] for a, b in self.slices], dim=-1)
        return observation

    def inverse(self, selected: torch.Tensor, dim: int | None = None) -> torch.Tensor:
        """A ``dim``-wide state (default: up to the last slice) holding ``selected`` at its slices
        and zeros elsewhere (values this step drops), e.g. for a server given the selected joints."""
        dim = max(b for _, b in self.slices) if dim is None else int(dim)
        self._check_dim(dim)
        if selected.shape[-1] != self.width:
            raise ValueError(
                f"{STATE_SELECT}.inverse: expected {self.width} values, got {selected.shape[-1]}."
            )
        out = selected.new_zeros((*selected.shape[:-1], dim))
        offset = 0
        for a, b in self.slices:
            out[..., a:b] = selected[..., offset : offset + b - a]
            offset += b - a
        return out

    def get_config(self) -> dict[str, Any]:
        return {"slices": self.slices, "key": self.key}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observation = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        if self.key in observation:
            feature = observation[self.key]
            self._check_dim(feature.shape[-1])
            observation[self.key] = _with_last_dim(feature, self.width)
        return {**features, PipelineFeatureType.OBSERVATION: observation}


def build_observation_transforms(
    names: Sequence[str], args: Mapping[str, Mapping[str, Any]] | None = None
) -> list[ProcessorStep]:
    """The registered steps ``names`` (in order), built with ``args[name]`` (a config's fields)."""
    args = dict(args or {})
    unused = sorted(set(args) - set(names))
    if unused:
        raise ValueError(
            f"policy.observation_transform_args names {unused}, which policy.observation_transforms "
            f"({list(names)}) does not list."
        )
    if len(set(names)) != len(names):
        raise ValueError(f"policy.observation_transforms lists a step twice: {list(names)}.")
    steps = []
    for name in names:
        try:
            cls = ProcessorStepRegistry.get(name)
        except KeyError:
            ours = [JOINT_SINCOS, STATE_SELECT]
            raise ValueError(
                f"policy.observation_transforms: {name!r} is not a registered processor step "
                f"(LayerRoute's: {ours}; any ProcessorStepRegistry name works)."
            ) from None
        try:
            steps.append(cls(**dict(args.get(name, {}))))
        except TypeError as e:
            raise ValueError(f"policy.observation_transform_args[{name!r}]: {e}") from None
    return steps


def check_observation_transforms(
    names: Sequence[str],
    args: Mapping[str, Mapping[str, Any]] | None,
    normalization_mapping: Mapping[str, Any],
    use_state: bool = True,
) -> None:
    """Build the steps once (unknown names and bad arguments fail at config time) and check
    that steps needing the raw state get it (and that a policy without state has no state step)."""
    steps = build_observation_transforms(names, args)
    on_state = [n for n, s in zip(names, steps, strict=True) if getattr(s, "key", None) == OBS_STATE]
    if on_state and not use_state:
        raise ValueError(
            f"policy.observation_transforms {on_state} transform '{OBS_STATE}', but policy.use_state=false "
            "leaves the state out; drop those steps or set policy.use_state=true."
        )
    state_mode = normalization_mapping.get("STATE", NormalizationMode.IDENTITY)
    state_mode = str(getattr(state_mode, "value", state_mode)).upper()
    raw = state_mode == NormalizationMode.IDENTITY.value
    for name, step in zip(names, steps, strict=True):
        if getattr(step, "requires_raw_state", False) and not raw:
            raise ValueError(
                f"policy.observation_transforms: {name} encodes raw joint angles (as StarVLA does for "
                f"RoboCasa-GR1), but policy.normalization_mapping normalises STATE ({state_mode}); set "
                'STATE to IDENTITY (e.g. {"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ACTION": "MIN_MAX"}).'
            )


def without_state(features: Mapping[str, PolicyFeature], use_state: bool) -> dict[str, PolicyFeature]:
    """``features`` without ``observation.state`` when the policy takes no state (``use_state=False``:
    StarVLA's SimplerEnv models take none and its SimplerEnv client sends none, issue 21)."""
    return {k: v for k, v in features.items() if use_state or k != OBS_STATE}


def model_input_features(
    input_features: Mapping[str, PolicyFeature],
    names: Sequence[str],
    args: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, PolicyFeature]:
    """``input_features`` as the policy network sees them: after every step's ``transform_features``."""
    features = {PipelineFeatureType.OBSERVATION: dict(input_features), PipelineFeatureType.ACTION: {}}
    for step in build_observation_transforms(names, args):
        features = step.transform_features(features)
    return dict(features[PipelineFeatureType.OBSERVATION])


__all__ = [
    "GR1_ARMS_WAIST_GROUPS",
    "GR1_ARMS_WAIST_SLICES",
    "JOINT_SINCOS",
    "STATE_SELECT",
    "JointSinCosProcessorStep",
    "StateSelectProcessorStep",
    "build_observation_transforms",
    "check_observation_transforms",
    "joint_sincos",
    "joint_sincos_inverse",
    "model_input_features",
    "without_state",
]
