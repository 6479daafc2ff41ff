"""The map-aware risk term: how far a selected trajectory leaves the drivable area.

    offroad(c) = mean_t sigma * softplus(sdf(c_t + offset) / sigma)

for each selected trajectory c [T, 2], where sdf is a drivable-area signed distance field
(metres, > 0 off the drivable area) sampled bilinearly, and ``offset`` moves the sampler's
coordinates (target-centred) back to the field's (global). The field arrives as tensors
(``OffroadField``), so this package never reads a map itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sampling.types import SamplingError


@dataclass(frozen=True)
class OffroadField:
    """Signed distance grids of M maps and which map (and offset) each of A agents uses.

    grid [M, H, W] metres; cell (i, j) of map m is centred at origin[m] + (j + 0.5, i + 0.5)
    * resolution; map_index [A] long; offset [A, 2]: added to an agent's coordinates to get
    the grid's. sigma (metres) is the width of the softplus."""

    grid: torch.Tensor
    origin: torch.Tensor
    resolution: float
    map_index: torch.Tensor
    offset: torch.Tensor
    sigma: float = 0.5

    def __post_init__(self):
        if self.grid.dim() != 3 or self.origin.shape != (self.grid.shape[0], 2):
            raise SamplingError(
                f"offroad field: grid must be [M, H, W] and origin [M, 2], got "
                f"{tuple(self.grid.shape)} and {tuple(self.origin.shape)}"
            )
        if min(self.grid.shape[1:]) < 2 or not self.resolution > 0 or not self.sigma > 0:
            raise SamplingError(
                "offroad field: grids need at least 2 x 2 cells, resolution > 0 and sigma > 0"
            )
        if self.map_index.dim() != 1 or self.offset.shape != (self.map_index.shape[0], 2):
            raise SamplingError(
                f"offroad field: map_index must be [A] and offset [A, 2], got "
                f"{tuple(self.map_index.shape)} and {tuple(self.offset.shape)}"
            )

    @property
    def agents(self) -> int:
        return int(self.map_index.shape[0])

    def subset(self, rows: slice | torch.Tensor) -> OffroadField:
        """The field of some agents only (a chunk of the batch)."""
        return OffroadField(
            self.grid,
            self.origin,
            self.resolution,
            self.map_index[rows],
            self.offset[rows],
            self.sigma,
        )

    def to(self, device, dtype) -> OffroadField:
        return OffroadField(
            self.grid.to(device, dtype),
            self.origin.to(device, dtype),
            self.resolution,
            self.map_index.to(device),
            self.offset.to(device, dtype),
            self.sigma,
        )

    def distance(self, traj: torch.Tensor) -> torch.Tensor:
        """Bilinear sdf [A, ...] at the points traj [A, ..., 2] (agent coordinates); outside
        a grid the nearest edge cell's value. Differentiable in traj."""
        a = traj.shape[0]
        if a != self.agents:
            raise SamplingError(f"offroad field has {self.agents} agents, the selection {a}")
        lead = (a, *([1] * (traj.dim() - 2)))
        m = self.map_index.view(lead)
        grid = self.grid.to(traj.dtype)
        # Agent coordinates -> fractional cell indices of the agent's grid.
        shift = (self.offset - self.origin[self.map_index]).to(traj.dtype).view(*lead, 2)
        uv = (traj + shift) / self.resolution - 0.5
        h, w = grid.shape[1:]
        u = uv[..., 0].clamp(0.0, w - 1.0)
        v = uv[..., 1].clamp(0.0, h - 1.0)
        j0 = u.detach().floor().clamp(max=w - 2).long()
        i0 = v.detach().floor().clamp(max=h - 2).long()
        fu, fv = u - j0, v - i0
        m = m.expand_as(j0)
        top = grid[m, i0, j0] * (1 - fu) + grid[m, i0, j0 + 1] * fu
        bottom = grid[m, i0 + 1, j0] * (1 - fu) + grid[m, i0 + 1, j0 + 1] * fu
        return top * (1 - fv) + bottom * fv

    def penalty(self, centres: torch.Tensor) -> torch.Tensor:
        """offroad(c) [A, k] of selected trajectories centres [A, k, T, 2]."""
        sdf = self.distance(centres)
        return (self.sigma * torch.nn.functional.softplus(sdf / self.sigma)).mean(-1)

    def penalty_grad(self, centres: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """offroad(c) [A, k] and its gradient [A, k, T, 2] with respect to centres."""
        with torch.enable_grad():
            c = centres.detach().requires_grad_(True)
            value = self.penalty(c)
            (grad,) = torch.autograd.grad(value.sum(), c)
        return value.detach(), grad
