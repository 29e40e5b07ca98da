"""Per-request latency of every serving protocol side by side, next to the policy's own time.

::

    .venv/bin/python scripts/serving_latency.py --checkpoint DIR [--requests 50] [--device cpu]

One :class:`ServedPolicy` (warmed up) serves, in turn: the openpi protocol and the StarVLA
protocol (an in-thread :class:`PolicyServer`, one raw WebSocket client sending batch-1
requests), and vla-eval at batch 1 and 2 (``scripts/vla_eval_latency.py``). The first row is
the policy alone (``ServedPolicy.infer_many`` of one observation, no wire). Printed per row:
median and p95 of the round trip and of the server-side ``infer_ms`` (validation, processors,
inference), in milliseconds.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
# Client, servers and the baseline share this process: OpenMP threads that spin-wait after one
# thread's inference would slow the next thread's by about 2x on a 2-core CPU; passive waiting
# keeps the rows comparable (a served process has one inference thread and no such contention).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _stats(values: list[float]) -> str:
    return f"{np.median(values):7.1f} / {np.percentile(values, 95):7.1f}"


def _wire_rows(policy: Any, requests: int) -> list[tuple[str, list[float], list[float]]]:
    from websockets.sync.client import connect

    from lerobot_layerroute.serving import PolicyServer, msgpack_numpy
    from lerobot_layerroute.serving.protocols import make_protocol

    observation = policy.example_observation()
    state = observation.get("observation.state")
    starvla_example = {"image": [observation[k] for k in policy.camera_keys], "lang": observation["task"]}
    if state is not None:
        starvla_example["state"] = state
    frames = {
        "openpi": msgpack_numpy.packb(observation),
        "starvla": msgpack_numpy.packb({"type": "infer", "request_id": 0, "examples": [starvla_example]}),
    }
    rows = []
    for name, frame in frames.items():
        server = PolicyServer(policy, port=0, protocol=make_protocol(name, policy))
        server.start_in_thread()
        round_trip, infer = [], []
        with connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as ws:
            ws.recv(timeout=60)  # the greeting
            for i in range(requests + 2):
                start = time.perf_counter()
                ws.send(frame)
                reply = msgpack_numpy.unpackb(ws.recv(timeout=120))
                if i >= 2:
                    round_trip.append((time.perf_counter() - start) * 1000.0)
                    infer.append(reply["server_timing"]["infer_ms"])
        server.stop()
        rows.append((f"{name}, batch 1", round_trip, infer))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--requests", type=int, default=50)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    from vla_eval_latency import measure_one

    from lerobot_layerroute.serving import ServedPolicy

    policy = ServedPolicy(args.checkpoint, device=args.device)
    policy.warm_up(2)
    alone = [policy.infer_many([policy.example_observation()]).infer_ms for _ in range(args.requests)]
    rows = [("policy alone (no wire)", alone, alone), *_wire_rows(policy, args.requests)]
    for batch in (1, 2):
        row = measure_one(policy, batch, args.requests)
        rows.append((f"vla-eval, batch {batch}", row["latencies"], row["infer"]))
    print(f"{policy.config.type} on {args.device}, {args.requests} requests each")
    print(f"{'':24s}  round trip median / p95   infer_ms median / p95")
    for name, round_trip, infer in rows:
        print(f"{name:24s}  {_stats(round_trip)}       {_stats(infer)}")


if __name__ == "__main__":
    main()
