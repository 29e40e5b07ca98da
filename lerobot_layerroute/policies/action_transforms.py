"""The action space as a config choice: registered action steps and their inverses (issue 20).

The paper and StarVLA's RoboCasa evaluator (``PolicyWarper``, which reads 29 values from
``data.actions``) use 29 of the 44 GR1 action dimensions, in the order left_arm, right_arm,
left_hand, right_hand, waist (7 + 7 + 6 + 6 + 3). :class:`ActionSelectProcessorStep`
(``layerroute_action_select``) picks them; :class:`ActionScatterProcessorStep`
(``layerroute_action_scatter``) is its inverse (the selected values back into the full
vector, every other dimension set to ``fill_value``).

Both policy configs have ``action_transforms`` (registry names, applied in order) and
``action_transform_args`` (constructor arguments by name), e.g. for RoboCasa-GR1::

    --policy.action_transforms='[layerroute_action_select]'
    --policy.action_transform_args='{"layerroute_action_select": {"slices": [[0, 7], [22, 29], [7, 13], [29, 35], [41, 44]]}}'

* ``output_features["action"]`` is the *model's* action (29-D): the config maps the dataset's
  action feature (44-D, as LeRobot's ``make_policy`` sets it) through the steps in
  ``validate_features`` and records the dataset's width as the step's ``dim``, so a saved
  config says 29 and a reloaded one is not mapped twice.
* Preprocessor: the steps run right after normalisation (normalised 44 -> 29). Per-dimension
  normalisation commutes with selection, so the target is the selected dimensions normalised
  by their own statistics.
* Postprocessor: the model's 29 values are scattered into the ``dim``-wide vector, the
  un-normaliser applies the dataset's own statistics, and the steps run again: the env gets
  the 29 un-normalised values in the selected order. With ``full_action_output=true`` the
  env gets the full vector instead, the unselected dimensions set to ``action_fill_value``
  (default 0.0).
* A mixture's ``action_dim_mask`` (dataset width) is selected the same way
  (:func:`model_action_mask`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import ProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import ACTION

from .observation_transforms import GR1_ARMS_WAIST_SLICES

ACTION_SELECT = "layerroute_action_select"
ACTION_SCATTER = "layerroute_action_scatter"
#: The 29 GR1 action dimensions in StarVLA's RoboCasa evaluator order (left_arm, right_arm,
#: left_hand, right_hand, waist): the same joints, in the same order, as the state's.
GR1_ACTION_SLICES: tuple[tuple[int, int], ...] = GR1_ARMS_WAIST_SLICES


def _checked_slices(slices: Sequence[Sequence[int]], name: str) -> list[list[int]]:
    out = [[int(a), int(b)] for a, b in slices]
    if not out:
        raise ValueError(f"{name} needs slices, e.g. {[list(s) for s in GR1_ACTION_SLICES]}.")
    bad = [s for s in out if not 0 <= s[0] < s[1]]
    if bad:
        raise ValueError(f"{name}: each slice must be [start, stop) with 0 <= start < stop: {bad}.")
    indices = [i for a, b in out for i in range(a, b)]
    if len(set(indices)) != len(indices):
        raise ValueError(f"{name}: the slices {out} pick some action dimension twice.")
    return out


@dataclass
class _SliceStep(ProcessorStep):
    """Shared fields: ``slices`` ([start, stop) pairs, in output order) and ``dim`` (the full width)."""

    slices: list[list[int]] = field(default_factory=list)
    #: Width of the full action vector (the dataset's); None until the config records it.
    dim: int | None = None

    def __post_init__(self) -> None:
        self.slices = _checked_slices(self.slices, self.name)
        self.dim = None if self.dim is None else int(self.dim)
        if self.dim is not None and self.stop > self.dim:
            raise ValueError(
                f"{self.name}: slices reach index {self.stop} but the action has {self.dim} values."
            )

    name = "action step"

    @property
    def width(self) -> int:
        """How many dimensions the slices pick."""
        return sum(b - a for a, b in self.slices)

    @property
    def stop(self) -> int:
        return max(b for _, b in self.slices)

    @property
    def indices(self) -> list[int]:
        return [i for a, b in self.slices for i in range(a, b)]

    def _full_dim(self, given: int) -> int:
        if self.dim is not None and given != self.dim:
            raise ValueError(f"{self.name}: expected a {self.dim}-D action, got {given}-D.")
        if given < self.stop:
            raise ValueError(
                f"{self.name}: slices reach index {self.stop} but the action has only {given} values."
            )
        return given

    def get_config(self) -> dict[str, Any]:
        return {"slices": self.slices, "dim": self.dim}

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        action = transition.get(TransitionKey.ACTION)
        if action is None:  # inference: the preprocessor sees no action
            return transition
        out = dict(transition)
        out[TransitionKey.ACTION] = self.apply(torch.as_tensor(action))
        return out

    def apply(self, values: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def map_dim(self, dim: int) -> int:
        raise NotImplementedError

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        actions = dict(features.get(PipelineFeatureType.ACTION, {}))
        if ACTION in actions:
            ft = actions[ACTION]
            actions[ACTION] = PolicyFeature(
                type=ft.type, shape=(*tuple(ft.shape)[:-1], self.map_dim(ft.shape[-1]))
            )
        return {**features, PipelineFeatureType.ACTION: actions}


@ProcessorStepRegistry.register(name=ACTION_SELECT)
@dataclass
class ActionSelectProcessorStep(_SliceStep):
    """``action[..., start:stop]`` for each ``[start, stop]`` of ``slices``, concatenated in that order.

    E.g. :data:`GR1_ACTION_SLICES`: the 29 GR1 arm, hand and waist dimensions of the 44-D
    action, in StarVLA's RoboCasa evaluator order. :meth:`inverse` is the scatter back.
    """

    name = ACTION_SELECT

    def apply(self, values: torch.Tensor) -> torch.Tensor:
        self._full_dim(values.shape[-1])
        index = torch.tensor(self.indices, device=values.device)
        return values.index_select(-1, index)

    def map_dim(self, dim: int) -> int:
        self._full_dim(dim)
        return self.width

    def inverse(self, fill_value: float = 0.0) -> ActionScatterProcessorStep:
        """The scatter of the selected values back into the ``dim``-wide vector."""
        if self.dim is None:
            raise ValueError(f"{ACTION_SELECT}: the inverse needs the full action width 'dim'.")
        return ActionScatterProcessorStep(slices=self.slices, dim=self.dim, fill_value=fill_value)


@ProcessorStepRegistry.register(name=ACTION_SCATTER)
@dataclass
class ActionScatterProcessorStep(_SliceStep):
    """The inverse of :class:`ActionSelectProcessorStep`: ``[..., width]`` into ``[..., dim]``,
    the selected values at their places, every other dimension ``fill_value``."""

    fill_value: float = 0.0
    name = ACTION_SCATTER

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.dim is None:
            raise ValueError(f"{ACTION_SCATTER} needs 'dim', the width of the full action vector.")
        self.fill_value = float(self.fill_value)

    def apply(self, values: torch.Tensor) -> torch.Tensor:
        if values.shape[-1] != self.width:
            raise ValueError(f"{ACTION_SCATTER}: expected a {self.width}-D action, got {values.shape[-1]}-D.")
        full = values.new_full((*values.shape[:-1], self.dim), self.fill_value)
        full[..., torch.tensor(self.indices, device=values.device)] = values
        return full

    def map_dim(self, dim: int) -> int:
        if dim != self.width:
            raise ValueError(f"{ACTION_SCATTER}: expected a {self.width}-D action, got {dim}-D.")
        return int(self.dim)

    def get_config(self) -> dict[str, Any]:
        return {**super().get_config(), "fill_value": self.fill_value}


# ------------------------------------------------------------------------- config side
def build_action_transforms(
    names: Sequence[str], args: Mapping[str, Mapping[str, Any]] | None = None
) -> list[ActionSelectProcessorStep]:
    """The steps ``names`` (in order), built with ``args[name]``; each must be an action
    selection (a step with an inverse for the postprocessor)."""
    args = dict(args or {})
    unused = sorted(set(args) - set(names))
    if unused:
        raise ValueError(
            f"policy.action_transform_args names {unused}, which policy.action_transforms ({list(names)}) "
            "does not list."
        )
    if len(set(names)) != len(names):
        raise ValueError(f"policy.action_transforms lists a step twice: {list(names)}.")
    steps = []
    for name in names:
        try:
            cls = ProcessorStepRegistry.get(name)
        except KeyError:
            cls = None
        if cls is None or not issubclass(cls, ActionSelectProcessorStep):
            raise ValueError(
                f"policy.action_transforms: {name!r} is not an action selection step with an inverse "
                f"(LayerRoute's: [{ACTION_SELECT!r}])."
            )
        try:
            steps.append(cls(**dict(args.get(name, {}))))
        except TypeError as e:
            raise ValueError(f"policy.action_transform_args[{name!r}]: {e}") from None
    return steps


def resolve_action_features(config: Any) -> None:
    """``config.output_features["action"]`` as the model predicts it, from the dataset's.

    LeRobot's ``make_policy`` sets the action feature from the dataset (or the env): with
    ``action_transforms`` that is the full vector, which the steps map to the model's width;
    the full width is recorded as each step's ``dim`` (``action_transform_args``), so a saved
    config (already the model's width) is left as it is.
    """
    names = list(getattr(config, "action_transforms", None) or [])
    if not names or ACTION not in config.output_features:
        return
    feature = config.output_features[ACTION]
    steps = build_action_transforms(names, config.action_transform_args)
    if all(s.dim is not None for s in steps):
        widths = [s.width for s in steps]
        if feature.shape[-1] == widths[-1] and feature.shape[-1] != steps[0].dim:
            return  # already the model's action
    args = {name: dict(config.action_transform_args.get(name, {})) for name in names}
    for name, step in zip(names, steps, strict=True):
        if step.dim is None:
            step.dim = int(feature.shape[-1])
            args[name]["dim"] = step.dim
        feature = step.transform_features({PipelineFeatureType.ACTION: {ACTION: feature}})[
            PipelineFeatureType.ACTION
        ][ACTION]
    config.action_transform_args = args
    config.output_features = {**config.output_features, ACTION: feature}


def model_action_feature(config: Any, feature: PolicyFeature) -> PolicyFeature:
    """A dataset-space action feature (e.g. one mixture source's) as the model predicts it."""
    names = list(getattr(config, "action_transforms", None) or [])
    for step in build_action_transforms(names, getattr(config, "action_transform_args", None)):
        feature = step.transform_features({PipelineFeatureType.ACTION: {ACTION: feature}})[
            PipelineFeatureType.ACTION
        ][ACTION]
    return feature


def output_action_feature(config: Any, feature: PolicyFeature) -> PolicyFeature:
    """A dataset-space action feature as the postprocessor returns it: the model's (selected)
    action, or the dataset's full vector with ``full_action_output``."""
    return feature if getattr(config, "full_action_output", False) else model_action_feature(config, feature)


def model_action_mask(config: Any, mask: torch.Tensor | None) -> torch.Tensor | None:
    """A mixture's ``action_dim_mask`` (``[B, dataset width]``) in the model's action space."""
    names = list(getattr(config, "action_transforms", None) or [])
    if mask is None or not names:
        return mask
    steps = build_action_transforms(names, config.action_transform_args)
    if steps[0].dim is not None and mask.shape[-1] != steps[0].dim:
        return mask  # already the model's width
    for step in steps:
        mask = step.apply(mask)
    return mask


def action_transform_steps(
    config: Any,
) -> tuple[list[ProcessorStep], list[ProcessorStep], list[ProcessorStep]]:
    """``(preprocessor, before_unnormalize, after_unnormalize)`` steps of the config's action space.

    The preprocessor selects (after normalisation); the postprocessor scatters the model's
    values into the full vector (filler 0: it only keeps the un-normaliser's statistics
    aligned), un-normalises, then selects again, or with ``full_action_output`` scatters into
    a full vector whose unselected dimensions are ``action_fill_value``.
    """
    names = list(getattr(config, "action_transforms", None) or [])
    steps = build_action_transforms(names, config.action_transform_args)
    if not steps:
        return [], [], []
    before = [s.inverse(0.0) for s in reversed(steps)]
    after: list[ProcessorStep] = list(build_action_transforms(names, config.action_transform_args))
    if getattr(config, "full_action_output", False):
        after += [s.inverse(float(config.action_fill_value)) for s in reversed(steps)]
    return list(steps), list(before), after


__all__ = [
    "ACTION_SCATTER",
    "ACTION_SELECT",
    "GR1_ACTION_SLICES",
    "ActionScatterProcessorStep",
    "ActionSelectProcessorStep",
    "action_transform_steps",
    "build_action_transforms",
    "model_action_feature",
    "model_action_mask",
    "output_action_feature",
    "resolve_action_features",
]
