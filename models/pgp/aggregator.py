"""PGP's aggregator: the discrete policy over the lane graph, the traversals sampled from
it, and the attention that turns each traversal into a context.

Contract: ``aggregator(batch, graph, draws) -> Traversals``. The policy scores every
node's outgoing edges (successor or proximal) and a "stop here" goal edge (column GOAL);
``draws.count`` traversals per target are sampled from the start nodes; attention over
the nodes each traversal visits gives its context. ``TraversalAggregator`` (PGP's
selective aggregation: queried by the target, with positional embeddings, once per
distinct traversal) serves the xy decoder; ``PathTraversalAggregator`` (the lane-path
ablation's: attention without positions, per sampled traversal; ``ground_truth`` gives
the ground-truth traversal and its context for teacher forcing) serves the path decoder.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.utils import to_dense_batch

from common.errors import ModelError
from common.settings import setting
from data.batch import SceneBatch
from models.layers import MLP, NEG_INF, concat_linear, gather_rows, maybe_dropout
from models.pgp.encoder import GraphEncoding

GOAL = 0  # column of the goal ("stop here") option in the policy table


@dataclass
class TraversalSettings:
    max_traversal: int = setting(8, ge=1)  # nodes per sampled traversal (PGP's horizon: 15)
    samples_train: int = setting(32, ge=1)  # traversal (+ z) samples per target while training
    samples_val: int = setting(
        200, ge=1
    )  # ... in validation while fitting (picks the best checkpoint)
    samples_eval: int = setting(1000, ge=1)  # ... for proposals and test (PGP: 1000)
    eval_seed: int = 0  # fixed sampling seed at eval, so deterministic members repeat exactly
    # PGP's selective aggregation (decoder=xy): heads, and the channels they split (None:
    # hidden); PGP: 32 heads of 128.
    attention_heads: int = setting(1, ge=1)
    attention_width: int | None = setting(None, ge=1)


@dataclass
class Draws:
    """What one forward pass samples."""

    count: int  # traversals (and latent samples) per target
    generator: torch.Generator | None  # None while training: the global RNG


@dataclass
class Traversals:
    edge_log_prob: torch.Tensor  # [Nl, 1 + max out-degree], column GOAL = stop
    edge_dest: torch.Tensor  # [Nl, 1 + max out-degree] destination node, -1 = none / goal
    visited: torch.Tensor  # [B, S, L] node ids, -1 after the goal
    context: torch.Tensor  # [U, D] per distinct traversal (xy) or [B, S, D] (path)
    inverse: torch.Tensor | None = None  # [B * S] into the distinct traversals (xy)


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


class Policy(nn.Module):
    """PGP's discrete policy: log-probabilities of every node's outgoing edges (successor
    or proximal) and of stopping there (the goal edge, column GOAL)."""

    def __init__(self, hidden: int, dropout: float):
        super().__init__()
        D = hidden
        self.edge_scorer = MLP(3 * D + 2, D, 1, dropout)
        self.goal_scorer = MLP(2 * D, D, 1, dropout)

    def forward(self, batch: SceneBatch, nodes: torch.Tensor, target: torch.Tensor):
        """(log_prob [Nl, W], destination table [Nl, W])."""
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
        # Both scorers' first layers read concatenations ([node, target] and [source node,
        # destination node, target, edge kind]): each part is projected once per node (or
        # target) and gathered per edge (models.layers.concat_linear).
        owner = batch.lanes_batch
        goal_in = concat_linear(self.goal_scorer[0], [(nodes, None), (target, owner)])
        logits = nodes.new_full(dest.shape, NEG_INF)
        logits[:, GOAL] = self.goal_scorer.after_first(goal_in).squeeze(-1)
        if src.numel():
            kinds = torch.eye(2, dtype=nodes.dtype, device=nodes.device)
            parts = [(nodes, src), (nodes, dst), (target, gather_rows(owner, src)), (kinds, kind)]
            edge_in = concat_linear(self.edge_scorer[0], parts)
            logits = logits.index_put(
                (src, slot), self.edge_scorer.after_first(edge_in).squeeze(-1)
            )
        return torch.log_softmax(logits, dim=-1), dest


def start_nodes(batch: SceneBatch, count: int, generator=None) -> torch.Tensor:
    """[B, count] global start-node ids, -1 for samples without any lane node.

    Uniform over the sample's start nodes; a sample without one starts at its node
    nearest to the target (the agent-frame origin)."""
    B, Nl = batch.size, batch.lanes.shape[0]
    if Nl == 0:
        return torch.full((B, count), -1, dtype=torch.long, device=batch.lanes.device)
    ids, has = to_dense_batch(
        torch.arange(Nl, device=batch.lanes.device), batch.lanes_batch, batch_size=B
    )
    start, _ = to_dense_batch(batch.lane_is_start, batch.lanes_batch, batch_size=B)
    dist = batch.lanes[..., :2].norm(dim=-1).masked_fill(~batch.lanes_mask, float("inf"))
    dist, _ = to_dense_batch(dist.amin(dim=1), batch.lanes_batch, batch_size=B)
    dist = dist.masked_fill(~has, float("inf"))
    weight = (start & has).float()
    no_start = weight.sum(1) == 0
    nearest = F.one_hot(dist.argmin(dim=1), ids.shape[1]).float()
    weight = torch.where(no_start.unsqueeze(1), nearest, weight)
    slots = torch.multinomial(weight, count, replacement=True, generator=generator)
    nodes = ids.gather(1, slots)
    return torch.where(has.any(1, keepdim=True), nodes, torch.full_like(nodes, -1))


def traverse(
    start: torch.Tensor, log_prob: torch.Tensor, dest: torch.Tensor, steps: int, generator=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll the policy from start [B, S] for `steps` nodes -> (visited [B, S, steps], -1
    once the goal edge was taken or for a sample without nodes; key [B, S], one integer per
    distinct traversal: the start node and the edge slots taken, renumbered densely
    whenever the next slot would overflow int64, as PGP's 15-node horizon does)."""
    current = start.flatten()
    alive = current >= 0
    current = current.clamp(min=0)
    # A diverged policy (NaN) must not crash sampling: the NaN reaches the loss instead,
    # whose check names the step and samples.
    prob = torch.nan_to_num(log_prob.detach().exp(), nan=0.0)
    prob[:, GOAL] += (prob.sum(-1) <= 0).to(prob.dtype)
    cum = prob.cumsum(-1)
    width = max(prob.shape[1], 1)
    key = start.flatten() + 1
    bound = max(prob.shape[0], 1) + 1  # every key is below it
    visited = []
    for _ in range(steps):
        visited.append(torch.where(alive, current, torch.full_like(current, -1)))
        if len(visited) < steps and not bool(alive.any()):
            # Every traversal has stopped: the rest is padding, and keys stay distinct.
            visited += [visited[-1]] * (steps - len(visited))
            break
        if bound * width >= 2**62:
            key = torch.unique(key, return_inverse=True)[1]
            bound = key.numel()
        bound *= width
        if prob.shape[0] == 0:
            key = key * width
            continue
        # Inverse-CDF draw of an edge slot (a multinomial per row, several times faster).
        row = gather_rows(cum, current)
        u = torch.rand(row.shape[0], 1, generator=generator, device=row.device) * row[:, -1:]
        choice = (u > row).sum(-1).clamp(max=width - 1)
        nxt = dest.view(-1).index_select(0, current * width + choice)
        choice = torch.where(alive, choice, torch.zeros_like(choice))
        key = key * width + choice
        alive = alive & (nxt >= 0)
        current = torch.where(alive, nxt, current)
    return torch.stack(visited, dim=-1).view(*start.shape, -1), key.view(start.shape)


