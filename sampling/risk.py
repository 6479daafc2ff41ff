"""Risks: the loss between a proposal y_s and a selected trajectory c_j, and their expectation.

A risk is a weighted sum of terms, each the expected min over the selection:

    R(C) = sum_r coef_r * sum_s w_s * min_j L_r(y_s, c_j)

with L_r one of
- ``ade``:  mean over t of ||y_t - c_t||  (the paper's minADE_k risk, Eq. 3),
- ``fde``:  ||y_T - c_T||,
- ``miss``: sigmoid((max_t ||y_t - c_t|| - threshold) / tau), a smooth miss rate
  (threshold 2 m as in nuScenes MR_k).

Ordered selections add levels: prefix sizes L_i with weights omega_i, and the risk is
sum_i omega_i R(first L_i of C).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import torch

from sampling.types import SamplingError

RISK_TERMS = ("ade", "fde", "miss")
# Elements of one [chunk, S, k, T] intermediate: bounds memory and keeps it cache-sized
# (2 MiB in float32: each elementwise pass then runs from the core's L2 cache, about 3x
# faster on CPU than passes over L3-sized tensors).
CHUNK_ELEMENTS = 1 << 19


def agent_chunks(
    num_agents: int, elements_per_agent: int, budget: int = CHUNK_ELEMENTS
) -> Iterator[slice]:
    step = max(1, budget // max(1, elements_per_agent))
    for start in range(0, num_agents, step):
        yield slice(start, min(num_agents, start + step))


@dataclass(frozen=True)
class Risk:
    terms: tuple[tuple[str, float], ...]
    tau: float = 0.25
    miss_threshold: float = 2.0

    @classmethod
    def parse(
        cls, spec: str | Mapping[str, float] | Risk, tau: float = 0.25, miss_threshold: float = 2.0
    ) -> Risk:
        if isinstance(spec, Risk):
            return spec
        items = {spec: 1.0} if isinstance(spec, str) else dict(spec)
        if not items:
            raise SamplingError("risk mix is empty; give e.g. 'ade' or {'ade': 1.0, 'miss': 0.5}")
        for name, coef in items.items():
            if name not in RISK_TERMS:
                raise SamplingError(
                    f"unknown risk term {name!r}; valid terms: {', '.join(RISK_TERMS)}"
                )
            if float(coef) < 0:
                raise SamplingError(f"risk coefficient for {name!r} must be >= 0, got {coef}")
        if tau <= 0:
            raise SamplingError(f"risk tau must be > 0, got {tau}")
        return cls(
            tuple((n, float(c)) for n, c in items.items()), float(tau), float(miss_threshold)
        )

    @property
    def is_ade(self) -> bool:
        return len(self.terms) == 1 and self.terms[0][0] == "ade"

    @property
    def needs_steps(self) -> bool:
        return any(name in ("ade", "miss") for name, _ in self.terms)

    def _from_steps(self, name: str, steps: torch.Tensor) -> torch.Tensor:
        """Loss from per-step distances [..., T]."""
        if name == "ade":
            return time_mean(steps)
        if name == "fde":
            return steps[..., -1]
        return torch.sigmoid((steps.amax(-1) - self.miss_threshold) / self.tau)

    def term_loss(self, name: str, y: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """One term's loss between every proposal y [A,S,T,2] and centre c [A,k,T,2]: [A,S,k]."""
        if name == "fde":
            return norm2(y[:, :, None, -1] - c[:, None, :, -1])
        return self._from_steps(name, pairwise_step_distances(y, c))

    def pair_losses(self, y: torch.Tensor, c: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every term's loss between proposals y [A,S,T,2] and selection c [A,k,T,2]: [A,S,k]."""
        out: dict[str, torch.Tensor] = {}
        steps = pairwise_step_distances(y, c) if self.needs_steps else None
        for name, _ in self.terms:
            if name == "fde" and steps is None:
                out[name] = norm2(y[:, :, None, -1] - c[:, None, :, -1])
            else:
                out[name] = self._from_steps(name, steps)
        return out

    def matched_loss(self, name: str, y: torch.Tensor, c_matched: torch.Tensor) -> torch.Tensor:
        """One term's loss between y [A,S,T,2] and the trajectory matched to each, [A,S,T,2] -> [A,S]."""
        if name == "fde":
            return norm2(y[:, :, -1] - c_matched[:, :, -1])
        return self._from_steps(name, norm2(y - c_matched))

    def matched_loss_grad(
        self, name: str, y: torch.Tensor, c_matched: torch.Tensor, scale: torch.Tensor
    ):
        """matched_loss [A,S] and the gradient of sum_s scale_s * loss_s with respect to
        c_matched [A,S,T,2].

        Written out by hand (it is the inner loop of Adam refinement); the gradient of a
        distance at zero is taken as 0, a subgradient."""
        diff = c_matched - y
        if name == "fde":
            last = diff[:, :, -1]
            dist = norm2(last)
            grad = torch.zeros_like(diff)
            grad[:, :, -1] = last * (scale / dist.clamp_min(1e-12))[..., None]
            return dist, grad
        dist = norm2(diff)  # [A,S,T]
        if name == "ade":
            factor = scale[:, :, None] / (dist.clamp_min(1e-12) * dist.shape[-1])
            return dist.mean(-1), diff.mul_(factor[..., None])
        top, t_star = dist.max(-1)
        loss = torch.sigmoid((top - self.miss_threshold) / self.tau)
        factor = scale * loss * (1 - loss) / (self.tau * top.clamp_min(1e-12))
        index = t_star[:, :, None, None].expand(*t_star.shape, 1, 2)
        grad = torch.zeros_like(diff)
        grad.scatter_(2, index, diff.gather(2, index) * factor[:, :, None, None])
        return loss, grad

    def cell_distance(self, losses: dict[str, torch.Tensor]) -> torch.Tensor:
        """The single distance that defines cells: the coefficient-weighted sum of the terms."""
        return sum(coef * losses[name] for name, coef in self.terms)


def time_mean(steps: torch.Tensor) -> torch.Tensor:
    """Mean over the last (time) dimension as a matrix-vector product: a reduction over a
    short contiguous dimension is 2-3x slower on CPU than the same sum as a matmul."""
    return steps @ steps.new_full((steps.shape[-1],), 1.0 / steps.shape[-1])


def norm2(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over a last dimension of size 2 (4x faster than vector_norm there)."""
    if torch.is_grad_enabled() and v.requires_grad:
        return torch.hypot(v[..., 0], v[..., 1])
    out = v[..., 0] * v[..., 0]
    return out.addcmul_(v[..., 1], v[..., 1]).sqrt_()


def pairwise_step_distances(y: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """||y_s,t - c_j,t|| for all s, j, t: y [A,S,T,2], c [A,k,T,2] -> [A,S,k,T]."""
    dx = y[:, :, None, :, 0] - c[:, None, :, :, 0]
    dy = y[:, :, None, :, 1] - c[:, None, :, :, 1]
    if torch.is_grad_enabled() and (y.requires_grad or c.requires_grad):
        return torch.hypot(dx, dy)
    # In place: this is the hot loop of every sampler, and memory traffic dominates.
    dx.mul_(dx).addcmul_(dy, dy)
    return dx.sqrt_()


def pairwise_ade(y: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """ADE between every proposal and every selected trajectory: [A,S,k]."""
    return time_mean(pairwise_step_distances(y, c))


def normalise_levels(levels: Mapping[int, float] | None, k: int) -> tuple[tuple[int, float], ...]:
    """Prefix levels for a k-selection, ascending; the plain problem is ((k, 1.0),)."""
    if not levels:
        return ((k, 1.0),)
    out: dict[int, float] = {}
    for size, omega in levels.items():
        size = int(size)
        if size < 1 or float(omega) < 0:
            raise SamplingError(
                f"ordered levels need sizes >= 1 and weights >= 0, got {size}: {omega}"
            )
        out[min(size, k)] = out.get(min(size, k), 0.0) + float(omega)
    out.setdefault(k, 0.0)
    if all(v == 0 for v in out.values()):
        raise SamplingError("ordered level weights are all zero")
    return tuple(sorted(out.items()))


def level_risk(
    risk: Risk,
    losses: dict[str, torch.Tensor],
    weight: torch.Tensor,
    levels: tuple[tuple[int, float], ...],
) -> torch.Tensor:
    """sum_i omega_i sum_r coef_r sum_s w_s min_{j < L_i} L_r[s, j]  -> [A]."""
    total = torch.zeros(weight.shape[0], dtype=weight.dtype, device=weight.device)
    for size, omega in levels:
        if omega == 0:
            continue
        for name, coef in risk.terms:
            best = losses[name][:, :, :size].amin(-1)
            total = total + (omega * coef) * (weight * best).sum(-1)
    return total


def expected_risk(
    selection_traj: torch.Tensor,
    traj: torch.Tensor,
    weight: torch.Tensor,
    risk: str | Mapping[str, float] | Risk = "ade",
    tau: float = 0.25,
) -> torch.Tensor:
    """The risk under q of a selection: selection [A,k,T,2], traj [A,S,T,2], weight [A,S] -> [A].

    For risk="ade" this is E_q[minADE_k]; with q = uniform weights on oracle futures it is
    the true expected minADE_k.
    """
    spec = Risk.parse(risk, tau)
    if (
        selection_traj.dim() != 4
        or selection_traj.shape[0] != traj.shape[0]
        or selection_traj.shape[2:] != traj.shape[2:]
    ):
        raise SamplingError(
            f"selection {tuple(selection_traj.shape)} does not match proposals {tuple(traj.shape)} "
            "([A, k, T, 2] vs [A, S, T, 2])"
        )
    k = selection_traj.shape[1]
    traj = torch.where(
        (weight > 0)[:, :, None, None], traj, torch.zeros((), dtype=traj.dtype, device=traj.device)
    )
    weight = weight.to(traj.dtype)
    levels = ((k, 1.0),)
    out = []
    per_agent = traj.shape[1] * k * traj.shape[2]
    with torch.no_grad():
        for sl in agent_chunks(traj.shape[0], per_agent):
            losses = spec.pair_losses(traj[sl], selection_traj[sl].to(traj.dtype))
            out.append(level_risk(spec, losses, weight[sl], levels))
    return torch.cat(out) if out else torch.zeros(0, dtype=traj.dtype, device=traj.device)
