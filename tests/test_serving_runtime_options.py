"""Serving options for a GPU box, checked on the CPU: precision, warm-up, readiness, timings."""

from __future__ import annotations

import http
from types import SimpleNamespace

import numpy as np
import pytest

from lerobot_layerroute.serving import PolicyServer, ServedPolicy

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def served(fetch_reach_checkpoint) -> ServedPolicy:
    return ServedPolicy(fetch_reach_checkpoint.path, seed=5)


def test_every_reply_carries_the_request_and_model_times(served):
    from lerobot_layerroute.serving import msgpack_numpy
    from lerobot_layerroute.serving.protocols.openpi import OpenPIProtocol

    reply = msgpack_numpy.unpackb(
        OpenPIProtocol(served).handle(msgpack_numpy.packb(served.example_observation()))
    )
    timing = reply["server_timing"]
    assert 0 < timing["model_ms"] <= timing["infer_ms"] <= timing["request_ms"]


def test_warm_up_runs_inference_and_leaves_answers_unchanged(served):
    observation = served.example_observation()
    before = served.infer(observation)["actions"]
    assert served.warm_up(2) > 0
    np.testing.assert_array_equal(served.infer(observation)["actions"], before)


def test_not_bound_until_warm():
    """Nothing listens until the warm-up is done (a refused connection, not a 503 handshake);
    once bound, /healthz answers OK and other paths go on to the WebSocket handshake."""
    import asyncio
    import threading
    import time

    from lerobot_layerroute.serving import health

    warming, release = threading.Event(), threading.Event()

    def warm_up(iterations: int) -> float:
        warming.set()
        release.wait(30)
        return 1.0

    policy = SimpleNamespace(max_frame_bytes=lambda: 1 << 20, metadata={}, warm_up=warm_up, checkpoint="x")
    server = PolicyServer(policy, port=0, protocol=SimpleNamespace(errors=0), warmup=2)
    thread = threading.Thread(target=lambda: asyncio.run(server.serve()), daemon=True)
    thread.start()
    assert warming.wait(30)
    time.sleep(0.2)
    assert server.port is None and not server.ready  # no socket yet
    release.set()
    deadline = time.monotonic() + 30
    while server.port is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.ready and health("127.0.0.1", server.port)

    class Connection:
        def respond(self, status, body):
            return status, body

    health_request, other = SimpleNamespace(path="/healthz"), SimpleNamespace(path="/")
    assert server._health_check(Connection(), health_request) == (http.HTTPStatus.OK, "OK\n")
    assert server._health_check(Connection(), other) is None  # the handshake goes on
    server.stop()
    thread.join(timeout=10)


def test_bfloat16_serving_stays_close_to_float32(fetch_reach_checkpoint, served):
    half = ServedPolicy(fetch_reach_checkpoint.path, seed=5, dtype="bfloat16")
    assert half.config.dtype == "bfloat16"  # pi0.5's own bfloat16 mode, not autocast
    observation = served.example_observation()
    full, low = served.infer(observation)["actions"], half.infer(observation)["actions"]
    assert low.dtype == np.float32 and np.isfinite(low).all()
    scale = np.abs(full).max() + 1e-6
    assert np.abs(low - full).max() / scale < 0.1


def test_unknown_dtype_is_a_clear_error(fetch_reach_checkpoint):
    with pytest.raises(ValueError, match="dtype must be one of float32, bfloat16"):
        ServedPolicy(fetch_reach_checkpoint.path, dtype="float8")


@pytest.mark.slow
def test_compiled_denoising_step_gives_the_eager_answer(fetch_reach_checkpoint, served):
    compiled = ServedPolicy(fetch_reach_checkpoint.path, seed=5, compile_step=True)
    assert compiled.config.compile_denoise_step and compiled.config.compile_mode == "default"
    observation = served.example_observation()
    compiled.warm_up(1)
    np.testing.assert_allclose(
        compiled.infer(observation)["actions"], served.infer(observation)["actions"], rtol=1e-4, atol=1e-5
    )