def gt_sequence(batch: SceneBatch) -> torch.Tensor:
    """Ids of the nodes the ground truth visits, grouped by sample, in visiting order."""
    visited = torch.nonzero(batch.lane_visit >= 0).squeeze(1)
    if visited.numel() == 0:
        return visited
    b = batch.lanes_batch[visited]
    key = b * (int(batch.lane_visit.max()) + 1) + batch.lane_visit[visited]
    return visited[torch.argsort(key)]


class TraversalAttention(nn.Module):
    """PGP's selective aggregation: attention, queried by the target, over the node
    encodings (plus a positional embedding) along each traversal, with ``heads`` heads
    splitting ``width`` channels (PGP: 32 heads of 128)."""

    def __init__(self, hidden: int, length: int, dropout: float, heads: int = 1, width=None):
        super().__init__()
        D, self.width = hidden, width or hidden
        if self.width % heads:
            raise ModelError(
                f"model.module.xy.traversal.attention_width={self.width} must be a multiple of "
                f"attention_heads={heads}"
            )
        self.heads = heads
        self.q, self.k, self.v = (nn.Linear(D, self.width) for _ in range(3))
        self.position = nn.Embedding(length, D)
        self.drop = maybe_dropout(dropout)

    def forward(self, nodes, target, visited, owner, node_owner) -> torch.Tensor:
        """Traversals visited [U, L] (node ids, -1 = none) of samples owner [U], over
        nodes [Nl, D] of samples node_owner [Nl] -> context [U, width] (zeros for an empty
        traversal).

        The projections are linear and a node only ever appears in its own sample's
        traversals, so every node's key score and value are computed once, not once per
        (traversal, position); positions add their own key score and value."""
        U, L = visited.shape
        H, W = self.heads, self.width
        valid = visited >= 0
        if nodes.shape[0] == 0:
            return target.new_zeros(U, W)
        scale = (W // H) ** -0.5
        position = self.position.weight[:L]
        query = self.q(target).view(-1, 1, H, W // H)  # [B, 1, H, d]
        node_query = gather_rows(query[:, 0], node_owner)
        node_score = (self.k(nodes).view(-1, H, W // H) * node_query).sum(-1)
        # k's bias is in node_score: positions add only their projection.
        pos_key = (position @ self.k.weight.T).view(1, L, H, W // H)
        pos_score = (query * pos_key).sum(-1)  # [B, L, H]
        index = visited.clamp(min=0)
        score = (gather_rows(node_score, index) + gather_rows(pos_score, owner)) * scale
        weight = torch.softmax(score.masked_fill(~valid.unsqueeze(-1), NEG_INF), dim=1)  # [U, L, H]
        weight = self.drop(weight) * valid.any(-1).view(U, 1, 1)
        values = gather_rows(self.v(nodes).view(-1, H, W // H), index)  # [U, L, H, d]
        pos_value = (position @ self.v.weight.T).view(L, H, W // H)
        context = torch.einsum("ulh,ulhd->uhd", weight, values)
        return (context + torch.einsum("ulh,lhd->uhd", weight, pos_value)).reshape(U, W)


class _SampledTraversals(nn.Module):
    """The policy and the traversals drawn from it, which both aggregators attend over."""

    def __init__(self, hidden: int, dropout: float, settings: TraversalSettings):
        super().__init__()
        self.max_traversal = settings.max_traversal
        self.policy = Policy(hidden, dropout)

    def sample(self, batch: SceneBatch, graph: GraphEncoding, draws: Draws):
        """(edge log-probabilities, destination table, visited [B, S, L], keys [B, S])."""
        log_prob, dest = self.policy(batch, graph.nodes, graph.target)
        start = start_nodes(batch, draws.count, draws.generator)
        visited, key = traverse(start, log_prob, dest, self.max_traversal, draws.generator)
        return log_prob, dest, visited, key


class TraversalAggregator(_SampledTraversals):
    """The traversals and PGP's selective aggregation of each distinct one."""

    def __init__(self, hidden: int, dropout: float, settings: TraversalSettings):
        super().__init__(hidden, dropout, settings)
        self.attention = TraversalAttention(
            hidden,
            settings.max_traversal,
            dropout,
            settings.attention_heads,
            settings.attention_width,
        )

    def forward(self, batch: SceneBatch, graph: GraphEncoding, draws: Draws) -> Traversals:
        log_prob, dest, visited, key = self.sample(batch, graph, draws)
        context, inverse = self._aggregate_distinct(batch, graph, visited, key)
        return Traversals(log_prob, dest, visited, context, inverse)

    def _aggregate_distinct(self, batch, graph, visited, key):
        """(Context [U, D] of the distinct traversals, inverse [B * S] into them) for the
        traversals visited [B, S, L]: sampled traversals repeat a lot (a few routes per
        target), so each distinct one (key [B, S]) is aggregated once."""
        B, S, L = visited.shape
        _, inverse = torch.unique(key.flatten(), return_inverse=True)
        first = torch.full((int(inverse.max()) + 1,), B * S, device=key.device)
        first = first.scatter_reduce(0, inverse, torch.arange(B * S, device=key.device), "amin")
        owner = first // S
        distinct = visited.flatten(0, 1)[first]
        context = self.attention(graph.nodes, graph.target, distinct, owner, batch.lanes_batch)
        return context, inverse


class NodeAttention(nn.Module):
    """Attention over each traversal's visited nodes, queried by the target (no positions)."""

    def __init__(self, hidden: int, dropout: float):
        super().__init__()
        D = hidden
        self.q, self.k, self.v = nn.Linear(D, D), nn.Linear(D, D), nn.Linear(D, D)
        self.drop = maybe_dropout(dropout)

    def forward(self, nodes, target, visited) -> torch.Tensor:
        """Traversals visited [B, S, L] (-1 = none) -> one context per traversal [B, S, D]
        (zeros for an empty one)."""
        valid = visited >= 0
        keys = self.k(nodes)[visited.clamp(min=0)]  # [B, S, L, D]
        values = self.v(nodes)[visited.clamp(min=0)]
        query = self.q(target)[:, None, None]
        score = (keys * query).sum(-1) / keys.shape[-1] ** 0.5
        weight = self.drop(torch.softmax(score.masked_fill(~valid, NEG_INF), dim=-1))
        return (weight.unsqueeze(-1) * values).sum(2) * valid.any(-1, keepdim=True)


class PathTraversalAggregator(_SampledTraversals):
    """The traversals and the lane-path ablation's attention over each."""

    def __init__(self, hidden: int, dropout: float, settings: TraversalSettings):
        super().__init__(hidden, dropout, settings)
        self.attention = NodeAttention(hidden, dropout)

    def forward(self, batch: SceneBatch, graph: GraphEncoding, draws: Draws) -> Traversals:
        log_prob, dest, visited, _ = self.sample(batch, graph, draws)
        context = self.attention(graph.nodes, graph.target, visited)
        return Traversals(log_prob, dest, visited, context)

    def ground_truth(
        self, batch: SceneBatch, graph: GraphEncoding
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The ground-truth traversal as visited [B, 1, L] and its context [B, 1, D] (for
        teacher forcing); None when no sample has one."""
        ordered = gt_sequence(batch)
        if ordered.numel() == 0:
            return None
        seq, seq_mask = to_dense_batch(ordered, batch.lanes_batch[ordered], batch_size=batch.size)
        seq = torch.where(seq_mask, seq, torch.full_like(seq, -1))[:, : self.max_traversal]
        visited = seq.unsqueeze(1)
        return visited, self.attention(graph.nodes, graph.target, visited)
