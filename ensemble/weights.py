"""Member weights fitted on a held-out split: EM (MAP, Dirichlet prior) for the mixture
weights of q(y) = sum_m w_m q_m(y) under an ADE kernel likelihood of the ground truth
(why this choice: ensemble/README.md)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.errors import EnsembleError
from ensemble.proposals import ProposalSet


def member_log_likelihoods(
    proposal_sets: Sequence[ProposalSet], gt: np.ndarray, bandwidth: float
) -> np.ndarray:
    """``[A, M]`` log q_m(gt) under the ADE kernel (normalising constants dropped: shared)."""
    columns = []
    for member in proposal_sets:
        ade = np.linalg.norm(member.traj - gt[:, None, None], axis=-1).mean(axis=-1)  # [A, P, N]
        log_kernel = -(ade**2) / (2.0 * bandwidth**2)
        prob = member.prob / member.passes
        with np.errstate(divide="ignore"):
            log_terms = np.log(prob) + log_kernel
        top = log_terms.max(axis=(1, 2), keepdims=True)
        columns.append(top[:, 0, 0] + np.log(np.exp(log_terms - top).sum(axis=(1, 2))))
    return np.stack(columns, axis=1)


def fit_member_weights(
    proposal_sets: Sequence[ProposalSet],
    gt: np.ndarray,
    bandwidth: float = 2.0,
    prior: float = 0.1,
    iterations: int = 200,
    tolerance: float = 1e-8,
) -> np.ndarray:
    """EM (MAP) for the mixture weights; ``gt [A, T, 2]`` in the proposals' coordinates.

    ``prior`` adds ``prior * A / M`` pseudo-agents to every member (a symmetric Dirichlet),
    which keeps a member that is never the best from being switched off entirely.
    """
    if not proposal_sets:
        raise EnsembleError("fit_member_weights: empty ensemble")
    if bandwidth <= 0:
        raise EnsembleError(f"member weight bandwidth must be > 0 metres, got {bandwidth}")
    log_lik = member_log_likelihoods(proposal_sets, np.asarray(gt, dtype=np.float64), bandwidth)
    agents, count = log_lik.shape
    pseudo = max(prior, 0.0) * agents / count
    weights = np.full(count, 1.0 / count)
    previous = -np.inf
    for _ in range(iterations):
        joint = log_lik + np.log(np.maximum(weights, 1e-300))
        top = joint.max(axis=1, keepdims=True)
        log_total = top[:, 0] + np.log(np.exp(joint - top).sum(axis=1))
        responsibility = np.exp(joint - log_total[:, None])
        weights = (responsibility.sum(axis=0) + pseudo) / (agents + count * pseudo)
        objective = float(log_total.mean())
        if objective - previous < tolerance:
            break
        previous = objective
    return weights / weights.sum()
