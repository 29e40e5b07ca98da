"""``lerobot-layerroute-serve --protocol starvla`` against a client written from StarVLA's messages.

The client is a raw WebSocket (``websockets.sync.client``) with msgpack-numpy frames, as
StarVLA's ``deployment/model_server/tools/websocket_policy_client.py`` talks: it reads one
metadata frame on connection, sends ``{"type": "infer", "request_id", "examples": [{"image":
[HxWx3 uint8, ...], "lang", "state"}, ...]}`` and reads the reply envelope ``{"status", "ok",
"type", "request_id", "data": {"actions", "normalized_actions"}}``. The server runs as a
subprocess (``--seed``) for both policy types; answers are compared with the in-process
``ServedPolicy.infer_many`` and with ``select_action``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from serving_protocol_utils import (
    CAMERA,
    SEED,
    STARVLA_CHUNK,
    STARVLA_STEPS,
    fetch_reach_frames,
    latency_line,
    save_starvla_checkpoint,
    selected_actions,
)
from serving_utils import ServerProcess

from lerobot_layerroute.serving import msgpack_numpy

pytestmark = pytest.mark.timeout(300)


class StarVLAClient:
    """What StarVLA's evaluators do over the wire, without StarVLA."""

    def __init__(self, port: int) -> None:
        from websockets.sync.client import connect

        self.ws = connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=60)
        self.metadata = msgpack_numpy.unpackb(self.ws.recv(timeout=60))

    def call(self, message: dict | bytes | str) -> dict:
        self.ws.send(msgpack_numpy.packb(message) if isinstance(message, dict) else message)
        reply = self.ws.recv(timeout=120)
        assert isinstance(reply, bytes), f"StarVLA's client expects binary replies, got text {reply!r}"
        return msgpack_numpy.unpackb(reply)

    def close(self) -> None:
        self.ws.close()


def example(frame) -> dict:
    return {"image": [frame.image], "lang": frame.task, "state": frame.state}


@pytest.fixture(scope="module")
def frames():
    return fetch_reach_frames(4)


@pytest.fixture(scope="module", params=["pi05_layerroute", "starvla_layerroute"])
def served(request, tmp_path_factory):
    """(server process, in-process ServedPolicy, chunk_size, n_action_steps) for one policy type."""
    from lerobot_layerroute.serving import ServedPolicy

    if request.param == "pi05_layerroute":
        info = request.getfixturevalue("fetch_reach_checkpoint")
        path, chunk, steps = info.path, info.chunk_size, info.n_action_steps
    else:
        path = save_starvla_checkpoint(
            tmp_path_factory.mktemp("starvla") / "checkpoint",
            request.getfixturevalue("fetch_reach_dataset"),
            request.getfixturevalue("tiny_qwen_vl_dir"),
        )
        chunk, steps = STARVLA_CHUNK, STARVLA_STEPS
    server = ServerProcess(path, "--protocol=starvla", f"--seed={SEED}")
    policy = ServedPolicy(path, seed=SEED)
    server.wait(timeout=180)
    client = StarVLAClient(server.port)
    yield server, client, policy, chunk, steps
    client.close()
    server.stop()
    assert "(starvla protocol)" in server.output()


def test_greeting_and_ping(served):
    _, client, policy, chunk, steps = served
    meta = client.metadata
    assert meta["action_chunk_size"] == chunk
    assert meta["training_obs_image_size"] == [64, 64]
    assert meta["policy_type"] == policy.config.type
    assert meta["chunk_size"] == chunk and meta["n_action_steps"] == steps and meta["action_dim"] == 4
    assert meta["images"] == {CAMERA: [3, 64, 64]} and meta["vectors"] == {"observation.state": [16]}
    reply = client.call({"type": "ping", "request_id": "ping-1"})
    assert reply["status"] == "ok" and reply["ok"] is True and reply["request_id"] == "ping-1"
    assert reply["data"] == {"pong": True}


