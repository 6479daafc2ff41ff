"""Brier-minFDE_k / Brier-minADE_k (metrics.brier) against values worked out by hand."""

import pytest
import torch

import metrics
from common.errors import MetricsError

T = 12


def example():
    """Agent 0: ground truth (0, t); modes by probability 0.5, 0.3, 0.2:
    m0 3 m to the side all along (ADE 3, FDE 3), m1 exact but 2 m off at the end
    (ADE 2/12, FDE 2), m2 1 m to the side (ADE 1, FDE 1).
    Agent 1: two identical modes (probabilities 0.3, 0.7) 1 m off: tied errors."""
    t = torch.arange(1, T + 1, dtype=torch.float64)
    gt = torch.stack([torch.zeros(T, dtype=torch.float64), t], -1)
    m0 = gt + torch.tensor([3.0, 0.0], dtype=torch.float64)
    m1 = gt.clone()
    m1[-1, 0] = 2.0
    m2 = gt + torch.tensor([1.0, 0.0], dtype=torch.float64)
    pred = torch.stack([torch.stack([m0, m1, m2]), torch.stack([m2, m2, m0])])
    prob = torch.tensor([[0.5, 0.3, 0.2], [0.3, 0.7, 0.0]], dtype=torch.float64)
    return pred, prob, torch.stack([gt, gt])


@pytest.mark.parametrize(
    ("k", "fde", "ade"),
    [
        # k = 1: m0 alone, p = 1 after renormalising.
        (1, [3.0, 1.0], [3.0, 1.0]),
        # k = 2: m0, m1 at 0.625, 0.375; the lowest FDE and ADE are both m1's.
        (2, [2 + 0.625**2, 1 + 0.3**2], [2 / 12 + 0.625**2, 1 + 0.3**2]),
        # k = 3: the lowest FDE is m2's (p 0.2), the lowest ADE m1's (p 0.3).
        (3, [1 + 0.8**2, 1 + 0.3**2], [2 / 12 + 0.7**2, 1 + 0.3**2]),
    ],
)
def test_brier_values_by_hand(k, fde, ade):
    pred, prob, gt = example()
    torch.testing.assert_close(metrics.brier_min_fde(pred, prob, gt, k), torch.tensor(fde).double())
    torch.testing.assert_close(metrics.brier_min_ade(pred, prob, gt, k), torch.tensor(ade).double())
    # The first terms are the devkit's minFDE_k / minADE_k themselves.
    assert (metrics.brier_min_fde(pred, prob, gt, k) >= metrics.min_fde(pred, prob, gt, k)).all()


def test_brier_running_mean_and_bad_probabilities():
    pred, prob, gt = example()
    running = metrics.BrierMinFDE(k=3)
    running.update(pred[:1], prob[:1], gt[:1])
    running.update(pred[1:], prob[1:], gt[1:])
    assert running.compute().item() == pytest.approx((1.64 + 1.09) / 2)
    ade = metrics.BrierMinADE(k=2)
    ade.update(pred.float(), prob.float(), gt.float())
    assert ade.compute().item() == pytest.approx((2 / 12 + 0.625**2 + 1.09) / 2, abs=1e-6)
    with pytest.raises(MetricsError, match="negative"):
        metrics.brier_min_fde(pred, -prob, gt, 3)
