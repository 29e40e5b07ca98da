"""The batch contract of multi-source training (issue 22, item 1): one owner for its keys,
its masks and for which side normalises.

A mixture (``--dataset.mixture``, :mod:`lerobot_layerroute.training.data`) and the policies'
per-source normaliser (:mod:`lerobot_layerroute.policies.normalization`) both import this
module; neither writes a key name of its own, and the generic trainer reads only what is
declared here (nothing probes the other side). It imports torch and LeRobot only.

Who does what:

* **Training (the dataset side)**: every frame is renamed, normalised with its own
  statistics group's statistics (LeRobot's ``NormalizerProcessorStep``, in the mode of the
  policy's ``normalization_mapping``), its vectors zero-padded to the mixture's sizes
  (:func:`pad_last`), its cameras resized or filled, and tagged: :data:`SOURCE_INDEX`,
  :data:`ACTION_DIM_MASK` (:func:`action_dim_mask`), ``<camera>_is_pad``
  (:func:`camera_pad_key`) for cameras some source lacks, and
  ``info[SOURCE_NORMALIZED]`` (:func:`mark_source_normalized`): the declaration that the
  frame is normalised already.
* **Inference (the policy side)**: the policy's per-source normaliser (a
  :class:`PerSourceNormalizer`) normalises inputs that are *not* marked
  (:func:`is_source_normalized`: an env's or a client's observation) with the one chosen
  group's statistics, pads them with :func:`pad_last` and adds the ``<camera>_is_pad`` flags
  of the cameras that group never had; a marked batch passes through it untouched.
* **The trainer** builds the policy's processors from a mixture's metadata
  (:func:`meta_sources`) and requires a :class:`PerSourceNormalizer` among the
  preprocessor's steps (:func:`per_source_normalizers`, the policy's explicit statement);
  after the preprocessor it re-attaches :data:`PASSTHROUGH_KEYS`, which LeRobot's batch
  converters do not carry.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import torch
import torch.nn.functional as F

#: ``int64`` per frame: the index of its statistics group in the metadata's ``source_names``.
SOURCE_INDEX = "source_index"
#: ``bool [max_action_dim]`` per frame: True on the source's real action dimensions.
ACTION_DIM_MASK = "action_dim_mask"
#: Suffix of the ``bool`` per-frame flags: ``<camera>_is_pad`` is True where the image is filler.
PAD_SUFFIX = "_is_pad"
#: The batch's ``info`` entry (LeRobot carries ``info`` through its converters).
INFO = "info"
#: ``info[SOURCE_NORMALIZED]``: True, the frame was normalised by its own group's statistics.
SOURCE_NORMALIZED = "source_normalized"
#: Keys the policy preprocessor's converters drop; the trainer re-attaches them after it.
PASSTHROUGH_KEYS = (SOURCE_INDEX, ACTION_DIM_MASK)


def camera_pad_key(camera: str) -> str:
    """The batch key flagging, per sample, that ``camera`` holds filler (a source without it)."""
    return camera + PAD_SUFFIX


def pad_base(key: str) -> str | None:
    """The feature a ``<key>_is_pad`` flag belongs to; None for other keys."""
    return key[: -len(PAD_SUFFIX)] if key.endswith(PAD_SUFFIX) else None


def pad_last(value: torch.Tensor, size: int) -> torch.Tensor:
    """``value`` zero-padded on its last dimension to ``size`` (unchanged when already as large)."""
    return F.pad(value, (0, size - value.shape[-1])) if value.shape[-1] < size else value


def action_dim_mask(own: int, size: int) -> torch.Tensor:
    """``bool [size]``: True on the first ``own`` (the source's real) action dimensions."""
    mask = torch.zeros(size, dtype=torch.bool)
    mask[:own] = True
    return mask


def mark_source_normalized(item: dict[str, Any]) -> None:
    """Declare ``item`` (one frame) normalised by its own group's statistics (the dataset side)."""
    item[INFO] = {SOURCE_NORMALIZED: torch.tensor(True)}


def is_source_normalized(info: Mapping[str, Any] | None) -> bool:
    """Whether a batch's ``info`` declares its frames normalised by their sources (all of them);
    a batch that mixes normalised and raw frames is an error."""
    flag = info.get(SOURCE_NORMALIZED) if isinstance(info, Mapping) else None
    if flag is None:
        return False
    flag = torch.as_tensor(flag).bool()
    if bool(flag.all()):
        return True
    if bool(flag.any()):
        raise ValueError("A batch mixes frames normalised by their source with raw ones.")
    return False


def meta_sources(dataset_meta: Any) -> list[str] | None:
    """The statistics groups of a mixture's metadata (``source_names``: what ``source_index``
    indexes and ``source_stats`` / ``source_features`` are keyed by), None for one dataset."""
    names = getattr(dataset_meta, "source_names", None)
    return list(names) if names else None


class PerSourceNormalizer:
    """What a policy's preprocessor step declares by subclassing: it keeps one set of
    statistics per group of :attr:`source_names` (built from ``dataset_meta.source_stats``)
    and follows the contract above. The trainer requires one for a mixture."""

    @property
    def source_names(self) -> list[str]:
        raise NotImplementedError


def per_source_normalizers(steps: Iterable[Any]) -> list[PerSourceNormalizer]:
    """The :class:`PerSourceNormalizer` steps among ``steps``."""
    return [step for step in steps if isinstance(step, PerSourceNormalizer)]


def attach_passthrough(out: dict[str, Any], batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """``out`` (a preprocessed batch) with :data:`PASSTHROUGH_KEYS` of ``batch`` moved to ``device``."""
    for key in PASSTHROUGH_KEYS:
        if key in batch and key not in out:
            value = batch[key]
            out[key] = value.to(device) if isinstance(value, torch.Tensor) else value
    return out


__all__ = [
    "ACTION_DIM_MASK",
    "INFO",
    "PAD_SUFFIX",
    "PASSTHROUGH_KEYS",
    "SOURCE_INDEX",
    "SOURCE_NORMALIZED",
    "PerSourceNormalizer",
    "action_dim_mask",
    "attach_passthrough",
    "camera_pad_key",
    "is_source_normalized",
    "mark_source_normalized",
    "meta_sources",
    "pad_base",
    "pad_last",
    "per_source_normalizers",
]
