"""What both routed policies share: one public surface, preset lookup, hub keyword
handling and the compiled denoising step.

The surface outside code uses (diagnostics, bench, the demo, the server), the same on
every policy type:

* ``policy.record_routing()``: a context manager capturing alpha/rho of every pass;
* ``policy.routing_layout()``: a :class:`~lerobot_layerroute.routing.RoutingLayout`
  (router sites, their candidates and slots, reread sites and their sources);
* ``policy.routing_parameters()``: every parameter LayerRoute adds, by ``state_dict`` name;
* ``policy.model.routing_parameter_counts()``: their sizes by component (``router``,
  ``adapter``, ``reread``), also on a model built on the ``meta`` device.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import torch
from torch import nn

from lerobot_layerroute.routing import RoutingLayout, RoutingRecorder

from .feature_check import ActionFeatureCheck

#: Attribute of a policy's inner model (``policy.model``) that holds every LayerRoute module.
ROUTING_MODULE = "layerroute"
#: ``state_dict`` prefix of every tensor LayerRoute adds (the routing parameter group).
ROUTING_PREFIX = f"model.{ROUTING_MODULE}."


def lookup_preset[Spec](presets: Mapping[str, Spec], name: str) -> Spec:
    """``presets[name]``, or an error naming the known presets."""
    try:
        return presets[name]
    except KeyError:
        raise ValueError(f"Unknown policy.preset={name!r}; expected one of {', '.join(presets)}.") from None


HUB_KWARGS = ("force_download", "resume_download", "proxies", "token", "cache_dir", "revision")


def pop_hub_kwargs(kwargs: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """Split ``from_pretrained``'s hub download options (and ``local_files_only``) off ``kwargs``."""
    hub = {k: kwargs.pop(k) for k in HUB_KWARGS if k in kwargs}
    return hub, kwargs.pop("local_files_only", False)


class RoutedModel:
    """Mixin of a policy's inner model: it holds its LayerRoute modules as ``self.layerroute``.

    ``layerroute`` implements ``layout() -> RoutingLayout`` and ``components()`` (component
    name -> its modules); ``recorder`` is the active :class:`RoutingRecorder` or None.
    """

    layerroute: nn.Module
    recorder: RoutingRecorder | None

    def routing_layout(self) -> RoutingLayout:
        return self.layerroute.layout()

    def routing_parameter_counts(self) -> dict[str, int]:
        """Parameters LayerRoute adds, by component (components without parameters left out)."""
        counts = {
            name: sum(p.numel() for module in modules for p in module.parameters())
            for name, modules in self.layerroute.components().items()
        }
        return {name: n for name, n in counts.items() if n}


class LayerRoutePolicy(ActionFeatureCheck):
    """Mixin of both policy classes: the routing surface that code outside ``policies/`` uses."""

    model: RoutedModel

    def routing_layout(self) -> RoutingLayout:
        """Router and reread sites, their candidates, slots and sources (this configuration)."""
        return self.model.routing_layout()

    def routing_parameters(self) -> dict[str, nn.Parameter]:
        """Every parameter LayerRoute adds, keyed by its ``state_dict`` name."""
        module = getattr(self.model, ROUTING_MODULE)
        return {f"{ROUTING_PREFIX}{name}": p for name, p in module.named_parameters()}

    @staticmethod
    def is_routing_key(key: str) -> bool:
        """Whether a ``state_dict`` key belongs to LayerRoute (parameters and buffers)."""
        return key.startswith(ROUTING_PREFIX)

    def remember_checkpoint_features(self, saved: Any) -> None:
        """Keep the output features of a checkpoint of this package (``saved``: its config), so
        the first inference can compare them with the env's (:class:`ActionFeatureCheck`).
        Base checkpoints of other policy types (e.g. LeRobot's ``pi05``) are a starting point
        for new features, so they are not kept."""
        if type(saved) is type(self.config):
            self.checkpoint_output_features = dict(saved.output_features)

    def train(self, mode: bool = True):
        """``nn.Module.train``, skipped where every module already is in ``mode``.

        LeRobot's inference entry points call ``self.eval()`` on every chunk; setting the flag on
        each of a VLA's few hundred modules costs about four times what reading them does.
        """
        if all(m.training == mode for m in self.modules()):
            return self
        return super().train(mode)

    @contextlib.contextmanager
    def record_routing(self) -> Iterator[RoutingRecorder]:
        recorder = RoutingRecorder()
        previous, self.model.recorder = self.model.recorder, recorder
        try:
            yield recorder
        finally:
            self.model.recorder = previous


_COMPILED: dict[tuple[type, str, str], Callable[..., Any]] = {}


def compiled_method(module: nn.Module, name: str, mode: str) -> Callable[..., Any]:
    """``module.<name>`` under ``torch.compile`` (static shapes), bound to ``module``.

    The compiled function is built once per class, method and mode and kept outside the
    module, so policies still pickle, deep-copy and ``save_pretrained`` as before. Dynamo
    guards tell instances apart: each policy instance compiles once (up to
    ``torch._dynamo.config.recompile_limit`` instances per process, then it runs eagerly).
    """
    key = (type(module), name, mode)
    if key not in _COMPILED:
        _COMPILED[key] = torch.compile(getattr(type(module), name), mode=mode, dynamic=False)
    return functools.partial(_COMPILED[key], module)
