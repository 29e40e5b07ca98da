"""``lerobot-layerroute-serve`` on 127.0.0.1: 50 requests (some malformed), health, equality with select_action.

A module fixture starts the server as a subprocess (``--port 0 --seed``) on the session's
untrained tiny ``pi05_layerroute`` FetchReach checkpoint (``fetch_reach_checkpoint`` in
``conftest.py``); the client sends real rendered FetchReach observations.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from serving_protocol_utils import save_starvla_checkpoint
from serving_utils import ServerProcess

from lerobot_layerroute.serving import PolicyClient, PolicyServerError, health, msgpack_numpy

TASK = "FetchReach-v4"
CAMERA = "observation.images.external_camera_0"
SEED = 7

pytestmark = pytest.mark.timeout(400)


@pytest.fixture(scope="module")
def server(fetch_reach_checkpoint):
    srv = ServerProcess(fetch_reach_checkpoint.path, f"--seed={SEED}")
    srv.wait(timeout=180)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def observations() -> list[dict]:
    from lerobot_layerroute.envs.wrapper import make_robotics_env

    env = make_robotics_env(TASK)
    rng = np.random.default_rng(0)
    out = []
    try:
        for seed in range(8):
            obs, _ = env.reset(seed=seed)
            for _ in range(5):
                out.append(
                    {
                        CAMERA: obs["pixels"]["external_camera_0"],
                        "observation.state": obs["agent_pos"],
                        "task": env.task_description,
                    }
                )
                obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
    finally:
        env.close()
    return out


def _malformed(good: dict) -> list[tuple[object, str]]:
    """(frame or message, text the error reply must contain)."""
    no_state = {k: v for k, v in good.items() if k != "observation.state"}
    no_task = {k: v for k, v in good.items() if k != "task"}
    return [
        (no_state, "missing observation.state"),
        ({**good, CAMERA: good[CAMERA][:, :, 0]}, f"{CAMERA} must be an image array (H, W, 3)"),
        ({**good, CAMERA: good[CAMERA].astype(np.float32)}, "float images must lie in [0, 1]"),
        (
            {**good, "observation.state": good["observation.state"][:15]},
            "observation.state must have shape (16,)",
        ),
        ({**good, "observation.state": np.full(16, np.nan, np.float32)}, "NaN"),
        (msgpack_numpy.packb([1, 2, 3]), "must be a map"),
        (b"\xc1\x00garbage", "not valid msgpack-numpy"),
        ("a text frame", "expected a binary msgpack frame"),
        (no_task, "missing task"),
        ({"__ctrl__": "explode"}, "unknown __ctrl__='explode'"),
    ]


def test_fifty_requests_with_malformed_ones(server, fetch_reach_checkpoint, observations):
    chunk, n_action_steps = fetch_reach_checkpoint.chunk_size, fetch_reach_checkpoint.n_action_steps
    port = server.wait(0)
    assert health("127.0.0.1", port)
    bad = _malformed(observations[0])
    replies_ok = 0
    with PolicyClient("127.0.0.1", port) as client:
        meta = client.metadata
        assert meta["policy_type"] == "pi05_layerroute" and meta["action_dim"] == 4
        assert meta["chunk_size"] == chunk and meta["n_action_steps"] == n_action_steps
        assert meta["images"] == {CAMERA: [3, 64, 64]} and meta["vectors"] == {"observation.state": [16]}
        good = iter(observations)
        for i in range(50):
            if i % 5 == 4:  # every fifth request is malformed: 10 of 50
                message, expected = bad[i // 5]
                frame = message if isinstance(message, bytes | str) else msgpack_numpy.packb(message)
                with pytest.raises(PolicyServerError, match=re.escape(expected)) as info:
                    client.request(frame)
                assert str(info.value).startswith("MalformedObservationError: ")
            else:
                reply = client.infer(next(good))
                actions = reply["actions"]
                assert actions.shape == (chunk, 4) and actions.dtype == np.float32
                assert np.isfinite(actions).all() and reply["server_timing"]["infer_ms"] > 0
                replies_ok += 1
        assert client.reset() == {"__ack__": "reset"}
    assert replies_ok == 40
    assert server.proc.poll() is None, "the server died"
    assert health("127.0.0.1", port)
    with PolicyClient("127.0.0.1", port) as client:  # and still answers a new client
        assert client.infer(observations[1])["actions"].shape == (chunk, 4)


def test_actions_equal_select_action_on_the_same_inputs(server, fetch_reach_checkpoint, observations):
    """Server chunk == predict_action_chunk == successive select_action, same seed and inputs."""
    from lerobot.envs.utils import preprocess_observation
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_layerroute.policies.pi05_layerroute.configuration_pi05_layerroute import (
        PI05LayerRouteConfig,
    )
    from lerobot_layerroute.policies.pi05_layerroute.modeling_pi05_layerroute import PI05LayerRoutePolicy

    checkpoint, n_action_steps = fetch_reach_checkpoint.path, fetch_reach_checkpoint.n_action_steps
    cfg = PI05LayerRouteConfig.from_pretrained(str(checkpoint))
    policy = PI05LayerRoutePolicy.from_pretrained(str(checkpoint), config=cfg).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))

    def lerobot_batch(obs: dict) -> dict:  # exactly what lerobot-eval's rollout builds
        batch = preprocess_observation(
            {"pixels": {"external_camera_0": obs[CAMERA][None]}, "agent_pos": obs["observation.state"][None]}
        )
        batch["task"] = [obs["task"]]
        return batch

    port = server.wait(0)
    with PolicyClient("127.0.0.1", port) as client:
        for obs in observations[::13]:
            served = client.infer(obs)["actions"]
            torch.manual_seed(SEED)
            policy.reset()
            processed = pre(lerobot_batch(obs))
            selected = torch.stack([post(policy.select_action(processed))[0] for _ in range(n_action_steps)])
            np.testing.assert_allclose(served[:n_action_steps], selected.numpy(), rtol=1e-4, atol=1e-5)
            torch.manual_seed(SEED)
            chunk = post(policy.predict_action_chunk(pre(lerobot_batch(obs))))[0]
            np.testing.assert_allclose(served, chunk.numpy(), rtol=1e-4, atol=1e-5)


def test_serves_a_starvla_checkpoint_in_process(
    tmp_path, fetch_reach_dataset, tiny_qwen_vl_dir, observations
):
    """The other policy type, through an in-thread server and the client."""
    from lerobot_layerroute.serving import MalformedObservationError, PolicyServer, ServedPolicy

    path = save_starvla_checkpoint(
        tmp_path / "starvla", fetch_reach_dataset, tiny_qwen_vl_dir, chunk_size=4, n_action_steps=4
    )
    served = ServedPolicy(path, seed=0)
    assert served.infer(observations[0])["actions"].shape == (4, 4)
    with pytest.raises(MalformedObservationError, match=re.escape("missing observation.state")):
        served.infer({CAMERA: observations[0][CAMERA], "task": "x"})
    server = PolicyServer(served, host="127.0.0.1", port=0)
    server.start_in_thread()
    try:
        with PolicyClient("127.0.0.1", server.port) as client:
            assert client.metadata["policy_type"] == "starvla_layerroute"
            np.testing.assert_array_equal(
                client.infer(observations[2])["actions"], served.infer(observations[2])["actions"]
            )
            with pytest.raises(PolicyServerError, match="must have shape"):
                client.infer({**observations[2], "observation.state": np.zeros(3, np.float32)})
        assert health("127.0.0.1", server.port)
    finally:
        server.stop()


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    from lerobot_layerroute.serving.serve import main

    assert main([f"--checkpoint={tmp_path}", "--port=0"]) == 2
