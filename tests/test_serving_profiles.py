"""Benchmark profiles (serving/profiles.py) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lerobot_layerroute.serving.profiles import (
    LiberoProfile,
    ProfileContext,
    SimplerEnvProfile,
    StickyGripper,
    euler_to_axis_angle,
    libero_state,
    make_profile,
    parse_profile_options,
    quat_wxyz_to_axis_angle,
    quat_xyzw_to_axis_angle,
)

CTX = ProfileContext(("observation.images.image", "observation.images.wrist"), "observation.state")


def test_euler_to_axis_angle_hand_computed():
    np.testing.assert_allclose(euler_to_axis_angle(math.pi / 2, 0.0, 0.0), [math.pi / 2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(euler_to_axis_angle(0.0, 0.0, -0.3), [0, 0, -0.3], atol=1e-12)
    np.testing.assert_allclose(euler_to_axis_angle(0.0, 0.0, 0.0), [0, 0, 0])
    # roll = pitch = pi/2 (static x then y): q = q_y * q_x = (1/2, 1/2, 1/2, -1/2), so the
    # rotation is 2 acos(1/2) = 2 pi / 3 about (1, 1, -1) / sqrt(3).
    expected = np.array([1.0, 1.0, -1.0]) / math.sqrt(3) * (2 * math.pi / 3)
    np.testing.assert_allclose(euler_to_axis_angle(math.pi / 2, math.pi / 2, 0.0), expected, atol=1e-12)


def test_euler_to_axis_angle_matches_scipy_extrinsic_xyz():
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    rng = np.random.default_rng(0)
    for rpy in rng.uniform(-1.5, 1.5, (20, 3)):
        np.testing.assert_allclose(
            euler_to_axis_angle(*rpy), rotation.from_euler("xyz", rpy).as_rotvec(), atol=1e-9
        )


def test_quaternion_to_axis_angle():
    s, c = math.sin(math.pi / 4), math.cos(math.pi / 4)  # 90 degrees about x
    np.testing.assert_allclose(quat_xyzw_to_axis_angle([s, 0, 0, c]), [math.pi / 2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(quat_wxyz_to_axis_angle([c, s, 0, 0]), [math.pi / 2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_axis_angle([0, 0, 0, 1]), [0, 0, 0])
    # robosuite's quat2axisangle keeps -q as is (angle > pi); the wxyz one takes the short way.
    np.testing.assert_allclose(quat_xyzw_to_axis_angle([-s, 0, 0, -c]), [-3 * math.pi / 2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(quat_wxyz_to_axis_angle([-c, -s, 0, 0]), [math.pi / 2, 0, 0], atol=1e-12)
    state = libero_state([1, 2, 3], [s, 0, 0, c], [0.04, -0.04])
    np.testing.assert_allclose(state, [1, 2, 3, math.pi / 2, 0, 0, 0.04, -0.04], rtol=1e-6)
    assert state.dtype == np.float32 and state.shape == (8,)


def test_libero_flip_rotates_raw_frames_180_degrees():
    hwc = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    chw = np.arange(3 * 4 * 5, dtype=np.uint8).reshape(3, 4, 5)
    obs = {"agentview_image": hwc, "robot0_eye_in_hand_image": chw, "observation.images.image": hwc}
    out = LiberoProfile().transform_observation(obs, CTX)
    # pixel (i, j) -> (H - 1 - i, W - 1 - j), channels unchanged
    np.testing.assert_array_equal(out["agentview_image"][0, 0], hwc[1, 2])
    np.testing.assert_array_equal(out["agentview_image"], np.rot90(hwc, 2, axes=(0, 1)))
    np.testing.assert_array_equal(out["robot0_eye_in_hand_image"], np.rot90(chw, 2, axes=(1, 2)))
    assert out["observation.images.image"] is hwc  # already-upright frames under other names: untouched
    assert obs["agentview_image"] is hwc  # the caller's observation is not modified
    every = LiberoProfile(flip="all").transform_observation(obs, CTX)
    np.testing.assert_array_equal(every["observation.images.image"], hwc[::-1, ::-1])
    none = LiberoProfile(flip="none").transform_observation(obs, CTX)
    assert none["agentview_image"] is hwc


def test_libero_state_and_gripper_sign():
    s, c = math.sin(0.1), math.cos(0.1)
    raw = {
        "robot0_eef_pos": [0.1, 0.2, 0.3],
        "robot0_eef_quat": [0, s, 0, c],
        "robot0_gripper_qpos": [0.01, -0.01],
    }
    out = LiberoProfile().transform_observation(raw, CTX)
    np.testing.assert_allclose(out["observation.state"], [0.1, 0.2, 0.3, 0, 0.2, 0, 0.01, -0.01], rtol=1e-5)
    given = LiberoProfile().transform_observation({**raw, "observation.state": np.ones(8)}, CTX)
    np.testing.assert_array_equal(given["observation.state"], np.ones(8))  # a sent state wins
    actions = np.zeros((1, 4, 7), np.float32)
    actions[0, :, 6] = [-0.3, 0.0, 0.7, -1e-4]
    actions[0, :, 0] = 0.25
    out = LiberoProfile().transform_actions(actions)
    np.testing.assert_array_equal(out[0, :, 6], [-1, 1, 1, -1])
    np.testing.assert_array_equal(out[0, :, :6], actions[0, :, :6])
    assert actions[0, 0, 6] == np.float32(-0.3)  # input untouched


def test_widowx_binary_gripper_and_euler_rotation():
    actions = np.zeros((1, 3, 7), np.float32)
    actions[0, :, 6] = [0.9, 0.5, 0.1]
    actions[0, 0, 3:6] = [math.pi / 2, 0, 0]
    actions[0, 1, 3:6] = [math.pi / 2, math.pi / 2, 0]
    out = make_profile("simplerenv-widowx").transform_actions(actions)
    np.testing.assert_array_equal(out[0, :, 6], [1, -1, -1])  # > 0.5 is open (+1)
    np.testing.assert_allclose(out[0, 0, 3:6], [math.pi / 2, 0, 0], atol=1e-6)
    np.testing.assert_allclose(
        out[0, 1, 3:6], np.array([1, 1, -1]) / math.sqrt(3) * 2 * math.pi / 3, atol=1e-6
    )
    passthrough = make_profile("simplerenv-widowx", {"rotation": "axis_angle"}).transform_actions(actions)
    np.testing.assert_array_equal(passthrough[0, :, 3:6], actions[0, :, 3:6])
    raw = make_profile("simplerenv-google", {"gripper": "raw"}).transform_actions(actions)
    np.testing.assert_array_equal(raw[0, :, 6], actions[0, :, 6])


def test_sticky_gripper_sequences():
    # Octo's difference command: previous - current open amount, held for `repeat` steps.
    sticky = StickyGripper(repeat=3)
    got = [sticky.step(g) for g in [1, 1, 0, 0, 0, 0, 0, 1, 1, 1, 1]]
    assert got == [0, 0, 1, 1, 1, 0, 0, -1, -1, -1, 0]
    # vla-eval / StarVLA: -(2 g - 1) from the open amount directly.
    sticky = StickyGripper(repeat=2, command="absolute")
    got = [sticky.step(g) for g in [0.5, 0.9, 0.1, 0.1, 0.6]]
    # 0.5 -> 0 (no command); 0.9 -> -0.8 starts a hold of 2 (the 0.1 is ignored); then 0.1 -> +0.8
    # starts a new hold; 0.6 -> held +0.8.
    assert got == pytest.approx([0, -0.8, -0.8, 0.8, 0.8])


def test_google_profile_keeps_state_across_chunks_and_resets():
    profile = make_profile("simplerenv-google", {"sticky_repeat": "3", "rotation": "axis_angle"})
    chunk = np.zeros((1, 4, 7), np.float32)
    chunk[0, :, 6] = [1, 0, 0, 0]  # close at step 1
    first = profile.transform_actions(chunk, n_executed=2)
    np.testing.assert_array_equal(first[0, :, 6], [0, 1, 1, 1])
    # Only two steps were executed (one of the three held steps): two more held, then released.
    second = profile.transform_actions(np.zeros((1, 3, 7), np.float32), n_executed=3)
    np.testing.assert_array_equal(second[0, :, 6], [1, 1, 0])
    profile.reset()
    again = profile.transform_actions(chunk, n_executed=2)
    np.testing.assert_array_equal(again[0, :, 6], first[0, :, 6])


def test_simplerenv_observation_primary_image_and_state():
    image, state = np.zeros((8, 8, 3), np.uint8), np.arange(8, dtype=np.float32)
    profile = make_profile("simplerenv-google")
    out = profile.transform_observation({"images": {"primary": image}, "states": state, "task": "x"}, CTX)
    assert out["observation.images.image"] is image and out["observation.state"] is state
    raw = {"image": image, "agent": {"eef_pos": state}}
    out = profile.transform_observation(raw, CTX)
    assert out["observation.images.image"] is image and out["observation.state"] is state


def test_profile_options_and_errors():
    assert parse_profile_options(["rotation=axis_angle", "flip = none"]) == {
        "rotation": "axis_angle",
        "flip": "none",
    }
    assert make_profile(None) is None
    assert isinstance(make_profile("libero", {"flip": "none"}), LiberoProfile)
    google = make_profile("simplerenv-google", {"sticky_repeat": "7"})
    assert (
        isinstance(google, SimplerEnvProfile)
        and google.sticky_repeat == 7
        and google.name == "simplerenv-google"
    )
    with pytest.raises(ValueError, match="Unknown profile 'maniskill'"):
        make_profile("maniskill")
    with pytest.raises(ValueError, match="has no option 'robot'"):
        make_profile("simplerenv-google", {"robot": "widowx"})
    with pytest.raises(ValueError, match="rotation must be euler or axis_angle"):
        make_profile("simplerenv-widowx", {"rotation": "quat"})
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_profile_options(["rotation"])
