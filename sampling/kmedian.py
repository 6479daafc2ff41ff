"""The default MBRM solver (`mode="default"`): the ADE risk as a weighted k-median problem.

`KMedian(**options).solve(traj, weight, k, risk, levels, seed, backend)` -> Solution, never
worse than its best start. Starts, one per restart: greedy facility location (on every
greedy_time_stride-th step), NMS picks (nms_threshold m), the weighted farthest point, then
seeded random farthest-point draws. Lloyd rounds (exact nearest centre per level,
weiszfeld_iters Weiszfeld steps, relocation of unused centres) until the relative
improvement is <= tol or max_iter rounds. Risks other than plain ADE: the best end under
the true risk, then polish_steps Adam steps at polish_lr on it (None: 0 for ADE, else 64).
backend="numba" runs what kmedian_kernels covers (plain ADE, <= 3 starts, one Weiszfeld
step, no polish, CPU float32/64); everything else runs in torch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sampling import kmedian_kernels
from sampling.algorithm1 import refine
from sampling.baselines import cpu_generator
from sampling.kmeans import nms_indices, sample_index
from sampling.risk import (
    BOUND_SLACK,
    Levels,
    NearestCentre,
    Risk,
    agent_chunks,
    gather_traj,
    norm2,
    pairwise_ade,
    scatter_centres,
)
from sampling.types import SamplingError, Solution

STARTS = ("greedy", "nms", "farthest")  # then "random"
KERNEL_STARTS = len(STARTS)
SOLVER_CHUNK_ELEMENTS = 1 << 21  # ~145 agents: Lloyd's passes stay near the L2 cache
GREEDY_CHUNK_ELEMENTS = 1 << 20
COINCIDENT = 1e-6  # metres: a centre this close to a proposal sits on it
MAX_KERNEL_LEVELS = 16


@dataclass
class KMedian:
    restarts: int = 1
    max_iter: int = 100
    tol: float = 1e-3
    weiszfeld_iters: int = 1
    greedy_time_stride: int = 12
    nms_threshold: float = 2.0
    polish_steps: int | None = None  # None: 0 for the ADE risk, 64 otherwise
    polish_lr: float = 0.02

    def __post_init__(self):
        for name in ("restarts", "max_iter", "weiszfeld_iters", "greedy_time_stride"):
            if int(getattr(self, name)) < (0 if name == "max_iter" else 1):
                raise SamplingError(
                    f"mbrm {name} must be >= {0 if name == 'max_iter' else 1}, "
                    f"got {getattr(self, name)}"
                )
        if self.tol < 0 or self.polish_lr <= 0:
            raise SamplingError(
                f"mbrm needs tol >= 0 and polish_lr > 0, got tol={self.tol}, "
                f"polish_lr={self.polish_lr}"
            )

    def solve(self, traj, weight, k: int, risk: Risk, levels: Levels, seed: int, backend: str):
        polish = (0 if risk.is_ade else 64) if self.polish_steps is None else self.polish_steps
        # A map term leaves the k-median's ADE part to the kernel, then polishes on it all.
        base = risk.pairs_only if risk.selection_terms else risk
        kernel = backend == "numba" and self._kernel_applies(traj, base, levels)
        if kernel and (polish == 0 or base is not risk):
            solution = self._solve_numba(traj, weight, k, levels)
            if base is risk:
                return solution
            value = risk.value(traj, weight, solution.centres, levels)
            centres, init_risk = solution.centres, value
        else:
            per_agent = traj.shape[1] * k * traj.shape[2]
            parts = [
                self._solve_torch(traj[sl], weight[sl], k, risk.rows(sl), levels, seed + sl.start)
                for sl in agent_chunks(traj.shape[0], per_agent, SOLVER_CHUNK_ELEMENTS)
            ]
            centres, value, init_risk = (torch.cat(p) for p in zip(*parts, strict=True))
        if polish > 0:
            centres, value = refine(
                traj, weight, centres, risk, levels, polish, self.polish_lr, True, backend
            )
        return Solution(centres, value, init_risk)

    def _kernel_applies(self, traj, risk: Risk, levels: Levels) -> bool:
        return (
            risk.is_ade
            and self.restarts <= KERNEL_STARTS
            and self.weiszfeld_iters == 1
            and traj.device.type == "cpu"
            and traj.dtype in (torch.float32, torch.float64)
            and len([1 for _, omega in levels if omega]) <= MAX_KERNEL_LEVELS
            and self.greedy_time_stride <= traj.shape[2]
        )

    def _solve_numba(self, traj, weight, k, levels) -> Solution:
        """One kernel call per start (the greedy one runs inside the kernel); per agent the
        best start is kept, ties to the earlier."""
        best = None
        for name in STARTS[: self.restarts]:
            start = None if name == "greedy" else self._start(name, traj, weight, k, None)
            centres, value, init_risk, masses, _ = kmedian_kernels.kmedian_ade(
                traj, weight, k, levels, start, self.greedy_time_stride, self.max_iter,
                self.tol, BOUND_SLACK,
            )  # fmt: skip
            if best is None:
                best = Solution(centres, value, init_risk, masses)
                continue
            better = value < best.risk
            best = Solution(
                torch.where(better[:, None, None, None], centres, best.centres),
                torch.minimum(best.risk, value),
                torch.minimum(best.init_risk, init_risk),
                None if masses is None else torch.where(better[:, None], masses, best.masses),
            )
        return best

    def _start(self, name, traj, weight, k, generator) -> torch.Tensor:
        """Start centres [A,k,T,2] (chunked over agents)."""
        per_agent = traj.shape[1] * k * traj.shape[2]
        index = torch.cat(
            [
                start_indices(
                    name,
                    traj[sl],
                    weight[sl],
                    k,
                    self.nms_threshold,
                    generator,
                    self.greedy_time_stride,
                )  # fmt: skip
                for sl in agent_chunks(traj.shape[0], per_agent, SOLVER_CHUNK_ELEMENTS)
            ]
        )
        return gather_traj(traj, index)

    def _solve_torch(self, traj, weight, k, risk, levels, seed):
        generator = cpu_generator(seed)  # random restarts only
        names = [STARTS[i] if i < len(STARTS) else "random" for i in range(self.restarts)]
        best_c = best_r = init_r = None
        for name in names:
            start = self._start(name, traj, weight, k, generator)
            centres, value, start_risk = lloyd_weiszfeld(
                traj, weight, start, levels, self.max_iter, self.tol, self.weiszfeld_iters
            )
            if not risk.is_ade:  # the k-median solves ADE: score both ends under the risk
                start_risk = risk.value(traj, weight, start, levels)
                value = risk.value(traj, weight, centres, levels)
                centres = torch.where((start_risk < value)[:, None, None, None], start, centres)
                value = torch.minimum(start_risk, value)
            if best_r is None:
                best_c, best_r, init_r = centres, value, start_risk
                continue
            better = value < best_r
            best_c = torch.where(better[:, None, None, None], centres, best_c)
            best_r = torch.minimum(best_r, value)
            init_r = torch.minimum(init_r, start_risk)
        return best_c, best_r, init_r


# ---------------------------------------------------------------- starts


def greedy_facility_location(
    traj: torch.Tensor, weight: torch.Tensor, k: int, time_stride: int = 12
) -> torch.Tensor:
    """Greedy k-median over the proposals as candidates, on the pairwise ADE over every
    time_stride-th step (ending at the last): each pick lowers sum_s w_s min_j d_sj the
    most (ties to the lower index). Nested. Indices [A,k]."""
    steps = traj[:, :, time_stride - 1 :: time_stride] if time_stride > 1 else traj
    s = traj.shape[1]
    picks = []
    # Small chunks: the [chunk, S, S] tables then stay in the core's cache across the k picks.
    for sl in agent_chunks(traj.shape[0], s * s * steps.shape[2], GREEDY_CHUNK_ELEMENTS):
        y, w = steps[sl], weight[sl]
        rows = torch.arange(y.shape[0], device=y.device)
        d = pairwise_ade(y, y)  # [a, S(proposal), S(candidate)], symmetric
        open_ = w > 0
        nearest = torch.full_like(w, float("inf"))
        capped = torch.empty_like(d)
        chunk = []
        for pick in range(k):
            if pick:
                torch.minimum(nearest[:, :, None], d, out=capped)
            cost = torch.bmm(w[:, None, :], capped if pick else d)[:, 0]
            j = cost.masked_fill_(~open_, float("inf")).argmin(-1)
            open_[rows, j] = False
            nearest = torch.minimum(nearest, d[rows, j])  # d is symmetric: a contiguous row
            chunk.append(j)
        picks.append(torch.stack(chunk, 1))
    return torch.cat(picks)


def weighted_farthest(
    traj: torch.Tensor, weight: torch.Tensor, k: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """The most probable proposal, then each next maximising (or, with a generator, drawn
    proportionally to) w_s * ADE to the picks so far. Indices [A,k]."""
    rows = torch.arange(traj.shape[0], device=traj.device)
    free = weight > 0
    idx = weight.argmax(-1)
    picks = [idx]
    free[rows, idx] = False
    nearest = norm2(traj - traj[rows, idx][:, None]).mean(-1)
    for _ in range(1, k):
        score = weight * nearest * free
        if generator is None:
            idx = score.masked_fill(~free, -1.0).argmax(-1)
        else:
            score = torch.where(score.sum(-1, keepdim=True) > 0, score, free.to(score.dtype))
            idx = sample_index(score, generator)
        free[rows, idx] = False
        picks.append(idx)
        nearest = torch.minimum(nearest, norm2(traj - traj[rows, idx][:, None]).mean(-1))
    return torch.stack(picks, 1)


def start_indices(name, traj, weight, k, nms_threshold, generator, time_stride=12):
    if name == "greedy":
        return greedy_facility_location(traj, weight, k, time_stride)
    if name == "nms":
        return nms_indices(traj, weight, k, nms_threshold)
    if name == "farthest":
        return weighted_farthest(traj, weight, k)
    return weighted_farthest(traj, weight, k, generator)


# ---------------------------------------------------------------- Lloyd + Weiszfeld (torch)


def weiszfeld_step(
    y: torch.Tensor, centres: torch.Tensor, contributions: list[tuple[torch.Tensor, torch.Tensor]]
) -> torch.Tensor:
    """One Weiszfeld step per centre and time step (Vardi-Zhang rule at a coincident
    proposal: never increases the per-centre objective). contributions: (assignment [A,S],
    weight [A,S]) pairs, one per level."""
    a, s, t, _ = y.shape
    k = centres.shape[1]
    sums = None
    for assign, w in contributions:
        dist = norm2(y - gather_traj(centres, assign))  # [A,S,T]
        coincident = dist <= COINCIDENT
        inv = torch.where(coincident, 0.0, w[:, :, None] / dist.clamp_min(COINCIDENT))
        on = torch.where(coincident, w[:, :, None], 0.0)
        features = torch.cat([(inv[..., None] * y).reshape(a, s, 2 * t), inv, on], -1)
        part = scatter_centres(features, assign, k)  # [A,k,4T]
        sums = part if sums is None else sums + part
    num = sums[..., : 2 * t].reshape(a, k, t, 2)
    den, on_point = sums[..., 2 * t : 3 * t], sums[..., 3 * t :]
    target = num / den.clamp_min(1e-30)[..., None]
    pull = norm2(num - den[..., None] * centres)  # |sum w (y - c) / d| over the others
    stay = torch.where(pull > 0, (on_point / pull.clamp_min(1e-30)).clamp(max=1.0), 1.0)
    moved = (1 - stay)[..., None] * target + stay[..., None] * centres
    return torch.where((den > 0)[..., None], moved, centres)


def _relocate_empty(y, w, cost, centres, contributions) -> torch.Tensor:
    """A centre no proposal uses (at any level) jumps onto the costliest proposal (cost [A,S]
    = w_s * its loss), whose loss then becomes 0."""
    k = centres.shape[1]
    mass = torch.zeros(y.shape[0], k, dtype=y.dtype, device=y.device)
    for assign, wc in contributions:
        mass.scatter_add_(1, assign, wc)
    used = mass > 0
    if used.all():
        return centres
    rows = torch.arange(y.shape[0], device=y.device)
    centres = centres.clone()
    for j in range(k):
        empty = ~used[:, j]
        if not empty.any():
            continue
        s = cost.argmax(-1)
        centres[:, j] = torch.where(empty[:, None, None], y[rows, s], centres[:, j])
        cost = torch.where(empty[:, None], cost.scatter(1, s[:, None], 0.0), cost)
    return centres


def lloyd_weiszfeld(
    traj: torch.Tensor,
    weight: torch.Tensor,
    centres: torch.Tensor,
    levels: Levels,
    max_iter: int = 100,
    tol: float = 1e-4,
    weiszfeld_iters: int = 1,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lloyd rounds on the ADE risk from centres [A,k,T,2]: (best centres, their risk [A],
    the start's risk [A]). Converged agents leave the active set."""
    ade = Risk.parse("ade")
    parts = [
        (omega, NearestCentre(ade, "ade", size, traj, centres)) for size, omega in levels if omega
    ]
    best_c = centres.clone()
    best_r = torch.full_like(weight[:, 0], float("inf"))
    init_r = None
    active = torch.arange(traj.shape[0], device=traj.device)
    y, w, c = traj, weight, centres
    prev = torch.full_like(best_r, float("inf"))
    for it in range(max_iter + 1):
        r = torch.zeros_like(w[:, 0])
        cost = torch.zeros_like(w)
        for omega, part in parts:
            part.update(y, c)
            loss, _ = part.matched(y, c)
            r += omega * (w * loss).sum(-1)
            cost += omega * w * loss
        if init_r is None:
            init_r = r.clone()
        better = r < best_r[active]
        best_r[active] = torch.where(better, r, best_r[active])
        best_c[active] = torch.where(better[:, None, None, None], c, best_c[active])
        going = (prev - r) > tol * r.abs().clamp_min(1e-12)
        if it == max_iter or not going.any():
            break
        if not going.all():
            keep = going.nonzero()[:, 0]
            active, y, w, c, r, cost = (x[keep] for x in (active, y, w, c, r, cost))
            for _, part in parts:
                part.keep(keep)
        prev = r
        contributions = [(part.assign, omega * w) for omega, part in parts]
        before = c
        for _ in range(weiszfeld_iters):
            c = weiszfeld_step(y, c, contributions)
        c = _relocate_empty(y, w, cost, c, contributions)
        delta = ade.matched_loss("ade", before, c)
        for _, part in parts:
            part.moved(delta)
    return best_c, best_r, init_r
