"""The resumable loader of one rank's batches.

* :class:`SeededSamples` seeds each sample's draws (image augmentation) from
  ``(seed, epoch, frame)``, so they do not depend on which worker or rank loads it, nor on a
  resume.
* :class:`TrainLoader` is an endless iterator over a rank's batches that counts what it has
  handed out, so its position can be saved and restored exactly. With a multi-source mixture
  it also counts every source's frames (all ranks', from the sampler's draws) for
  ``data/share/<source>``; both are saved in ``training_state/`` and checked on resume
  (:func:`check_resume_sources`, also run by the pre-flight before anything is built).
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from ..errors import ResumeError
from ..seeding import sample_seed, worker_generator_seed, worker_init_fn
from .sampler import ShardedEpisodeSampler


@contextlib.contextmanager
def kept_cpu_streams() -> Iterator[None]:
    """Python's, NumPy's and torch's CPU streams as they were once the block ends (the package's
    one save / restore of the global streams). CUDA's is left alone on purpose: LeRobot's
    ``get_rng_state`` / ``set_rng_state`` read it, which a forked data-loader worker must not."""
    py_state, np_state = random.getstate(), np.random.get_state()
    try:
        with torch.random.fork_rng(devices=[]):
            yield
    finally:
        random.setstate(py_state)
        np.random.set_state(np_state)


def check_resume_sources(saved: dict[str, Any] | None, now: dict[str, Any]) -> None:
    """A checkpoint's mixture state (``saved``: its loader's ``sources``) against the mixture's
    fingerprint now (:func:`~.sampler.mixture_fingerprint`); :class:`ResumeError` if they differ."""
    if saved is None or {k: saved.get(k) for k in now} != now:
        was = None if saved is None else {k: saved.get(k) for k in now}
        raise ResumeError(
            f"Cannot resume this mixture exactly: the checkpoint drew from {was}, the mixture "
            f"now is {now}. Resume with the mixture file of the run that wrote it."
        )


class SeededSamples(torch.utils.data.Dataset):
    """``dataset[frame]`` with its random draws seeded by ``(seed, epoch, frame)``."""

    def __init__(self, dataset: torch.utils.data.Dataset, seed: int) -> None:
        self.dataset = dataset
        self.seed = seed

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> Any:
        epoch, frame = key
        seed = sample_seed(self.seed, epoch, frame)
        with kept_cpu_streams():
            torch.manual_seed(seed)
            random.seed(seed)
            np.random.seed(seed % 2**32)
            return self.dataset[frame]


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
            check_resume_sources(saved, self.sampler.fingerprint())
            self.source_seen = [int(c) for c in saved["seen"]]
        self.epoch = int(state["epoch"])
        self.batch_in_epoch = int(state["batch_in_epoch"])
