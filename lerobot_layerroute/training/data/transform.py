"""One source's frame turned into a mixture frame: the dataset side of the batch contract
(:mod:`lerobot_layerroute.batch_contract`).

Renamed, its task read from ``task_from``, normalised with its **own group's statistics** in
the mode of the policy's ``normalization_mapping`` (LeRobot's ``NormalizerProcessorStep``),
vectors zero-padded to the mixture's sizes, cameras resized with padding (LeRobot's
``resize_with_pad_torch``, as serving resizes) or filled, and tagged with the contract's keys.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from lerobot.utils.constants import ACTION, OBS_PREFIX

from ...batch_contract import (
    ACTION_DIM_MASK,
    PAD_SUFFIX,
    SOURCE_INDEX,
    action_dim_mask,
    camera_pad_key,
    mark_source_normalized,
    pad_base,
    pad_last,
)
from ..errors import DatasetCheckError
from .checks import task_texts
from .harmonise import META_KEYS

if TYPE_CHECKING:
    from .metadata import MixtureMetadata


def resize_with_pad(image: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``[C, H, W]`` uint8 / float frame fitted to ``height`` x ``width`` (aspect kept, centred
    zero padding): LeRobot's ``resize_with_pad_torch``, given channels-last with a batch
    dimension so that its layout guess is exact."""
    from lerobot.policies.common.vla_utils import resize_with_pad_torch

    if tuple(image.shape[-2:]) == (height, width):
        return image
    hwc = image.permute(1, 2, 0).unsqueeze(0).contiguous()
    return resize_with_pad_torch(hwc, height, width)[0].permute(2, 0, 1).contiguous()


def _as_dtype(image: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """A camera frame as uint8 (0-255) or float32 ([0, 1])."""
    if image.dtype == dtype:
        return image
    if dtype == torch.uint8:
        return (image.float() * 255.0).round().clamp(0, 255).to(torch.uint8)
    return image.to(torch.float32) / 255.0 if image.dtype == torch.uint8 else image.to(dtype)


class SourceTransform:
    """Turns one source's item into a mixture item (rename, task, normalise with its group's
    statistics, pad, tag); picklable."""

    def __init__(self, meta: MixtureMetadata, index: int, norm_map: dict[str, Any]) -> None:
        from lerobot.processor import NormalizerProcessorStep
        from lerobot.utils.feature_utils import dataset_to_policy_features

        src = meta.sources[index]
        self.index = index
        self.name = src.name
        self.group = src.stats_group
        self.group_index = meta.group_index[index]
        self.rename_map = dict(src.rename_map)
        self.own = meta.own_features(index)
        #: ``task_from``: the column and ``task_index`` -> text (the frame's task).
        self.task_from = src.task_from
        self.task_texts = task_texts(meta.source_metas[index]) if src.task_from else {}
        self.keep = set(self.own) | set(META_KEYS) | {"task"}
        self.vector_sizes = {k: int(meta.features[k]["shape"][0]) for k in meta.harmonised.padded_vectors}
        self.action_size = int(meta.features[ACTION]["shape"][0])
        self.own_action = int(self.own[ACTION]["shape"][0])
        self.cameras = {k: tuple(meta.features[k]["shape"]) for k in meta.harmonised.cameras}  # HWC
        #: Per camera the frames' dtype in the mixture (uint8 where every source decodes uint8).
        self.camera_dtypes = {k: torch.float32 for k in self.cameras}
        self.padded_cameras = list(meta.harmonised.padded_cameras)
        self.normalizer = NormalizerProcessorStep(
            features=dataset_to_policy_features(self.own),
            norm_map=dict(norm_map),
            stats=meta.source_stats[self.group],
        )

    def _rename(self, key: str) -> str:
        base = pad_base(key)
        if base is not None:
            return self.rename_map.get(base, base) + PAD_SUFFIX
        return self.rename_map.get(key, key)

    def _task(self, item: dict[str, Any]) -> str:
        value = item.get(self.task_from)
        if value is None:
            raise DatasetCheckError(
                f"Mixture source {self.name!r}: its frames have no {self.task_from!r} column."
            )
        index = int(torch.as_tensor(value).reshape(-1)[0])
        text = self.task_texts.get(index)
        if not text:
            raise DatasetCheckError(
                f"Mixture source {self.name!r}: frame {int(item['index'])} has {self.task_from}={index}, "
                f"{'an empty task' if text == '' else 'not a task index of meta/tasks'}."
            )
        return text

    def __call__(self, item: dict[str, Any]) -> dict[str, Any]:
        from lerobot.lerobot_types import TransitionKey
        from lerobot.processor.converters import create_transition

        out: dict[str, Any] = {}
        if self.task_from is not None:
            out["task"] = self._task(item)
        for key, value in item.items():
            if key == "task" and self.task_from is not None:
                continue
            new = self._rename(key)
            if (pad_base(new) or new) in self.keep:
                out[new] = value
        observation = {k: v for k, v in out.items() if k.startswith(OBS_PREFIX) and k in self.own}
        transition = self.normalizer(create_transition(observation=observation, action=out.get(ACTION)))
        out.update(transition[TransitionKey.OBSERVATION] or {})
        if ACTION in out:
            out[ACTION] = transition[TransitionKey.ACTION]
        for key, size in self.vector_sizes.items():
            out[key] = pad_last(out[key], size)
        for key, (height, width, channels) in self.cameras.items():
            dtype = self.camera_dtypes[key]
            if key in out:
                out[key] = resize_with_pad(_as_dtype(out[key], dtype), height, width)
            else:
                out[key] = torch.zeros((channels, height, width), dtype=dtype)
        for key in self.padded_cameras:
            out[camera_pad_key(key)] = torch.tensor(key not in self.own)
        out[ACTION_DIM_MASK] = action_dim_mask(self.own_action, self.action_size)
        out[SOURCE_INDEX] = torch.tensor(self.group_index, dtype=torch.int64)
        mark_source_normalized(out)
        return out
