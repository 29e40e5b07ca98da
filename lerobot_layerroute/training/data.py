"""Training data: LeRobot's dataset factory, a seed-only, rank-sharded sampler, a resumable loader.

* :class:`ShardedEpisodeSampler` extends LeRobot's :class:`EpisodeAwareSampler` (same
  episode boundaries, same ``(seed, epoch)`` permutation): every rank computes the same
  epoch order from the seed alone and takes its own slice of each global batch, so no frame
  is drawn twice in an epoch across ranks (the tail that does not fill a global batch is
  dropped; the next epoch's permutation differs). Its items are ``(epoch, frame)`` pairs.
* :class:`SeededSamples` seeds each sample's draws (image augmentation) from
  ``(seed, epoch, frame)``, so they do not depend on which worker or rank loads it, nor on
  a resume.
* :class:`TrainLoader` is an endless iterator over a rank's batches that counts what it has
  handed out, so its position can be saved and restored exactly. With a multi-source
  mixture (:mod:`.mixture`: ``--dataset.mixture``) it also counts every source's frames
  (all ranks', from the sampler's draws) for ``data/share/<source>``; both are saved in
  ``training_state/`` and checked on resume.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import torch
from lerobot.datasets import EpisodeAwareSampler

from .errors import DatasetUnavailableError, TrainerSetupError
from .seeding import sample_seed, worker_generator_seed, worker_init_fn

if TYPE_CHECKING:
    from .config import TrainConfig


def hub_offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in {"1", "true", "yes", "on"}


def is_mixture(cfg: TrainConfig) -> bool:
    return getattr(cfg.dataset, "mixture", None) is not None


def check_dataset_available(cfg: TrainConfig) -> None:
    """The pre-flight of the data (training and ``--dry-run``), before anything is built.

    A mixture's sources are checked always: their metadata is read, their features harmonised
    and every source held to :mod:`.dataset_checks` (v3.0 layout, statistics for what the
    policy normalises, readable data files, existing videos of the kept cameras, non-empty
    tasks). One ``--dataset.repo_id`` dataset gets the same checks when it is on disk
    (``--dataset.root`` or the LeRobot cache); offline it must be.
    """
    if is_mixture(cfg):
        from .mixture import build_mixture_metadata, check_mixture_files

        check_mixture_files(cfg, build_mixture_metadata(cfg))
        return
    from pathlib import Path

    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.utils.constants import HF_LEROBOT_HOME

    from . import dataset_checks

    repo_id = cfg.dataset.repo_id
    root = Path(cfg.dataset.root) if cfg.dataset.root else Path(HF_LEROBOT_HOME) / repo_id
    label = f"Dataset --dataset.repo_id={repo_id} ({root})"
    if cfg.dataset.root or (root / dataset_checks.INFO_FILE).is_file():
        dataset_checks.check_format(label, root)
    local = (root / dataset_checks.INFO_FILE).is_file()
    if not local and not hub_offline():
        return  # LeRobot downloads it
    try:
        meta = LeRobotDatasetMetadata(repo_id, root=cfg.dataset.root, revision=cfg.dataset.revision)
    except Exception as e:  # LeRobot raises hub errors, FileNotFoundError, ... depending on the case
        where = (
            f"--dataset.root={cfg.dataset.root}"
            if cfg.dataset.root
            else "the LeRobot cache ($HF_LEROBOT_HOME)"
        )
        raise DatasetUnavailableError(
            f"Dataset --dataset.repo_id={repo_id} is not available locally ({where} holds no "
            f"meta/info.json for it) and HF_HUB_OFFLINE=1 forbids downloading it. Point "
            f"--dataset.root at a local copy, or unset HF_HUB_OFFLINE. ({type(e).__name__}: {e})"
        ) from e
    norm_map = getattr(cfg.policy, "normalization_mapping", None) or {}
    dataset_checks.check_stats(label, Path(meta.root), meta.stats, meta.features, norm_map)
    if cfg.dataset.root or hub_offline():  # what LeRobot would not download
        files = dataset_checks.data_files(label, meta, cfg.dataset.episodes)
        dataset_checks.check_videos(label, meta, cfg.dataset.episodes, meta.video_keys)
        dataset_checks.check_tasks(label, meta, files, None)


class SamplerPosition:
    """Where a sampler stands (epoch, first batch), saved and restored for an exact resume."""

    _epoch: int = 0
    _start_batch: int = 0

    def set_position(self, epoch: int, batch: int) -> None:
        self._epoch, self._start_batch = epoch, batch

    def state_dict(self) -> dict:
        return {"epoch": self._epoch, "start_batch": self._start_batch}

    def load_state_dict(self, state: dict) -> None:
        self.set_position(int(state["epoch"]), int(state["start_batch"]))

    def next_epoch(self) -> tuple[int, int]:
        """The epoch to iterate and its first batch; the following one starts at batch 0."""
        epoch, start = self._epoch, self._start_batch
        self._epoch, self._start_batch = epoch + 1, 0
        return epoch, start


class ShardedEpisodeSampler(SamplerPosition, EpisodeAwareSampler):
    """Seed-only epoch order, sharded across ranks; yields ``(epoch, frame_index)`` pairs."""

    def __init__(
        self,
        dataset_from_indices: list[int],
        dataset_to_indices: list[int],
        *,
        batch_size: int,
        num_replicas: int = 1,
        rank: int = 0,
        seed: int = 0,
        shuffle: bool = True,
        episode_indices_to_use: list | None = None,
        drop_n_first_frames: int = 0,
        drop_n_last_frames: int = 0,
        absolute_to_relative_idx: dict[int, int] | None = None,
    ) -> None:
        super().__init__(
            dataset_from_indices,
            dataset_to_indices,
            episode_indices_to_use=episode_indices_to_use,
            drop_n_first_frames=drop_n_first_frames,
            drop_n_last_frames=drop_n_last_frames,
            shuffle=shuffle,
            seed=seed,
            absolute_to_relative_idx=absolute_to_relative_idx,
        )
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} is outside [0, {num_replicas}).")
        self.batch_size = batch_size
        self.num_replicas = num_replicas
        self.rank = rank
        if self.batches_per_epoch == 0:
            raise TrainerSetupError(
                f"The dataset has {self._num_frames} usable frames, fewer than one global batch "
                f"(--batch_size={batch_size} x {num_replicas} process(es) = {batch_size * num_replicas}). "
                "Lower --batch_size or use more data."
            )
        self._start_batch = 0

    @property
    def batches_per_epoch(self) -> int:
        """Batches each rank draws per epoch (the same on every rank)."""
        return self._num_frames // (self.batch_size * self.num_replicas)

    def epoch_order(self, epoch: int) -> list[int]:
        """The epoch's frame order, identical on every rank (a function of seed and epoch)."""
        if self.shuffle:
            order = torch.randperm(self._num_frames, generator=self._epoch_generator(epoch)).tolist()
        else:
            order = list(range(self._num_frames))
        return [self._frame_index(k) for k in order]

    def rank_frames(self, epoch: int, start_batch: int = 0) -> list[int]:
        """This rank's frames of ``epoch`` from batch ``start_batch`` on, in order."""
        order = self.epoch_order(epoch)
        b, w = self.batch_size, self.num_replicas
        frames: list[int] = []
        for k in range(start_batch, self.batches_per_epoch):
            first = (k * w + self.rank) * b
            frames.extend(order[first : first + b])
        return frames

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch, start = self.next_epoch()
        return ((epoch, frame) for frame in self.rank_frames(epoch, start))

    def __len__(self) -> int:
        return self.batches_per_epoch * self.batch_size


