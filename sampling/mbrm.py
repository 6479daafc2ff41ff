"""MBRM: model-based risk minimisation (paper Eq. 3), in paper mode or our default mode.

- mode="paper": Algorithm 1, batched over agents: random initialisation (sampling/paper.py),
  Adam with lr 0.1 for 256 steps on the risk. keep_best=True (default) returns each agent's
  best iterate, so the result is never worse than its initialisation. kernel="native"
  (default) runs the ADE case as one fused C kernel, "eager" in torch (sampling/adam.py);
  both compute the same iterates.
- mode="default" (ours): the ADE risk is a weighted k-median problem (sampling/kmedian.py).
  `restarts` initialisations (1, the default: greedy facility location on the proposals'
  pairwise ADE; 2: + NMS picks; 3: + weighted farthest point; more: seeded random
  farthest-point draws), each refined by Lloyd/Weiszfeld alternation until the relative
  improvement is below `tol` (at most `max_iter` rounds); per agent the best is kept.
  For risks other than plain ADE, the k-median solution (scored under the true risk) starts
  a short Adam polish on the true risk, keeping the best iterate. An optional Adam polish
  applies to ADE as well (polish_steps > 0). kernel="native" (default) runs the plain ADE
  case with up to 3 restarts and no polish (ordered levels included) on CPU float tensors
  with one fused C kernel call per restart (sampling/kmedian_kernel.py: the same greedy
  start, Lloyd/Weiszfeld rounds and stopping rule, and the cell masses of the result, so no
  separate probability pass); anything else (random restarts, other risks, a polish, GPU), a
  failed build (one warning line) or kernel="eager" takes the torch path.
- ordered: prefix levels {1: w1, 5: w5, 10: w10} (ordered=True means weight 1 each): the
  risk becomes sum_i w_i R(first L_i), optimised jointly (greedy nested initialisation, then
  Lloyd/Weiszfeld with per-level assignments). The optimised order is kept; the sorted cell
  masses are handed out along it, so ranking by prob reproduces the order.

Probabilities: the q-mass of each trajectory's cell under the risk's own distance
(coefficient-weighted sum of its terms; ADE for the paper's risk).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

from sampling import kmedian_kernel
from sampling.adam import BOUND_SLACK, KERNELS, adam_refine, risk_of
from sampling.baselines import cpu_generator
from sampling.cells import finalise, gather_traj
from sampling.kmedian import initial_indices, lloyd_weiszfeld
from sampling.paper import random_init
from sampling.risk import Risk, agent_chunks, normalise_levels
from sampling.types import SamplingError, Selection
from sampling.validation import check_inputs

DEFAULT_ORDER_LEVELS = {1: 1.0, 5: 1.0, 10: 1.0}
INIT_SEQUENCE = ("greedy", "nms", "farthest")
SOLVER_CHUNK_ELEMENTS = 1 << 21  # ~145 agents: Lloyd's passes stay near the L2 cache


@dataclass
class Solution:
    """Raw solver output before probabilities: centres [A,k,T,2], their risk and the
    risk of the best initialisation [A] (risk > init_risk never happens); masses [A,k]: the
    cell masses of the centres when the solver computed them exactly (else None)."""

    centres: torch.Tensor
    risk: torch.Tensor
    init_risk: torch.Tensor
    masses: torch.Tensor | None = None


class MBRM:
    def __init__(
        self,
        mode: str = "default",
        risk: str | Mapping[str, float] = "ade",
        tau: float = 0.25,
        ordered: bool | Mapping[int, float] = False,
        seed: int = 0,
        # paper mode
        steps: int = 256,
        lr: float = 0.1,
        keep_best: bool = True,
        init: str = "proposals",
        init_noise: float = 0.5,
        kernel: str = "native",
        # default mode
        restarts: int = 1,
        max_iter: int = 100,
        tol: float = 2e-2,
        weiszfeld_iters: int = 1,
        greedy_time_stride: int = 12,
        nms_threshold: float = 2.0,
        polish_steps: int | None = None,
        polish_lr: float = 0.02,
    ):
        if mode not in ("default", "paper"):
            raise SamplingError(f"mbrm mode must be 'default' or 'paper', got {mode!r}")
        if restarts < 1:
            raise SamplingError(f"mbrm restarts must be >= 1, got {restarts}")
        if kernel not in KERNELS:
            raise SamplingError(f"mbrm kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
        self.mode = mode
        self.risk = Risk.parse(risk, tau)
        if ordered is True:
            ordered = DEFAULT_ORDER_LEVELS
        self.ordered = dict(ordered) if ordered else None
        self.seed, self.steps, self.lr, self.keep_best = seed, steps, lr, keep_best
        self.init, self.init_noise, self.kernel = init, init_noise, kernel
        self.restarts, self.max_iter, self.tol = restarts, max_iter, tol
        self.weiszfeld_iters, self.nms_threshold = weiszfeld_iters, nms_threshold
        self.greedy_time_stride = greedy_time_stride
        self.polish_steps = (
            (0 if self.risk.is_ade else 64) if polish_steps is None else polish_steps
        )
        self.polish_lr = polish_lr

    def levels(self, k: int):
        return normalise_levels(self.ordered, k)

    def _distance(self, y: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return self.risk.cell_distance(self.risk.pair_losses(y, c))

    def __call__(self, traj: torch.Tensor, weight: torch.Tensor, k: int) -> Selection:
        traj, weight = check_inputs(traj, weight, k)
        solution = self.solve(traj, weight, k, checked=True)
        return finalise(
            solution.centres,
            traj,
            weight,
            self._distance,
            keep_order=self.ordered is not None,
            masses=solution.masses,
        )

    def solve(
        self, traj: torch.Tensor, weight: torch.Tensor, k: int, checked: bool = False
    ) -> Solution:
        if not checked:
            traj, weight = check_inputs(traj, weight, k)
        levels = self.levels(k)
        with torch.no_grad():
            if self.mode == "paper":
                start = random_init(traj, weight, k, self.seed, self.init, self.init_noise)
                init_risk = risk_of(traj, weight, start, self.risk, levels)
                centres, risk = adam_refine(
                    traj,
                    weight,
                    start,
                    self.risk,
                    levels,
                    self.steps,
                    self.lr,
                    self.keep_best,
                    kernel=self.kernel,
                )
                return Solution(centres, risk, init_risk)
            return self._solve_default(traj, weight, k, levels)

    def _default_kernel(self, traj, levels):
        """The fused k-median kernel's library when kernel="native" and it applies (plain ADE,
        deterministic restarts (at most 3), no polish, CPU float tensors) and builds; else
        None (torch path)."""
        if self.kernel != "native" or not self.risk.is_ade:
            return None
        if self.restarts > len(INIT_SEQUENCE) or self.polish_steps > 0:
            return None
        if not kmedian_kernel.supported(traj, levels, self.greedy_time_stride):
            return None
        return kmedian_kernel.build(dtype=traj.dtype).lib

    def _solve_default(self, traj, weight, k, levels) -> Solution:
        """The fused kernel where it applies; else the torch path, chunked over agents so that
        the [chunk, S, k, T] distance tables stay bounded."""
        lib = self._default_kernel(traj, levels)
        if lib is not None:
            return self._solve_default_native(lib, traj, weight, k, levels)
        per_agent = traj.shape[1] * k * traj.shape[2]
        parts = [
            self._solve_default_chunk(traj[sl], weight[sl], k, levels, sl.start)
            for sl in agent_chunks(traj.shape[0], per_agent, SOLVER_CHUNK_ELEMENTS)
        ]
        return Solution(
            *(torch.cat([getattr(p, f) for p in parts]) for f in ("centres", "risk", "init_risk"))
        )

    def _solve_default_native(self, lib, traj, weight, k, levels) -> Solution:
        """Each restart refined by the fused kernel (greedy runs inside it; NMS and farthest
        point starts come from kmedian.initial_indices); per agent the best is kept."""
        best = None
        for name in INIT_SEQUENCE[: self.restarts]:
            start = None
            if name != "greedy":
                per_agent = traj.shape[1] * k * traj.shape[2]
                index = torch.cat(
                    [
                        initial_indices(name, traj[sl], weight[sl], k, self.nms_threshold, None)
                        for sl in agent_chunks(traj.shape[0], per_agent, SOLVER_CHUNK_ELEMENTS)
                    ]
                )
                start = gather_traj(traj, index)
            out = kmedian_kernel.kmedian_ade(
                lib,
                traj,
                weight,
                k,
                levels,
                self.max_iter,
                self.tol,
                self.weiszfeld_iters,
                self.greedy_time_stride,
                BOUND_SLACK,
                start=start,
            )
            if best is None:
                best = Solution(out.centres, out.risk, out.init_risk, out.masses)
                continue
            better = out.risk < best.risk  # ties keep the earlier restart, as the torch path
            best = Solution(
                torch.where(better[:, None, None, None], out.centres, best.centres),
                torch.minimum(best.risk, out.risk),
                torch.minimum(best.init_risk, out.init_risk),
                None
                if out.masses is None
                else torch.where(better[:, None], out.masses, best.masses),
            )
        return best

    def _solve_default_chunk(self, traj, weight, k, levels, offset: int) -> Solution:
        ade_levels = levels
        generator = cpu_generator(self.seed + offset)  # random restarts only
        names = [
            INIT_SEQUENCE[i] if i < len(INIT_SEQUENCE) else "random" for i in range(self.restarts)
        ]
        best_c = best_r = init_r = None
        for name in names:
            start = gather_traj(
                traj,
                initial_indices(
                    name, traj, weight, k, self.nms_threshold, generator, self.greedy_time_stride
                ),
            )
            centres, risk, start_risk = lloyd_weiszfeld(
                traj, weight, start, ade_levels, self.max_iter, self.tol, self.weiszfeld_iters
            )
            if not self.risk.is_ade:  # score both ends under the true risk
                start_risk = risk_of(traj, weight, start, self.risk, levels)
                risk = risk_of(traj, weight, centres, self.risk, levels)
                centres = torch.where((start_risk < risk)[:, None, None, None], start, centres)
                risk = torch.minimum(start_risk, risk)
            if best_r is None:
                best_c, best_r, init_r = centres, risk, start_risk
                continue
            better = risk < best_r
            best_c = torch.where(better[:, None, None, None], centres, best_c)
            best_r = torch.minimum(best_r, risk)
            init_r = torch.minimum(init_r, start_risk)
        if self.polish_steps > 0:
            best_c, best_r = adam_refine(
                traj,
                weight,
                best_c,
                self.risk,
                levels,
                self.polish_steps,
                self.polish_lr,
                keep_best=True,
                kernel=self.kernel,
            )
        return Solution(best_c, best_r, init_r)
