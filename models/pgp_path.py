"""PGP-style member: a traversal policy over the lane graph and a latent-variable decoder.

Lane-graph nodes are encoded with GRUs, receive the surrounding agents through
agent-to-node attention and each other through graph attention over successor and
proximal edges. A policy scores every node's outgoing edges plus a "stop here" goal
edge; traversals sampled from the start nodes are pooled by attention into a context
per traversal. Each traversal is also a path: its nodes' poses in visiting order. The
latent-variable decoder (context, z, the target's recent motion and cues of that path:
curves, leader, stop lines, crossings, junctions ahead) outputs a speed profile and
lateral offsets that are decoded along the traversal's own path (models.paths). z is a
learned code drawn from a prior given the traversal (``latent=categorical``) or
N(0, I) (``gaussian``). The decoded samples are clustered with a batched k-means into
``clusters`` medoids, of which the N proposals are the largest clusters or (``selection
=coverage``) the greedy choice covering the most samples; probabilities are the sizes of
the clusters the samples then form around the proposals.
Training: minADE_k of the proposals, the policy's NLL of the ground-truth traversal, and
(``w_teacher``) the decoder run along the ground-truth traversal's path, best code (or
best of a few z), with the prior learning which code wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.utils import to_dense_batch

from data.batch import FUTURE_STEPS, SceneBatch
from models.base import MemberModule
from models.errors import ModelError
from models.layers import (
    MLP,
    NEG_INF,
    ade,
    batched_kmeans,
    cluster_means,
    maybe_dropout,
)
from models.paths import (
    CUE_FEATURES,
    MIN_MASS,
    MOTION_FEATURES,
    ProfileHead,
    arclength,
    compact_polyline,
    decode_along_shared,
    leader_along,
    path_cues,
    project,
    recent_motion,
    straight_path,
)
from models.pgp import (
    GraphEncoder,
    PGPOutput,
    Policy,
    gt_sequence,
    policy_nll,
    start_nodes,
    traverse,
)

# path_cues + how far the traversal's lanes reach + (present, distance) of the first stop
# line, pedestrian crossing and junction with a choice of successors along it.
ROUTE_CUES = CUE_FEATURES + 1 + 3 * 2
REPRESENTATIVES = ("mean", "medoid")
LATENTS = ("categorical", "gaussian")


@dataclass
class PGPPathOutput(PGPOutput):
    teacher_traj: torch.Tensor | None = None  # [B, draws, T, 2] along the GT traversal (training)
    teacher_prior: torch.Tensor | None = None  # [B, latent_modes] prior logits there (categorical)


def traversal_paths(
    lanes_xy: torch.Tensor, lanes_mask: torch.Tensor, visited: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Paths of traversals visited [N, L] (node ids, -1 = none) over nodes with poses
    lanes_xy [Nl, P, 2] (valid where lanes_mask): the visited nodes' poses in order,
    compacted into one polyline [N, L * P, 2] (models.paths.compact_polyline), and the
    arclength [N] where its real poses end. A traversal with fewer than two poses gets
    the straight path along the heading (its end at 0)."""
    N, L = visited.shape
    P = lanes_xy.shape[1]
    if lanes_xy.shape[0] == 0:
        poses = lanes_xy.new_zeros(N, L, P, 2)
        mask = torch.zeros(N, L, P, dtype=torch.bool, device=lanes_xy.device)
    else:
        poses = lanes_xy[visited.clamp(min=0)]
        mask = lanes_mask[visited.clamp(min=0)] & (visited >= 0).unsqueeze(-1)
    mask = mask.flatten(1)
    path = compact_polyline(poses.flatten(1, 2), mask)
    count = mask.sum(1)
    cum, _, _ = arclength(path)
    end = cum.gather(1, (count - 1).clamp(min=0).unsqueeze(1)).squeeze(1)
    real = count >= 2
    path = torch.where(real[:, None, None], path, straight_path(path))
    return path, torch.where(real, end, torch.zeros_like(end))


