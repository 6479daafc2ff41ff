"""Random horizontal flips of training samples (x -> -x in the agent frame; what changes sign
and why only training flips: data/README.md), and the (seed, epoch) sampler that decides them.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch.utils.data import Dataset, Sampler

from data.batch import SceneSample

# feature columns
AGENT_X, AGENT_YAW_RATE = 0, 4
LANE_X, LANE_YAW = 0, 2
VEC_X, VEC_LEFT, VEC_RIGHT, VEC_YAW = 0, 2, 3, 5


def _negate(x: torch.Tensor, cols: list[int]) -> torch.Tensor:
    sign = torch.ones(x.shape[-1], dtype=x.dtype)
    sign[cols] = -1.0
    return x * sign


def flip_sample(sample: SceneSample) -> SceneSample:
    """The mirror of one sample (a new one: samples are shared and read-only)."""
    agent_cols = [AGENT_X, AGENT_YAW_RATE]
    vec = _negate(sample.vec, [VEC_X, VEC_YAW])
    perm = torch.arange(vec.shape[-1])
    perm[VEC_LEFT], perm[VEC_RIGHT] = VEC_RIGHT, VEC_LEFT
    return replace(
        sample,
        hist=_negate(sample.hist, agent_cols),
        gt=_negate(sample.gt, [0]),
        cand=_negate(sample.cand, [0]),
        cand_agent=_negate(sample.cand_agent, agent_cols),
        agents=_negate(sample.agents, agent_cols),
        lanes=_negate(sample.lanes, [LANE_X, LANE_YAW]),
        vec=vec[..., perm],
    )


class RandomFlip(Dataset):
    """A view of ``dataset`` indexed by ``(index, flip)`` pairs (from ``EpochSampler``):
    the sample, mirrored when ``flip`` is True. A plain index is never flipped."""

    def __init__(self, dataset: Dataset, prob: float):
        self.dataset = dataset
        self.prob = float(prob)
        # A sample's mirror never changes: made once, then shared like the sample itself
        # (flipping costs about a millisecond, as much as a training step spends on it).
        self._mirrored: dict[int, object] = {}

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        index, flip = key if isinstance(key, tuple) else (key, False)
        if not flip:
            return self.dataset[index]
        mirrored = self._mirrored.get(index)
        if mirrored is None:
            mirrored = self._mirrored[index] = flip_sample(self.dataset[index])
        return mirrored


class EpochSampler(Sampler):
    """Shuffled ``(index, flip)`` pairs that depend only on (seed, epoch, prob).

    Not drawn from the global RNG: a run resumed from a checkpoint sees the same
    order and the same flips in each epoch as an uninterrupted one. Lightning calls
    ``set_epoch`` at the start of every training epoch.
    """

    def __init__(self, size: int, prob: float, seed: int = 0, epoch_fn=None):
        self.size, self.prob, self.seed = int(size), float(prob), int(seed)
        self.epoch = 0
        # Under DDP Lightning wraps this sampler and set_epoch no longer reaches it;
        # epoch_fn (the trainer's current epoch) still does.
        self.epoch_fn = epoch_fn

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.size

    def __iter__(self):
        epoch = self.epoch if self.epoch_fn is None else int(self.epoch_fn())
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        order = torch.randperm(self.size, generator=g).tolist()
        flips = (torch.rand(self.size, generator=g) < self.prob).tolist()
        return iter(zip(order, flips))