class SeededSamples(torch.utils.data.Dataset):
    """``dataset[frame]`` with its random draws seeded by ``(seed, epoch, frame)``."""

    def __init__(self, dataset: torch.utils.data.Dataset, seed: int) -> None:
        self.dataset = dataset
        self.seed = seed

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> Any:
        import random

        import numpy as np

        epoch, frame = key
        seed = sample_seed(self.seed, epoch, frame)
        py_state, np_state = random.getstate(), np.random.get_state()
        try:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                random.seed(seed)
                np.random.seed(seed % 2**32)
                return self.dataset[frame]
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)


class TrainLoader:
    """An endless iterator over one rank's batches, with an exact, saveable position."""

    def __init__(
        self,
        dataset: torch.utils.data.Dataset,
        sampler: ShardedEpisodeSampler,
        *,
        seed: int,
        rank: int,
        num_workers: int = 0,
        collate_fn: Any = None,
        pin_memory: bool = False,
        prefetch_factor: int | None = None,
        persistent_workers: bool = False,
        multiprocessing_context: str | None = None,
    ) -> None:
        self.sampler = sampler
        self.seed = seed
        self.rank = rank
        self.generator = torch.Generator()
        workers = num_workers > 0
        self.loader = torch.utils.data.DataLoader(
            SeededSamples(dataset, seed),
            batch_size=sampler.batch_size,
            sampler=sampler,
            drop_last=True,
            num_workers=num_workers,
            collate_fn=collate_fn,
            pin_memory=pin_memory,
            worker_init_fn=worker_init_fn,
            generator=self.generator,
            prefetch_factor=prefetch_factor if workers else None,
            persistent_workers=persistent_workers and workers,
            multiprocessing_context=multiprocessing_context if workers else None,
        )
        self.epoch = 0
        self.batch_in_epoch = 0
        #: Mixture samplers: the source names and the frames drawn from each so far (all ranks).
        self.source_names: list[str] | None = getattr(sampler, "source_names", None)
        self.source_seen = [0] * len(self.source_names) if self.source_names is not None else None

    @property
    def batches_per_epoch(self) -> int:
        return self.sampler.batches_per_epoch

    def __iter__(self) -> Iterator[Any]:
        while True:
            self.sampler.set_position(self.epoch, self.batch_in_epoch)
            self.generator.manual_seed(worker_generator_seed(self.seed, self.rank, self.epoch))
            for batch in self.loader:
                if self.source_seen is not None:
                    counts = self.sampler.source_counts(self.epoch, self.batch_in_epoch)
                    self.source_seen = [a + b for a, b in zip(self.source_seen, counts, strict=True)]
                self.batch_in_epoch += 1
                yield batch
            self.epoch += 1
            self.batch_in_epoch = 0

    def metrics(self) -> dict[str, float]:
        """``data/share/<source>``: each source's share of the frames seen so far (mixtures only)."""
        if self.source_seen is None or not sum(self.source_seen):
            return {}
        total = sum(self.source_seen)
        return {
            f"data/share/{n}": c / total for n, c in zip(self.source_names, self.source_seen, strict=True)
        }

    def state_dict(self) -> dict:
        state: dict[str, Any] = {"epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch}
        if self.source_seen is not None:
            state["sources"] = {"seen": list(self.source_seen), **self.sampler.fingerprint()}
        return state

    def load_state_dict(self, state: dict) -> None:
        if self.source_seen is not None:
            saved = state.get("sources")
            now = self.sampler.fingerprint()
            if saved is None or {k: saved.get(k) for k in now} != now:
                from .errors import ResumeError

                was = None if saved is None else {k: saved.get(k) for k in now}
                raise ResumeError(
                    f"Cannot resume this mixture exactly: the checkpoint drew from {was}, the mixture "
                    f"now is {now}. Resume with the mixture file of the run that wrote it."
                )
            self.source_seen = [int(c) for c in saved["seen"]]
        self.epoch = int(state["epoch"])
        self.batch_in_epoch = int(state["batch_in_epoch"])


def make_datasets(cfg: TrainConfig) -> tuple[Any, Any]:
    """``(train, eval)`` datasets: LeRobot's ``make_train_eval_datasets``, or a mixture (no eval split)."""
    if is_mixture(cfg):
        from .mixture import build_mixture_dataset

        return build_mixture_dataset(cfg), None
    from lerobot.datasets.factory import make_train_eval_datasets

    return make_train_eval_datasets(cfg)


def data_seed(cfg: TrainConfig) -> int:
    """The seed of the data order and per-sample draws: ``--trainer.data_seed``, else ``--seed``."""
    if cfg.trainer.data_seed is not None:
        return cfg.trainer.data_seed
    return cfg.seed if cfg.seed is not None else 0


def build_sampler(cfg: TrainConfig, dataset: Any, rank: int, world_size: int) -> ShardedEpisodeSampler:
    if is_mixture(cfg):
        from .mixture import MixtureSampler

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
