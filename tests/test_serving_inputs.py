"""ServedPolicy's frame resizing, layouts, dtypes and key mapping (``--resize``/``--camera-map``/``--state-key``),
and a profile applied inside it, in-process on tiny untrained checkpoints."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from lerobot_layerroute.serving.inputs import InputOptions, parse_camera_map, resize_image
from lerobot_layerroute.serving.policy import MalformedObservationError, ServedPolicy
from lerobot_layerroute.serving.profiles import LiberoProfile, libero_state

TOP, WRIST = "observation.images.top", "observation.images.wrist"


@pytest.fixture(scope="module")
def tiny56(tmp_path_factory, tiny_tokenizer_dir):
    """An untrained pi05_layerroute with two 56x56 cameras, an 8-D state and a 7-D action (LIBERO-like)."""
    from lerobot_layerroute.fixtures import save_initial_checkpoint
    from lerobot_layerroute.fixtures.datasets import make_synthetic_dataset

    root = tmp_path_factory.mktemp("inputs56") / "data"
    make_synthetic_dataset(
        root, repo_id="local/inputs56", cameras=("top", "wrist"), image_size=56, state_dim=8, action_dim=7
    )
    return save_initial_checkpoint(
        tmp_path_factory.mktemp("inputs56_ckpt") / "checkpoint",
        dataset_root=root,
        repo_id="local/inputs56",
        tokenizer_dir=tiny_tokenizer_dir,
        chunk_size=4,
        n_action_steps=2,
        tokenizer_max_length=32,
    )


@pytest.fixture(scope="module")
def served56(tiny56):
    return ServedPolicy(tiny56, seed=0)


def _obs(top, wrist=None, state=None, **extra):
    rng = np.random.default_rng(1)
    return {
        TOP: top,
        WRIST: rng.integers(0, 256, (56, 56, 3), dtype=np.uint8) if wrist is None else wrist,
        "observation.state": np.zeros(8, np.float32) if state is None else state,
        "task": "Pick up the red cube.",
        **extra,
    }


def _halves(height: int, width: int, left: int, right: int) -> np.ndarray:
    frame = np.empty((height, width, 3), np.uint8)
    frame[:, : width // 2], frame[:, width // 2 :] = left, right
    return frame


@pytest.mark.parametrize("side", [224, 256])
def test_large_frames_are_accepted_by_a_56_checkpoint(served56, side):
    frame = np.random.default_rng(side).integers(0, 256, (side, side, 3), dtype=np.uint8)
    batch = served56.validate(_obs(frame, wrist=frame))
    assert batch[TOP].shape == (1, 3, 56, 56) and batch[WRIST].shape == (1, 3, 56, 56)
    assert served56.infer(_obs(frame))["actions"].shape == (4, 7)


def test_fetch_reach_checkpoint_accepts_224_frames(fetch_reach_checkpoint):
    served = ServedPolicy(fetch_reach_checkpoint.path, seed=0)
    (camera,) = served.camera_keys
    frame = np.full((224, 224, 3), 128, np.uint8)
    obs = {
        camera: frame,
        "observation.state": np.zeros(16, np.float32),
        "task": fetch_reach_checkpoint.dataset.task,
    }
    batch = served.validate(obs)
    assert batch[camera].shape == (1, 3, 64, 64)
    torch.testing.assert_close(batch[camera], torch.full((1, 3, 64, 64), 128 / 255))


def test_resize_with_pad_and_plain_match_hand_computed_frames(served56, tiny56):
    # A 56x112 frame, left half 200 and right half 40: pad halves it to 28x56 and pads 14 rows
    # above and below with black; plain stretches it to 56x56 (bilinear samples at 2j + 0.5, so
    # each half stays exact).
    frame = _halves(56, 112, 200, 40)
    expected_pad = torch.zeros(3, 56, 56)
    expected_pad[:, 14:42, :28], expected_pad[:, 14:42, 28:] = 200 / 255, 40 / 255
    expected_plain = torch.zeros(3, 56, 56)
    expected_plain[:, :, :28], expected_plain[:, :, 28:] = 200 / 255, 40 / 255

    image = torch.from_numpy(np.moveaxis(frame, -1, 0).astype(np.float32) / 255)
    torch.testing.assert_close(resize_image(image, 56, 56, "pad"), expected_pad)
    torch.testing.assert_close(resize_image(image, 56, 56, "plain"), expected_plain)
    torch.testing.assert_close(served56.validate(_obs(frame))[TOP][0], expected_pad)  # default: pad

    plain = ServedPolicy(tiny56, seed=0, inputs=InputOptions(resize="plain"))
    torch.testing.assert_close(plain.validate(_obs(frame))[TOP][0], expected_plain)
    # A tall frame pads left and right instead; an already-sized frame is untouched.
    tall = np.ascontiguousarray(np.transpose(frame, (1, 0, 2)))
    torch.testing.assert_close(served56.validate(_obs(tall))[TOP][0], expected_pad.transpose(1, 2))
    same = _halves(56, 56, 10, 250)
    assert torch.equal(
        served56.validate(_obs(same))[TOP][0], torch.from_numpy(np.moveaxis(same, -1, 0) / 255.0).float()
    )


def test_layouts_and_dtypes_give_the_same_batch(served56):
    frame = np.random.default_rng(3).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    as_float = frame.astype(np.float32) / np.float32(255.0)
    variants = [
        frame,
        np.moveaxis(frame, -1, 0),
        as_float,
        np.moveaxis(as_float, -1, 0),
        as_float.astype(np.float64),
    ]
    batches = [served56.validate(_obs(v))[TOP] for v in variants]
    for batch in batches[1:]:
        torch.testing.assert_close(batch, batches[0], rtol=0, atol=1e-6)


def test_openpi_style_keys_map_onto_the_checkpoint(tiny56, served56):
    inputs = InputOptions(
        camera_map=parse_camera_map(
            "observation/image=observation.images.top, observation/wrist_image=" + WRIST
        ),
        state_key="observation/state",
    )
    mapped = ServedPolicy(tiny56, seed=0, inputs=inputs)
    native = _obs(_halves(256, 256, 1, 2), state=np.arange(8, dtype=np.float32))
    foreign = {
        "observation/image": native[TOP],
        "observation/wrist_image": native[WRIST],
        "observation/state": native["observation.state"],
        "prompt": native["task"],
    }
    a, b = mapped.validate(foreign), served56.validate(native)
    assert a.keys() == b.keys()
    for key in (TOP, WRIST, "observation.state"):
        assert torch.equal(a[key], b[key])
    np.testing.assert_array_equal(mapped.infer(foreign)["actions"], served56.infer(native)["actions"])


def test_mismatches_name_both_sides(tiny56, served56):
    with pytest.raises(ValueError, match=re.escape("observation/image -> observation.images.front")) as info:
        ServedPolicy(
            tiny56, inputs=InputOptions(camera_map={"observation/image": "observation.images.front"})
        )
    assert TOP in str(info.value) and WRIST in str(info.value)
    with pytest.raises(ValueError, match="SENDER=CHECKPOINT_KEY"):
        parse_camera_map("observation/image")
    with pytest.raises(ValueError, match="resize must be one of pad, plain"):
        InputOptions(resize="crop")

    mapped = ServedPolicy(tiny56, inputs=InputOptions(camera_map={"observation/image": TOP}))
    obs = _obs(None)
    del obs[TOP]
    obs["image"] = np.zeros((56, 56, 3), np.uint8)
    with pytest.raises(MalformedObservationError) as info:
        mapped.validate(obs)
    message = str(info.value)
    assert f"missing {TOP} (sent as observation/image)" in message
    assert "the checkpoint needs" in message and "got " in message and "image" in message

    frame = np.zeros((224, 224, 4), np.uint8)
    with pytest.raises(
        MalformedObservationError, match=re.escape(f"{TOP} must be an image array (H, W, 3)")
    ) as info:
        served56.validate(_obs(frame))
    assert "got shape (224, 224, 4)" in str(info.value)
    with pytest.raises(MalformedObservationError, match=re.escape(f"{TOP} must be an image array")) as info:
        served56.validate(_obs(np.zeros((56, 56), np.uint8)))
    assert "got array of shape (56, 56)" in str(info.value)
    with pytest.raises(MalformedObservationError, match="float images must lie in"):
        served56.validate(_obs(np.full((224, 224, 3), 2.0, np.float32)))
    with pytest.raises(MalformedObservationError, match="float images must lie in"):
        served56.validate(_obs(np.full((224, 224, 3), np.nan, np.float32)))
    with pytest.raises(MalformedObservationError, match="too elongated"):
        served56.validate(_obs(np.zeros((1, 500, 3), np.uint8)))
    with pytest.raises(MalformedObservationError, match="must be uint8"):
        served56.validate(_obs(np.zeros((56, 56, 3), np.int32)))


def test_libero_profile_applies_inside_served_policy(tiny56):
    inputs = InputOptions(camera_map={"agentview_image": TOP, "robot0_eye_in_hand_image": WRIST})
    served = ServedPolicy(tiny56, seed=0, inputs=inputs, profile=LiberoProfile())
    rng = np.random.default_rng(5)
    agent, wrist = (rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(2))
    pos, quat, grip = (
        np.array([0.1, -0.2, 0.3]),
        np.array([0.0, 0.0, np.sin(0.25), np.cos(0.25)]),
        np.array([0.02, -0.02]),
    )
    raw = {
        "agentview_image": agent,
        "robot0_eye_in_hand_image": wrist,
        "robot0_eef_pos": pos,
        "robot0_eef_quat": quat,
        "robot0_gripper_qpos": grip,
        "task": "Pick up the red cube.",
    }
    batch = served.validate(raw)
    upright = _obs(
        agent[::-1, ::-1].copy(), wrist=wrist[::-1, ::-1].copy(), state=libero_state(pos, quat, grip)
    )
    plain = ServedPolicy(tiny56, seed=0)
    expected = plain.validate(upright)
    for key in (TOP, WRIST, "observation.state"):
        assert torch.equal(batch[key], expected[key]), key
    np.testing.assert_allclose(batch["observation.state"][0, 3:6].numpy(), [0.0, 0.0, 0.5], atol=1e-6)
    actions = served.infer(raw)["actions"]
    reference = plain.infer(upright)["actions"]
    assert set(np.unique(actions[:, 6])) <= {-1.0, 1.0}
    np.testing.assert_array_equal(actions[:, :6], reference[:, :6])
    np.testing.assert_array_equal(actions[:, 6], np.where(reference[:, 6] < 0, -1.0, 1.0))


def test_a_profile_needs_the_benchmarks_action_size(fetch_reach_checkpoint):
    with pytest.raises(ValueError, match="expects a 7-D action, the checkpoint's is 4-D"):
        ServedPolicy(fetch_reach_checkpoint.path, profile=LiberoProfile())


def test_a_nested_images_map_is_mapped_too(tiny56, served56):
    inputs = InputOptions(camera_map={"agentview": TOP, "wrist": WRIST}, state_key="states")
    mapped = ServedPolicy(tiny56, seed=0, inputs=inputs)
    native = _obs(_halves(256, 256, 3, 4))
    sent = {
        "images": {"agentview": native[TOP], "wrist": native[WRIST]},
        "states": native["observation.state"],
        "task": native["task"],
    }
    a, b = mapped.validate(sent), served56.validate(native)
    for key in (TOP, WRIST, "observation.state"):
        assert torch.equal(a[key], b[key])
