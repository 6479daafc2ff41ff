"""Pooling members' proposals into one weighted set q(y) (paper, Eq. 1).

q(y) = sum_m sum_p sum_n  w_m * prob[m, p, n] / P_m * delta(y - traj[m, p, n]):
each MC-dropout pass counts as a pseudo-member (weight w_m / P_m), and with
uniform member weights w_m = 1 / M every proposal weight is prob / (M * P).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from common.errors import EnsembleError
from ensemble.proposals import ProposalSet

WEIGHT_SUM_TOLERANCE = 1e-4


@dataclass
class PooledSet:
    """The pooled proposals of an ensemble, ready for a sampler."""

    tokens: list[str]
    traj: torch.Tensor  # [A, S, T, 2] float32 (coordinates as the members stored them)
    weight: torch.Tensor  # [A, S] float32, sums to 1 per agent
    source: np.ndarray  # [S, 2] int: (member index, pass index) of each proposal

    @property
    def num_proposals(self) -> int:
        return int(self.traj.shape[1])

    def require_k(self, k: int) -> None:
        if k > self.num_proposals:
            raise EnsembleError(
                f"k = {k} is larger than the {self.num_proposals} pooled proposals; "
                "lower k or add members"
            )
        if k < 1:
            raise EnsembleError(f"k = {k}: k must be at least 1")

    def subset(self, index: np.ndarray) -> PooledSet:
        """The pooled set of agents ``index`` only."""
        picked = torch.as_tensor(index, device=self.traj.device)
        return PooledSet(
            [self.tokens[i] for i in index], self.traj[picked], self.weight[picked], self.source
        )

    def to(self, device: torch.device | str) -> PooledSet:
        return PooledSet(self.tokens, self.traj.to(device), self.weight.to(device), self.source)

    def shifted(self, offset: torch.Tensor) -> PooledSet:
        """The same set with ``offset [A, 2]`` subtracted (e.g. global -> target-centred)."""
        return PooledSet(
            self.tokens, self.traj - offset[:, None, None, :], self.weight, self.source
        )


def check_member_weights(member_weights: Sequence[float], count: int) -> np.ndarray:
    weights = np.asarray(member_weights, dtype=np.float64)
    if weights.shape != (count,):
        raise EnsembleError(
            f"member_weights has {weights.size} entries for {count} members; give one per member"
        )
    if not np.isfinite(weights).all() or (weights < 0).any():
        raise EnsembleError(f"member_weights {weights.tolist()} must be finite and >= 0")
    if abs(weights.sum() - 1.0) > WEIGHT_SUM_TOLERANCE:
        raise EnsembleError(f"member_weights sum to {weights.sum():.6f}, not 1; normalise them")
    return weights


def pool(
    proposal_sets: Sequence[ProposalSet], member_weights: Sequence[float] | None = None
) -> PooledSet:
    """Concatenate all members' passes and modes with weights w_m * prob / P_m."""
    if len(proposal_sets) == 0:
        raise EnsembleError("empty ensemble: nothing to pool")
    first = proposal_sets[0]
    for index, member in enumerate(proposal_sets):
        if member.tokens != first.tokens:
            raise EnsembleError(
                f"pool: member {index} ({member.path}) has other tokens than member 0 "
                f"({first.path})"
            )
        if member.traj.shape[3:] != first.traj.shape[3:]:
            raise EnsembleError(
                f"pool: member {index} ({member.path}) has horizon {member.traj.shape[3]} "
                f"but member 0 has {first.traj.shape[3]}"
            )
    return pool_tensors(
        list(first.tokens),
        [torch.from_numpy(np.asarray(m.traj, dtype=np.float32)) for m in proposal_sets],
        [torch.from_numpy(np.asarray(m.prob, dtype=np.float32)) for m in proposal_sets],
        member_weights,
    )


def pool_tensors(
    tokens: list[str],
    trajs: Sequence[torch.Tensor],
    probs: Sequence[torch.Tensor],
    member_weights: Sequence[float] | None = None,
) -> PooledSet:
    """``pool`` on members' tensors (traj [A, P, N, T, 2], prob [A, P, N], float32, any device):
    the in-memory predictor pools here, the proposal files through ``pool``."""
    count = len(trajs)
    weights = (
        np.full(count, 1.0 / count)
        if member_weights is None
        else check_member_weights(member_weights, count)
    )
    pooled_traj, pooled_weight, sources = [], [], []
    for index, (traj, prob) in enumerate(zip(trajs, probs)):
        agents, passes, modes = prob.shape
        # Renormalise each pass exactly (files allow a small tolerance) before weighting.
        prob = prob / prob.sum(dim=2, keepdim=True)
        pooled_traj.append(traj.reshape(agents, passes * modes, *traj.shape[3:]))
        pooled_weight.append(float(weights[index] / passes) * prob.reshape(agents, passes * modes))
        pass_ids = np.repeat(np.arange(passes), modes)
        sources.append(np.stack([np.full(passes * modes, index), pass_ids], axis=1))
    return PooledSet(
        list(tokens),
        torch.cat(pooled_traj, dim=1).float(),
        torch.cat(pooled_weight, dim=1).float(),
        np.concatenate(sources, axis=0),
    )
