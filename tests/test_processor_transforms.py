"""The RoboCasa-GR1 state transforms of both policies (App. "Cross-benchmark execution").

* StarVLA-pi: ``layerroute_joint_sincos``, 29 joint angles to 58 sines and cosines (checked
  against numpy, inverted with atan2, saved and loaded with the processor, and seen by the
  model as a 58-value state).
* pi0.5: ``layerroute_state_select`` picks the 29 joints out of the 44-value GR1 state after
  normalisation; pi0.5's own step discretises them into the prompt (29 state tokens, no
  padding), and only the action target is padded, to ``max_action_dim`` = 32.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import TransitionKey
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
from lerobot.processor import TokenizerProcessorStep
from lerobot.processor.converters import create_transition

from lerobot_layerroute.policies.observation_transforms import (
    GR1_ARMS_WAIST_GROUPS,
    GR1_ARMS_WAIST_SLICES,
    JOINT_SINCOS,
    STATE_SELECT,
    JointSinCosProcessorStep,
    StateSelectProcessorStep,
    joint_sincos,
    joint_sincos_inverse,
)
from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import PI05LayerRouteConfig
from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy
from lerobot_layerroute.policies.pi05_layerroute.processor_pi05_layerroute import (
    make_pi05_layerroute_pre_post_processors,
)
from lerobot_layerroute.policies.starvla_layerroute.configuration_starvla_layerroute import (
    StarVLALayerRouteConfig,
)
from lerobot_layerroute.policies.starvla_layerroute.processor_starvla_layerroute import (
    make_starvla_layerroute_pre_post_processors,
)

GR1_RAW_STATE, GR1_JOINTS, GR1_ACTION, CHUNK = 44, 29, 29, 4
CAM = "observation.images.top"
GR1_SLICES = [list(s) for s in GR1_ARMS_WAIST_SLICES]
RAW_STATE = {"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ACTION": "MIN_MAX"}


def _angles(shape, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-np.pi, np.pi, size=shape).astype(np.float32)


# ------------------------------------------------------------ sine/cosine
def test_sincos_equals_hand_computed_values():
    x = np.array([[0.0, np.pi / 2, -np.pi / 6]], dtype=np.float32)
    out = joint_sincos(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(out, [[0.0, 1.0, -0.5, 1.0, 0.0, np.sqrt(3) / 2]], atol=1e-6)

    state = _angles((2, 3, GR1_JOINTS))  # [batch, time, joints]
    flat = joint_sincos(torch.from_numpy(state)).numpy()
    assert flat.shape == (2, 3, 58)
    np.testing.assert_allclose(flat, np.concatenate([np.sin(state), np.cos(state)], -1), atol=1e-6)

    # The upstream GR1 layout: [sin, cos] per joint group (left/right arm, left/right hand, waist).
    grouped = joint_sincos(torch.from_numpy(state), GR1_ARMS_WAIST_GROUPS).numpy()
    bounds = np.cumsum([0, *GR1_ARMS_WAIST_GROUPS])
    expected = np.concatenate(
        [f(state[..., a:b]) for a, b in itertools.pairwise(bounds) for f in (np.sin, np.cos)], -1
    )
    np.testing.assert_allclose(grouped, expected, atol=1e-6)
    with pytest.raises(ValueError, match="sum to 28"):
        joint_sincos(torch.from_numpy(state), [7, 7, 6, 6, 2])


@pytest.mark.parametrize("groups", [None, list(GR1_ARMS_WAIST_GROUPS)])
def test_sincos_inverse_round_trips(groups):
    state = torch.from_numpy(_angles((5, GR1_JOINTS), seed=1)).double()
    step = JointSinCosProcessorStep(groups=groups)
    back = step.inverse(joint_sincos(state, groups))
    torch.testing.assert_close(back, state, atol=1e-12, rtol=0)
    # Outside (-pi, pi] the angle comes back modulo 2 pi.
    wrapped = joint_sincos_inverse(joint_sincos(state + 4 * np.pi, groups), groups)
    torch.testing.assert_close(wrapped, state, atol=1e-9, rtol=0)
    with pytest.raises(ValueError, match="odd"):
        joint_sincos_inverse(torch.zeros(2, 57))


def test_steps_change_the_state_feature_the_model_sees():
    features = {
        PipelineFeatureType.OBSERVATION: {
            "observation.state": PolicyFeature(FeatureType.STATE, (GR1_RAW_STATE,))
        },
        PipelineFeatureType.ACTION: {},
    }
    selected = StateSelectProcessorStep(slices=GR1_SLICES).transform_features(features)
    assert selected[PipelineFeatureType.OBSERVATION]["observation.state"].shape == (GR1_JOINTS,)
    both = JointSinCosProcessorStep(groups=list(GR1_ARMS_WAIST_GROUPS)).transform_features(selected)
    assert both[PipelineFeatureType.OBSERVATION]["observation.state"].shape == (58,)
    with pytest.raises(ValueError, match="only 20 values"):
        StateSelectProcessorStep(slices=GR1_SLICES).transform_features(
            {PipelineFeatureType.OBSERVATION: {"observation.state": PolicyFeature(FeatureType.STATE, (20,))}}
        )

    config = starvla_config()
    assert config.input_features["observation.state"].shape == (GR1_JOINTS,)  # what the preprocessor gets
    assert config.model_input_features["observation.state"].shape == (58,)  # what the network gets
    assert config.model_input_features[CAM] == config.input_features[CAM]


def test_transforms_are_chosen_by_config_and_checked():
    with pytest.raises(ValueError, match="not a registered processor step"):
        StarVLALayerRouteConfig(preset="tiny", observation_transforms=["layerroute_sin_cos"])
    with pytest.raises(ValueError, match="does not list"):
        StarVLALayerRouteConfig(preset="tiny", observation_transform_args={JOINT_SINCOS: {"groups": [29]}})
    with pytest.raises(
        ValueError, match="STATE to IDENTITY"
    ):  # sin/cos of raw angles, not of normalised ones
        StarVLALayerRouteConfig(preset="tiny", observation_transforms=[JOINT_SINCOS])
    with pytest.raises(ValueError, match="unexpected keyword"):
        PI05LayerRouteConfig(
            preset="tiny",
            observation_transforms=[STATE_SELECT],
            observation_transform_args={STATE_SELECT: {"x": 1}},
        )


# --------------------------------------------------------------- StarVLA
def starvla_config(**kwargs) -> StarVLALayerRouteConfig:
    return StarVLALayerRouteConfig(
        preset="tiny",
        device="cpu",
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        normalization_mapping={k: NormalizationMode(v) for k, v in RAW_STATE.items()},
        observation_transforms=[JOINT_SINCOS],
        observation_transform_args={JOINT_SINCOS: {"groups": list(GR1_ARMS_WAIST_GROUPS)}},
        input_features={
            CAM: PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
            "observation.state": PolicyFeature(FeatureType.STATE, (GR1_JOINTS,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (GR1_ACTION,))},
        **kwargs,
    )


def _stats(state_dim: int, action_dim: int) -> dict[str, dict[str, np.ndarray]]:
    rng = np.random.default_rng(3)

    def block(dim):
        # Ranges that hold every test value (angles in [-pi, pi]): all bins in 0..255.
        lo = rng.uniform(-4.0, -3.6, dim).astype(np.float32)
        hi = rng.uniform(3.6, 4.0, dim).astype(np.float32)
        return {"min": lo, "max": hi, "q01": lo * 0.9, "q99": hi * 0.9, "mean": (lo + hi) / 2, "std": hi - lo}

    return {"observation.state": block(state_dim), "action": block(action_dim)}


def _raw_batch(state_dim: int, action_dim: int, batch: int = 2) -> dict:
    g = torch.Generator().manual_seed(5)
    return {
        CAM: torch.rand(batch, 3, 64, 64, generator=g),
        "observation.state": torch.from_numpy(_angles((batch, state_dim), seed=2)),
        "action": torch.rand(batch, CHUNK, action_dim, generator=g) * 2 - 1,
        "task": ["pick the cube", "open the drawer and put the cube inside"][:batch],
    }


def test_starvla_sincos_survives_processor_save_and_load(tmp_path):
    config = starvla_config()
    pre, post = make_starvla_layerroute_pre_post_processors(config, _stats(GR1_JOINTS, GR1_ACTION))
    raw = _raw_batch(GR1_JOINTS, GR1_ACTION)
    out = pre(dict(raw))
    expected = joint_sincos(raw["observation.state"], GR1_ARMS_WAIST_GROUPS)
    torch.testing.assert_close(out["observation.state"], expected)  # raw angles: the state is not normalised

    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded, _ = make_pre_post_processors(config, pretrained_path=str(tmp_path))
    steps = [s for s in loaded.steps if isinstance(s, JointSinCosProcessorStep)]
    assert len(steps) == 1 and steps[0].get_config() == {
        "key": "observation.state",
        "groups": [7, 7, 6, 6, 3],
    }
    again = loaded(dict(raw))
    for key in ("observation.state", "action", CAM):
        torch.testing.assert_close(again[key], out[key])


def test_starvla_model_takes_the_58_value_state(tiny_qwen_vl_dir):
    from lerobot_layerroute.policies.starvla_layerroute.modeling_starvla_layerroute import (
        StarVLALayerRoutePolicy,
    )

    config = starvla_config(tokenizer_name=str(tiny_qwen_vl_dir))
    torch.manual_seed(0)
    policy = StarVLALayerRoutePolicy(config)
    first = next(m for m in policy.model.head.state_encoder.modules() if isinstance(m, torch.nn.Linear))
    assert first.in_features == 58
    pre, _ = make_starvla_layerroute_pre_post_processors(config, _stats(GR1_JOINTS, GR1_ACTION))
    loss, _ = policy.forward(pre(_raw_batch(GR1_JOINTS, GR1_ACTION)))
    assert torch.isfinite(loss)


# ----------------------------------------------------------------- pi0.5
def pi05_config(tokenizer_dir, **kwargs) -> PI05LayerRouteConfig:
    return PI05LayerRouteConfig(
        preset="tiny",
        device="cpu",
        tokenizer_name=str(tokenizer_dir),
        tokenizer_max_length=96,
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        input_features={
            CAM: PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
            "observation.state": PolicyFeature(FeatureType.STATE, (GR1_RAW_STATE,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (GR1_ACTION,))},
        **kwargs,
    )


GR1_PI05 = {
    "observation_transforms": [STATE_SELECT],
    "observation_transform_args": {STATE_SELECT: {"slices": GR1_SLICES}},
}


def test_pi05_discretises_the_29_joints_into_the_prompt_and_pads_only_the_action(tiny_tokenizer_dir):
    config = pi05_config(tiny_tokenizer_dir, **GR1_PI05)
    assert config.max_state_dim == config.max_action_dim == 32
    stats = _stats(GR1_RAW_STATE, GR1_ACTION)
    pre, _ = make_pi05_layerroute_pre_post_processors(config, stats)
    raw = _raw_batch(GR1_RAW_STATE, GR1_ACTION)
    out = pre(dict(raw))

    # Independently: pi0.5's quantile normalisation, the GR1 joints, 256 bins (numpy).
    state = raw["observation.state"].numpy()
    q01, q99 = stats["observation.state"]["q01"], stats["observation.state"]["q99"]
    normalised = 2 * (state - q01) / (q99 - q01) - 1
    joints = np.concatenate([normalised[:, a:b] for a, b in GR1_SLICES], axis=1)
    assert joints.shape == (2, GR1_JOINTS)
    bins = np.digitize(joints, bins=np.linspace(-1, 1, 256 + 1)[:-1]) - 1
    assert bins.min() >= 0 and bins.max() <= 255 and len(set(bins.flatten().tolist())) > 20
    prompts = [
        f"Task: {task}, State: {' '.join(map(str, row))};\nAction: "
        for task, row in zip(raw["task"], bins, strict=True)
    ]
    tokenizer = TokenizerProcessorStep(
        tokenizer_name=str(tiny_tokenizer_dir), max_length=96, padding_side="right", padding="max_length"
    )
    expected = tokenizer.input_tokenizer(
        prompts, max_length=96, padding="max_length", truncation=True, return_tensors="pt"
    )
    assert torch.equal(out["observation.language.tokens"], expected["input_ids"])
    assert torch.equal(out["observation.language.attention_mask"].bool(), expected["attention_mask"].bool())
    # 29 state tokens (the state is not padded to 32): each bin is one token of the tiny vocabulary.
    vocab = tokenizer.input_tokenizer
    for i, row in enumerate(bins):
        pieces = vocab.convert_ids_to_tokens(out["observation.language.tokens"][i].tolist())
        start = pieces.index("State") + 2  # after "State", ":"
        assert pieces[start : pieces.index(";")] == [str(b) for b in row]

    # ... and exactly what LeRobot's own pi0.5 step makes of those 29 normalised values.
    transition = create_transition(
        observation={"observation.state": torch.from_numpy(joints)},
        complementary_data={"task": list(raw["task"])},
    )
    lerobot_prompt = Pi05PrepareStateTokenizerProcessorStep(max_state_dim=32)(transition)
    assert lerobot_prompt[TransitionKey.COMPLEMENTARY_DATA]["task"] == prompts
    assert out["observation.state"].shape == (2, GR1_JOINTS)

    # The action target is padded to max_action_dim = 32, and nothing else is.
    policy = PI05LayerRoutePolicy(config)
    padded = policy.prepare_action(out)
    assert padded.shape == (2, CHUNK, 32)
    torch.testing.assert_close(padded[..., :GR1_ACTION], out["action"])
    assert not padded[..., GR1_ACTION:].any()
    loss, _ = policy.forward(out)
    assert torch.isfinite(loss)


def test_pi05_without_the_selection_rejects_the_44_value_state(tiny_tokenizer_dir):
    with pytest.raises(ValueError, match=r"44 is larger than policy\.max_state_dim=32"):
        PI05LayerRoutePolicy(pi05_config(tiny_tokenizer_dir))
