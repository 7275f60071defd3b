"""The order a run draws its training samples in, and each sample's own random draws, as a
function of the run's seed and the position in it alone.

Epoch ``e``'s order is a permutation drawn from ``(seed, e)``, sharded over the processes as
``DistributedSampler`` shards it (padded to a multiple of the world size, rank ``r`` taking
every ``world``-th entry from ``r``). Every entry also carries the seed of its own generator,
drawn from ``(seed, e, position in the epoch)``, and the dataset draws that sample's crop and
dropped scans from it (:class:`Seeded`). So what a step trains on depends on ``(seed, epoch,
batch)`` only: not on how many loader workers made it, on what came before it in the process,
or on whether the run was stopped and resumed there (:meth:`EpochSampler.set_position`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any, Protocol

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

# Purposes of a derived seed, so that no epoch's order shares a stream with a sample's draws.
_ORDER, _ITEM = 0, 1


def derived_seed(*words: int) -> int:
    """A 64-bit seed hashed from non-negative integers (numpy's SeedSequence)."""
    return int(np.random.SeedSequence(list(words)).generate_state(1, np.uint64)[0])


class EpochSampler(Sampler):
    """Yields ``(index, item_seed)`` for one process's share of an epoch, from the batch set by
    :meth:`set_position` (0 of epoch 0 at first) to the epoch's end. ``batches`` is the number
    of batches of ``batch_size`` an epoch has on each process (the last one may be short)."""

    def __init__(self, samples: int, batch_size: int, seed: int, rank: int = 0,
                 world: int = 1) -> None:
        if samples <= 0 or batch_size <= 0 or seed < 0 or not 0 <= rank < world:
            raise ValueError(f"EpochSampler needs samples > 0, batch_size > 0, seed >= 0 and "
                             f"0 <= rank < world; got {samples}, {batch_size}, {seed}, {rank}, "
                             f"{world}")
        self.samples, self.batch_size, self.seed = samples, batch_size, seed
        self.rank, self.world = rank, world
        self.per_rank = math.ceil(samples / world)
        self.batches = math.ceil(self.per_rank / batch_size)
        self.epoch, self.batch = 0, 0

    def set_position(self, epoch: int, batch: int) -> None:
        """The next iteration starts at batch ``batch`` of epoch ``epoch`` (0-based)."""
        if epoch < 0 or not 0 <= batch < self.batches:
            raise ValueError(f"no batch {batch} in epoch {epoch} (an epoch has {self.batches})")
        self.epoch, self.batch = epoch, batch

    def order(self, epoch: int) -> list[int]:
        """Epoch ``epoch``'s permutation of the samples, padded to a multiple of the world."""
        gen = torch.Generator().manual_seed(derived_seed(self.seed, _ORDER, epoch))
        perm = torch.randperm(self.samples, generator=gen).tolist()
        total = self.per_rank * self.world
        return (perm * math.ceil(total / self.samples))[:total]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        order = self.order(self.epoch)
        for i in range(self.batch * self.batch_size, self.per_rank):
            position = self.rank + self.world * i
            yield order[position], derived_seed(self.seed, _ITEM, self.epoch, position)

    def __len__(self) -> int:
        return self.per_rank - self.batch * self.batch_size


class Drawn(Protocol):
    """A dataset whose items can be drawn with a given generator (None: torch's global one)."""

    def __len__(self) -> int: ...

    def item(self, index: int, generator: torch.Generator | None = None) -> Any: ...


class Seeded(Dataset):
    """``dataset``'s items by :class:`EpochSampler`'s keys ``(index, item_seed)``: each drawn
    with a generator seeded by its own seed."""

    def __init__(self, dataset: Drawn) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> Any:
        index, seed = key
        return self.dataset.item(index, torch.Generator().manual_seed(seed))
