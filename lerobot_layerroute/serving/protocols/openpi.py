"""openpi's framing (``openpi_client.websocket_client_policy.WebsocketClientPolicy``); schema in :mod:`..server`.

This module owns openpi's wire details: the metadata frame (:func:`metadata`), the reply
``{"actions", "server_timing"}``, the control frames ``{"__ctrl__": ...}`` answered
``{"__ack__": ...}`` and the text-frame errors.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

from .. import msgpack_numpy
from ..policy import TASK_KEYS, MalformedObservationError, ServedPolicy
from .base import Protocol, ServeOptions

logger = logging.getLogger(__name__)

CONTROL_KEY = "__ctrl__"
ACK_KEY = "__ack__"
#: Control commands: each resets the policy's internal state (and a profile's).
CONTROL_COMMANDS = ("reset", "episode_start", "episode_end")


def metadata(policy: ServedPolicy) -> dict[str, Any]:
    """The metadata frame sent to every openpi client on connection (see :mod:`..server`)."""
    return {
        "server": "lerobot-layerroute",
        "protocol": "openpi-msgpack-numpy",
        **policy.metadata,
        "task_keys": list(TASK_KEYS),
    }


def control(policy: ServedPolicy, message: Mapping[str, Any]) -> dict[str, Any]:
    """``{"__ctrl__": "reset" | "episode_start" | "episode_end"}``: reset the policy, acknowledge."""
    command = message.get(CONTROL_KEY)
    if not isinstance(command, str) or command not in CONTROL_COMMANDS:
        raise MalformedObservationError(
            f"unknown {CONTROL_KEY}={repr(command)[:80]}; use reset, episode_start or episode_end"
        )
    policy.reset()
    return {ACK_KEY: command}


class OpenPIProtocol(Protocol):
    """Metadata on connection; one observation map in, ``{"actions", "server_timing"}`` out.

    Errors are text frames ``"<ExceptionType>: <message>"`` (openpi's client raises on them).
    """

    name = "openpi"

    def greeting(self) -> bytes:
        return msgpack_numpy.packb(metadata(self.policy))

    def handle(self, message: bytes | str, session: dict[str, Any] | None = None) -> bytes | str:
        start = time.monotonic()
        try:
            request = self.decode(message)
            if isinstance(request, dict) and CONTROL_KEY in request:
                return msgpack_numpy.packb(control(self.policy, request))
            result = self.policy.infer(request)
            timing = {
                "infer_ms": result["infer_ms"],
                "model_ms": result["model_ms"],
                "request_ms": (time.monotonic() - start) * 1000.0,
            }
            return msgpack_numpy.packb({"actions": result["actions"], "server_timing": timing})
        except MalformedObservationError as e:
            self.errors += 1
            logger.info("malformed request: %s", e)
            return f"MalformedObservationError: {e}"
        except Exception as e:  # an inference failure: report it, keep serving
            self.errors += 1
            logger.exception("inference failed")
            return f"{type(e).__name__}: {e}"


def make(policy: ServedPolicy, options: ServeOptions) -> OpenPIProtocol:
    """openpi's WebsocketClientPolicy framing."""
    return OpenPIProtocol(policy)
