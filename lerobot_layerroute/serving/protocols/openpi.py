"""openpi's framing (``openpi_client.websocket_client_policy.WebsocketClientPolicy``); schema in :mod:`..server`."""

from __future__ import annotations

import logging
import time
from typing import Any

from .. import msgpack_numpy
from ..policy import MalformedObservationError
from . import Protocol

logger = logging.getLogger(__name__)


class OpenPIProtocol(Protocol):
    """Metadata on connection; one observation map in, ``{"actions", "server_timing"}`` out.

    Errors are text frames ``"<ExceptionType>: <message>"`` (openpi's client raises on them).
    """

    name = "openpi"

    def greeting(self) -> bytes:
        return msgpack_numpy.packb(self.policy.metadata)

    def handle(self, message: bytes | str, session: dict[str, Any] | None = None) -> bytes | str:
        start = time.monotonic()
        try:
            request = self.decode(message)
            if isinstance(request, dict) and "__ctrl__" in request:
                return msgpack_numpy.packb(self.policy.control(request))
            reply = self.policy.infer(request)
            reply["server_timing"]["request_ms"] = (time.monotonic() - start) * 1000.0
            return msgpack_numpy.packb(reply)
        except MalformedObservationError as e:
            self.errors += 1
            logger.info("malformed request: %s", e)
            return f"MalformedObservationError: {e}"
        except Exception as e:  # an inference failure: report it, keep serving
            self.errors += 1
            logger.exception("inference failed")
            return f"{type(e).__name__}: {e}"
