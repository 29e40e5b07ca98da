"""``lerobot-layerroute-serve``: serve a checkpoint over WebSocket (schema: :mod:`.server`).

::

    lerobot-layerroute-serve --checkpoint outputs/train/checkpoints/last/pretrained_model \\
        --host 127.0.0.1 --port 8000 --device cpu

Prints ``[serve] listening on ws://HOST:PORT`` once the socket is bound (``--port 0`` picks
a free port) and serves until interrupted (Ctrl-C / SIGTERM).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="lerobot-layerroute-serve",
        description="Serve a LeRobot policy checkpoint (pi05_layerroute, starvla_layerroute, ...) "
        "over WebSocket with openpi's msgpack-numpy framing.",
    )
    parser.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model directory")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default: 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port; 0 picks a free one (default: 8000)")
    parser.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    parser.add_argument(
        "--max-frame-bytes",
        type=int,
        default=None,
        help="largest request frame read; a larger one closes its connection (code 1009). Default: "
        "derived from the checkpoint's features (every camera as float32 up to 512x512, x2)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help="reseed torch before every chunk so that answers depend on the observation only",
    )
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from .policy import ServedPolicy
    from .server import PolicyServer

    try:
        policy = ServedPolicy(args.checkpoint, device=args.device, seed=args.seed)
    except (FileNotFoundError, ValueError) as e:
        print(f"lerobot-layerroute-serve: {e}", file=sys.stderr)
        return 2
    try:
        server = PolicyServer(policy, host=args.host, port=args.port, max_frame_bytes=args.max_frame_bytes)
    except ValueError as e:
        print(f"lerobot-layerroute-serve: {e}", file=sys.stderr)
        return 2

    def ready(srv: PolicyServer) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, srv.stop)
        print(f"[serve] {policy.config.type} from {policy.checkpoint}", flush=True)
        print(f"[serve] frames up to {srv.max_frame_bytes} bytes", flush=True)
        print(f"[serve] listening on ws://{srv.host}:{srv.port}", flush=True)

    server.serve_forever(ready)
    print(f"[serve] stopped after {server.requests} requests ({server.errors} errors)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