def traversal_point_features(
    features: torch.Tensor, lanes_mask: torch.Tensor, visited: torch.Tensor
) -> torch.Tensor:
    """Per-pose features [Nl, P, F] of traversals visited [N, L], in the point order of
    traversal_paths' polylines [N, L * P, F] (valid poses first, zeros after)."""
    N, L = visited.shape
    P, nf = features.shape[1:]
    if features.shape[0] == 0:
        return features.new_zeros(N, L * P, nf)
    values = features[visited.clamp(min=0)].flatten(1, 2)
    mask = (lanes_mask[visited.clamp(min=0)] & (visited >= 0).unsqueeze(-1)).flatten(1)
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)
    values = values.gather(1, order.unsqueeze(-1).expand(-1, -1, nf))
    return values * mask.gather(1, order).unsqueeze(-1).to(values.dtype)


def first_ahead(cum: torch.Tensor, flag: torch.Tensor, s0: torch.Tensor) -> torch.Tensor:
    """Cue [N, F, 2] per flag: (present, distance / 50 m) of the first flagged point
    (flag [N, Q, F] bool at arclengths cum [N, Q]) ahead of s0 [N] (within 2 m behind
    counts: the target is on it)."""
    ahead = cum - s0.unsqueeze(1)  # [N, Q]
    hit = flag & (ahead > -2.0).unsqueeze(-1)
    dist = torch.where(hit, ahead.unsqueeze(-1), torch.full_like(hit, 1e4, dtype=cum.dtype))
    nearest = dist.amin(1)  # [N, F]
    present = hit.any(1)
    gap = torch.where(present, (nearest / 50.0).clamp(-0.1, 2.0), torch.zeros_like(nearest))
    return torch.stack([present.to(cum.dtype), gap], dim=-1)


