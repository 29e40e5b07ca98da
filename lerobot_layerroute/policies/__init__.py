"""LeRobot policy types added by this package, one sub-package each (registered on import).

Every sub-package here is imported, so a new policy type is a new folder: its
``__init__`` imports its ``configuration_<type>`` module (which registers the config with
``PreTrainedConfig.register_subclass``) and its ``processor_<type>`` module if it registers
processor steps.
"""

import importlib
import pkgutil

from . import normalization  # noqa: F401  (registers the multi-source (un)normaliser steps)
from .pi05_layerroute import PI05LayerRouteConfig
from .starvla_layerroute import StarVLALayerRouteConfig

for _package in pkgutil.iter_modules(__path__):
    if _package.ispkg:
        importlib.import_module(f"{__name__}.{_package.name}")

__all__ = ["PI05LayerRouteConfig", "StarVLALayerRouteConfig"]
