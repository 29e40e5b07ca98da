"""Samplers whose draws are a function of the seed alone, sharded across ranks; yield ``(epoch, index)``.

* :class:`ShardedEpisodeSampler` (one dataset) extends LeRobot's :class:`EpisodeAwareSampler`
  (same episode boundaries, same ``(seed, epoch)`` permutation): every rank computes the same
  epoch order from the seed alone and takes its own slice of each global batch, so no frame
  is drawn twice in an epoch across ranks (the tail that does not fill a global batch is
  dropped; the next epoch's permutation differs).
* :class:`MixtureSampler` (``--dataset.mixture``): each draw picks a source with its weight,
  then a frame of that source uniformly. The draws of global batch ``k`` of epoch ``e`` are a
  function of ``(seed, e, k)`` only; rank ``r`` takes the ``r``-th slice of every global batch,
  so rank streams are disjoint and every rank knows the global source counts without
  communicating (:meth:`MixtureSampler.source_counts`, logged as ``data/share/<source>``). An
  "epoch" is as many draws as the sources have usable frames. What must match for an exact
  resume (:func:`mixture_fingerprint`) is computed from the metadata alone, so the pre-flight
  checks it before anything is built (:func:`metadata_fingerprint`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from lerobot.datasets import EpisodeAwareSampler

from ..errors import TrainerSetupError
from ..seeding import derive_seed

if TYPE_CHECKING:
    from .metadata import MixtureMetadata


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


def source_frames(
    episodes: Any,
    selected: list[int] | None,
    drop_n_last_frames: int,
    absolute_to_relative_idx: dict[int, int] | None = None,
) -> EpisodeAwareSampler:
    """The frames of one source LeRobot's ``EpisodeAwareSampler`` would use (its episode
    selection and the policy's ``drop_n_last_frames``), in order; ``episodes`` is the source's
    ``meta.episodes`` table."""
    return EpisodeAwareSampler(
        episodes["dataset_from_index"],
        episodes["dataset_to_index"],
        episode_indices_to_use=selected,
        drop_n_last_frames=drop_n_last_frames,
        shuffle=False,
        absolute_to_relative_idx=absolute_to_relative_idx,
    )


def mixture_fingerprint(
    names: Sequence[str], probabilities: Sequence[float], usable: Sequence[int]
) -> dict[str, Any]:
    """What must match for an exact resume of a mixture (saved with the loader's position)."""
    return {
        "sources": list(names),
        "probabilities": [round(float(p), 12) for p in probabilities],
        "usable_frames": [int(u) for u in usable],
    }


def metadata_fingerprint(meta: MixtureMetadata, drop_n_last_frames: int = 0) -> dict[str, Any]:
    """:func:`mixture_fingerprint` of a mixture from its metadata alone (no frames read)."""
    usable = [
        source_frames(m.episodes, s.episodes, drop_n_last_frames)._num_frames
        for s, m in zip(meta.sources, meta.source_metas, strict=True)
    ]
    return mixture_fingerprint(meta.sampling_names, meta.source_probabilities, usable)


class MixtureSampler(SamplerPosition):
    """Weighted source, then uniform frame; global batches sliced by rank; yields ``(epoch, index)``.

    The frames of a source are the ones LeRobot's ``EpisodeAwareSampler`` would use (its
    episode selection and the policy's ``drop_n_last_frames``). ``dataset`` is a
    :class:`~.dataset.MixtureDataset` (its ``datasets``, ``offsets``, ``sampling_names``, ``meta``).
    """

    def __init__(
        self,
        dataset: Any,
        *,
        batch_size: int,
        num_replicas: int = 1,
        rank: int = 0,
        seed: int = 0,
        drop_n_last_frames: int = 0,
    ) -> None:
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} is outside [0, {num_replicas}).")
        self.batch_size = batch_size
        self.num_replicas = num_replicas
        self.rank = rank
        self.seed = seed
        self.source_names = list(dataset.sampling_names)
        self.offsets = dataset.offsets
        self.frames = [
            source_frames(
                source.meta.episodes,
                source.episodes,
                drop_n_last_frames,
                getattr(source, "absolute_to_relative_idx", None),
            )
            for source in dataset.datasets
        ]
        self.usable = np.asarray([f._num_frames for f in self.frames], dtype=np.int64)
        self.probabilities = np.asarray(dataset.meta.source_probabilities, dtype=np.float64)
        self._cdf = np.cumsum(self.probabilities)
        self._cdf[-1] = 1.0
        self.draws_per_epoch = int(self.usable.sum())
        if self.batches_per_epoch == 0:
            raise TrainerSetupError(
                f"The mixture has {self.draws_per_epoch} usable frames, fewer than one global batch "
                f"(--batch_size={batch_size} x {num_replicas} process(es)). Lower --batch_size or use more data."
            )
        self._epoch = 0
        self._start_batch = 0

    @property
    def batches_per_epoch(self) -> int:
        return self.draws_per_epoch // (self.batch_size * self.num_replicas)

    def global_draws(self, epoch: int, batch: int) -> tuple[np.ndarray, np.ndarray]:
        """Sources and positions (within the source's usable frames) of global batch ``batch``."""
        rng = np.random.Generator(np.random.PCG64(derive_seed(self.seed, epoch, batch, 0x313C)))
        n = self.batch_size * self.num_replicas
        sources = np.minimum(np.searchsorted(self._cdf, rng.random(n), side="right"), len(self._cdf) - 1)
        positions = np.minimum(
            np.floor(rng.random(n) * self.usable[sources]).astype(np.int64), self.usable[sources] - 1
        )
        return sources, positions

    def rank_indices(self, epoch: int, batch: int) -> list[int]:
        """This rank's mixture indices of global batch ``batch`` (its slice of the draws)."""
        sources, positions = self.global_draws(epoch, batch)
        lo = self.rank * self.batch_size
        return [
            int(self.offsets[s]) + int(self.frames[s]._frame_index(int(p)))
            for s, p in zip(
                sources[lo : lo + self.batch_size], positions[lo : lo + self.batch_size], strict=True
            )
        ]

    def source_counts(self, epoch: int, batch: int) -> list[int]:
        """Frames per source in global batch ``batch`` (every rank's), without communication."""
        sources, _ = self.global_draws(epoch, batch)
        return np.bincount(sources, minlength=len(self.source_names)).tolist()

    def fingerprint(self) -> dict[str, Any]:
        """What must match for an exact resume."""
        return mixture_fingerprint(self.source_names, self.probabilities, self.usable.tolist())

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch, start = self.next_epoch()
        for batch in range(start, self.batches_per_epoch):
            for index in self.rank_indices(epoch, batch):
                yield (epoch, index)

    def __len__(self) -> int:
        return self.batches_per_epoch * self.batch_size
