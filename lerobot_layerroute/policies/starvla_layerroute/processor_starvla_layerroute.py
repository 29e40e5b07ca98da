"""Processor pipelines of ``starvla_layerroute`` (LeRobot's default policy steps).

Normalisation (min-max to [-1, 1] for state and action), batching and device moves are
LeRobot's; images and the task string pass through untouched, because the VLM's own
processor (inside the policy) turns them into tokens, so the two can never disagree.
``policy.observation_transforms`` (registered steps, e.g. the RoboCasa-GR1 sine/cosine state)
run right after normalisation, and so do ``policy.action_transforms`` (e.g. RoboCasa-GR1's 29
action dimensions); the postprocessor un-normalises with the dataset's statistics and selects
again (:mod:`..action_transforms`).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from ..action_transforms import action_transform_steps
from ..feature_check import FeatureCheckProcessorStep
from ..normalization import feature_check_features, normalization_steps
from ..observation_transforms import build_observation_transforms
from .configuration_starvla_layerroute import StarVLALayerRouteConfig


def make_starvla_layerroute_pre_post_processors(
    config: StarVLALayerRouteConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    steps = make_default_policy_processor_steps(config, dataset_stats)
    # A training mixture (dataset_meta.source_stats): per-source statistics (policies/normalization.py).
    normalize, unnormalize = normalization_steps(config, dataset_meta, steps.normalize, steps.unnormalize)
    # e.g. RoboCasa-GR1's 29 action dimensions (policy.action_transforms)
    select_actions, scatter_actions, output_actions = action_transform_steps(config)
    return make_policy_processor_pipelines(
        input_steps=[
            steps.rename_observations,
            steps.add_batch_dim,
            FeatureCheckProcessorStep.from_features(
                feature_check_features(config, dataset_meta), config.type
            ),
            normalize,
            # e.g. RoboCasa-GR1's 58-value sine/cosine state (policy.observation_transforms)
            *build_observation_transforms(config.observation_transforms, config.observation_transform_args),
            *select_actions,
            steps.to_device,
        ],
        output_steps=[*scatter_actions, unnormalize, *output_actions, steps.to_cpu],
    )
