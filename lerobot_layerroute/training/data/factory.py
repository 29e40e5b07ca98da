"""The trainer's data: ``(train, eval)`` datasets, the rank's sampler and its resumable loader,
for one LeRobot dataset (LeRobot's factory) or a ``--dataset.mixture``."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from ..errors import TrainerSetupError
from .dataset import build_mixture_dataset
from .loader import TrainLoader
from .sampler import MixtureSampler, ShardedEpisodeSampler
from .spec import is_mixture

if TYPE_CHECKING:
    from ..config import TrainConfig


def make_datasets(cfg: TrainConfig) -> tuple[Any, Any]:
    """``(train, eval)`` datasets: LeRobot's ``make_train_eval_datasets``, or a mixture (no eval split)."""
    if is_mixture(cfg):
        return build_mixture_dataset(cfg), None
    from lerobot.datasets.factory import make_train_eval_datasets

    return make_train_eval_datasets(cfg)


def data_seed(cfg: TrainConfig) -> int:
    """The seed of the data order and per-sample draws: ``--trainer.data_seed``, else ``--seed``."""
    if cfg.trainer.data_seed is not None:
        return cfg.trainer.data_seed
    return cfg.seed if cfg.seed is not None else 0


def build_sampler(
    cfg: TrainConfig, dataset: Any, rank: int, world_size: int
) -> ShardedEpisodeSampler | MixtureSampler:
    if is_mixture(cfg):
        return MixtureSampler(
            dataset,
            batch_size=cfg.batch_size,
            num_replicas=world_size,
            rank=rank,
            seed=data_seed(cfg),
            drop_n_last_frames=getattr(cfg.policy, "drop_n_last_frames", 0),
        )
    if cfg.dataset.streaming:
        raise TrainerSetupError(
            "--dataset.streaming=true is not supported by lerobot-layerroute-train (the sampler must "
            "shard a map-style dataset); use lerobot-train for streaming datasets."
        )
    return ShardedEpisodeSampler(
        dataset.meta.episodes["dataset_from_index"],
        dataset.meta.episodes["dataset_to_index"],
        batch_size=cfg.batch_size,
        num_replicas=world_size,
        rank=rank,
        seed=data_seed(cfg),
        episode_indices_to_use=dataset.episodes,
        drop_n_last_frames=getattr(cfg.policy, "drop_n_last_frames", 0),
        absolute_to_relative_idx=dataset.absolute_to_relative_idx,
    )


def build_loader(
    cfg: TrainConfig, dataset: Any, sampler: ShardedEpisodeSampler, rank: int, device: torch.device
) -> TrainLoader:
    from lerobot.utils.collate import lerobot_collate_fn

    return TrainLoader(
        dataset,
        sampler,
        seed=data_seed(cfg),
        rank=rank,
        num_workers=cfg.num_workers,
        collate_fn=lerobot_collate_fn if dataset.meta.has_language_columns else None,
        pin_memory=device.type == "cuda",
        prefetch_factor=cfg.prefetch_factor,
        persistent_workers=cfg.persistent_workers,
        multiprocessing_context=cfg.dataloader_multiprocessing_context,
    )
