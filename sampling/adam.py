"""Gradient refinement of a selection with Adam on any risk (the paper's Algorithm 1 step).

The gradient of sum_s w_s min_j L(y_s, c_j) flows only through each proposal's
minimising centre, so it is the weighted sum of each matched pair's gradient, written out
by hand (risk.matched_loss_grad): the same gradient autograd gives through torch.min (up
to exact ties; checked against the autograd loop in tests), at a fraction of the cost.

For metric terms (ADE, FDE) the exact assignment is also kept cheaply across Adam's small
steps with triangle-inequality bounds (Hamerly's trick for k-means): a proposal's
distances to all k centres are recomputed only when the upper bound on its assigned
distance exceeds the lower bound on every other. This changes no iterate, only the cost.
Adam is elementwise, so running it per agent chunk equals one batched run.
"""

from __future__ import annotations

import torch

from sampling.cells import gather_traj
from sampling.risk import Risk, agent_chunks, level_risk

Levels = tuple[tuple[int, float], ...]
METRIC_TERMS = ("ade", "fde")
ADAM_CHUNK_ELEMENTS = 1 << 24
BOUND_SLACK = 1e-5  # metres: float rounding in the bounds never hides a reassignment


def risk_of(traj, weight, centres, risk: Risk, levels: Levels) -> torch.Tensor:
    """Level risk [A] of centres [A,k,T,2], chunked."""
    out = []
    per_agent = traj.shape[1] * centres.shape[1] * traj.shape[2]
    with torch.no_grad():
        for sl in agent_chunks(traj.shape[0], per_agent):
            out.append(
                level_risk(risk, risk.pair_losses(traj[sl], centres[sl]), weight[sl], levels)
            )
    return torch.cat(out)


def _nearest_two(d: torch.Tensor):
    """(argmin, min, second min) along the last dim; second min is inf for one centre."""
    if d.shape[-1] == 1:
        return (
            torch.zeros_like(d[..., 0], dtype=torch.long),
            d[..., 0],
            torch.full_like(d[..., 0], float("inf")),
        )
    val, idx = d.topk(2, dim=-1, largest=False)
    return idx[..., 0], val[..., 0], val[..., 1]


class NearestCentre:
    """Exact nearest-centre assignment [A,S] among the first `size` centres for one term."""

    def __init__(self, risk: Risk, name: str, size: int, y: torch.Tensor, c: torch.Tensor):
        self.risk, self.name, self.size = risk, name, size
        self.bounded = name in METRIC_TERMS
        self.refresh_all(y, c)

    def refresh_all(self, y, c):
        self.assign, self.upper, self.lower = _nearest_two(
            self.risk.term_loss(self.name, y, c[:, : self.size])
        )

    def update(self, y: torch.Tensor, c: torch.Tensor) -> None:
        """Make the assignment exact for centres c."""
        if not self.bounded:
            self.refresh_all(y, c)
            return
        stale = self.upper > self.lower - BOUND_SLACK
        if not stale.any():
            return
        ai, si = stale.nonzero(as_tuple=True)
        d = self.risk.term_loss(self.name, y[ai, si][:, None], c[ai, : self.size])[:, 0]
        assign, upper, lower = _nearest_two(d)
        self.assign[ai, si], self.upper[ai, si], self.lower[ai, si] = assign, upper, lower

    def matched(self, y: torch.Tensor, c: torch.Tensor, scale: torch.Tensor | None = None):
        """Loss [A,S] to the assigned centre and, given per-proposal scale [A,S], the
        gradient of sum_s scale_s loss_s with respect to c [A,k,T,2]; tightens the upper bound."""
        matched = gather_traj(c, self.assign)
        if scale is None:
            loss, grad = self.risk.matched_loss(self.name, y, matched), None
        else:
            loss, pair_grad = self.risk.matched_loss_grad(self.name, y, matched, scale)
            # Sum per centre as a matmul with the one-hot assignment (faster than scatter_add).
            onehot = torch.nn.functional.one_hot(self.assign, c.shape[1]).to(c.dtype)
            grad = torch.bmm(onehot.transpose(1, 2), pair_grad.flatten(2)).view_as(c)
        self.upper = loss.clone()
        return loss, grad

    def keep(self, rows: torch.Tensor) -> None:
        """Restrict the state to a subset of agents (Lloyd drops converged ones)."""
        self.assign, self.upper, self.lower = self.assign[rows], self.upper[rows], self.lower[rows]

    def moved(self, delta: torch.Tensor) -> None:
        """Centres moved by delta [A,k] (in this term's metric): loosen the bounds."""
        if self.bounded:
            self.upper = self.upper + delta.gather(1, self.assign)
            self.lower = self.lower - delta[:, : self.size].amax(-1, keepdim=True)


class Adam:
    """torch.optim.Adam's update (defaults: betas 0.9/0.999, eps 1e-8), written out for one
    tensor: the same iterates, without the optimizer's per-step overhead and lazy imports."""

    def __init__(self, param: torch.Tensor, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.param, self.lr, self.betas, self.eps = param, lr, betas, eps
        self.m, self.v, self.t = torch.zeros_like(param), torch.zeros_like(param), 0

    def step(self, grad: torch.Tensor) -> None:
        b1, b2 = self.betas
        self.t += 1
        self.m.lerp_(grad, 1 - b1)
        self.v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
        denom = (self.v.sqrt() / (1 - b2**self.t) ** 0.5).add_(self.eps)
        self.param.addcdiv_(self.m, denom, value=-self.lr / (1 - b1**self.t))


def adam_refine(
    traj: torch.Tensor,
    weight: torch.Tensor,
    centres: torch.Tensor,
    risk: Risk,
    levels: Levels,
    steps: int,
    lr: float,
    keep_best: bool = True,
    chunk_elements: int = ADAM_CHUNK_ELEMENTS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """`steps` Adam steps on the risk from `centres`. Returns (centres, risk [A]).

    keep_best=True returns, per agent, the best iterate seen (the start included), so the
    result is never worse than the start; False returns the last iterate (pure Alg. 1).
    """
    per_agent = traj.shape[1] * centres.shape[1] * traj.shape[2]
    out_c, out_r = [], []
    for sl in agent_chunks(traj.shape[0], per_agent, chunk_elements):
        c, r = _refine_chunk(traj[sl], weight[sl], centres[sl], risk, levels, steps, lr, keep_best)
        out_c.append(c)
        out_r.append(r)
    return torch.cat(out_c), torch.cat(out_r)


def _refine_chunk(y, w, start, risk, levels, steps, lr, keep_best):
    c = start.detach().clone()
    opt = Adam(c, lr)
    with torch.no_grad():
        parts = [
            (omega * coef, NearestCentre(risk, name, size, y, c))
            for size, omega in levels
            if omega
            for name, coef in risk.terms
            if coef
        ]
        best_c = c.detach().clone()
        best_r = torch.full_like(w[:, 0], float("inf"))
        for step in range(steps + 1):
            r = torch.zeros_like(best_r)
            grad = torch.zeros_like(c)
            for scale, part in parts:
                part.update(y, c)
                loss, g = part.matched(y, c, scale * w)
                r += scale * (w * loss).sum(-1)
                grad += g
            better = r < best_r if keep_best else torch.ones_like(r, dtype=torch.bool)
            best_r = torch.where(better, r, best_r)
            best_c = torch.where(better[:, None, None, None], c, best_c)
            if step == steps:
                break
            before = c.clone()
            opt.step(grad)
            for _, part in parts:
                if part.bounded:
                    part.moved(risk.matched_loss(part.name, before, c))
    return best_c, best_r
