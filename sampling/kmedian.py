"""The default MBRM solver (`mode="default"`): the ADE risk as a weighted k-median problem.

`KMedian(**options).solve(traj, weight, k, risk, levels, seed, backend)` -> Solution, never
worse than its best start. Starts, one per restart: greedy facility location (on every
greedy_time_stride-th step), NMS picks (nms_threshold m), the weighted farthest point, then
seeded random farthest-point draws. Lloyd rounds (exact nearest centre per level,
weiszfeld_iters Weiszfeld steps, relocation of unused centres) until the relative
improvement is <= tol or max_iter rounds. Risks other than plain ADE: the best end under
the true risk, then polish_steps Adam steps at polish_lr on it (None: 0 for ADE, else 64).
backend="numba" runs what kmedian_kernels covers (plain ADE, <= 3 starts, one Weiszfeld
step, no polish, CPU float32/64); everything else runs in torch (kmedian_torch.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sampling import kmedian_kernels
from sampling.algorithm1 import refine
from sampling.baselines import cpu_generator
from sampling.kmeans import nms_indices, sample_index
from sampling.kmedian_torch import lloyd_weiszfeld
from sampling.risk import BOUND_SLACK, Levels, Risk, agent_chunks, gather_traj, norm2
from sampling.types import SamplingError, Solution

STARTS = ("greedy", "nms", "farthest")  # then "random"
KERNEL_STARTS = len(STARTS)
SOLVER_CHUNK_ELEMENTS = 1 << 22  # ~290 agents a torch chunk: measured fastest on the bench machine
GREEDY_CHUNK_ELEMENTS = 1 << 20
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
            centres, value, init_risk, masses = zip(*parts, strict=True)
            centres, value, init_risk = torch.cat(centres), torch.cat(value), torch.cat(init_risk)
            if polish == 0:
                masses = None if masses[0] is None else torch.cat(masses)
                return Solution(centres, value, init_risk, masses)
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
        best_c = best_r = init_r = best_m = None
        for name in names:
            start = self._start(name, traj, weight, k, generator)
            centres, value, start_risk, masses = lloyd_weiszfeld(
                traj, weight, start, levels, self.max_iter, self.tol, self.weiszfeld_iters
            )
            if not risk.is_ade:  # the k-median solves ADE: score both ends under the risk
                start_risk = risk.value(traj, weight, start, levels)
                value = risk.value(traj, weight, centres, levels)
                centres = torch.where((start_risk < value)[:, None, None, None], start, centres)
                value = torch.minimum(start_risk, value)
                masses = None  # cells under the risk's own distance: finalise computes them
            if best_r is None:
                best_c, best_r, init_r, best_m = centres, value, start_risk, masses
                continue
            better = value < best_r
            best_c = torch.where(better[:, None, None, None], centres, best_c)
            best_r = torch.minimum(best_r, value)
            init_r = torch.minimum(init_r, start_risk)
            if masses is not None:
                best_m = torch.where(better[:, None], masses, best_m)
        return best_c, best_r, init_r, best_m


# ---------------------------------------------------------------- starts


def greedy_facility_location(
    traj: torch.Tensor, weight: torch.Tensor, k: int, time_stride: int = 12
) -> torch.Tensor:
    """Greedy k-median over the proposals as candidates, on the pairwise ADE over every
    time_stride-th step (ending at the last): each pick lowers sum_s w_s min_j d_sj the
    most (ties to the lower index). Nested. Indices [A,k]."""
    steps = traj[:, :, time_stride - 1 :: time_stride] if time_stride > 1 else traj
    # Planes [2, A, m, S], proposals last: the pairwise passes then run over rows of S
    # (with the endpoint alone, m = 1, a last dimension of 1 made them 3x slower).
    planes = steps.permute(3, 0, 2, 1).contiguous()
    s, m = traj.shape[1], steps.shape[2]
    picks = []
    # Small chunks: the [chunk, S, S] tables then stay in the core's cache across the k picks.
    for sl in agent_chunks(traj.shape[0], s * s * m, GREEDY_CHUNK_ELEMENTS):
        w = weight[sl]
        rows = torch.arange(w.shape[0], device=w.device)
        d = _pairwise_step_mean(planes[:, sl])  # [a, S(proposal), S(candidate)], symmetric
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


def _pairwise_step_mean(planes: torch.Tensor) -> torch.Tensor:
    """Mean over the m steps of ||y_s - y_j||: planes [2, a, m, S] -> [a, S, S]."""
    dx = planes[0][:, :, :, None] - planes[0][:, :, None, :]
    dy = planes[1][:, :, :, None] - planes[1][:, :, None, :]
    dist = dx.mul_(dx).addcmul_(dy, dy).sqrt_()  # [a, m, S, S]
    return dist[:, 0] if dist.shape[1] == 1 else dist.sum(1).mul_(1.0 / dist.shape[1])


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
