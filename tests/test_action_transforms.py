"""The action space as a config choice (issue 20) and training without state (issue 21).

* ``layerroute_action_select`` picks the 29 GR1 action dimensions in StarVLA's RoboCasa
  evaluator order (left_arm, right_arm, left_hand, right_hand, waist); its inverse
  ``layerroute_action_scatter`` puts them back into the 44-D vector.
* The configs map the dataset's 44-D action feature to the model's 29 (once), both
  processors select the normalised target and un-normalise the 29 outputs with the
  selected dimensions' own statistics.
* ``use_state=false``: no ``observation.state`` in the config, a prompt without state
  (pi0.5), a model without a state encoder (StarVLA).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature

from lerobot_layerroute.policies.action_transforms import (
    ACTION_SELECT,
    GR1_ACTION_SLICES,
    ActionScatterProcessorStep,
    ActionSelectProcessorStep,
    model_action_feature,
    model_action_mask,
)
from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import PI05LayerRouteConfig
from lerobot_layerroute.policies.pi05_layerroute.processor_pi05_layerroute import (
    make_pi05_layerroute_pre_post_processors,
)
from lerobot_layerroute.policies.starvla_layerroute.configuration_starvla_layerroute import (
    StarVLALayerRouteConfig,
)
from lerobot_layerroute.policies.starvla_layerroute.processor_starvla_layerroute import (
    make_starvla_layerroute_pre_post_processors,
)

GR1, SELECTED, CHUNK = 44, 29, 4
CAM = "observation.images.ego_view"
SLICES = [list(s) for s in GR1_ACTION_SLICES]
#: The evaluator's order, written out: left_arm 0:7, right_arm 22:29, left_hand 7:13,
#: right_hand 29:35, waist 41:44 of the 44-D GR1 vector (meta/modality.json).
EVALUATOR_ORDER = [*range(0, 7), *range(22, 29), *range(7, 13), *range(29, 35), *range(41, 44)]
SELECT_ARGS = {
    "action_transforms": [ACTION_SELECT],
    "action_transform_args": {ACTION_SELECT: {"slices": SLICES}},
}


def _action(dim: int) -> dict[str, PolicyFeature]:
    return {"action": PolicyFeature(FeatureType.ACTION, (dim,))}


# ------------------------------------------------------------------------- the steps
def test_select_puts_left_arm_first_and_waist_last():
    step = ActionSelectProcessorStep(slices=SLICES)
    x = torch.arange(GR1, dtype=torch.float32).expand(2, CHUNK, GR1)
    out = step.apply(x)
    assert out.shape == (2, CHUNK, SELECTED)
    assert out[0, 0].tolist() == [float(i) for i in EVALUATOR_ORDER]
    assert out[0, 0, :7].tolist() == [0, 1, 2, 3, 4, 5, 6]  # left_arm first
    assert out[0, 0, 7:14].tolist() == [22, 23, 24, 25, 26, 27, 28]  # then right_arm
    assert out[0, 0, -3:].tolist() == [41, 42, 43]  # waist last
    features = {PipelineFeatureType.ACTION: _action(GR1)}
    assert step.transform_features(features)[PipelineFeatureType.ACTION]["action"].shape == (SELECTED,)
    with pytest.raises(ValueError, match="only 40 values"):
        step.apply(torch.zeros(2, 40))
    with pytest.raises(ValueError, match="twice"):
        ActionSelectProcessorStep(slices=[[0, 7], [5, 9]])


def test_scatter_is_the_inverse_with_a_documented_fill():
    select = ActionSelectProcessorStep(slices=SLICES, dim=GR1)
    scatter = select.inverse(fill_value=-7.0)
    assert isinstance(scatter, ActionScatterProcessorStep)
    assert scatter.get_config() == {"slices": SLICES, "dim": GR1, "fill_value": -7.0}
    x = torch.randn(3, CHUNK, GR1)
    full = scatter.apply(select.apply(x))
    assert full.shape == x.shape
    torch.testing.assert_close(full[..., EVALUATOR_ORDER], x[..., EVALUATOR_ORDER])
    others = [i for i in range(GR1) if i not in EVALUATOR_ORDER]
    assert len(others) == GR1 - SELECTED and (full[..., others] == -7.0).all()  # legs and neck
    features = {PipelineFeatureType.ACTION: _action(SELECTED)}
    assert scatter.transform_features(features)[PipelineFeatureType.ACTION]["action"].shape == (GR1,)
    with pytest.raises(ValueError, match="expected a 29-D action"):
        scatter.apply(torch.zeros(1, GR1))
    with pytest.raises(ValueError, match="needs 'dim'"):
        ActionScatterProcessorStep(slices=SLICES)


# ------------------------------------------------------------------------ the configs
def _starvla(**kwargs) -> StarVLALayerRouteConfig:
    return StarVLALayerRouteConfig(
        preset="tiny",
        device="cpu",
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        normalization_mapping={
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        },
        input_features={
            CAM: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
            "observation.state": PolicyFeature(FeatureType.STATE, (GR1,)),
        },
        output_features=_action(GR1),
        **kwargs,
    )


def test_config_maps_the_dataset_action_to_the_model_action_once(tmp_path):
    config = _starvla(**SELECT_ARGS)
    assert config.output_features["action"].shape == (SELECTED,)
    assert config.action_transform_args[ACTION_SELECT]["dim"] == GR1  # recorded for the inverse
    config.validate_features()  # a second mapping leaves it alone
    assert config.output_features["action"].shape == (SELECTED,)
    config.output_features = _action(GR1)  # what make_policy sets from the dataset / env
    config.validate_features()
    assert config.output_features["action"].shape == (SELECTED,)

    config._save_pretrained(tmp_path)
    loaded = StarVLALayerRouteConfig.from_pretrained(tmp_path)
    assert loaded.output_features["action"].shape == (SELECTED,)  # the saved config's action is 29-D
    assert model_action_feature(loaded, PolicyFeature(FeatureType.ACTION, (GR1,))).shape == (SELECTED,)
    mask = torch.zeros(2, GR1, dtype=torch.bool)
    mask[:, 41:] = True  # the waist only
    assert model_action_mask(loaded, mask).nonzero()[:, 1].unique().tolist() == [26, 27, 28]

    with pytest.raises(ValueError, match="not an action selection step"):
        _starvla(action_transforms=["layerroute_state_select"])
    with pytest.raises(ValueError, match="does not list"):
        _starvla(action_transform_args={ACTION_SELECT: {"slices": SLICES}})
    with pytest.raises(ValueError, match="expected a 44-D action, got 40-D"):
        StarVLALayerRouteConfig(
            preset="tiny",
            output_features=_action(40),
            action_transforms=[ACTION_SELECT],
            action_transform_args={ACTION_SELECT: {"slices": SLICES, "dim": GR1}},
        )


def _stats(dim: int) -> dict[str, dict[str, np.ndarray]]:
    rng = np.random.default_rng(4)
    lo = rng.uniform(-3.0, -1.0, dim).astype(np.float32)
    hi = rng.uniform(1.0, 3.0, dim).astype(np.float32)
    block = {"min": lo, "max": hi, "q01": lo * 0.9, "q99": hi * 0.9, "mean": (lo + hi) / 2, "std": hi - lo}
    return {"observation.state": dict(block), "action": dict(block)}


@pytest.mark.parametrize("full", [False, True], ids=["selected", "full_action_output"])
def test_starvla_processors_select_the_target_and_unnormalise_the_29(full):
    config = _starvla(**SELECT_ARGS, full_action_output=full, action_fill_value=0.5)
    stats = _stats(GR1)
    pre, post = make_starvla_layerroute_pre_post_processors(config, stats)
    g = torch.Generator().manual_seed(0)
    lo, hi = torch.from_numpy(stats["action"]["min"]), torch.from_numpy(stats["action"]["max"])
    raw = lo + (hi - lo) * torch.rand(2, CHUNK, GR1, generator=g)
    batch = {
        CAM: torch.rand(2, 3, 32, 32, generator=g),
        "observation.state": torch.rand(2, GR1, generator=g),
        "action": raw.clone(),
        "task": ["pick", "place"],
    }
    target = pre(batch)["action"]
    assert target.shape == (2, CHUNK, SELECTED)
    # The selected dimensions normalised by their own statistics (min-max to [-1, 1]).
    idx = EVALUATOR_ORDER
    torch.testing.assert_close(target, 2 * (raw[..., idx] - lo[idx]) / (hi[idx] - lo[idx]) - 1)
    out = post(target)  # a model predicting exactly the target
    if not full:
        assert out.shape == (2, CHUNK, SELECTED)
        torch.testing.assert_close(out, raw[..., idx], atol=1e-5, rtol=0)
        torch.testing.assert_close(out[..., :7], raw[..., 0:7], atol=1e-5, rtol=0)  # left_arm first
        torch.testing.assert_close(out[..., -3:], raw[..., 41:44], atol=1e-5, rtol=0)  # waist last
    else:
        assert out.shape == (2, CHUNK, GR1)
        torch.testing.assert_close(out[..., idx], raw[..., idx], atol=1e-5, rtol=0)
        others = [i for i in range(GR1) if i not in idx]
        assert (out[..., others] == 0.5).all()


# --------------------------------------------------------------------- without state
def _pi05(tokenizer_dir, **kwargs) -> PI05LayerRouteConfig:
    return PI05LayerRouteConfig(
        preset="tiny",
        device="cpu",
        tokenizer_name=str(tokenizer_dir),
        tokenizer_max_length=48,
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        input_features={
            CAM: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
            "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
        },
        output_features=_action(7),
        **kwargs,
    )


def test_pi05_without_state_has_no_state_feature_and_no_state_in_the_prompt(tiny_tokenizer_dir):
    from lerobot.processor import TokenizerProcessorStep

    from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy

    config = _pi05(tiny_tokenizer_dir, use_state=False)
    assert "observation.state" not in config.input_features
    config.validate_features()  # LeRobot's pi0.5 adds a state feature; ours takes it out again
    assert "observation.state" not in config.input_features
    stats = _stats(8)
    stats["action"] = {k: v[:7] for k, v in stats["action"].items()}
    pre, post = make_pi05_layerroute_pre_post_processors(config, stats)
    tasks = ["Pick up the red cube.", "Place the cube in the blue bowl."]
    observation = {CAM: torch.rand(2, 3, 32, 32), "task": tasks}  # no state, as StarVLA's SimplerEnv client
    out = pre(dict(observation))
    tokenizer = TokenizerProcessorStep(
        tokenizer_name=str(tiny_tokenizer_dir), max_length=48, padding_side="right", padding="max_length"
    )
    expected = tokenizer.input_tokenizer(
        [f"Task: {t};\nAction: " for t in tasks],
        max_length=48,
        padding="max_length",
        truncation=True,
        return_tensors="pt",
    )
    assert torch.equal(out["observation.language.tokens"], expected["input_ids"])
    policy = PI05LayerRoutePolicy(config)
    action = post(policy.select_action(out))
    assert action.shape == (2, 7) and torch.isfinite(action).all()

    with pytest.raises(ValueError, match="use_state=false"):
        _pi05(
            tiny_tokenizer_dir,
            use_state=False,
            observation_transforms=["layerroute_state_select"],
            observation_transform_args={"layerroute_state_select": {"slices": [[0, 4]]}},
        )


def test_starvla_without_state_trains_and_acts_without_state(tiny_qwen_vl_dir):
    from lerobot_layerroute.policies.starvla_layerroute.modeling_starvla_layerroute import (
        StarVLALayerRoutePolicy,
    )

    config = _starvla(use_state=False, tokenizer_name=str(tiny_qwen_vl_dir), repeated_diffusion_steps=1)
    assert "observation.state" not in config.input_features
    torch.manual_seed(0)
    policy = StarVLALayerRoutePolicy(config)
    assert policy.model.head.state_encoder is None
    pre, post = make_starvla_layerroute_pre_post_processors(config, _stats(GR1))
    batch = {
        CAM: torch.rand(2, 3, 32, 32),
        "action": torch.rand(2, CHUNK, GR1),
        "task": ["Pick up the red cube.", "Place the cube in the blue bowl."],
    }
    loss, _ = policy.forward(pre(dict(batch)))
    assert torch.isfinite(loss)
    del batch["action"]
    action = post(policy.select_action(pre(batch)))
    assert action.shape == (2, GR1) and torch.isfinite(action).all()
