"""Drive ``lerobot-layerroute-serve`` with openpi's own client, as a simulator-side process would.

Runs under ``.venv-openpi/bin/python`` (``make test`` builds it: ``openpi-client==0.1.2`` with
its numpy<2), so it imports only the standard library, NumPy and ``openpi_client``::

    python openpi_client_script.py HOST PORT IN.npz OUT.npz [--camera KEY] [--task-key prompt|task]
        [--latency N]

``IN.npz`` holds ``images`` (N, H, W, 3) uint8, ``states`` (N, D) and ``tasks`` (N,) strings.
``OUT.npz`` gets ``actions`` (N, C, A) (one ``infer`` per observation), ``error`` (the
``RuntimeError`` text of one malformed request), ``metadata`` (JSON), and, for ``--latency N``,
``round_trip_ms`` and ``infer_ms`` of N more requests.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("host")
    parser.add_argument("port", type=int)
    parser.add_argument("inputs")
    parser.add_argument("outputs")
    parser.add_argument("--camera", default="observation.images.external_camera_0")
    parser.add_argument("--state-key", default="observation.state")
    parser.add_argument("--task-key", default="prompt", choices=("prompt", "task"))
    parser.add_argument("--latency", type=int, default=0)
    args = parser.parse_args()

    inputs = np.load(args.inputs)
    images, states, tasks = inputs["images"], inputs["states"], inputs["tasks"]

    def observation(i: int) -> dict:
        return {args.camera: images[i], args.state_key: states[i], args.task_key: str(tasks[i])}

    client = WebsocketClientPolicy(args.host, args.port)
    metadata = client.get_server_metadata()
    actions = np.stack([np.asarray(client.infer(observation(i))["actions"]) for i in range(len(images))])

    try:  # a malformed request: openpi's client raises on the server's text frame
        client.infer({args.camera: images[0], args.task_key: str(tasks[0])})
        error = ""
    except RuntimeError as e:
        error = str(e)
    after = np.asarray(client.infer(observation(0))["actions"])  # the connection still serves

    round_trip, infer = [], []
    for i in range(args.latency):
        start = time.perf_counter()
        reply = client.infer(observation(i % len(images)))
        round_trip.append((time.perf_counter() - start) * 1000.0)
        infer.append(float(reply["server_timing"]["infer_ms"]))

    np.savez(
        args.outputs,
        actions=actions,
        after_error=after,
        error=np.array(error),
        metadata=np.array(json.dumps(metadata, default=str)),
        round_trip_ms=np.array(round_trip),
        infer_ms=np.array(infer),
        numpy_version=np.array(np.__version__),
    )


if __name__ == "__main__":
    main()