class PGPPathMember(MemberModule):
    def __init__(
        self,
        decoder: str = "path",
        num_modes: int = 10,
        hidden: int = 32,
        lr: float = 3e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        gat_layers: int = 2,
        latent_dim: int = 32,
        max_traversal: int = 8,
        traversals_train: int = 48,
        traversals_eval: int = 200,
        kmeans_iters: int = 8,
        w_policy: float = 1.0,
        eval_seed: int = 0,
        lane_stride: int = 2,
        w_teacher: float = 1.0,
        teacher_draws: int = 6,
        max_lateral: float = 2.0,
        reach_cue: bool = True,
        representative: str = "medoid",
        path_stride: int = 2,
        leader_points: int = 48,
        latent: str = "categorical",
        latent_modes: int = 6,
        w_prior: float = 0.5,
        w_modes: float = 1.0,
        clusters: int | None = None,
        selection: str = "size",
        coverage_radius: float = 2.0,
        traversals_val: int = 128,
    ):
        super().__init__(num_modes=num_modes, lr=lr, weight_decay=weight_decay, dropout=dropout)
        self.check_decoder(decoder, "path")
        if min(traversals_train, traversals_eval, traversals_val) < num_modes:
            raise ModelError(
                f"PGPMember: traversals_train/_val/_eval must be >= num_modes "
                f"({num_modes}) to cluster into num_modes proposals"
            )
        if representative not in REPRESENTATIVES:
            raise ModelError(
                f"PGPMember: representative={representative!r} is not one of {REPRESENTATIVES}"
            )
        if latent not in LATENTS:
            raise ModelError(f"PGPMember: latent={latent!r} is not one of {LATENTS}")
        D = hidden

        self.graph = GraphEncoder(D, gat_layers, lane_stride, dropout)
        self.policy = Policy(D, dropout)
        # Traversal aggregation and the latent-variable decoder (a profile along the path).
        self.agg_q, self.agg_k, self.agg_v = nn.Linear(D, D), nn.Linear(D, D), nn.Linear(D, D)
        self.agg_drop = maybe_dropout(dropout)
        head_dim = 2 * D + latent_dim + MOTION_FEATURES + ROUTE_CUES
        self.decoder = ProfileHead(head_dim, 4 * D, FUTURE_STEPS, dropout, max_lateral)
        if latent == "categorical":
            # z is one of latent_modes learned codes, drawn from a prior given the
            # traversal: speed modes stay sharp (a continuous z smears them) and their
            # probabilities are learned, so cluster sizes rank them.
            self.latent_codes = nn.Embedding(latent_modes, latent_dim)
            self.prior = MLP(head_dim - latent_dim, D, latent_modes, dropout)

    def _routes(self, batch: SceneBatch, visited: torch.Tensor):
        """Distinct paths [U, P, 2], which of them each traversal [B, S, L] takes [B, S], and
        the route cues [B, S, ROUTE_CUES].

        Sampled traversals repeat a lot (a few routes per target), so paths and cues are
        built once per distinct (sample, traversal)."""
        B, S, L = visited.shape
        owner = torch.arange(B, device=visited.device).view(B, 1, 1).expand(B, S, 1)
        keys = torch.cat([owner, visited], dim=-1).view(B * S, L + 1)
        unique, inverse = torch.unique(keys, dim=0, return_inverse=True)
        stride = self.hparams.path_stride
        paths, ends = traversal_paths(
            batch.lanes[:, ::stride, :2], batch.lanes_mask[:, ::stride], unique[:, 1:]
        )
        cues = self._route_cues(batch, paths, ends, unique[:, 0], self.hparams.leader_points)
        flags = traversal_point_features(
            self._pose_flags(batch)[:, ::stride], batch.lanes_mask[:, ::stride], unique[:, 1:]
        )
        s0, _ = project(paths, paths.new_zeros(paths.shape[0], 2))
        cum, _, _ = arclength(paths)
        events = first_ahead(cum, flags > 0.5, s0).flatten(1)
        if not self.hparams.reach_cue:  # how far the lanes reach: known along the GT traversal only
            cues[:, CUE_FEATURES] = 0.0
        cues = torch.cat([cues, events], dim=-1)
        return paths, inverse.view(B, S), cues[inverse].view(B, S, -1)

    def _pose_flags(self, batch: SceneBatch) -> torch.Tensor:
        """[Nl, P, 3] per lane pose: on a stop line, on a pedestrian crossing, and the last
        (strided) pose of a node with several successors (where undecided drivers slow)."""
        Nl, P = batch.lanes_mask.shape
        src = batch.succ_edge_index[0]
        branching = torch.bincount(src, minlength=Nl)[:Nl] > 1
        strided = torch.zeros_like(batch.lanes_mask)
        strided[:, :: self.hparams.path_stride] = True
        steps = torch.arange(P, device=batch.lanes_mask.device)
        valid = batch.lanes_mask & strided
        last = torch.where(valid, steps, torch.zeros_like(steps)).amax(1)
        junction = (steps == last.unsqueeze(1)) & branching.unsqueeze(1) & valid
        return torch.cat([batch.lanes[..., 3:5], junction.unsqueeze(-1).to(batch.lanes.dtype)], -1)

    @staticmethod
    def _route_cues(batch: SceneBatch, paths, ends, owner, leader_points: int) -> torch.Tensor:
        """[U, ROUTE_CUES] for paths [U, P, 2] of samples owner [U]: path_cues with the
        leader along each path, and how far the traversal's lanes reach ahead of the
        target (a traversal that stops early says the vehicle does not get far)."""
        now = batch.agents[:, -1, :3]
        B = batch.size
        agents, listed = to_dense_batch(now, batch.agents_batch, batch_size=B)  # [B, A, 3]
        valid, _ = to_dense_batch(batch.agents_mask[:, -1], batch.agents_batch, batch_size=B)
        agents, valid = agents[owner], (valid & listed)[owner]
        # Only the first poses matter for who is ahead within the horizon.
        lead, has = leader_along(paths[:, :leader_points], agents[..., :2], valid)
        lead = agents.gather(1, lead.view(-1, 1, 1).expand(-1, 1, 3)).squeeze(1)
        cues = path_cues(paths, lead[:, :2], lead[:, 2], has)
        s0, _ = project(paths, paths.new_zeros(paths.shape[0], 2))
        reach = ((ends - s0) / 50.0).clamp(-1.0, 3.0)
        return torch.cat([cues, reach.unsqueeze(-1)], dim=-1)

    def forward(self, batch: SceneBatch) -> PGPPathOutput:
        h = self.hparams
        B = batch.size
        generator = None
        if not self.training:  # repeatable evaluation: MC passes then differ only by dropout
            generator = torch.Generator(device=batch.hist.device).manual_seed(h.eval_seed)
        # Fewer traversals while fitting: validation only picks the best checkpoint, and
        # 200 samples per target there would cost as much as training; proposals and
        # test use traversals_eval.
        S = h.traversals_train if self.training else h.traversals_eval
        if self.validating:
            S = h.traversals_val

        target, nodes = self.graph(batch)
        log_prob, dest = self.policy(batch, nodes, target)
        visited, _ = traverse(
            start_nodes(batch, S, generator), log_prob, dest, h.max_traversal, generator
        )

        context = self._aggregate(nodes, target, visited)
        paths, which, cues = self._routes(batch, visited)
        z = self._draw_latent(batch, target, context, cues, generator)
        samples = self._decode(batch, target, context, z, (paths, which), cues).flatten(2)

        K = self.num_modes
        clusters = max(self.hparams.clusters or K, K)
        assign, size, centres = batched_kmeans(
            samples.detach(), clusters, self.hparams.kmeans_iters
        )
        modes = self._representatives(samples, assign, centres)
        if self.hparams.selection == "coverage":
            modes, size = self._coverage_select(samples, modes, size, K)
        else:
            # The N largest clusters are the proposals; a smaller cluster's mass goes to
            # the kept one nearest to it, so probabilities stay cluster sizes.
            kept = size.argsort(dim=1, descending=True, stable=True)[:, :K]
            modes = modes.gather(1, kept.unsqueeze(-1).expand(-1, -1, modes.shape[-1]))
            size = self._folded_sizes(size, centres, kept)
        order = size.argsort(dim=1, descending=True, stable=True)
        modes = modes.gather(1, order.unsqueeze(-1).expand(-1, -1, modes.shape[-1]))
        # Cluster sizes; a floor keeps an emptied cluster's mode a proposal (zero = padding).
        prob = (size.gather(1, order).to(samples.dtype) / S).clamp_min(MIN_MASS)
        prob = prob / prob.sum(1, keepdim=True)
        teacher, teacher_prior = None, None
        if self.training and self.hparams.w_teacher > 0:
            teacher, teacher_prior = self._teacher_forced(batch, nodes, target)
        return PGPPathOutput(
            teacher_prior=teacher_prior,
            traj=modes.view(B, K, FUTURE_STEPS, 2),
            prob=prob,
            edge_log_prob=log_prob,
            edge_dest=dest,
            teacher_traj=teacher,
        )

    def _coverage_select(self, samples, candidates, size, count):
        """Greedy max coverage: repeatedly keep the cluster representative (of candidates
        [B, C, T*2]; empty clusters never) that comes within coverage_radius metres at every
        step of the most samples [B, S, T*2] not covered yet. Returns the kept [B, count,
        T*2] and the sizes [B, count] of the clusters formed by giving every sample to its
        nearest kept one. A miss is a best mode >= 2 m off somewhere, so the top modes
        should each cover as much of the decoded distribution as possible."""
        B, S, _ = samples.shape
        pts = samples.detach().view(B, S, FUTURE_STEPS, 2)
        cand = candidates.detach().view(B, -1, FUTURE_STEPS, 2)
        gap = (cand.unsqueeze(2) - pts.unsqueeze(1)).norm(dim=-1).amax(-1)  # [B, C, S]
        covers = gap <= self.hparams.coverage_radius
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

    @staticmethod
    def _folded_sizes(size, centres, kept) -> torch.Tensor:
        """Cluster sizes [B, K] of the kept clusters kept [B, K] (indices into size [B, C])
        after each dropped cluster adds its size to the kept cluster nearest to it."""
        kept_centres = centres.gather(1, kept.unsqueeze(-1).expand(-1, -1, centres.shape[-1]))
        home = torch.cdist(centres, kept_centres).argmin(-1)  # [B, C] nearest kept slot
        folded = torch.zeros_like(kept, dtype=centres.dtype)
        return folded.scatter_add_(1, home, size.to(centres.dtype))

    def _representatives(self, samples, assign, centres) -> torch.Tensor:
        """One trajectory per cluster [B, K, T*2]. "mean": the members' mean (blurs two
        speeds, or two routes, into one in between); "medoid": the member nearest to that
        mean, a trajectory the decoder actually drew along one path. Empty clusters keep
        their k-means centre."""
        K = centres.shape[1]
        size = F.one_hot(assign, K).sum(1)
        means = cluster_means(samples, assign, K)
        if self.hparams.representative == "medoid":
            dist = torch.cdist(samples.detach(), means.detach())  # [B, S, K]
            member = F.one_hot(assign, K).bool()
            pick = dist.masked_fill(~member, float("inf")).argmin(1)  # [B, K]
            means = samples.gather(1, pick.unsqueeze(-1).expand(-1, -1, samples.shape[-1]))
        return torch.where(size.unsqueeze(-1) > 0, means, centres)

    def _aggregate(self, nodes, target, visited) -> torch.Tensor:
        """Attention over each traversal's visited nodes [B, S, L] (-1 = none), queried by
        the target -> one context per traversal [B, S, D] (zeros for an empty one)."""
        valid = visited >= 0
        keys = self.agg_k(nodes)[visited.clamp(min=0)]  # [B, S, L, D]
        values = self.agg_v(nodes)[visited.clamp(min=0)]
        query = self.agg_q(target)[:, None, None]
        score = (keys * query).sum(-1) / keys.shape[-1] ** 0.5
        weight = self.agg_drop(torch.softmax(score.masked_fill(~valid, NEG_INF), dim=-1))
        return (weight.unsqueeze(-1) * values).sum(2) * valid.any(-1, keepdim=True)

    @staticmethod
    def _condition(batch, target, context, cues) -> torch.Tensor:
        """What the decoder and the prior see per traversal [B, S, F]: target, traversal
        context, recent motion and route cues."""
        B, S, _ = context.shape
        motion = recent_motion(batch).unsqueeze(1).expand(B, S, -1)
        return torch.cat([target.unsqueeze(1).expand(B, S, -1), context, motion, cues], -1)

    def _draw_latent(self, batch, target, context, cues, generator) -> torch.Tensor:
        """z [B, S, latent_dim] per traversal: N(0, I), or a code drawn from the prior."""
        B, S, _ = context.shape
        if self.hparams.latent == "gaussian":
            return torch.randn(
                B, S, self.hparams.latent_dim, generator=generator, device=target.device
            )
        logits = self.prior(self._condition(batch, target, context, cues))
        prob = torch.nan_to_num(torch.softmax(logits.detach(), -1), nan=1.0).flatten(0, 1)
        code = torch.multinomial(prob, 1, generator=generator).view(B, S)
        return self.latent_codes(code)

    def _decode(self, batch, target, context, z, paths, cues) -> torch.Tensor:
        """Trajectories [B, S, T, 2]: a speed profile and lateral offsets from (target,
        traversal context, z, recent motion, route cues), decoded along each path: paths
        is either [B, S, P, 2] or (distinct paths [U, P, 2], index [B, S] into them)."""
        B, S, _ = context.shape
        dec_in = torch.cat([self._condition(batch, target, context, cues), z], -1)
        speed_now = torch.nan_to_num(batch.hist[:, -1, 2], nan=0.0).view(B, 1).expand(B, S)
        travelled, lateral = self.decoder(dec_in, speed_now)
        if not isinstance(paths, tuple):
            paths = (paths.flatten(0, 1), torch.arange(B * S, device=z.device).view(B, S))
        return decode_along_shared(*paths, travelled, lateral)

    def _teacher_forced(self, batch, nodes, target):
        """Decoded futures [B, draws, T, 2] along the ground-truth traversal's path, so the
        decoder learns the speed profiles of the route it is given, and (categorical
        latent) the prior's logits [B, latent_modes] there; (None, None) if no sample has
        a ground-truth traversal. The draws are every code (categorical) or teacher_draws
        samples of z (gaussian)."""
        ordered = gt_sequence(batch)
        if ordered.numel() == 0:
            return None, None
        seq, seq_mask = to_dense_batch(ordered, batch.lanes_batch[ordered], batch_size=batch.size)
        seq = torch.where(seq_mask, seq, torch.full_like(seq, -1))[:, : self.hparams.max_traversal]
        context = self._aggregate(nodes, target, seq.unsqueeze(1))
        paths, which, cues = self._routes(batch, seq.unsqueeze(1))
        prior = None
        if self.hparams.latent == "categorical":
            Z = self.hparams.latent_modes
            prior = self.prior(self._condition(batch, target, context, cues)).squeeze(1)
            z = self.latent_codes.weight.expand(batch.size, -1, -1)
        else:
            Z = self.hparams.teacher_draws
            z = torch.randn(batch.size, Z, self.hparams.latent_dim, device=target.device)
        context, which, cues = (
            context.expand(-1, Z, -1),
            which.expand(-1, Z),
            cues.expand(-1, Z, -1),
        )
        return self._decode(batch, target, context, z, (paths, which), cues), prior

    # -- losses -----------------------------------------------------------------
    @staticmethod
    def _best_of(traj: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Smooth L1 in metres (1 m knee: L1-like on the errors that decide a miss) of the
        best of traj [B, M, T, 2] by ADE, per sample [B], and which one that was [B]."""
        best = ade(traj.detach(), gt).argmin(1)
        winner = traj[torch.arange(traj.shape[0], device=traj.device), best]
        return F.smooth_l1_loss(winner, gt, reduction="none").mean((1, 2)), best

    def losses(self, batch: SceneBatch, out: PGPPathOutput) -> dict[str, torch.Tensor]:
        min_ade = self._best_of(out.traj, batch.gt)[0].mean()
        policy = policy_nll(batch, out.edge_log_prob, out.edge_dest)
        terms = {"min_ade": min_ade, "policy": policy}
        loss = self.hparams.w_modes * min_ade + self.hparams.w_policy * policy
        if out.teacher_traj is not None:
            has_gt = torch.zeros(batch.size, dtype=torch.bool, device=batch.gt.device)
            has_gt[batch.lanes_batch[batch.lane_visit >= 0]] = True
            # Best of a few z draws: the latent keeps the freedom to vary along the path.
            teacher, best = self._best_of(out.teacher_traj, batch.gt)
            teacher = teacher[has_gt].mean()
            terms["teacher"] = teacher
            loss = loss + self.hparams.w_teacher * teacher
            if out.teacher_prior is not None:  # the prior learns which code wins
                prior = F.cross_entropy(out.teacher_prior[has_gt], best[has_gt])
                terms["prior"] = prior
                loss = loss + self.hparams.w_prior * prior
        terms["loss"] = loss
        return terms
