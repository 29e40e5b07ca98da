"""Wire protocols over one :class:`~lerobot_layerroute.serving.policy.ServedPolicy`, by name.

:data:`PROTOCOLS` is the registry ``{name: factory}`` that ``lerobot-layerroute-serve
--protocol NAME`` looks up (its choices are the registry's names; issue 22): a factory takes
the served policy and the server's :class:`~.base.ServeOptions` and returns a
:class:`~.base.Service` to run. Each protocol's module owns what its factory does (the
options it reads, their defaults, its replies and errors):

* ``openpi`` (:mod:`.openpi`): openpi's ``WebsocketClientPolicy`` framing (the default);
* ``starvla`` (:mod:`.starvla`): StarVLA's policy-server messages (SimplerEnv, RoboCasa-GR1);
* ``vla-eval``: allenai's vla-evaluation-harness, served by its own ``PredictModelServer``
  (:mod:`.vla_eval`, optional extra ``[vla-eval]``, imported only when chosen).

Frame protocols (:class:`~.base.Protocol`) are served by :class:`~..server.PolicyServer`
(:class:`FrameProtocol` wraps their ``make``). :func:`register_protocol` adds another.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..policy import ServedPolicy
from . import openpi, starvla
from .base import Protocol, ServeOptions, Service

ProtocolFactory = Callable[[ServedPolicy, ServeOptions], Service]


@dataclass(frozen=True)
class FrameProtocol:
    """The factory of a frame protocol: its module's ``make``, served by ``PolicyServer``.

    The frame limit defaults to one observation's budget (``ServedPolicy.max_frame_bytes``)
    per example a frame may carry (:attr:`~.base.Protocol.examples_per_frame`).
    """

    cls: type[Protocol]
    make: Callable[[ServedPolicy, ServeOptions], Protocol]

    @property
    def summary(self) -> str:
        return self.make.__doc__ or self.cls.__name__

    def __call__(self, policy: ServedPolicy, options: ServeOptions) -> Service:
        from ..server import PolicyServer

        protocol = self.make(policy, options)
        max_frame_bytes = options.max_frame_bytes
        if max_frame_bytes is None:
            max_frame_bytes = policy.max_frame_bytes() * protocol.examples_per_frame
        return PolicyServer(
            policy,
            host=options.host,
            port=options.port,
            max_frame_bytes=max_frame_bytes,
            protocol=protocol,
            warmup=options.warmup,
        )


def _vla_eval(policy: ServedPolicy, options: ServeOptions) -> Service:
    """allenai's vla-evaluation-harness (its own model server; extra [vla-eval])."""
    from .vla_eval import make_service  # ImportError naming the install command without the extra

    return make_service(policy, options)


#: name -> factory; ``--protocol``'s choices, in this order (the first is the default).
PROTOCOLS: dict[str, ProtocolFactory] = {}


def register_protocol(name: str, factory: ProtocolFactory) -> None:
    """Add ``factory`` as ``--protocol NAME`` (a name taken twice is an error)."""
    if name in PROTOCOLS:
        raise ValueError(f"protocol {name!r} is registered already")
    PROTOCOLS[name] = factory


register_protocol(openpi.OpenPIProtocol.name, FrameProtocol(openpi.OpenPIProtocol, openpi.make))
register_protocol(starvla.StarVLAProtocol.name, FrameProtocol(starvla.StarVLAProtocol, starvla.make))
register_protocol("vla-eval", _vla_eval)


def protocol_names() -> list[str]:
    return list(PROTOCOLS)


def protocol_factory(name: str) -> ProtocolFactory:
    """The registered factory of ``name``, or a ``ValueError`` naming the choices."""
    if name not in PROTOCOLS:
        raise ValueError(f"Unknown protocol {name!r}; expected one of {', '.join(protocol_names())}.")
    return PROTOCOLS[name]


def protocol_summary(name: str) -> str:
    """The first line of the factory's ``summary`` or docstring (``--protocol``'s help)."""
    factory = protocol_factory(name)
    text = getattr(factory, "summary", None) or factory.__doc__ or name
    return text.strip().splitlines()[0].rstrip(".:")


def make_protocol(name: str, policy: ServedPolicy, **options: Any) -> Protocol:
    """The frame-level protocol ``name`` with its class's keyword ``options`` (``vla-eval`` runs
    its own server: use its factory, :data:`PROTOCOLS`)."""
    factory = protocol_factory(name)
    if not isinstance(factory, FrameProtocol):
        raise ValueError(f"protocol {name!r} is not served frame by frame; run PROTOCOLS[{name!r}] instead")
    return factory.cls(policy, **options)


__all__ = [
    "PROTOCOLS",
    "FrameProtocol",
    "Protocol",
    "ProtocolFactory",
    "ServeOptions",
    "Service",
    "make_protocol",
    "protocol_factory",
    "protocol_names",
    "protocol_summary",
    "register_protocol",
]
