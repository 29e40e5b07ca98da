"""What the GPU check (``scripts/gpu_check.py``) needs to know of one policy (issue 22).

Each policy's ``benchmark.py`` offers ``device_check(preset, *, bfloat16, local_dir)``
returning a :class:`DeviceCheckSpec`: the config fields of its inference and training
policies, how it runs bf16 and gradient checkpointing. The check holds no policy-type
branches; ``local_dir(kind)`` is the check's builder of offline files the policy names
(e.g. ``"qwen3_vl"``: a tiny Qwen3-VL processor, ``"qwen3_vl_4b"``: a Qwen3-VL-4B
architecture without weights).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import nn

#: ``local_dir(kind) -> Path``: an offline directory of ``kind``, built by the check.
LocalDir = Callable[[str], Path]


@dataclass(frozen=True)
class DeviceCheckSpec:
    """One policy's settings in the GPU check (random weights, nothing downloaded)."""

    #: Config fields of the latency phase's policies (e.g. pi0.5's ``dtype="bfloat16"``).
    inference_fields: dict[str, Any] = field(default_factory=dict)
    #: Config fields of the training step's policies (e.g. ``gradient_checkpointing=True``).
    training_fields: dict[str, Any] = field(default_factory=dict)
    #: Applied to each inference policy once built, before the next is (e.g. a bf16 cast).
    prepare_inference: Callable[[nn.Module], None] | None = None
    #: Applied to each training policy once built (e.g. transformers' gradient checkpointing).
    prepare_training: Callable[[nn.Module], None] | None = None
    #: Inference runs under ``torch.autocast(bfloat16)`` (a policy without a dtype field).
    inference_autocast: bool = False
    #: The report's words for the inference precision and the training step's checkpointing.
    precision: str = "float32"
    checkpointing: str = "none"
