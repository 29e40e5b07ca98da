"""Offline helpers of the tests and the demo, built on the spot.

A tiny tokenizer and Qwen-VL checkpoints (``tokenizer``, ``qwen_vl``), small LeRobot datasets
(``datasets``), untrained policy checkpoints (``checkpoints``) and the ``lerobot-train`` /
``lerobot-eval`` command lines with a subprocess runner (``commands``).

Nothing here downloads anything; every helper is deterministic given its arguments.
Names are imported lazily so that ``import lerobot_layerroute.testing`` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "build_tiny_tokenizer": "tokenizer",
    "pi05_prompt": "tokenizer",
    "PUSHT_TASK": "datasets",
    "make_synthetic_dataset": "datasets",
    "record_pusht_dataset": "datasets",
    "build_tiny_qwen3_vl": "qwen_vl",
    "build_tiny_qwen2_5_vl": "qwen_vl",
    "save_initial_checkpoint": "checkpoints",
    "DATASET_REPO_ID": "commands",
    "OFFLINE_ENV": "commands",
    "lerobot_eval_command": "commands",
    "lerobot_executable": "commands",
    "lerobot_train_command": "commands",
    "parse_losses": "commands",
    "run_streaming": "commands",
    "subprocess_env": "commands",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
