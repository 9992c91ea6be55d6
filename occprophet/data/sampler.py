"""A resumable, sharded epoch sampler.

Ray's ``prepare_data_loader`` adds a ``DistributedSampler``, which can only restart an epoch
from its beginning.  A run restored from a mid-epoch checkpoint must continue with exactly the
samples an uninterrupted run would have seen next, so the order is a pure function of
(seed, epoch) and the sampler can start at any position.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import torch
from torch.utils.data import Sampler


class ShardedEpochSampler(Sampler[int]):
    """Indices of one rank's shard of ``epoch``'s permutation, from ``start`` (in samples)."""

    def __init__(self, length: int, rank: int = 0, world_size: int = 1, seed: int = 0,
                 shuffle: bool = True, drop_last: bool = False) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world of {world_size}")
        self.length, self.rank, self.world_size = length, rank, world_size
        self.seed, self.shuffle, self.drop_last = seed, shuffle, drop_last
        self.epoch, self.start = 0, 0

    @property
    def per_rank(self) -> int:
        if self.drop_last:
            return self.length // self.world_size
        return math.ceil(self.length / self.world_size)

    def set_position(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def indices(self, epoch: int) -> list[int]:
        if self.shuffle:
            gen = torch.Generator().manual_seed(self.seed * 100_003 + epoch)
            order = torch.randperm(self.length, generator=gen).tolist()
        else:
            order = list(range(self.length))
        total = self.per_rank * self.world_size
        order = (order + order[: total - len(order)])[:total]  # pad by wrapping, like DistributedSampler
        return order[self.rank:total:self.world_size]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices(self.epoch)[self.start:])

    def __len__(self) -> int:
        return max(self.per_rank - self.start, 0)
