"""What every wire protocol shares: the frame-translator base class and the server's options.

A frame protocol only translates frames: :meth:`Protocol.greeting` is the frame sent when a
client connects (or None), :meth:`Protocol.handle` turns one request frame into one reply
frame, shaped (errors included) by the protocol alone. Validation, preprocessing and
inference stay in the served policy. Every protocol decodes frames with
:mod:`..msgpack_numpy`'s hostile-input limits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any
from typing import Protocol as TypingProtocol

from .. import msgpack_numpy
from ..policy import MalformedObservationError, ServedPolicy


@dataclass(frozen=True)
class ServeOptions:
    """``lerobot-layerroute-serve``'s server flags, as each protocol's factory reads them.

    ``max_frame_bytes`` / ``max_batch_size``: None leaves the protocol its own default.
    """

    host: str = "127.0.0.1"
    port: int = 8000
    warmup: int = 0
    max_frame_bytes: int | None = None
    max_batch_size: int | None = None


class Service(TypingProtocol):
    """What a protocol's factory returns: a server that serves until interrupted."""

    def run(self) -> int:
        """Serve until SIGINT / SIGTERM; the process exit status."""
        ...


class Protocol:
    """Translate frames of one wire protocol to and from a served policy."""

    name = ""

    def __init__(self, policy: ServedPolicy) -> None:
        self.policy = policy
        self.errors = 0  # requests answered with an error

    @property
    def examples_per_frame(self) -> int:
        """The most observations one request frame may carry (scales the default frame limit)."""
        return 1

    def greeting(self) -> bytes | str | None:
        """The frame sent on connection, or None."""
        return None

    def handle(self, message: bytes | str, session: dict[str, Any] | None = None) -> bytes | str:
        """The reply frame to one request frame; must not raise. ``session``: the connection's
        state, kept by the server between its requests (None: no session)."""
        raise NotImplementedError

    @staticmethod
    def decode(message: bytes | str) -> Any:
        """One binary msgpack-numpy request frame, decoded as hostile input."""
        if isinstance(message, str):
            raise MalformedObservationError("expected a binary msgpack frame, got a text frame")
        try:
            return msgpack_numpy.unpackb(message)
        except msgpack_numpy.FrameDecodeError as e:
            raise MalformedObservationError(f"the frame is not valid msgpack-numpy: {e}") from e
