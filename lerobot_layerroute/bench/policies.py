"""The one way the bench reaches a policy: its package's ``benchmark`` module.

A LayerRoute policy type ``<name>_layerroute`` registered with LeRobot is benchmarked as
``--policy <name>``; its package (the one holding ``configuration_<type>.py``) provides
``benchmark.py`` with ``meta_model``, ``flop_workload``, ``build_policy`` and
``example_batch`` (see :mod:`lerobot_layerroute.policies.pi05_layerroute.benchmark`), and
optionally ``build_lerobot_policy`` (LeRobot's own policy on a built policy's base weights:
the latency bench's ``lerobot`` row).
"""

from __future__ import annotations

import importlib
from types import ModuleType

#: Table 6's component variants, as ``RoutingConfig`` switches: the ablation's one variant table.
from lerobot_layerroute.ablate.variants import COMPONENT_SWITCHES as VARIANTS

SUFFIX = "_layerroute"


def policy_names() -> list[str]:
    """``--policy`` choices: every registered ``*_layerroute`` type, without the suffix."""
    from lerobot.configs import PreTrainedConfig

    from lerobot_layerroute.plugin import register_plugins

    register_plugins()
    return sorted(t.removesuffix(SUFFIX) for t in PreTrainedConfig.get_known_choices() if t.endswith(SUFFIX))


def benchmark_module(policy: str) -> ModuleType:
    """The ``benchmark`` module of ``policy`` (``pi05`` or ``pi05_layerroute``)."""
    from lerobot.configs import PreTrainedConfig

    names = policy_names()
    name = policy.removesuffix(SUFFIX)
    if name not in names:
        raise ValueError(f"Unknown policy {policy!r}; expected one of {', '.join(names)}.")
    config_class = PreTrainedConfig.get_choice_class(name + SUFFIX)
    package = config_class.__module__.rsplit(".", 1)[0]
    try:
        return importlib.import_module(f"{package}.benchmark")
    except ModuleNotFoundError as e:
        raise ValueError(f"{name}{SUFFIX} has no {package}.benchmark module to benchmark it with.") from e


def routing_config(variant: str):
    """The ``RoutingConfig`` of a Table 6 variant (other fields at the policy's defaults)."""
    from lerobot_layerroute.routing import RoutingConfig

    if variant not in VARIANTS:
        raise ValueError(f"Unknown variant {variant!r}; expected one of {', '.join(VARIANTS)}.")
    return RoutingConfig(**VARIANTS[variant])
