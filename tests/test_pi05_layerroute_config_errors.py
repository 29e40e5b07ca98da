"""Bad configuration and bad input get clear errors that name the problem."""

from __future__ import annotations

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from pi05_utils import make_batch, tiny_config, tiny_policy

from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import PI05LayerRouteConfig
from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy
from lerobot_layerroute.routing import RoutingConfig


def test_vlm_layer_outside_the_backbone_depth():
    with pytest.raises(ValueError, match=r"routing\.vlm_layers.*\[18\].*0\.\.17"):
        PI05LayerRouteConfig(routing=RoutingConfig(vlm_layers=[2, 5, 18]))


def test_action_memory_layer_outside_the_expert_depth():
    with pytest.raises(ValueError, match=r"routing\.action_memory_layers.*\[6\].*0\.\.5"):
        PI05LayerRouteConfig(preset="tiny", routing=RoutingConfig(action_memory_layers=[1, 6]))


def test_empty_candidate_set():
    config = RoutingConfig(vlm_layers=[])
    with pytest.raises(ValueError, match="empty"):
        config.validate_layers(vlm_depth=18, action_depth=18)


def test_unknown_route_name():
    with pytest.raises(ValueError, match=r"routing\.route='sideways'.*current.*static_mixture"):
        PI05LayerRouteConfig(routing=RoutingConfig(route="sideways"))


def test_unknown_preset():
    with pytest.raises(ValueError, match=r"policy\.preset='huge'.*full.*tiny"):
        PI05LayerRouteConfig(preset="huge")


def test_action_dimension_larger_than_max_action_dim():
    config = tiny_config()
    config.output_features["action"] = PolicyFeature(FeatureType.ACTION, (40,))
    with pytest.raises(ValueError, match=r"action dimension 40 is larger than policy\.max_action_dim=32"):
        PI05LayerRoutePolicy(config)


def test_missing_camera_key_names_the_camera():
    policy = tiny_policy()
    batch = make_batch()
    del batch["observation.images.wrist"]
    with pytest.raises(KeyError, match=r"observation\.images\.wrist"):
        policy.predict_action_chunk(batch)


def test_missing_state_in_the_processor_names_the_key(tiny_tokenizer_dir):
    from lerobot_layerroute.policies.pi05_layerroute.processor_pi05_layerroute import (
        make_pi05_layerroute_pre_post_processors,
    )

    config = tiny_config()
    config.tokenizer_name = str(tiny_tokenizer_dir)
    pre, _ = make_pi05_layerroute_pre_post_processors(config, dataset_stats=None)
    sample = {
        "observation.images.top": torch.rand(3, 56, 56),
        "observation.images.wrist": torch.rand(3, 56, 56),
        "task": "pick the cube",
    }
    from lerobot_layerroute.policies.feature_check import FeatureMismatchError

    # The preprocessor's first step (the feature check) names the key before anything reads it.
    with pytest.raises(
        FeatureMismatchError, match=r"observation\.state: the checkpoint expects \(\d+,\), the env has no"
    ):
        pre(sample)


def test_processor_tokenizes_with_a_local_tokenizer(tiny_tokenizer_dir):
    from lerobot_layerroute.policies.pi05_layerroute.processor_pi05_layerroute import (
        make_pi05_layerroute_pre_post_processors,
    )

    config = tiny_config()
    config.tokenizer_name = str(tiny_tokenizer_dir)
    config.tokenizer_max_length = 32
    pre, post = make_pi05_layerroute_pre_post_processors(config, dataset_stats=None)
    sample = {
        "observation.images.top": torch.rand(3, 56, 56),
        "observation.images.wrist": torch.rand(3, 56, 56),
        "observation.state": torch.zeros(4),
        "task": "pick the cube",
    }
    out = pre(sample)
    tokens = out["observation.language.tokens"]
    assert tokens.shape == (1, 32) and out["observation.language.attention_mask"].sum() > 5
    policy = tiny_policy()
    actions = post(policy.predict_action_chunk({**out, **{k: v for k, v in out.items()}}))
    assert actions.shape == (1, config.chunk_size, 3)


def test_tokenizer_larger_than_the_preset_vocabulary(tiny_tokenizer_dir, monkeypatch):
    from lerobot_layerroute.policies.pi05_layerroute import processor_pi05_layerroute as proc
    from lerobot_layerroute.policies.pi05_layerroute.presets import PI05_PRESETS, PI05BackboneSpec

    small = PI05BackboneSpec(**{**PI05_PRESETS["tiny"].__dict__, "vocab_size": 8})
    monkeypatch.setitem(PI05_PRESETS, "tiny", small)
    config = tiny_config()
    config.tokenizer_name = str(tiny_tokenizer_dir)
    with pytest.raises(ValueError, match=r"tokens but the 'tiny' preset embeds only 8"):
        proc.make_tokenizer_step(config)
