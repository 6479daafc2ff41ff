"""The sampler's result type and error type (the contract in DESIGN.md), and a solver's."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from common.errors import MbrmError


class SamplingError(MbrmError, ValueError):
    """Bad sampler input or options (one line naming the agent, proposal or option)."""


@dataclass
class Selection:
    """k trajectories per agent with their probabilities.

    traj: [A, k, T, 2], prob: [A, k] (descending along k, each row sums to 1).
    """

    traj: torch.Tensor
    prob: torch.Tensor

    def __post_init__(self) -> None:
        if self.traj.shape[:2] != self.prob.shape:
            raise SamplingError(
                f"Selection.traj {tuple(self.traj.shape)} and prob {tuple(self.prob.shape)} "
                "disagree on [A, k]"
            )

    @property
    def k(self) -> int:
        return self.traj.shape[1]

    def first(self, k: int) -> Selection:
        """The first k trajectories, probabilities renormalised (for ordered selections)."""
        prob = self.prob[:, :k]
        return Selection(self.traj[:, :k], prob / prob.sum(-1, keepdim=True).clamp_min(1e-12))


@dataclass
class Solution:
    """An MBRM solver's output: centres [A,k,T,2], their risk [A] and the risk of the best
    start [A] (risk <= init_risk); masses [A,k], the centres' cell masses when the solver
    computed them (else None)."""

    centres: torch.Tensor
    risk: torch.Tensor
    init_risk: torch.Tensor
    masses: torch.Tensor | None = None
