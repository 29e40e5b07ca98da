"""``--state-encoding sincos``: StarVLA's RoboCasa-GR1 client state for a checkpoint of raw joints.

StarVLA's ``PolicyWarper`` (``lerobot_layerroute.fixtures.starvla_clients``) sends per part the sine
and cosine of left_arm, right_arm, left_hand, right_hand, waist; pi05_layerroute's GR1 checkpoint
selects those 29 raw joints out of the 44-value state. The server decodes the 58 values back into
the 44 slots the checkpoint's preprocessor takes (the others 0), and refuses what is no such encoding.
"""

from __future__ import annotations

import numpy as np
import pytest
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_layerroute.fixtures.starvla_clients import PolicyWarper
from lerobot_layerroute.policies.observation_transforms import GR1_ARMS_WAIST_SLICES, STATE_SELECT
from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import PI05LayerRouteConfig
from lerobot_layerroute.serving.inputs import InputOptions
from lerobot_layerroute.serving.policy import MalformedObservationError, StateDecoder

PARTS = {"left_arm": 7, "right_arm": 7, "left_hand": 6, "right_hand": 6, "waist": 3}


def _pi05_gr1_config() -> PI05LayerRouteConfig:
    return PI05LayerRouteConfig(
        preset="tiny",
        device="cpu",
        observation_transforms=[STATE_SELECT],
        observation_transform_args={STATE_SELECT: {"slices": [list(s) for s in GR1_ARMS_WAIST_SLICES]}},
        input_features={
            "observation.images.ego_view": PolicyFeature(FeatureType.VISUAL, (3, 56, 56)),
            "observation.state": PolicyFeature(FeatureType.STATE, (44,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (29,))},
    )


def test_the_policy_warpers_sines_and_cosines_decode_into_the_selected_joints():
    rng = np.random.default_rng(3)
    parts = {k: rng.uniform(-3.0, 3.0, (1, d)) for k, d in PARTS.items()}
    sent = np.concatenate(list(PolicyWarper.normalize_state(dict(parts)).values()), axis=-1)[0]
    assert sent.shape == (58,)
    decoder = StateDecoder(_pi05_gr1_config(), InputOptions(state_encoding="sincos").state_encoding)
    assert decoder.encoded_shape == (58,) and decoder.accepts((58,), (44,))
    raw = decoder.decode(sent, (44,))
    expected = np.zeros(44, dtype=np.float32)
    for (a, b), key in zip(GR1_ARMS_WAIST_SLICES, PARTS, strict=True):
        expected[a:b] = parts[key][0]
    np.testing.assert_allclose(raw, expected, atol=1e-5)


def test_without_the_flag_the_checkpoint_takes_raw_states_only():
    decoder = StateDecoder(_pi05_gr1_config())  # the 44 values, or the 29 selected ones
    assert decoder.encoded_shape == (29,) and decoder.accepts((29,), (44,))
    assert not decoder.accepts((58,), (44,))


def test_values_that_are_no_sine_cosine_pairs_are_refused():
    decoder = StateDecoder(_pi05_gr1_config(), "sincos")
    with pytest.raises(MalformedObservationError, match="does not re-encode"):
        decoder.decode(np.full(58, 0.9), (44,))


def test_an_unknown_encoding_names_the_choices():
    with pytest.raises(ValueError, match="raw, sincos"):
        InputOptions(state_encoding="quaternion")
