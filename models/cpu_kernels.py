"""Numba CPU kernels of the members' searches without gradients, each beside its torch
reference in models/layers.py (which is also the GPU path). Both return what the reference
returns, bit for bit: the same operations in the same order and dtype.

- `lloyd_from_starts(points, starts, iters)` -> (assign [B, S] int64, size [B, k] int64,
  centres [B, k, D]) for CPU float tensors points [B, S, D] and starts [B, k, D]: the rounds
  of ``batched_kmeans`` (reference ``lloyd_rounds``). Every point to its nearest centre by
  Euclidean distance (ties to the lower index), then every non-empty cluster's centre to
  its points' mean (an emptied one keeps its centre), until the assignment repeats or after
  ``iters`` updates. Each sample stops on its own here, where the torch loop runs until the
  last sample converges; a converged sample's later rounds reproduce it exactly. Sums run
  in the points' order, as scatter_add does. PGP's training step clusters 64 samples of
  64 targets every batch: in torch about 40 small launch-bound kernels.
- `nearest_points(queries, centres)` -> (squared distance [B, Q], index [B, Q] int64) for
  CPU float tensors queries [B, Q, 2] and centres [B, V, 2] (V >= 1): each query's nearest
  centre of its own sample (reference ``nearest_points_torch``), the first on ties, NaN
  propagated as torch's min does. LAformer's mode scorer looks up 120 positions a target
  among ~135 lane vectors every batch.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit


@njit(cache=True)
def _lloyd(points, centres, iters, assign, size):
    batch, count, width = points.shape
    k = centres.shape[1]
    previous = np.empty(count, dtype=np.int64)
    sums = np.empty((k, width), dtype=points.dtype)
    for b in range(batch):
        for done in range(iters + 1):
            for s in range(count):
                best, best_distance = 0, np.inf
                for c in range(k):
                    total = points.dtype.type(0)
                    for d in range(width):
                        diff = points[b, s, d] - centres[b, c, d]
                        total += diff * diff
                    distance = np.sqrt(total)
                    if distance < best_distance:
                        best, best_distance = c, distance
                assign[b, s] = best
            size[b, :] = 0
            for s in range(count):
                size[b, assign[b, s]] += 1
            if done == iters or (done > 0 and np.array_equal(assign[b], previous)):
                break  # converged: the centres would not move again
            previous[:] = assign[b]
            sums[:] = 0
            for s in range(count):
                for d in range(width):
                    sums[assign[b, s], d] += points[b, s, d]
            for c in range(k):
                if size[b, c] > 0:
                    for d in range(width):
                        centres[b, c, d] = sums[c, d] / points.dtype.type(size[b, c])


def lloyd_from_starts(
    points: torch.Tensor, starts: torch.Tensor, iters: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    points_np = points.detach().contiguous().numpy()
    centres = starts.detach().to(points.dtype).contiguous().numpy().copy()
    batch, count, _ = points_np.shape
    assign = np.zeros((batch, count), dtype=np.int64)
    size = np.zeros((batch, centres.shape[1]), dtype=np.int64)
    _lloyd(points_np, centres, int(iters), assign, size)
    return torch.from_numpy(assign), torch.from_numpy(size), torch.from_numpy(centres)


@njit(cache=True)
def _nearest(queries, centres, squared, index):
    batch, count, _ = queries.shape
    for b in range(batch):
        for q in range(count):
            best, best_squared = 0, np.inf
            for v in range(centres.shape[1]):
                dx = queries[b, q, 0] - centres[b, v, 0]
                dy = queries[b, q, 1] - centres[b, v, 1]
                d2 = dx * dx + dy * dy
                if d2 != d2:  # NaN: torch's min returns the first NaN
                    best, best_squared = v, d2
                    break
                if d2 < best_squared:
                    best, best_squared = v, d2
            squared[b, q], index[b, q] = best_squared, best


def nearest_points(
    queries: torch.Tensor, centres: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    queries_np = queries.detach().contiguous().numpy()
    centres_np = centres.detach().to(queries.dtype).contiguous().numpy()
    squared = np.empty(queries_np.shape[:2], dtype=queries_np.dtype)
    index = np.empty(queries_np.shape[:2], dtype=np.int64)
    _nearest(queries_np, centres_np, squared, index)
    return torch.from_numpy(squared), torch.from_numpy(index)
