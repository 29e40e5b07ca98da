"""WebSocket policy server; by default wire-compatible with openpi's ``WebsocketClientPolicy``.

The server runs one :class:`~.protocols.Protocol` (``--protocol``, :mod:`.protocols`) over one
served policy. The default, openpi's, has this message schema (every binary frame is msgpack
with NumPy arrays as in :mod:`.msgpack_numpy`):

1. On connection the server sends one binary frame, the **metadata** map::

       {"server": "lerobot-layerroute", "protocol": "openpi-msgpack-numpy",
        "policy_type": "pi05_layerroute", "checkpoint": "<dir>",
        "images": {"observation.images.<cam>": [3, H, W], ...},
        "vectors": {"observation.state": [D], ...},
        "action_dim": A, "chunk_size": C, "n_action_steps": N, "task_keys": ["task", "prompt"]}

2. The client sends an **observation**, one binary frame holding a map with one unbatched
   value per key of ``images`` and ``vectors`` plus the instruction::

       {"observation.images.<cam>": uint8 (H, W, 3) or (3, H, W)   (or float32 in [0, 1]),
        "observation.state": float (D,),
        "task": "Pick up the black block ..."}            # openpi's "prompt" also accepted

   and receives one binary frame, the **action chunk**::

       {"actions": float32 (C, A)    # unnormalised by the checkpoint's postprocessor
        "server_timing": {"infer_ms": float,     # validation, processors and inference
                          "model_ms": float,     # the policy's inference alone
                          "request_ms": float}}  # the whole request, decoding included

   A client executes the first ``n_action_steps`` rows (what ``select_action`` would).

3. **Control** frames ``{"__ctrl__": "reset" | "episode_start" | "episode_end"}`` reset the
   policy's internal state and are answered with ``{"__ack__": <command>}``.

4. **Errors**: a request that cannot be served (not msgpack, not a map, a missing key, a
   wrong shape or dtype, a NaN, an unknown control) is answered with one **text** frame
   ``"MalformedObservationError: <what was expected and what came>"`` (an inference failure:
   ``"<ExceptionType>: <message>"``) and the connection stays open for the next request.
   openpi's client raises ``RuntimeError`` on a text frame, as it does for its own server.

5. **Readiness**: the server binds its port only once the policy is warm (``--warmup``
   inferences first), so a client that connects early is refused at the TCP level, what
   StarVLA's and openpi's clients retry on (an HTTP 503 handshake would end their evaluation),
   and gets its handshake as soon as the server is ready. ``GET /healthz`` over plain HTTP
   therefore answers ``200 OK`` with body ``OK`` whenever it is answered at all; before the
   warm-up ends it is refused like any connection (:func:`~.client.health` reports False).

6. **Limits**: every frame is decoded as hostile input (:class:`~.msgpack_numpy.DecodeLimits`:
   bool/int/float dtypes only, exact shapes, bounded nesting and sizes). A frame larger than
   ``max_frame_bytes`` (default :meth:`ServedPolicy.max_frame_bytes`, derived from the
   checkpoint's features; ``--max-frame-bytes``) closes that connection with WebSocket
   code 1009 before it is buffered; the server keeps serving everyone else.

One inference runs at a time (a single worker thread), so seeded servers are deterministic;
connections are served concurrently otherwise.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import http
import logging
import signal
import threading
from collections.abc import Callable
from typing import Any

from .client import HEALTH_PATH
from .policy import ServedPolicy
from .protocols.base import Protocol
from .protocols.openpi import OpenPIProtocol

logger = logging.getLogger(__name__)


class PolicyServer:
    """Serve ``policy`` on ``ws://host:port`` (``port=0``: any free port, see :attr:`port`)."""

    def __init__(
        self,
        policy: ServedPolicy,
        host: str = "127.0.0.1",
        port: int = 8000,
        max_frame_bytes: int | None = None,
        protocol: Protocol | None = None,
        warmup: int = 0,
    ) -> None:
        self.policy = policy
        self.protocol = OpenPIProtocol(policy) if protocol is None else protocol
        self.max_frame_bytes = policy.max_frame_bytes() if max_frame_bytes is None else int(max_frame_bytes)
        if self.max_frame_bytes < 1:
            raise ValueError(f"max_frame_bytes must be positive, got {self.max_frame_bytes}")
        self.host = host
        self.requested_port = port
        self.port: int | None = None
        self.requests = 0
        self.warmup = warmup
        self.ready = False
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- request handling ------------------------------------------------------------------
    @property
    def errors(self) -> int:
        return self.protocol.errors

    def handle(self, message: bytes | str, session: dict[str, Any] | None = None) -> bytes | str:
        """The reply frame to one request frame (runs in the inference thread); ``session`` is
        the connection's state (e.g. StarVLA's session ``unnorm_key``)."""
        self.requests += 1
        return self.protocol.handle(message, session)

    async def _handler(self, websocket: Any) -> None:
        import websockets

        loop = asyncio.get_running_loop()
        logger.info("connection from %s", websocket.remote_address)
        session: dict[str, Any] = {}
        try:
            greeting = self.protocol.greeting()
            if greeting is not None:
                await websocket.send(greeting)
            async for message in websocket:
                reply = await loop.run_in_executor(self._executor, self.handle, message, session)
                await websocket.send(reply)
        except websockets.ConnectionClosed:
            pass
        logger.info("connection from %s closed", websocket.remote_address)

    def _health_check(self, connection: Any, request: Any) -> Any:
        if request.path == HEALTH_PATH:  # only reachable once bound, i.e. warm
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        return None

    # -- running ---------------------------------------------------------------------------
    async def serve(self, on_ready: Callable[[PolicyServer], None] | None = None) -> None:
        """Warm up, then bind and run until :meth:`stop`; ``on_ready`` is called once bound."""
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        if self.warmup > 0:  # before binding: nothing listens until the policy is warm
            logger.info("warming up (%d inferences)", self.warmup)
            ms = await self._loop.run_in_executor(self._executor, self.policy.warm_up, self.warmup)
            logger.info("warm after %.0f ms", ms)
        async with serve(
            self._handler,
            self.host,
            self.requested_port,
            compression=None,
            max_size=self.max_frame_bytes,
            max_queue=2,  # frames buffered per connection while one is served
            process_request=self._health_check,
        ) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self.ready = True
            logger.info("serving %s on ws://%s:%d", self.policy.checkpoint, self.host, self.port)
            if on_ready is not None:
                on_ready(self)
            await self._stop.wait()
        self._executor.shutdown(wait=False)

    def serve_forever(self, on_ready: Callable[[PolicyServer], None] | None = None) -> None:
        asyncio.run(self.serve(on_ready))

    def run(self) -> int:
        """Serve until SIGINT / SIGTERM, announcing the bound port (``[serve] listening on ...``);
        the exit status (``lerobot-layerroute-serve``)."""
        policy = self.policy

        def ready(srv: PolicyServer) -> None:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, srv.stop)
            print(
                f"[serve] {policy.config.type} from {policy.checkpoint} ({self.protocol.name} protocol)",
                flush=True,
            )
            print(f"[serve] frames up to {srv.max_frame_bytes} bytes", flush=True)
            print(f"[serve] listening on ws://{srv.host}:{srv.port}", flush=True)

        self.serve_forever(ready)
        print(f"[serve] stopped after {self.requests} requests ({self.errors} errors)", flush=True)
        return 0

    def stop(self) -> None:
        """Stop serving (thread-safe)."""
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)

    def start_in_thread(self, timeout: float = 30.0) -> threading.Thread:
        """Serve from a daemon thread; returns once :attr:`port` is bound."""
        ready = threading.Event()
        thread = threading.Thread(target=self.serve_forever, args=(lambda _: ready.set(),), daemon=True)
        thread.start()
        if not ready.wait(timeout):
            raise TimeoutError(f"the policy server did not start within {timeout} s")
        return thread
