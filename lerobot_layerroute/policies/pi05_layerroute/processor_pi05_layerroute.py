"""Processor pipelines of ``pi05_layerroute``: LeRobot's pi0.5 pipeline, composed anew.

Same steps and order as ``make_pi05_pre_post_processors`` (rename, batch, relative
actions, normalize, state discretisation into the prompt, tokenize, device), with the
tokenizer taken from ``policy.tokenizer_name`` (hub id or local directory) and a
vocabulary check against the model's embedding table. ``policy.observation_transforms``
(registered steps, e.g. picking RoboCasa-GR1's 29 joints) run between normalisation and the
state discretisation; the state is not padded (the prompt holds one token per state value),
only the action target is, to ``max_action_dim``, by the policy. ``policy.action_transforms``
(e.g. RoboCasa-GR1's 29 action dimensions) select the action target after normalisation, and
the postprocessor un-normalises with the dataset's statistics and selects again
(:mod:`..action_transforms`). With ``policy.use_state=false`` the prompt has no state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    RelativeActionsProcessorStep,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)
from lerobot.utils.constants import OBS_STATE

from ..action_transforms import action_transform_steps
from ..feature_check import FeatureCheckProcessorStep
from ..normalization import feature_check_features, mixture_sources, normalization_steps
from ..observation_transforms import build_observation_transforms
from .configuration_pi05_layerroute import PI05LayerRouteConfig


@ProcessorStepRegistry.register(name="pi05_layerroute_prepare_state_tokenizer_processor_step")
@dataclass
class PI05LayerRoutePrepareStateStep(Pi05PrepareStateTokenizerProcessorStep):
    """LeRobot's pi0.5 state-into-prompt step, with errors that name the missing key.

    ``use_state=False`` (``policy.use_state``): the prompt is ``"Task: <task>;\nAction: "``,
    pi0.5's prompt without its ``State:`` part, and any state in the observation is ignored.
    """

    use_state: bool = True

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        observation = transition.get(TransitionKey.OBSERVATION) or {}
        if not self.use_state:
            return self._prompt_without_state(transition)
        if observation.get(OBS_STATE) is None:
            raise KeyError(
                f"pi05_layerroute needs '{OBS_STATE}' in the observation (it is discretised into the "
                f"prompt); keys present: {sorted(observation)}."
            )
        complementary = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        if complementary.get(self.task_key) is None:
            raise KeyError(
                f"pi05_layerroute needs the task string '{self.task_key}' in the batch "
                "(LeRobot datasets provide it as 'task')."
            )
        return super().__call__(transition)

    def _prompt_without_state(self, transition: EnvTransition) -> EnvTransition:
        complementary = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        tasks = complementary.get(self.task_key)
        if tasks is None:
            raise KeyError(f"pi05_layerroute needs the task string '{self.task_key}' in the batch.")
        tasks = [tasks] if isinstance(tasks, str) else list(tasks)
        complementary[self.task_key] = [
            f"Task: {t.strip().replace('_', ' ').replace(chr(10), ' ')};\nAction: " for t in tasks
        ]
        out = dict(transition)
        out[TransitionKey.COMPLEMENTARY_DATA] = complementary
        return out

    def get_config(self) -> dict[str, Any]:
        return {"max_state_dim": self.max_state_dim, "task_key": self.task_key, "use_state": self.use_state}


def make_tokenizer_step(config: PI05LayerRouteConfig) -> TokenizerProcessorStep:
    step = TokenizerProcessorStep(
        tokenizer_name=config.tokenizer_name,
        max_length=config.tokenizer_max_length,
        padding_side="right",
        padding="max_length",
    )
    vocab = len(step.input_tokenizer)
    limit = config.backbone_spec.vocab_size
    if vocab > limit:
        raise ValueError(
            f"Tokenizer {config.tokenizer_name!r} has {vocab} tokens but the {config.preset!r} preset embeds "
            f"only {limit}; use a tokenizer that fits the preset."
        )
    return step


def make_pi05_layerroute_pre_post_processors(
    config: PI05LayerRouteConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    relative_step = RelativeActionsProcessorStep(
        enabled=config.use_relative_actions,
        exclude_joints=list(config.relative_exclude_joints),
        action_names=config.action_feature_names,
    )
    steps = make_default_policy_processor_steps(config, dataset_stats)
    # A training mixture (dataset_meta.source_stats): per-source statistics (policies/normalization.py).
    normalize, unnormalize = normalization_steps(config, dataset_meta, steps.normalize, steps.unnormalize)
    if mixture_sources(dataset_meta) and config.use_relative_actions:
        raise ValueError(
            "policy.use_relative_actions is not supported with --dataset.mixture (frames are "
            "normalised per source before the relative-action step would run)."
        )
    # e.g. RoboCasa-GR1's 29 action dimensions (policy.action_transforms)
    select_actions, scatter_actions, output_actions = action_transform_steps(config)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        FeatureCheckProcessorStep.from_features(feature_check_features(config, dataset_meta), config.type),
        relative_step,
        normalize,  # before the state step: it discretises the normalised state
        # e.g. RoboCasa-GR1's 29 joints out of 44 (policy.observation_transforms)
        *build_observation_transforms(config.observation_transforms, config.observation_transform_args),
        *select_actions,
        PI05LayerRoutePrepareStateStep(max_state_dim=config.max_state_dim, use_state=config.use_state),
        make_tokenizer_step(config),
        steps.to_device,
    ]
    output_steps: list[ProcessorStep] = [
        *scatter_actions,  # the model's actions into the dataset's vector, for its statistics
        unnormalize,
        AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative_step),
        *output_actions,
        steps.to_cpu,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
