"""Pieces both routed policies share (recording routing weights, hub keyword handling,
the compiled denoising step)."""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import nn

from lerobot_layerroute.routing import RoutingRecorder

HUB_KWARGS = ("force_download", "resume_download", "proxies", "token", "cache_dir", "revision")


def pop_hub_kwargs(kwargs: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """Split ``from_pretrained``'s hub download options (and ``local_files_only``) off ``kwargs``."""
    hub = {k: kwargs.pop(k) for k in HUB_KWARGS if k in kwargs}
    return hub, kwargs.pop("local_files_only", False)


class RoutingRecording:
    """Mixin: ``with policy.record_routing() as rec:`` captures alpha/rho of every pass.

    The policy's ``model`` carries a ``recorder`` attribute that the routed layers check.
    """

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
