"""Per-request latency of a checkpoint served over vla-eval, next to the policy's own time.

::

    .venv/bin/python scripts/vla_eval_latency.py --checkpoint DIR [--requests 50] [--batch-sizes 1 2]

For each batch size B the checkpoint is served by ``LayerRouteModelServer`` (with
``max_batch_size=B`` and ``chunk_size=1``, so that every request runs the policy) through
``vla_eval.serve_background``, and B vla-eval ``Connection`` sessions send ``--requests``
observations in all, in lockstep. Printed per B: the client's round trip (median, p95), the
server's ``infer_ms`` per inference batch (validation, processors, inference; median, p95) and
the batch sizes vla-eval formed. Client and server share this process.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np


def _observations(policy: Any, count: int, seed: int = 0) -> list[dict[str, Any]]:
    """vla-eval observations (``images`` by camera name, ``state``, ``task_description``)."""
    from lerobot_layerroute.serving.protocols.vla_eval import STATE_KEY, camera_name

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        obs: dict[str, Any] = {
            "images": {
                camera_name(key): rng.integers(0, 256, (h, w, c), dtype=np.uint8)
                for key, (c, h, w) in policy.image_features.items()
            },
            "task_description": "reach the red target",
        }
        if STATE_KEY in policy.vector_features:
            obs["state"] = rng.standard_normal(policy.vector_features[STATE_KEY]).astype(np.float32)
        out.append(obs)
    return out


def _stats(values: list[float]) -> tuple[float, float]:
    return float(np.median(values)), float(np.percentile(values, 95))


def measure_one(policy: Any, batch_size: int, requests: int, warmup: int = 2) -> dict[str, Any]:
    import anyio
    import vla_eval
    from vla_eval.connection import Connection

    from lerobot_layerroute.serving.protocols.vla_eval import LayerRouteModelServer

    model_server = LayerRouteModelServer(policy, max_batch_size=batch_size, chunk_size=1)
    per_client = -(-requests // batch_size)
    observations = _observations(policy, per_client + warmup, seed=batch_size)
    latencies: list[float] = []

    async def client(url: str) -> None:
        async with Connection(url, timeout=120) as conn:
            await conn.start_episode({"task": {"name": "latency"}})
            for i, obs in enumerate(observations):
                start = time.perf_counter()
                await conn.act(obs)
                if i >= warmup:
                    latencies.append((time.perf_counter() - start) * 1000.0)
            await conn.end_episode({"success": False})

    with vla_eval.serve_background(model_server) as handle:

        async def main() -> None:
            async with anyio.create_task_group() as tg:
                for _ in range(batch_size):
                    tg.start_soon(client, handle.url)

        anyio.run(main)
    timings = list(model_server.timings)[warmup:]
    latency = _stats(latencies)
    infer = _stats([ms for _, ms in timings])
    return {
        "batch_size": batch_size,
        "requests": len(latencies),
        "latency_ms": latency,
        "infer_ms": infer,
        "batches": dict(sorted(model_server.batch_sizes.items())),
        "latencies": latencies,  # every request's round trip
        "infer": [ms for _, ms in timings],  # every inference batch's infer_ms
    }


def measure(
    checkpoint: str | Path,
    batch_sizes: tuple[int, ...] = (1, 2),
    requests: int = 50,
    device: str = "cpu",
    seed: int | None = None,
) -> list[dict[str, Any]]:
    """One row per batch size (see the module docstring)."""
    from lerobot_layerroute.serving import ServedPolicy

    policy = ServedPolicy(checkpoint, device=device, seed=seed)
    if hasattr(policy, "warm_up"):
        policy.warm_up(2)
    return [measure_one(policy, b, requests) for b in batch_sizes]


def format_table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "batch  requests  latency median / p95 (ms)  infer_ms median / p95 (per batch)  batches formed",
    ]
    for row in rows:
        (lat_med, lat_p95), (inf_med, inf_p95) = row["latency_ms"], row["infer_ms"]
        formed = ", ".join(f"{n}x{size}" for size, n in row["batches"].items())
        lines.append(
            f"{row['batch_size']:>5}  {row['requests']:>8}  {lat_med:>13.1f} / {lat_p95:<9.1f}  "
            f"{inf_med:>17.1f} / {inf_p95:<15.1f}  {formed}"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--requests", type=int, default=50, help="requests per batch size (default: 50)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=None, help="as --seed of the server (one forward each)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows = measure(args.checkpoint, tuple(args.batch_sizes), args.requests, args.device, args.seed)
    print(format_table(rows))


if __name__ == "__main__":
    main()
