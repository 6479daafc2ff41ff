"""Input checks shared by every sampler: one clear SamplingError per problem."""

from __future__ import annotations

import torch

from sampling.types import SamplingError

WEIGHT_SUM_TOLERANCE = 1e-3


def _first_bad(mask: torch.Tensor) -> int:
    return int(mask.nonzero()[0, 0])


def check_inputs(
    traj: torch.Tensor, weight: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate (traj [A,S,T,2], weight [A,S], k) and return them with padding zeroed.

    Padded proposals (weight 0) may hold anything, NaN included: they are replaced by
    zeros so that no arithmetic on them can poison a valid agent.
    """
    if not isinstance(traj, torch.Tensor) or not isinstance(weight, torch.Tensor):
        raise SamplingError("traj and weight must be torch tensors")
    if traj.dim() != 4 or traj.shape[-1] != 2:
        raise SamplingError(f"traj must be [A, S, T, 2], got {tuple(traj.shape)}")
    if not traj.is_floating_point():
        raise SamplingError(f"traj must be a floating tensor, got {traj.dtype}")
    if weight.shape != traj.shape[:2]:
        raise SamplingError(
            f"weight must be [A, S] = {tuple(traj.shape[:2])} to match traj, got {tuple(weight.shape)}"
        )
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise SamplingError(f"k must be a positive integer, got {k!r}")
    weight = weight.to(traj.dtype)
    if traj.device.type == "meta":  # no data to check; shapes only
        return traj, weight
    weight_sums = weight.sum(-1)  # finite rows have finite weights: the full check only if not
    if not torch.isfinite(weight_sums).all() and not torch.isfinite(weight).all():
        raise SamplingError(
            f"weight has a non-finite value for agent {_first_bad(~torch.isfinite(weight))}"
        )
    # One min answers both "any negative?" and "all valid?" (10x cheaper than the masks).
    low = weight.min() if weight.numel() else None
    if low is not None and low < 0:
        raise SamplingError(f"weight has a negative value for agent {_first_bad(weight < 0)}")
    valid = None if low is not None and low > 0 else weight > 0  # None: all are valid
    # A sum is finite when all its values are (one pass, ~20x cheaper than isfinite over
    # every value): first per agent, then per proposal of the agents whose sum is not
    # (NaN padding, a bad value, or a huge finite proposal overflowing), then value by value.
    agents = (~torch.isfinite(traj.reshape(traj.shape[0], -1).sum(-1))).nonzero()[:, 0]
    if len(agents):
        suspect = traj[agents]
        bad = ~torch.isfinite(suspect.flatten(2).sum(-1))
        if valid is not None:
            bad = bad & valid[agents]
        if bad.any():
            bad = bad & ~torch.isfinite(suspect).flatten(2).all(-1)
        if bad.any():
            a, s = (int(v) for v in bad.nonzero()[0])
            raise SamplingError(
                f"traj has NaN/inf in proposal {s} of agent {int(agents[a])} (a proposal with "
                "non-zero weight)"
            )
    n_valid = (
        torch.full(weight.shape[:1], weight.shape[1], device=weight.device)
        if valid is None
        else valid.sum(-1)
    )
    short = n_valid < k
    if short.any():
        a = _first_bad(short)
        raise SamplingError(
            f"k={k} is larger than the {int(n_valid[a])} valid (non-zero weight) proposals "
            f"of agent {a}"
        )
    off = (weight_sums - 1).abs() > WEIGHT_SUM_TOLERANCE
    if off.any():
        a = _first_bad(off)
        raise SamplingError(
            f"weights of agent {a} sum to {float(weight[a].sum()):.6f}, not 1; "
            "normalise each agent's weights (w / (M * P) summed over members)"
        )
    if valid is not None and not valid.all():
        traj = torch.where(
            valid[:, :, None, None], traj, torch.zeros((), dtype=traj.dtype, device=traj.device)
        )
    return traj, weight
