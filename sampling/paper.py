"""The paper's MBRM (Algorithm 1): random initialisation, Adam (lr 0.1), 256 steps.

Random initialisation (the paper leaves its distribution open), seeded, drawn on the CPU
so that it is the same on every device:
- "proposals" (default): k distinct proposals drawn from q without replacement, each
  perturbed by Gaussian noise of `noise` metres per time step and coordinate;
- "gaussian": mu + sigma * eps per time step and coordinate, mu and sigma the q-weighted
  mean and standard deviation of the agent's proposals. Many of these starts land where no
  proposal is nearest, never receive a gradient and stay put, so this reading of the
  paper gives a much weaker sampler (kept as an option for comparison).
"""

from __future__ import annotations

import torch

from sampling.baselines import cpu_generator
from sampling.cells import gather_traj
from sampling.types import SamplingError

INITS = ("proposals", "gaussian")


def random_init(
    traj: torch.Tensor,
    weight: torch.Tensor,
    k: int,
    seed: int,
    init: str = "proposals",
    noise: float = 0.5,
) -> torch.Tensor:
    """Initial selection [A,k,T,2] for paper mode."""
    a, s, t, d = traj.shape
    g = cpu_generator(seed)
    eps = torch.randn((a, k, t, d), generator=g, dtype=torch.float64).to(traj.device, traj.dtype)
    if init == "proposals":
        u = torch.rand((a, s), generator=g, dtype=torch.float64).clamp(1e-12, 1 - 1e-12)
        keys = torch.log(weight.detach().cpu().double()) - torch.log(-torch.log(u))  # Gumbel-top-k
        index = keys.topk(k, dim=-1).indices.to(traj.device)
        return gather_traj(traj, index) + noise * eps
    if init == "gaussian":
        w = weight[:, :, None, None]
        mean = (w * traj).sum(1)
        std = (w * (traj - mean[:, None]) ** 2).sum(1).clamp_min(0).sqrt()
        return mean[:, None] + std[:, None] * eps
    raise SamplingError(f"unknown paper-mode init {init!r}; valid: {', '.join(INITS)}")


def paper_loop(
    traj: torch.Tensor,
    weight: torch.Tensor,
    k: int,
    steps: int = 256,
    lr: float = 0.1,
    seed: int = 0,
    init: torch.Tensor | None = None,
) -> torch.Tensor:
    """Algorithm 1 as written, one agent at a time in a Python loop (the benchmark's
    reference point): loss = sum_s w_s minADE_k(y_s, Y_hat) through torch.min, backward,
    Adam step. Returns the last iterate [A,k,T,2]."""
    init = random_init(traj, weight, k, seed) if init is None else init
    out = []
    for a in range(traj.shape[0]):
        valid = weight[a] > 0
        y, w = traj[a, valid], weight[a, valid]
        y_hat = init[a].clone().requires_grad_(True)
        opt = torch.optim.Adam([y_hat], lr=lr)
        for _ in range(steps):
            ade = torch.linalg.vector_norm(y[:, None] - y_hat[None], dim=-1).mean(-1)  # [S,k]
            loss = (w * ade.min(dim=1).values).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
        out.append(y_hat.detach())
    return torch.stack(out) if out else init[:0]
