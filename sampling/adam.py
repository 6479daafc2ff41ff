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

kernel="native" (the default) runs the paper's case, ADE at one level on CPU, as one fused
C kernel (sampling/adam_kernel.py: the same iterates, about 10x less CPU time); other risks,
ordered levels, other devices, or a machine where the kernel cannot be built (one warning
line) take the eager torch path below, which kernel="eager" forces.
"""

from __future__ import annotations

import torch

from sampling import adam_kernel
from sampling.cells import gather_traj
from sampling.risk import Risk, agent_chunks, level_risk, time_mean
from sampling.types import SamplingError

Levels = tuple[tuple[int, float], ...]
METRIC_TERMS = ("ade", "fde")
ADAM_CHUNK_ELEMENTS = 1 << 22  # ~290 agents at S=120, k=10, T=12: fastest per step on CPU
BOUND_SLACK = 1e-5  # metres: float rounding in the bounds never hides a reassignment
KERNELS = ("native", "eager")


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


def flat_assignment(assign: torch.Tensor, k: int) -> torch.Tensor:
    """Assignment [A,S] as row indices [A*S] into centres viewed as [A*k, ...]."""
    offset = torch.arange(0, assign.shape[0] * k, k, device=assign.device)[:, None]
    return (assign + offset).view(-1)


def scatter_centres(pair: torch.Tensor, assign: torch.Tensor, k: int) -> torch.Tensor:
    """Sum per-proposal tensors [A,S,T,2] into their assigned centres: [A,k,T,2]."""
    a, s = assign.shape
    out = pair.new_zeros(a * k, pair[0, 0].numel())
    out.index_add_(0, flat_assignment(assign, k), pair.reshape(a * s, -1))
    return out.view(a, k, *pair.shape[2:])


def ade_matched(y, c, assign, scale=None):
    """ADE [A,S] of each proposal y [A,S,T,2] to its assigned centre in c [A,k,T,2] and,
    given scale [A,S], the gradient of sum_s scale_s ADE_s with respect to c.

    The inner loop of paper mode, so written for few memory passes: one flat row gather,
    in-place arithmetic, 1/d from one rsqrt, and one index_add per centre row. A zero
    distance has a zero difference, so its gradient is 0 (a subgradient)."""
    a, s, t, _ = y.shape
    k = c.shape[1]
    flat = flat_assignment(assign, k)
    diff = c.reshape(a * k, 2 * t).index_select(0, flat).view(a, s, t, 2).sub_(y)
    sq = diff[..., 0] * diff[..., 0]
    sq.addcmul_(diff[..., 1], diff[..., 1])  # [A,S,T]
    if scale is None:
        return time_mean(sq.sqrt_()), None
    inv = sq.clamp_min_(1e-24).rsqrt()
    loss = time_mean(sq.mul_(inv))
    inv.mul_(scale[:, :, None] * (1.0 / t))
    # Broadcasting over the trailing pair dimension is slow; expand to a contiguous pair.
    diff.mul_(inv[..., None].expand(a, s, t, 2))
    grad = c.new_zeros(a * k, 2 * t).index_add_(0, flat, diff.view(a * s, 2 * t))
    return loss, grad.view_as(c)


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
        stale = (self.upper > self.lower - BOUND_SLACK).view(-1).nonzero()[:, 0]
        if stale.numel() == 0:
            return
        a, s = self.assign.shape
        # Flat row gathers (index_select) are much cheaper than 2-d advanced indexing here.
        ai = stale.div(s, rounding_mode="floor")
        ys = y.reshape(a * s, *y.shape[2:]).index_select(0, stale)[:, None]
        cs = c[:, : self.size].index_select(0, ai)
        assign, upper, lower = _nearest_two(self.risk.term_loss(self.name, ys, cs)[:, 0])
        self.assign.view(-1).index_copy_(0, stale, assign)
        self.upper.view(-1).index_copy_(0, stale, upper)
        self.lower.view(-1).index_copy_(0, stale, lower)

    def matched(self, y: torch.Tensor, c: torch.Tensor, scale: torch.Tensor | None = None):
        """Loss [A,S] to the assigned centre and, given per-proposal scale [A,S], the
        gradient of sum_s scale_s loss_s with respect to c [A,k,T,2]; tightens the upper bound."""
        if self.name == "ade":
            loss, grad = ade_matched(y, c, self.assign, scale)
        else:
            matched = gather_traj(c, self.assign)
            if scale is None:
                loss, grad = self.risk.matched_loss(self.name, y, matched), None
            else:
                loss, pair_grad = self.risk.matched_loss_grad(self.name, y, matched, scale)
                grad = scatter_centres(pair_grad, self.assign, c.shape[1])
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
    kernel: str = "native",
) -> tuple[torch.Tensor, torch.Tensor]:
    """`steps` Adam steps on the risk from `centres`. Returns (centres, risk [A]).

    keep_best=True returns, per agent, the best iterate seen (the start included), so the
    result is never worse than the start; False returns the last iterate (pure Alg. 1).
    kernel: "native" (fused C kernel where it applies, see the module docstring) or "eager".
    """
    lib = native_kernel(kernel, traj, centres, risk, levels)
    if lib is not None:
        # One ADE term at one level: its coefficients scale the weights.
        scale = levels[0][1] * risk.terms[0][1]
        return adam_kernel.adam_ade(
            lib, traj, weight * scale, centres, steps, lr, keep_best, BOUND_SLACK
        )
    per_agent = traj.shape[1] * centres.shape[1] * traj.shape[2]
    out_c, out_r = [], []
    for sl in agent_chunks(traj.shape[0], per_agent, chunk_elements):
        c, r = _refine_chunk(traj[sl], weight[sl], centres[sl], risk, levels, steps, lr, keep_best)
        out_c.append(c)
        out_r.append(r)
    return torch.cat(out_c), torch.cat(out_r)


def native_kernel(kernel: str, traj, centres, risk: Risk, levels: Levels):
    """The fused kernel's library when `kernel` asks for it, it applies and it builds."""
    if kernel not in KERNELS:
        raise SamplingError(f"unknown adam kernel {kernel!r}; valid: {', '.join(KERNELS)}")
    applies = risk.is_ade and len(levels) == 1 and levels[0][0] == centres.shape[1]
    if kernel == "eager" or not applies or not adam_kernel.supported(traj, centres):
        return None
    return adam_kernel.build().lib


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
