"""Realistic synthetic pooled proposals for tests and the sampler benchmark.

Each agent has 2-4 route modes (a curvature and a speed profile, heading along +y as in
the agent frame). Each of M members predicts N modes: a mode follows one route (drawn
from the member's own, biased belief over routes), with a member-specific speed scale
and lateral offset plus per-mode noise; its weight is a softmax over the member's modes.
Pooled weights are w / M, as ensemble/ produces them.
"""

from __future__ import annotations

import torch

from sampling.baselines import cpu_generator

DT = 0.5  # s between future steps (2 Hz)


def route_paths(
    speed: torch.Tensor, accel: torch.Tensor, curvature: torch.Tensor, steps: int
) -> torch.Tensor:
    """Paths [..., T, 2] from speed, acceleration and curvature tensors of equal shape."""
    t = torch.arange(1, steps + 1, dtype=torch.float64) * DT
    arc = (speed[..., None] * t + 0.5 * accel[..., None] * t**2).clamp_min(0)
    arc = torch.cummax(arc, dim=-1).values  # never drive backwards
    heading = curvature[..., None] * arc
    step_len = torch.diff(arc, prepend=torch.zeros_like(arc[..., :1]), dim=-1)
    dx = -torch.sin(heading) * step_len
    dy = torch.cos(heading) * step_len
    return torch.stack([dx.cumsum(-1), dy.cumsum(-1)], -1)


def synthetic_proposals(
    agents: int = 256,
    members: int = 12,
    modes: int = 10,
    steps: int = 12,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(traj [A, M*N, T, 2], weight [A, M*N]) with rows of weight summing to 1."""
    g = cpu_generator(seed)
    a, m, n, routes = agents, members, modes, 4

    def rand(*shape):
        return torch.rand(shape, generator=g, dtype=torch.float64)

    def randn(*shape):
        return torch.randn(shape, generator=g, dtype=torch.float64)

    n_routes = torch.randint(2, routes + 1, (a,), generator=g)
    route_ok = torch.arange(routes)[None] < n_routes[:, None]  # [A, R]
    speed = 3 + 12 * rand(a, 1).expand(a, routes)
    curvature = torch.cat([torch.zeros(a, 1), (rand(a, routes - 1) - 0.5) * 0.12], 1)
    accel = randn(a, routes) * 0.8
    route_logit = torch.where(route_ok, randn(a, routes) * 1.0, float("-inf"))
    # Each member's belief over routes: the truth plus its own bias.
    belief = torch.softmax(route_logit[:, None] + randn(a, m, routes) * 0.8, -1)  # [A,M,R]
    route = torch.multinomial(belief.reshape(-1, routes), n, replacement=True, generator=g).reshape(
        a, m, n
    )

    def pick(per_route: torch.Tensor) -> torch.Tensor:  # [A,R] -> value of each mode's route
        return (
            per_route[:, None, None, :].expand(a, m, n, routes).gather(-1, route[..., None])[..., 0]
        )

    member_speed = 1 + 0.08 * randn(a, m, 1)
    member_offset = 0.4 * randn(a, m, 1)
    mode_speed = pick(speed) * member_speed * (1 + 0.12 * randn(a, m, n))
    mode_accel = pick(accel) + 0.3 * randn(a, m, n)
    mode_curv = pick(curvature) * (1 + 0.15 * randn(a, m, n)) + 0.004 * randn(a, m, n)
    paths = route_paths(mode_speed, mode_accel, mode_curv, steps)  # [A,M,N,T,2]
    lateral = (member_offset + 0.2 * randn(a, m, n))[..., None] * torch.linspace(0.2, 1, steps)
    paths = paths + torch.stack([lateral, torch.zeros_like(lateral)], -1)
    paths = paths + 0.15 * randn(a, m, n, steps, 2).cumsum(-2) / steps**0.5
    logit = torch.log(belief.gather(-1, route).clamp_min(1e-9)) + 0.7 * randn(a, m, n)
    weight = torch.softmax(logit, -1) / m
    return paths.reshape(a, m * n, steps, 2).to(dtype), weight.reshape(a, m * n).to(dtype)
