"""How PGP turns its decoded samples into N modes (PGP's k-means; MBRM; the lane-path
ablation's cluster medoids).

Contract: ``modes(samples [B, S, T * 2], generator=None) -> (traj [B, K, T, 2], prob [B, K])``, most
probable first, probabilities floored at MIN_MASS and summing to 1. ``KMeansModes``
(``model.aggregator=kmeans``, PGP's own): k-means from ``num_modes`` samples drawn at
random (``generator``: the pass's, seeded at eval) on every ``kmeans_stride``-th step from
the first, the cluster means as modes, probabilities by PGP's Ward ranking (1 / rank) or cluster sizes
(always sizes while training: no loss reads them). ``MBRMModes`` (``model.aggregator=mbrm``,
an inference-time switch of a trained member): the project's default MBRM solver on the
same samples with uniform weights; training keeps k-means, whose means the loss reads.
``PathModes`` (the lane-path ablation): k-means into ``clusters`` clusters, their medoids
(or means), the largest clusters or the greedy choice covering the most samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from common.settings import setting
from data.batch import FUTURE_STEPS
from models.layers import MIN_MASS, batched_kmeans, cluster_means


@dataclass
class KMeansSettings:
    kmeans_iters: int = setting(20, ge=0)  # PGP: scikit-learn's KMeans, max_iter=20
    kmeans_stride: int = setting(3, ge=1)  # k-means on steps 0, 3, 6, 9 (PGP's 0::3)
    probabilities: str = setting("rank", choices=("rank", "size"))  # Ward ranking or sizes


@dataclass
class PathModesSettings:
    kmeans_iters: int = setting(8, ge=0)
    clusters: int | None = setting(30, ge=1)  # k-means clusters (at least num_modes)
    selection: str = setting("coverage", choices=("coverage", "size"))
    coverage_radius: float = setting(1.5, gt=0)  # metres, at every step
    representative: str = setting("medoid", choices=("medoid", "mean"))


def ward_ranks(size: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """PGP's ranking of clusters (sizes [B, K], centres [B, K, D]) -> ranks [B, K] in 1..K.

    Repeatedly merge the two clusters with the smallest Ward distance (n1 n2 / (n1 + n2)
    times the centre distance); the smaller of the two gets the lowest rank still free
    (K, then K - 1, ...), and the pair becomes one cluster at their weighted mean."""
    B, K, _ = centres.shape
    size = size.to(centres.dtype).clamp_min(1e-6).clone()
    centres = centres.clone()
    alive = torch.ones(B, K, dtype=torch.bool, device=centres.device)
    ranks = torch.ones(B, K, dtype=torch.long, device=centres.device)
    rows = torch.arange(B, device=centres.device)
    eye = torch.eye(K, dtype=torch.bool, device=centres.device)
    for rank in range(K, 1, -1):
        n1, n2 = size.unsqueeze(2), size.unsqueeze(1)
        ward = n1 * n2 / (n1 + n2) * torch.cdist(centres, centres)
        usable = alive.unsqueeze(2) & alive.unsqueeze(1) & ~eye
        ward = ward.masked_fill(~usable, float("inf"))
        pair = ward.flatten(1).argmin(1)
        a, b = pair // K, pair % K
        small = torch.where(size[rows, a] <= size[rows, b], a, b)
        big = torch.where(small == a, b, a)
        ranks[rows, small] = rank
        merged = size[rows, small] + size[rows, big]
        centres[rows, big] = (
            size[rows, big, None] * centres[rows, big]
            + size[rows, small, None] * centres[rows, small]
        ) / merged.unsqueeze(-1)
        size[rows, big] = merged
        alive[rows, small] = False
    return ranks


def coverage_select(samples, candidates, size, count: int, radius: float):
    """Greedy max coverage: repeatedly keep the cluster representative (of candidates
    [B, C, T*2]; empty clusters never) that comes within ``radius`` metres at every
    step of the most samples [B, S, T*2] not covered yet. Returns the kept [B, count,
    T*2] and the sizes [B, count] of the clusters formed by giving every sample to its
    nearest kept one. A miss is a best mode >= 2 m off somewhere, so the top modes
    should each cover as much of the decoded distribution as possible."""
    B, S, _ = samples.shape
    pts = samples.detach().view(B, S, FUTURE_STEPS, 2)
    cand = candidates.detach().view(B, -1, FUTURE_STEPS, 2)
    gap = (cand.unsqueeze(2) - pts.unsqueeze(1)).norm(dim=-1).amax(-1)  # [B, C, S]
    covers = gap <= radius
    uncovered = torch.ones(B, S, dtype=torch.bool, device=samples.device)
    usable = size > 0
    rows = torch.arange(B, device=samples.device)
    picks = []
    for _ in range(count):
        gain = (covers & uncovered.unsqueeze(1)).sum(-1).to(samples.dtype)
        gain = gain + usable.to(samples.dtype) * 0.5  # ties: a real cluster first
        if picks:
            gain = gain.scatter(1, torch.stack(picks, 1), -1.0)
        pick = gain.argmax(1)
        uncovered = uncovered & ~covers[rows, pick]
        picks.append(pick)
    picks = torch.stack(picks, 1)
    home = gap.gather(1, picks.unsqueeze(-1).expand(-1, -1, S)).argmin(1)  # [B, S]
    kept = candidates.gather(1, picks.unsqueeze(-1).expand(-1, -1, candidates.shape[-1]))
    return kept, F.one_hot(home, count).sum(1)


def folded_sizes(size, centres, kept) -> torch.Tensor:
    """Cluster sizes [B, K] of the kept clusters kept [B, K] (indices into size [B, C])
    after each dropped cluster adds its size to the kept cluster nearest to it."""
    kept_centres = centres.gather(1, kept.unsqueeze(-1).expand(-1, -1, centres.shape[-1]))
    home = torch.cdist(centres, kept_centres).argmin(-1)  # [B, C] nearest kept slot
    folded = torch.zeros_like(kept, dtype=centres.dtype)
    return folded.scatter_add_(1, home, size.to(centres.dtype))


def representatives(samples, assign, centres, kind: str) -> torch.Tensor:
    """One trajectory per cluster [B, K, T*2]. "mean": the members' mean (blurs two
    speeds, or two routes, into one in between); "medoid": the member nearest to that
    mean, a trajectory the decoder actually drew along one path. Empty clusters keep
    their k-means centre."""
    K = centres.shape[1]
    size = F.one_hot(assign, K).sum(1)
    means = cluster_means(samples, assign, K)
    if kind == "medoid":
        dist = torch.cdist(samples.detach(), means.detach())  # [B, S, K]
        member = F.one_hot(assign, K).bool()
        pick = dist.masked_fill(~member, float("inf")).argmin(1)  # [B, K]
        means = samples.gather(1, pick.unsqueeze(-1).expand(-1, -1, samples.shape[-1]))
    return torch.where(size.unsqueeze(-1) > 0, means, centres)


class Modes(nn.Module):
    """Every modes part is built from (num_modes, its settings, seed); the seed is the MBRM
    solver's (k-means draws its starts from the pass's generator)."""

    def __init__(self, num_modes: int, settings, seed: int = 0):
        super().__init__()
        self.num_modes, self.settings = num_modes, settings


def random_starts(points: torch.Tensor, k: int, generator=None) -> torch.Tensor:
    """k distinct rows of each sample's points [B, S, D], drawn uniformly -> [B, k, D]:
    scikit-learn's init="random", which PGP uses (farthest points would start from the
    outliers)."""
    B, S, D = points.shape
    order = torch.rand(B, S, generator=generator, device=points.device).argsort(dim=1)
    return points.gather(1, order[:, :k, None].expand(-1, -1, D))


class KMeansModes(Modes):
    def forward(self, samples: torch.Tensor, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
        B, S, _ = samples.shape
        K, T, h = self.num_modes, FUTURE_STEPS, self.settings
        coarse = samples.detach().view(B, S, T, 2)[:, :, :: h.kmeans_stride].flatten(2)
        starts = random_starts(coarse, K, generator)
        assign, size, centres = batched_kmeans(coarse, K, h.kmeans_iters, starts)
        modes = cluster_means(samples, assign, K)
        if (size == 0).any():  # an emptied cluster: the sample nearest its centre
            nearest = torch.cdist(centres, coarse).argmin(-1)  # [B, K]
            fallback = samples.gather(1, nearest.unsqueeze(-1).expand(-1, -1, T * 2))
            modes = torch.where((size > 0).unsqueeze(-1), modes, fallback)
        if h.probabilities == "rank" and not self.training:
            score = 1.0 / ward_ranks(size, centres).to(samples.dtype)
        else:  # cluster sizes (while training no loss term reads the probabilities)
            score = size.to(samples.dtype)
        prob = (score / score.sum(1, keepdim=True)).clamp_min(MIN_MASS)
        order = prob.argsort(dim=1, descending=True, stable=True)
        modes = modes.gather(1, order.unsqueeze(-1).expand(-1, -1, T * 2))
        prob = prob.gather(1, order)
        return modes.view(B, K, T, 2), prob / prob.sum(1, keepdim=True)


class MBRMModes(KMeansModes):
    def __init__(self, num_modes: int, settings: KMeansSettings, seed: int = 0):
        super().__init__(num_modes, settings)
        from sampling import get_sampler  # only members switched to mbrm pay for its import

        self.mbrm = get_sampler("mbrm", seed=seed)

    def forward(self, samples: torch.Tensor, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
        if self.training:
            return super().forward(samples, generator)
        samples = samples.view(*samples.shape[:2], FUTURE_STEPS, 2)
        weight = torch.full(samples.shape[:2], 1.0 / samples.shape[1], dtype=samples.dtype)
        selection = self.mbrm(samples.detach(), weight.to(samples.device), self.num_modes)
        prob = selection.prob.to(samples.dtype).clamp_min(MIN_MASS)
        return selection.traj.to(samples.dtype), prob / prob.sum(1, keepdim=True)


class PathModes(Modes):
    def forward(self, samples: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, S, _ = samples.shape
        K, h = self.num_modes, self.settings
        clusters = max(h.clusters or K, K)
        assign, size, centres = batched_kmeans(samples.detach(), clusters, h.kmeans_iters)
        modes = representatives(samples, assign, centres, h.representative)
        if h.selection == "coverage":
            modes, size = coverage_select(samples, modes, size, K, h.coverage_radius)
        else:
            # The N largest clusters are the proposals; a smaller cluster's mass goes to
            # the kept one nearest to it, so probabilities stay cluster sizes.
            kept = size.argsort(dim=1, descending=True, stable=True)[:, :K]
            modes = modes.gather(1, kept.unsqueeze(-1).expand(-1, -1, modes.shape[-1]))
            size = folded_sizes(size, centres, kept)
        order = size.argsort(dim=1, descending=True, stable=True)
        modes = modes.gather(1, order.unsqueeze(-1).expand(-1, -1, modes.shape[-1]))
        # Cluster sizes; a floor keeps an emptied cluster's mode a proposal (zero = padding).
        prob = (size.gather(1, order).to(samples.dtype) / S).clamp_min(MIN_MASS)
        return modes.view(B, K, FUTURE_STEPS, 2), prob / prob.sum(1, keepdim=True)
