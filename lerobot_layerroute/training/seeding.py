"""Rank-seeded randomness (App. "Randomness control").

Before the model is built every rank seeds Python, NumPy, torch and CUDA with
``seed + rank``; the parameters are then broadcast from rank 0, so every rank starts from
the same weights while the stochastic streams (flow-matching noise and timesteps, dropout)
differ per rank. Data randomness never comes from the global streams: the sampler's order
is a function of ``(seed, epoch)`` only (:mod:`.data`), every sample's augmentation draws
come from ``(seed, epoch, index)``, and each data-loader worker starts from a generator
specific to ``(seed, rank, epoch, worker)``. :func:`get_rng_state` / :func:`set_rng_state`
save and restore every global stream (LeRobot's ``random_utils`` helpers).
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Any

import lerobot.utils.random_utils as lerobot_random
import numpy as np
import torch

_MASK64 = (1 << 63) - 1
#: Key of every CUDA device's generator state in :func:`get_rng_state` (beside LeRobot's keys).
_CUDA_ALL = "torch_cuda_random_state_all"


def derive_seed(*parts: int) -> int:
    """A 63-bit seed that depends on every part (NumPy's ``SeedSequence`` hashing)."""
    words = [int(p) & 0xFFFFFFFFFFFFFFFF for p in parts]
    return int(np.random.SeedSequence(words).generate_state(1, dtype=np.uint64)[0]) & _MASK64


@dataclass(frozen=True)
class SeedRecord:
    """The seeds a run used (written to the runtime record and the trainer state)."""

    seed: int
    rank: int
    world_size: int
    rank_seed: int
    rank_seeding: bool

    @property
    def per_rank(self) -> list[int]:
        return [self.seed + r if self.rank_seeding else self.seed for r in range(self.world_size)]


def seed_everything(seed: int, rank: int = 0, world_size: int = 1, rank_seeding: bool = True) -> SeedRecord:
    """Seed Python, NumPy, torch and every CUDA device with ``seed + rank`` (or ``seed``)."""
    rank_seed = seed + rank if rank_seeding else seed
    random.seed(rank_seed)
    np.random.seed(rank_seed % 2**32)
    torch.manual_seed(rank_seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(rank_seed)
    return SeedRecord(
        seed=seed, rank=rank, world_size=world_size, rank_seed=rank_seed, rank_seeding=rank_seeding
    )


def worker_generator_seed(seed: int, rank: int, epoch: int) -> int:
    """Seed of a rank's data-loader generator for one epoch (workers derive theirs from it)."""
    return derive_seed(seed, rank, epoch, 0x5EED)


def worker_init_fn(worker_id: int) -> None:
    """Seed Python and NumPy in a data-loader worker from torch's per-worker seed.

    torch gives worker ``w`` the seed ``base + w``, where ``base`` is drawn from the loader's
    generator, itself seeded per ``(seed, rank, epoch)``: so each worker of each rank has its
    own, reproducible streams.
    """
    worker_seed = torch.initial_seed() & _MASK64
    random.seed(worker_seed)
    np.random.seed(worker_seed % 2**32)


def sample_seed(seed: int, epoch: int, index: int) -> int:
    """Seed of one sample's draws (augmentation) in one epoch, wherever it is loaded."""
    return derive_seed(seed, epoch, index, 0xDA7A)


def get_rng_state() -> dict[str, Any]:
    """Python, NumPy, torch and CUDA generator states, to restore a stream exactly with
    :func:`set_rng_state`: LeRobot's ``random_utils.get_rng_state`` plus every CUDA device's
    state where there are several (LeRobot's keeps the current device's)."""
    state = lerobot_random.get_rng_state()
    if torch.cuda.is_available() and torch.cuda.device_count() > 1:
        state[_CUDA_ALL] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`get_rng_state` returned (LeRobot's ``random_utils.set_rng_state``)."""
    lerobot_random.set_rng_state(state)
    if _CUDA_ALL in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state[_CUDA_ALL])
