"""MBRM: model-based risk minimisation (paper Eq. 3) as a sampler.

`MBRM(mode, risk, tau, ordered, seed, backend, **solver options)(traj, weight, k)` validates
the input, solves with mode="default" (sampling/kmedian.py, our k-median solver) or
mode="paper" (sampling/algorithm1.py, Algorithm 1), and returns the Selection whose
probabilities are the q-masses of the centres' cells under the risk's cell distance.
ordered=True (= {1: 1, 5: 1, 10: 1}) or {prefix: weight} optimises the prefixes jointly
and keeps their order. backend: "auto" (numba for CPU tensors, torch otherwise), "numba"
(CPU tensors only) or "torch".
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields

import torch

from sampling.algorithm1 import Algorithm1
from sampling.cells import finalise
from sampling.kmedian import KMedian
from sampling.offroad import OffroadField
from sampling.risk import Levels, Risk
from sampling.types import SamplingError, Selection, Solution
from sampling.validation import check_inputs

MODES = {"default": KMedian, "paper": Algorithm1}
BACKENDS = ("auto", "numba", "torch")
DEFAULT_ORDER_LEVELS = {1: 1.0, 5: 1.0, 10: 1.0}


class MBRM:
    def __init__(
        self,
        mode: str = "default",
        risk: str | Mapping[str, float] = "ade",
        tau: float = 0.25,
        ordered: bool | Mapping[int, float] = False,
        seed: int = 0,
        backend: str = "auto",
        **options,
    ):
        if mode not in MODES:
            raise SamplingError(f"mbrm mode must be one of {', '.join(MODES)}, got {mode!r}")
        if backend not in BACKENDS:
            raise SamplingError(
                f"mbrm backend must be one of {', '.join(BACKENDS)}, got {backend!r}"
            )
        solver = MODES[mode]
        valid = [f.name for f in fields(solver)]
        unknown = sorted(set(options) - set(valid))
        if unknown:
            raise SamplingError(
                f"mbrm mode={mode!r} has no option {', '.join(map(repr, unknown))}; "
                f"its options: {', '.join(valid)}"
            )
        self.mode, self.backend, self.seed = mode, backend, int(seed)
        self.risk = Risk.parse(risk, tau)
        self.ordered = dict(DEFAULT_ORDER_LEVELS if ordered is True else ordered or {}) or None
        prefix_levels(self.ordered, 1 << 30)  # bad levels fail here, not on the first call
        self.solver = solver(**options)

    def __call__(
        self, traj: torch.Tensor, weight: torch.Tensor, k: int, field: OffroadField | None = None
    ) -> Selection:
        """``field``: the drivable-area grids a risk with an "offroad" term needs."""
        traj, weight = check_inputs(traj, weight, k)
        solution = self.solve(traj, weight, k, checked=True, field=field)
        return finalise(
            solution.centres,
            traj,
            weight,
            self.risk.cell_distance,
            keep_order=self.ordered is not None,
            masses=solution.masses,
        )

    def solve(
        self, traj, weight, k: int, checked: bool = False, field: OffroadField | None = None
    ) -> Solution:
        """The solver's raw output (centres, their risk, the start's risk)."""
        if not checked:
            traj, weight = check_inputs(traj, weight, k)
        if field is not None:
            if field.agents != traj.shape[0]:
                raise SamplingError(
                    f"the offroad field has {field.agents} agents, the proposals {traj.shape[0]}"
                )
            field = field.to(traj.device, traj.dtype)
        risk = self.risk.bind(field)
        backend = self.backend
        if backend == "auto":
            backend = "numba" if traj.device.type == "cpu" else "torch"
        elif backend == "numba" and traj.device.type != "cpu":
            raise SamplingError(
                f"mbrm backend='numba' runs on CPU tensors, got {traj.device.type}; "
                "use backend='auto' or 'torch'"
            )
        levels = prefix_levels(self.ordered, k)
        with torch.no_grad():
            return self.solver.solve(traj, weight, k, risk, levels, self.seed, backend)


def prefix_levels(levels: Mapping[int, float] | None, k: int) -> Levels:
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
