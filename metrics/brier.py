"""Brier-minFDE_k and Brier-minADE_k per agent: a displacement error plus (1 - p)^2.

    brier_min_fde(pred, prob, gt, k) = FDE(best) + (1 - p_best)^2,  best = lowest FDE
    brier_min_ade(pred, prob, gt, k) = ADE(best) + (1 - p_best)^2,  best = lowest ADE

over the first min(k, K) modes in the devkit's probability order (``metrics.ranking``, the
modes minADE_k and minFDE_k see, so the first terms ARE those metrics), with p the best
mode's probability renormalised over those modes; on tied errors the more probable mode is
the best. Probabilities only rank modes in the devkit's metrics; here they also score, so a
selector whose probabilities mean nothing pays up to 1 per agent.

The definition is Argoverse's (facts read in the sources, no code taken): argoverse-api
``argoverse/evaluation/eval_forecasting.py::get_displacement_errors_and_miss_rate`` keeps the
``max_guesses`` most probable trajectories (stable sort), renormalises their probabilities,
takes as best the lowest endpoint error (strict ``<``: the first on ties) and reports
brier-minFDE = its FDE + (1 - p)^2; Argoverse 2's av2-api
``datasets/motion_forecasting/eval/metrics.py::compute_brier_fde`` is the same per-mode
FDE + (1 - p)^2 (probabilities optionally normalised). Argoverse's brier-minADE adds the
penalty to the ADE of that lowest-FDE trajectory (its minADE is that ADE too); here minADE_k
is the devkit's (the lowest ADE), so brier_min_ade takes the lowest-ADE mode and its
probability. The two agree whenever one mode has both the lowest ADE and the lowest FDE.
Tied probabilities at the cut-off follow the devkit's order, as minADE_k does.
"""

import torch

from common.errors import MetricsError
from metrics.displacement import _result_dtype, as_tensors, check_inputs, pointwise_distances
from metrics.ranking import devkit_mode_order


def _brier(pred, prob, gt, k: int, reduce) -> torch.Tensor:
    pred, prob, gt = as_tensors(pred, prob, gt)
    check_inputs(pred, prob, gt, k)
    if (prob < 0).any():
        raise MetricsError("prob has a negative value; probabilities must be >= 0")
    distances = pointwise_distances(pred, gt.unsqueeze(1))  # [A, K, T]
    top = devkit_mode_order(prob)[:, : min(k, pred.shape[1])]
    error = torch.gather(reduce(distances), 1, top)  # [A, k'] in probability order
    p = torch.gather(prob.to(distances.dtype), 1, top)
    p = p / p.sum(-1, keepdim=True).clamp_min(torch.finfo(p.dtype).tiny)
    best = error.argmin(-1, keepdim=True)  # the first (most probable) of tied minima
    value = error.gather(1, best) + (1.0 - p.gather(1, best)) ** 2
    return value[:, 0].to(_result_dtype(pred))


def brier_min_ade(pred: torch.Tensor, prob: torch.Tensor, gt: torch.Tensor, k: int) -> torch.Tensor:
    """Per-agent brier-minADE_k [A]: minADE_k + (1 - p)^2, p of the lowest-ADE mode."""
    return _brier(pred, prob, gt, k, lambda d: d.mean(-1))


def brier_min_fde(pred: torch.Tensor, prob: torch.Tensor, gt: torch.Tensor, k: int) -> torch.Tensor:
    """Per-agent brier-minFDE_k [A]: minFDE_k + (1 - p)^2, p of the lowest-FDE mode."""
    return _brier(pred, prob, gt, k, lambda d: d[..., -1])
