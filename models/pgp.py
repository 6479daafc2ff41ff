"""PGP-style member: a traversal policy over the lane graph and a latent-variable decoder.

Lane-graph nodes are encoded with GRUs, receive the surrounding agents through
agent-to-node attention and each other through graph attention over successor and
proximal edges. A policy scores every node's outgoing edges plus a "stop here" goal
edge; traversals sampled from the start nodes are pooled by attention into a context
per traversal, decoded with a latent z ~ N(0, I), and the decoded samples are
clustered with a batched k-means into the N proposals (probabilities = cluster sizes).
Training: minADE_k of the clusters, the policy's NLL of the ground-truth traversal, and
(``w_teacher``) the decoder run along the ground-truth traversal, best of a few z.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.nn import GATConv
from torch_geometric.utils import softmax as edge_softmax

from data.batch import FUTURE_STEPS, SceneBatch
from models.base import MemberModule, MemberOutput
from models.errors import ModelError
from models.layers import (
    MLP,
    NEG_INF,
    POSITION_SCALE,
    GRUEncoder,
    ade,
    batched_kmeans,
    cluster_means,
    constant_velocity_prior,
    dense_by_batch,
    maybe_dropout,
    scale_motion,
    with_mask_channel,
)

GOAL = 0  # column of the goal ("stop here") option in the policy table


@dataclass
class PGPOutput(MemberOutput):
    edge_log_prob: torch.Tensor  # [Nl, 1 + max out-degree], column GOAL = stop
    edge_dest: torch.Tensor  # [Nl, 1 + max out-degree] destination node, -1 = none / goal
    teacher_traj: torch.Tensor | None = None  # [B, draws, T, 2] along the GT traversal (training)


def lane_features(lanes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(x, y, yaw, stop, crossing) -> (x/10, y/10, cos, sin, stop, crossing, valid)."""
    yaw = lanes[..., 2:3]
    x = torch.cat([lanes[..., :2] / POSITION_SCALE, yaw.cos(), yaw.sin(), lanes[..., 3:5]], dim=-1)
    return with_mask_channel(x, mask)


