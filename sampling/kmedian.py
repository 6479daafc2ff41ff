"""The default MBRM solver: the minADE_k risk as a weighted k-median problem.

    R(C) = sum_s w_s min_j ADE(y_s, c_j),  ADE(y, c) = mean_t ||y_t - c_t||

For a fixed assignment of proposals to centres the risk separates per centre and per
time step, so the best centre is a per-timestep weighted geometric median of the
proposals assigned to it. Lloyd-style alternation (assign each proposal to its
nearest centre by ADE; move each centre by Weiszfeld iterations) therefore never
increases the risk, and it stops per agent once the relative improvement is below a
tolerance. Ordered selections (prefix levels L_i with weights omega_i) fit the same
scheme: a proposal is assigned once per level (nearest among the first L_i centres),
and a centre's geometric-median weights add up over the levels it takes part in.
"""

from __future__ import annotations

import torch

from sampling.adam import NearestCentre, scatter_centres
from sampling.cells import gather_traj
from sampling.kmeans import nms_indices, sample_index
from sampling.risk import Risk, agent_chunks, norm2, pairwise_ade

Levels = tuple[tuple[int, float], ...]
GREEDY_CHUNK_ELEMENTS = 1 << 20
COINCIDENT = (
    1e-6  # metres: a centre this close to a proposal sits on it (Weiszfeld's singular case)
)


# ---------------------------------------------------------------- initialisations


def greedy_facility_location(
    traj: torch.Tensor, weight: torch.Tensor, k: int, time_stride: int = 12
) -> torch.Tensor:
    """Greedy k-median over the proposals as candidate centres: each step adds the proposal
    that lowers sum_s w_s min_j ADE(y_s, c_j) most. Nested by construction (the first pick
    is the best single proposal). Returns indices [A,k].

    The S x S ADE table is the cost here, so it is computed on every `time_stride`-th
    step (ending at the last one): an approximation for the initialisation only; the
    Lloyd refinement that follows uses the exact ADE."""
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
            # d is symmetric, so the picked column is a contiguous row.
            nearest = torch.minimum(nearest, d[rows, j])
            chunk.append(j)
        picks.append(torch.stack(chunk, 1))
    return torch.cat(picks)


def weighted_farthest(
    traj: torch.Tensor, weight: torch.Tensor, k: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """k-means++-style seeding for k-median: the first pick is the most probable proposal,
    each next maximises (or, with a generator, is drawn proportionally to) w_s * ADE to the
    picks so far. Indices [A,k]."""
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
        ade = norm2(traj - traj[rows, idx][:, None]).mean(-1)
        nearest = torch.minimum(nearest, ade)
    return torch.stack(picks, 1)


def initial_indices(
    name: str, traj, weight, k, nms_threshold: float, generator, time_stride: int = 12
) -> torch.Tensor:
    if name == "greedy":
        return greedy_facility_location(traj, weight, k, time_stride)
    if name == "nms":
        return nms_indices(traj, weight, k, nms_threshold)
    if name == "farthest":
        return weighted_farthest(traj, weight, k)
    if name == "random":
        return weighted_farthest(traj, weight, k, generator)
    raise ValueError(f"unknown initialisation {name!r}")


# ---------------------------------------------------------------- Lloyd + Weiszfeld


def weiszfeld_step(
    y: torch.Tensor, centres: torch.Tensor, contributions: list[tuple[torch.Tensor, torch.Tensor]]
) -> torch.Tensor:
    """One Weiszfeld step per centre and time step, with the Vardi-Zhang rule for a centre
    that coincides with a proposal (it moves only if the pull of the others beats the
    weight sitting on it), so a step never increases the per-centre objective.

    y [A,S,T,2]; centres [A,k,T,2]; contributions: (assignment [A,S], weight [A,S]) pairs.
    Per-centre sums are one flat index_add over the assignment (faster than a one-hot matmul
    or scatter_add on CPU).
    """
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
    """A centre that no proposal uses (at any level) jumps onto the proposal that costs the
    most (cost [A,S] = w_s * its loss); that proposal's loss becomes 0, so the risk drops."""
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
    """Alternate assignment and geometric-median (Weiszfeld) updates until each agent's
    relative risk improvement is below tol (at most max_iter rounds). Returns (best centres
    [A,k,T,2], their risk [A], the initial risk [A]); best is never worse than the start.

    Assignments are exact and kept with triangle-inequality bounds (NearestCentre), so a
    round costs little more than one Weiszfeld step once few proposals change cells."""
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
            active, y, w, c, r, cost = (
                active[going],
                y[going],
                w[going],
                c[going],
                r[going],
                cost[going],
            )
            for _, part in parts:
                part.keep(going.nonzero()[:, 0])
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
