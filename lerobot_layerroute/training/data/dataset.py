"""The mixture dataset: the sources' frames end to end, each a mixture frame (:mod:`.transform`).

:func:`build_mixture_dataset` reads every source as a LeRobot dataset (each with the policy's
delta timestamps at its own fps; the cameras its ``cameras:`` keep list leaves out are never
decoded). What the trainer gets knows no policy type: :class:`~.metadata.MixtureMetadata` as
``dataset.meta``, and items carrying the keys of :mod:`lerobot_layerroute.batch_contract`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ...batch_contract import PASSTHROUGH_KEYS
from .harmonise import dropped_cameras
from .loader import kept_cpu_streams
from .metadata import MixtureMetadata, build_mixture_metadata, fix_policy_dims
from .transform import SourceTransform

if TYPE_CHECKING:
    from ..config import TrainConfig

logger = logging.getLogger(__name__)


def _first_item(source: Any) -> dict[str, Any]:
    """``source[0]``, leaving the global random streams where they were."""
    with kept_cpu_streams():
        return source[0]


class MixtureDataset(torch.utils.data.Dataset):
    """The sources' frames end to end (index ``offsets[s] + i`` is frame ``i`` of source ``s``),
    each returned as a normalised, padded, tagged mixture item (:class:`SourceTransform`)."""

    passthrough_keys = PASSTHROUGH_KEYS

    def __init__(self, meta: MixtureMetadata, datasets: Sequence[Any], norm_map: dict[str, Any]) -> None:
        self.meta = meta
        self.datasets = list(datasets)
        #: What ``source_index`` indexes: the statistics groups (``meta.source_names``).
        self.source_names = list(meta.source_names)
        #: The sources (sampling, ``data/share/<source>``).
        self.sampling_names = list(meta.sampling_names)
        self.transforms = [SourceTransform(meta, i, norm_map) for i in range(len(self.datasets))]
        lengths = [len(d) for d in self.datasets]
        self.offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        self.episodes = None
        # Frames of one camera must batch: keep uint8 where every source decodes uint8 (videos),
        # else float32 in [0, 1] (image datasets); one frame per source tells.
        dtypes: dict[str, set] = {}
        for transform, source in zip(self.transforms, self.datasets, strict=True):
            if len(source) and transform.cameras:
                item = _first_item(source)
                for key, value in item.items():
                    new = transform._rename(key)
                    if new in transform.cameras and isinstance(value, torch.Tensor):
                        dtypes.setdefault(new, set()).add(value.dtype)
        for transform in self.transforms:
            transform.camera_dtypes = {
                k: torch.uint8 if dtypes.get(k) == {torch.uint8} else torch.float32 for k in transform.cameras
            }

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def num_frames(self) -> int:
        return len(self)

    @property
    def num_episodes(self) -> int:
        return sum(int(getattr(d, "num_episodes", 0)) for d in self.datasets)

    def locate(self, index: int) -> tuple[int, int]:
        """``(source, index within the source dataset)`` of a mixture index."""
        source = int(np.searchsorted(self.offsets, index, side="right") - 1)
        if not 0 <= source < len(self.datasets):
            raise IndexError(f"mixture index {index} is outside [0, {len(self)})")
        return source, int(index - self.offsets[source])

    def __getitem__(self, index: int) -> dict[str, Any]:
        source, local = self.locate(int(index))
        return self.transforms[source](self.datasets[source][local])


def drop_cameras(dataset: Any, cameras: Sequence[str]) -> None:
    """Remove ``cameras`` from a loaded ``LeRobotDataset``: out of its features (so its reader
    never decodes their videos) and, for image cameras, out of its frame table (never decoded)."""
    if not cameras:
        return
    info = dataset.meta.info
    images = [k for k in cameras if info.features[k]["dtype"] == "image"]
    info.features = {k: v for k, v in info.features.items() if k not in cameras}
    if images:
        from lerobot.datasets.io_utils import hf_transform_to_torch

        reader = dataset.reader
        reader.hf_dataset = reader.hf_dataset.remove_columns(images)
        reader.hf_dataset.set_transform(hf_transform_to_torch)


def build_mixture_dataset(cfg: TrainConfig) -> MixtureDataset:
    """The sources as LeRobot datasets (each with the policy's delta timestamps at its own fps)."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.transforms import ImageTransforms

    meta = build_mixture_metadata(cfg)
    fix_policy_dims(cfg.policy, meta)
    image_transforms = (
        ImageTransforms(cfg.dataset.image_transforms) if cfg.dataset.image_transforms.enable else None
    )
    datasets = []
    for src, source_meta in zip(meta.sources, meta.source_metas, strict=True):
        dropped = dropped_cameras(src, source_meta.features)
        delta = resolve_delta_timestamps(cfg.trainable_config, source_meta)
        if delta is not None:
            delta = {k: v for k, v in delta.items() if k not in dropped}
        dataset = LeRobotDataset(
            src.repo_id,
            root=src.root,
            episodes=src.episodes,
            delta_timestamps=delta or None,
            image_transforms=image_transforms,
            revision=src.revision,
            video_backend=cfg.dataset.video_backend,
            return_uint8=True,
            depth_output_unit=cfg.dataset.depth_output_unit,
            tolerance_s=cfg.tolerance_s,
        )
        drop_cameras(dataset, dropped)
        datasets.append(dataset)
    norm_map = dict(getattr(cfg.policy, "normalization_mapping", {}) or {})
    dataset = MixtureDataset(meta, datasets, norm_map)
    logger.info(
        "Mixture %s: %s",
        meta.mixture_name,
        ", ".join(
            f"{s.name} p={s.probability:.3f} ({len(d)} frames)"
            for s, d in zip(meta.sources, datasets, strict=True)
        ),
    )
    return dataset