def out_edge_table(
    src: torch.Tensor, dst: torch.Tensor, num_nodes: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """For each node, the slot (1-based; slot 0 is the goal) of each of its outgoing edges,
    and the table [num_nodes, 1 + max degree] of destinations (-1 = empty / goal)."""
    degree = torch.bincount(src, minlength=num_nodes)
    width = 1 + (int(degree.max()) if src.numel() else 0)
    order = torch.argsort(src, stable=True)
    starts = torch.cumsum(degree, 0) - degree
    slot = torch.empty_like(src)
    slot[order] = torch.arange(src.numel(), device=src.device) - starts[src[order]] + 1
    table = torch.full((num_nodes, width), -1, dtype=torch.long, device=src.device)
    table[src, slot] = dst
    return slot, table


class PGPMember(MemberModule):
    def __init__(
        self,
        num_modes: int = 10,
        hidden: int = 32,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        gat_layers: int = 2,
        latent_dim: int = 5,
        max_traversal: int = 8,
        traversals_train: int = 48,
        traversals_eval: int = 200,
        kmeans_iters: int = 8,
        w_policy: float = 1.0,
        eval_seed: int = 0,
        lane_stride: int = 2,
        w_teacher: float = 1.0,
        teacher_draws: int = 4,
        cv_anchor: bool = True,
    ):
        super().__init__(num_modes=num_modes, lr=lr, weight_decay=weight_decay, dropout=dropout)
        if min(traversals_train, traversals_eval) < num_modes:
            raise ModelError(
                f"PGPMember: traversals_train/traversals_eval must be >= num_modes "
                f"({num_modes}) to cluster into num_modes proposals"
            )
        D = hidden
        self.latent_dim = latent_dim
        self.max_traversal = max_traversal
        self.traversals_train = traversals_train
        self.traversals_eval = traversals_eval
        self.kmeans_iters = kmeans_iters
        self.w_policy = w_policy
        self.eval_seed = eval_seed
        self.lane_stride = lane_stride
        self.w_teacher = w_teacher
        self.teacher_draws = teacher_draws
        self.cv_anchor = cv_anchor

        self.target_enc = GRUEncoder(6, D)
        self.agent_enc = GRUEncoder(6, D)
        self.agent_type = nn.Embedding(2, D)
        self.lane_enc = GRUEncoder(7, D)
        self.enc_drop = maybe_dropout(dropout)
        # Agent -> node attention.
        self.a2n_q, self.a2n_k, self.a2n_v = nn.Linear(D, D), nn.Linear(D, D), nn.Linear(D, D)
        self.a2n_out = nn.Linear(D, D)
        self.a2n_drop = maybe_dropout(dropout)
        # Graph attention; succ edges are used in both directions, prox edges as given.
        self.gat_succ = nn.ModuleList(GATConv(D, D, add_self_loops=True) for _ in range(gat_layers))
        self.gat_prox = nn.ModuleList(
            GATConv(D, D, add_self_loops=False) for _ in range(gat_layers)
        )
        self.gat_norm = nn.ModuleList(nn.LayerNorm(D) for _ in range(gat_layers))
        self.gat_drop = maybe_dropout(dropout)
        # Policy.
        self.edge_scorer = MLP(3 * D + 2, D, 1, dropout)
        self.goal_scorer = MLP(2 * D, D, 1, dropout)
        # Traversal aggregation and decoder.
        self.agg_q, self.agg_k, self.agg_v = nn.Linear(D, D), nn.Linear(D, D), nn.Linear(D, D)
        self.agg_drop = maybe_dropout(dropout)
        self.decoder = nn.Sequential(
            nn.Linear(2 * D + latent_dim, 2 * D),
            nn.ReLU(),
            maybe_dropout(dropout),
            nn.Linear(2 * D, 2 * D),
            nn.ReLU(),
            maybe_dropout(dropout),
            nn.Linear(2 * D, FUTURE_STEPS * 2),
        )

    # -- encoders -------------------------------------------------------------
    def _encode_nodes(self, batch: SceneBatch, target: torch.Tensor) -> torch.Tensor:
        # Every lane_stride-th pose: segments are smooth, and the GRU is the costliest part.
        poses, pose_mask = (
            batch.lanes[:, :: self.lane_stride],
            batch.lanes_mask[:, :: self.lane_stride],
        )
        nodes = self.enc_drop(self.lane_enc(lane_features(poses, pose_mask), pose_mask))
        agents = self.agent_enc(
            with_mask_channel(scale_motion(batch.agents), batch.agents_mask), batch.agents_mask
        )
        agents = self.enc_drop(agents + self.agent_type(batch.agents_type))
        a, n = batch.agent_lane_edge_index
        if a.numel():
            score = (self.a2n_q(nodes)[n] * self.a2n_k(agents)[a]).sum(-1) / nodes.shape[1] ** 0.5
            weight = self.a2n_drop(edge_softmax(score, n, num_nodes=nodes.shape[0]))
            message = torch.zeros_like(nodes).index_add_(
                0, n, weight.unsqueeze(-1) * self.a2n_v(agents)[a]
            )
            nodes = nodes + self.a2n_out(message)
        succ = torch.cat([batch.succ_edge_index, batch.succ_edge_index.flip(0)], dim=1)
        for gat_s, gat_p, norm in zip(self.gat_succ, self.gat_prox, self.gat_norm):
            update = gat_s(nodes, succ) + gat_p(nodes, batch.prox_edge_index)
            nodes = norm(nodes + self.gat_drop(F.relu(update)))
        return nodes

    def _policy(self, batch: SceneBatch, nodes: torch.Tensor, target: torch.Tensor):
        Nl = nodes.shape[0]
        src = torch.cat([batch.succ_edge_index[0], batch.prox_edge_index[0]])
        dst = torch.cat([batch.succ_edge_index[1], batch.prox_edge_index[1]])
        kind = torch.cat(
            [
                torch.zeros(batch.succ_edge_index.shape[1], dtype=torch.long, device=src.device),
                torch.ones(batch.prox_edge_index.shape[1], dtype=torch.long, device=src.device),
            ]
        )
        slot, dest = out_edge_table(src, dst, Nl)
        ctx = target[batch.lanes_batch]
        logits = nodes.new_full(dest.shape, NEG_INF)
        logits[:, GOAL] = self.goal_scorer(torch.cat([nodes, ctx], dim=-1)).squeeze(-1)
        if src.numel():
            edge_in = torch.cat(
                [nodes[src], nodes[dst], ctx[src], F.one_hot(kind, 2).to(nodes.dtype)], dim=-1
            )
            logits = logits.index_put((src, slot), self.edge_scorer(edge_in).squeeze(-1))
        return torch.log_softmax(logits, dim=-1), dest

    # -- traversals -----------------------------------------------------------
    def _start_nodes(self, batch: SceneBatch, count: int, generator) -> torch.Tensor:
        """[B, count] global start-node ids, -1 for samples without any lane node.

        Uniform over the sample's start nodes; a sample without one starts at its node
        nearest to the target (the agent-frame origin)."""
        B, Nl = batch.size, batch.lanes.shape[0]
        ids, has = dense_by_batch(torch.arange(Nl, device=batch.lanes.device), batch.lanes_batch, B)
        start, _ = dense_by_batch(batch.lane_is_start, batch.lanes_batch, B)
        dist = batch.lanes[..., :2].norm(dim=-1).masked_fill(~batch.lanes_mask, float("inf"))
        dist, _ = dense_by_batch(dist.amin(dim=1), batch.lanes_batch, B)
        dist = dist.masked_fill(~has, float("inf"))
        weight = (start & has).float()
        no_start = weight.sum(1) == 0
        nearest = F.one_hot(dist.argmin(dim=1), ids.shape[1]).float()
        weight = torch.where(no_start.unsqueeze(1), nearest, weight)
        slots = torch.multinomial(weight, count, replacement=True, generator=generator)
        nodes = ids.gather(1, slots)
        return torch.where(has.any(1, keepdim=True), nodes, torch.full_like(nodes, -1))

    def _traverse(self, start: torch.Tensor, log_prob: torch.Tensor, dest: torch.Tensor, generator):
        """Roll the policy from start [B, S] for max_traversal nodes -> visited [B, S, L]."""
        current = start.flatten()
        alive = current >= 0
        current = current.clamp(min=0)
        # A diverged policy (NaN) must not crash sampling: the NaN reaches the loss instead,
        # whose check names the step and samples.
        prob = torch.nan_to_num(log_prob.detach().exp(), nan=0.0)
        prob[:, GOAL] += (prob.sum(-1) <= 0).to(prob.dtype)
        visited = []
        for _ in range(self.max_traversal):
            visited.append(torch.where(alive, current, torch.full_like(current, -1)))
            if prob.shape[0] == 0:
                break
            choice = torch.multinomial(prob[current], 1, generator=generator).squeeze(1)
            nxt = dest[current, choice]
            alive = alive & (nxt >= 0)
            current = torch.where(alive, nxt, current)
        return torch.stack(visited, dim=-1).view(*start.shape, -1)

    def forward(self, batch: SceneBatch) -> PGPOutput:
        B = batch.size
        generator = None
        if not self.training:  # repeatable evaluation: MC passes then differ only by dropout
            generator = torch.Generator(device=batch.hist.device).manual_seed(self.eval_seed)
        S = self.traversals_train if self.training else self.traversals_eval

        target = self.enc_drop(
            self.target_enc(
                with_mask_channel(scale_motion(batch.hist), batch.hist_mask), batch.hist_mask
            )
        )
        nodes = self._encode_nodes(batch, target)
        log_prob, dest = self._policy(batch, nodes, target)
        visited = self._traverse(self._start_nodes(batch, S, generator), log_prob, dest, generator)

        context = self._aggregate(nodes, target, visited)
        z = torch.randn(B, S, self.latent_dim, generator=generator, device=target.device)
        samples = self._decode(batch, target, context, z)  # [B, S, T*2]

        K = self.num_modes
        assign, size, centres = batched_kmeans(samples.detach(), K, self.kmeans_iters)
        means = cluster_means(samples, assign, K)
        modes = torch.where(size.unsqueeze(-1) > 0, means, centres)
        prob = size.to(samples.dtype) / S
        order = prob.argsort(dim=1, descending=True)
        modes = modes.gather(1, order.unsqueeze(-1).expand_as(modes))
        teacher = None
        if self.training and self.w_teacher > 0:
            teacher = self._teacher_forced(batch, nodes, target)
        return PGPOutput(
            traj=modes.view(B, K, FUTURE_STEPS, 2),
            prob=prob.gather(1, order),
            edge_log_prob=log_prob,
            edge_dest=dest,
            teacher_traj=teacher,
        )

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

    def _decode(self, batch, target, context, z) -> torch.Tensor:
        B, S, _ = context.shape
        dec_in = torch.cat([target.unsqueeze(1).expand(B, S, -1), context, z], dim=-1)
        out = self.decoder(dec_in) * POSITION_SCALE  # [B, S, T*2]
        if self.cv_anchor:
            out = out + constant_velocity_prior(batch.hist, FUTURE_STEPS).view(B, 1, -1)
        return out

    def _teacher_forced(self, batch, nodes, target) -> torch.Tensor | None:
        """Decoded futures [B, teacher_draws, T, 2] along the ground-truth traversal, so the
        decoder learns to follow whichever traversal it is given (None if no sample has
        one)."""
        ordered = self._gt_sequence(batch)
        if ordered.numel() == 0:
            return None
        seq, seq_mask = dense_by_batch(ordered, batch.lanes_batch[ordered], batch.size)
        seq = torch.where(seq_mask, seq, torch.full_like(seq, -1))[:, : self.max_traversal]
        Z = self.teacher_draws
        context = self._aggregate(nodes, target, seq.unsqueeze(1)).expand(-1, Z, -1)
        z = torch.randn(batch.size, Z, self.latent_dim, device=target.device)
        return self._decode(batch, target, context, z).view(batch.size, Z, FUTURE_STEPS, 2)

    # -- losses -----------------------------------------------------------------
    @staticmethod
    def _gt_sequence(batch: SceneBatch) -> torch.Tensor:
        """Ids of the nodes the ground truth visits, grouped by sample, in visiting order."""
        visited = torch.nonzero(batch.lane_visit >= 0).squeeze(1)
        if visited.numel() == 0:
            return visited
        b = batch.lanes_batch[visited]
        key = b * (int(batch.lane_visit.max()) + 1) + batch.lane_visit[visited]
        return visited[torch.argsort(key)]

    def _policy_nll(self, batch: SceneBatch, out: PGPOutput) -> torch.Tensor:
        """NLL of the ground-truth traversal: the edges between consecutively visited nodes
        (lane_visit order) and the goal at the last visited node. Transitions that are
        not edges of the graph are skipped."""
        visited = self._gt_sequence(batch)
        if visited.numel() == 0:
            return out.edge_log_prob.sum() * 0.0
        b = batch.lanes_batch[visited]
        same = b[:-1] == b[1:]
        src, dst = visited[:-1][same], visited[1:][same]
        match = out.edge_dest[src] == dst.unsqueeze(1)
        has_edge = match.any(1)
        edge_lp = out.edge_log_prob[src[has_edge], match[has_edge].float().argmax(1)]
        is_last = torch.ones_like(b, dtype=torch.bool)
        is_last[:-1] = ~same
        goal_lp = out.edge_log_prob[visited[is_last], GOAL]
        samples = int(is_last.sum())
        return -(edge_lp.sum() + goal_lp.sum()) / samples

    def losses(self, batch: SceneBatch, out: PGPOutput) -> dict[str, torch.Tensor]:
        min_ade = ade(out.traj, batch.gt).amin(dim=1).mean() / POSITION_SCALE
        policy = self._policy_nll(batch, out)
        terms = {"min_ade": min_ade, "policy": policy}
        loss = min_ade + self.w_policy * policy
        if out.teacher_traj is not None:
            has_gt = torch.zeros(batch.size, dtype=torch.bool, device=batch.gt.device)
            has_gt[batch.lanes_batch[batch.lane_visit >= 0]] = True
            # Best of a few z draws: the latent keeps the freedom to vary along the path.
            teacher = ade(out.teacher_traj, batch.gt).amin(dim=1)[has_gt].mean() / POSITION_SCALE
            terms["teacher"] = teacher
            loss = loss + self.w_teacher * teacher
        terms["loss"] = loss
        return terms
