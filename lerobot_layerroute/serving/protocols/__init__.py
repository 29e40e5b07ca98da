"""Wire protocols over one :class:`~lerobot_layerroute.serving.policy.ServedPolicy`.

A protocol only translates frames: :meth:`Protocol.greeting` is the frame sent when a
client connects (or None), :meth:`Protocol.handle` turns one request frame into one reply
frame. Validation, preprocessing and inference stay in the served policy. Every protocol
decodes frames with :mod:`..msgpack_numpy`'s hostile-input limits.

* ``openpi`` (:mod:`.openpi`): openpi's ``WebsocketClientPolicy`` framing (the default);
* ``starvla`` (:mod:`.starvla`): StarVLA's policy-server messages (SimplerEnv, RoboCasa-GR1);
* ``vla-eval``: allenai's vla-evaluation-harness, served by its own ``PredictModelServer``
  (:mod:`.vla_eval`, optional extra ``[vla-eval]``).
"""

from __future__ import annotations

from typing import Any

from .. import msgpack_numpy
from ..policy import MalformedObservationError, ServedPolicy


class Protocol:
    """Translate frames of one wire protocol to and from a served policy."""

    name = ""

    def __init__(self, policy: ServedPolicy) -> None:
        self.policy = policy
        self.errors = 0  # requests answered with an error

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


def protocol_names() -> list[str]:
    return ["openpi", "starvla", "vla-eval"]


def make_protocol(name: str, policy: ServedPolicy, **options: Any) -> Protocol:
    """The frame-level protocol ``name`` (``vla-eval`` runs its own server, see :mod:`.vla_eval`)."""
    if name == "openpi":
        from .openpi import OpenPIProtocol

        return OpenPIProtocol(policy, **options)
    if name == "starvla":
        from .starvla import StarVLAProtocol

        return StarVLAProtocol(policy, **options)
    raise ValueError(f"Unknown protocol {name!r}; expected one of {', '.join(protocol_names())}.")