def test_infer_envelope_batch_and_in_process_answer(served, frames):
    _, client, policy, chunk, _ = served
    reply = client.call({"type": "infer", "request_id": 42, "examples": [example(f) for f in frames[:2]]})
    assert reply["status"] == "ok" and reply["ok"] is True
    assert reply["type"] == "inference_result" and reply["request_id"] == 42
    actions, normalized = reply["data"]["actions"], reply["data"]["normalized_actions"]
    assert actions.shape == normalized.shape == (2, chunk, 4)
    assert actions.dtype == normalized.dtype == np.float32
    assert not np.allclose(actions, normalized)  # unnormalised by the postprocessor
    expected = policy.infer_many([f.lerobot() for f in frames[:2]])
    np.testing.assert_allclose(actions, expected.actions, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(normalized, expected.normalized_actions, rtol=1e-4, atol=1e-5)
    # Seeded answers do not depend on batching; StarVLA's own clients send no type or request_id.
    single = client.call({"examples": [example(frames[1])], "unnorm_key": "x", "do_sample": False})
    assert single["ok"] is True and single["request_id"] == "default"
    np.testing.assert_allclose(single["data"]["actions"][0], actions[1], rtol=1e-4, atol=1e-5)


def test_actions_follow_select_action(served, frames):
    """The first n_action_steps of the served chunk are what successive select_action calls return."""
    _, client, policy, chunk, steps = served
    for frame in frames[2:]:
        served_chunk = client.call({"type": "infer", "request_id": "s", "examples": [example(frame)]})
        served_chunk = served_chunk["data"]["actions"][0]
        assert served_chunk.shape == (chunk, 4)
        np.testing.assert_allclose(
            served_chunk[:steps], selected_actions(policy, frame, steps), rtol=1e-4, atol=1e-5
        )


def test_errors_come_back_in_the_envelope(served, frames):
    server, client, _, chunk, _ = served
    good = example(frames[0])
    bad = [
        (
            {"type": "infer", "request_id": 1, "examples": [{**good, "image": [frames[0].image] * 2}]},
            f"examples[0].image has 2 image(s); the checkpoint expects 1, in order: [{CAMERA}]",
        ),
        (
            {"type": "infer", "request_id": 2, "examples": [{k: v for k, v in good.items() if k != "state"}]},
            "examples[0] has no 'state'",
        ),
        (
            {"type": "infer", "request_id": 3, "examples": [{**good, "state": frames[0].state[:3]}]},
            "observation.state must have shape (16,)",
        ),
        (
            {"type": "infer", "request_id": 4, "examples": [{**good, "lang": None}]},
            "examples[0].lang must be",
        ),
        ({"type": "infer", "request_id": 5, "examples": []}, "'examples' must be a non-empty list"),
        ({"type": "explode", "request_id": 6}, "unsupported message type 'explode'"),
        (b"\xc1\x00garbage", "not valid msgpack-numpy"),
        ("a text frame", "expected a binary msgpack frame"),
    ]
    for message, text in bad:
        reply = client.call(message)
        assert reply["status"] == "error" and reply["ok"] is False, reply
        assert text in reply["error"]["message"], reply
        if isinstance(message, dict):
            assert reply["request_id"] == message["request_id"]
        after = client.call({"type": "infer", "request_id": "after", "examples": [good]})
        assert after["ok"] is True and after["data"]["actions"].shape == (1, chunk, 4)
    assert server.proc.poll() is None, "the server died"


def test_latency_at_batch_one(served, frames, capsys):
    """Round trip and server infer time over 50 requests (reported, not asserted)."""
    _, client, policy, _, _ = served
    round_trip, infer = [], []
    for i in range(50):
        start = time.perf_counter()
        reply = client.call(
            {"type": "infer", "request_id": i, "examples": [example(frames[i % len(frames)])]}
        )
        round_trip.append((time.perf_counter() - start) * 1000.0)
        assert reply["ok"] is True
        infer.append(reply["server_timing"]["infer_ms"])
    with capsys.disabled():
        print("\n" + latency_line(f"starvla protocol, {policy.config.type}", round_trip, infer))


def test_a_request_with_more_examples_than_allowed_is_refused(fetch_reach_checkpoint, frames):
    from lerobot_layerroute.serving import ServedPolicy
    from lerobot_layerroute.serving.protocols.starvla import StarVLAProtocol

    protocol = StarVLAProtocol(ServedPolicy(fetch_reach_checkpoint.path, seed=SEED), max_examples=1)
    request = {"type": "infer", "request_id": 9, "examples": [example(frames[0]), example(frames[1])]}
    reply = msgpack_numpy.unpackb(protocol.handle(msgpack_numpy.packb(request)))
    assert reply["ok"] is False and reply["request_id"] == 9
    assert "more than this server's 1" in reply["error"]["message"]
    one = {"type": "infer", "request_id": 10, "examples": [example(frames[0])]}
    assert msgpack_numpy.unpackb(protocol.handle(msgpack_numpy.packb(one)))["ok"] is True


def test_camera_map_positions_order_the_image_lists():
    from lerobot_layerroute.serving.protocols.starvla import camera_order

    assert camera_order({"1": "observation.images.wrist", "0": "observation.images.top"}) == [
        "observation.images.top",
        "observation.images.wrist",
    ]
    assert camera_order({"observation/image": "observation.images.top"}) is None
    with pytest.raises(ValueError, match=r"positions for StarVLA image lists must be 0\.\.1, got 0, 2"):
        camera_order({"0": "a", "2": "b"})
