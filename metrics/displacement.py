"""minADE_k, minFDE_k and miss rate per agent, as nuScenes' prediction devkit defines them.

The devkit (``nuscenes.eval.prediction.metrics``) ranks the K modes of each agent by
probability (see ``metrics.ranking``), takes the first ``min(k, K)`` of them (with fewer modes
than k the value for k is the value over all K) and reports the minimum over those of:

- ADE: the mean over the T steps of the L2 distance to the ground truth;
- FDE: the L2 distance at the last step;
- miss: 1 if the largest pointwise L2 distance is ``>= threshold`` (2 m), else 0, so the
  miss rate at k is 1 only when every one of the top-k modes misses.

Distances are computed in float64 (as the devkit does, which decides the exact ``>= 2 m``
comparison) unless the device lacks float64; the result has ``pred``'s dtype.
"""

import torch

from common.errors import MetricsError
from metrics.ranking import devkit_mode_order


def _compute_dtype(device: torch.device) -> torch.dtype:
    return torch.float32 if device.type == "mps" else torch.float64


def _result_dtype(pred: torch.Tensor) -> torch.dtype:
    return pred.dtype if pred.is_floating_point() else torch.float64


def as_tensors(*arrays) -> tuple[torch.Tensor, ...]:
    """Numpy arrays (or lists) become tensors; tensors pass through untouched."""
    return tuple(x if isinstance(x, torch.Tensor) else torch.as_tensor(x) for x in arrays)


def check_inputs(pred: torch.Tensor, prob: torch.Tensor, gt: torch.Tensor, k: int) -> None:
    """Raise MetricsError unless pred [A,K,T,2], prob [A,K], gt [A,T,2] and k >= 1 agree."""
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise MetricsError(f"pred must be [A, K, T, 2]; got shape {tuple(pred.shape)}")
    a, n_modes, t = pred.shape[:3]
    if n_modes < 1:
        raise MetricsError("pred has no modes (K = 0); give at least one mode per agent")
    if tuple(prob.shape) != (a, n_modes):
        raise MetricsError(f"prob must be [A, K] = [{a}, {n_modes}]; got {tuple(prob.shape)}")
    if gt.ndim != 3 or tuple(gt.shape) != (a, t, 2):
        raise MetricsError(f"gt must be [A, T, 2] = [{a}, {t}, 2]; got {tuple(gt.shape)}")
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise MetricsError(f"k must be an integer >= 1; got {k!r}")


def pointwise_distances(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L2 distance per step, [..., T]; written as sqrt(dx^2 + dy^2) to match numpy's norm bit
    for bit (both round the same two products and one sum)."""
    dtype = _compute_dtype(pred.device)
    diff = pred.to(dtype) - target.to(device=pred.device, dtype=dtype)
    return torch.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1])


def min_over_top_k(values: torch.Tensor, order: torch.Tensor, k: int) -> torch.Tensor:
    """Minimum of ``values [A, ..., K]`` over the first min(k, K) modes of ``order [A, K]``."""
    top = order[:, : min(k, order.shape[1])]
    top = top.reshape(top.shape[0], *([1] * (values.ndim - 2)), top.shape[1])
    return torch.gather(values, -1, top.expand(*values.shape[:-1], top.shape[-1])).amin(-1)


def _per_mode(pred, prob, gt, k, reduce) -> torch.Tensor:
    pred, prob, gt = as_tensors(pred, prob, gt)
    check_inputs(pred, prob, gt, k)
    per_mode = reduce(pointwise_distances(pred, gt.unsqueeze(1)))  # [A, K]
    return min_over_top_k(per_mode, devkit_mode_order(prob), k).to(_result_dtype(pred))


def min_ade(pred: torch.Tensor, prob: torch.Tensor, gt: torch.Tensor, k: int) -> torch.Tensor:
    """Per-agent minADE_k [A]."""
    return _per_mode(pred, prob, gt, k, lambda d: d.mean(-1))


def min_fde(pred: torch.Tensor, prob: torch.Tensor, gt: torch.Tensor, k: int) -> torch.Tensor:
    """Per-agent minFDE_k [A]."""
    return _per_mode(pred, prob, gt, k, lambda d: d[..., -1])


def miss_rate(
    pred: torch.Tensor, prob: torch.Tensor, gt: torch.Tensor, k: int, threshold: float = 2.0
) -> torch.Tensor:
    """Per-agent miss at k [A]: 1.0 when all top-k modes stray >= threshold metres, else 0.0."""
    return _per_mode(pred, prob, gt, k, lambda d: (d.amax(-1) >= threshold).to(d.dtype))


# Chunks of agents for the expected-risk functions keep [chunk, F, K, T] under ~2^24 values.
_EXPECTED_CHUNK_VALUES = 1 << 24


def _expected(pred, prob, futures, k, reduce, steps: slice = slice(None)) -> torch.Tensor:
    """Mean over the futures of the min over the top-k modes of ``reduce`` of the pointwise
    distances at ``steps``. Only the top-k modes and the steps the reduction reads are
    compared with the futures (the minADE/minFDE values are the same, bit for bit)."""
    pred, prob, futures = as_tensors(pred, prob, futures)
    if futures.ndim != 4 or futures.shape[-1] != 2:
        raise MetricsError(f"futures must be [A, F, T, 2]; got shape {tuple(futures.shape)}")
    a, f = futures.shape[:2]
    if f < 1:
        raise MetricsError("futures has no sampled futures (F = 0); give at least one")
    check_inputs(pred, prob, futures[:, 0], k)
    top = devkit_mode_order(prob)[:, : min(k, pred.shape[1])]
    pred = torch.gather(pred, 1, top[:, :, None, None].expand(-1, -1, *pred.shape[2:]))
    pred, futures = pred[:, :, steps], futures[:, :, steps]
    per_chunk = max(1, _EXPECTED_CHUNK_VALUES // max(1, f * pred.shape[1] * pred.shape[2]))
    out = []
    for start in range(0, a, per_chunk):
        sl = slice(start, start + per_chunk)
        dist = pointwise_distances(pred[sl].unsqueeze(1), futures[sl].unsqueeze(2))  # [a,F,k,T]
        out.append(reduce(dist).amin(-1).mean(-1))
    return torch.cat(out).to(_result_dtype(pred))


def expected_min_ade(
    pred: torch.Tensor, prob: torch.Tensor, futures: torch.Tensor, k: int
) -> torch.Tensor:
    """Per-agent expected minADE_k [A] under F sampled futures [A, F, T, 2]: the mean over the
    futures of the minADE_k each would give as the ground truth."""
    return _expected(pred, prob, futures, k, lambda d: d.mean(-1))


def expected_min_fde(
    pred: torch.Tensor, prob: torch.Tensor, futures: torch.Tensor, k: int
) -> torch.Tensor:
    """Per-agent expected minFDE_k [A] under F sampled futures [A, F, T, 2]."""
    return _expected(pred, prob, futures, k, lambda d: d[..., -1], steps=slice(-1, None))
