"""LayerRoute for LeRobot: policy types ``pi05_layerroute`` and ``starvla_layerroute``.

The package root imports nothing heavy, so the routing core
(``lerobot_layerroute.routing``) and the diagnostics work without LeRobot. Importing
``lerobot_layerroute.plugin`` (done by the ``lerobot_policy_layerroute`` shim that LeRobot's
``register_third_party_plugins`` imports) registers the policy configs with LeRobot.
"""

import os

__version__ = "0.1.0"

#: The values of ``HF_HUB_OFFLINE`` that forbid downloads.
_TRUE = frozenset({"1", "true", "yes", "on"})


def hub_offline() -> bool:
    """Whether ``HF_HUB_OFFLINE`` forbids downloading from the Hugging Face Hub, read now (the
    package's one reading of it; ``huggingface_hub``'s own constant is fixed at its import)."""
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in _TRUE
