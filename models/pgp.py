"""PGP-style member (Deo et al., CoRL 2021): graph traversals and a latent-variable xy decoder.

Lane-graph nodes are encoded with GRUs, receive the surrounding agents through
agent-to-node attention and each other through graph attention over successor and
proximal edges. A discrete policy scores every node's outgoing edges plus a "stop here"
goal edge; traversals are sampled from the start nodes, and the nodes each visits are
aggregated by attention (queried by the target, with positional embeddings) into a
context per traversal. The decoder is PGP's latent-variable model: an MLP regressing
the xy trajectory (offsets from the current position) from [target, traversal context,
z], z ~ N(0, I) 5-d, one z per traversal sample. At inference ``samples_eval`` (1000 by
default) samples are drawn and clustered with k-means into K = 10 modes, the cluster
means. Probabilities are PGP's ranking (``probabilities=rank``: clusters ranked by
Ward's merging order, scores 1 / rank) or the cluster sizes (``size``). Training is
PGP's: minADE_K of the cluster means plus the policy's behaviour-cloning NLL of the
ground-truth traversal.

``aggregator=mbrm`` replaces the k-means at inference (validation, test, prediction) by
the project's default MBRM solver on the same samples with uniform weights: the K modes
minimising the samples' expected minADE, each with the share of samples in its cell as its
probability. Training always clusters with k-means (its loss reads the cluster means), so
the aggregator is an inference-time switch of a trained member.

The lane-path decoder of earlier versions is the ablation ``decoder=path``
(models.pgp_path).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.nn import GATConv
from torch_geometric.utils import softmax as edge_softmax
from torch_geometric.utils import to_dense_batch

from data.batch import FUTURE_STEPS, SceneBatch
from models.base import MemberModule, MemberOutput, build_member
from models.errors import ModelError
from models.layers import (
    MLP,
    NEG_INF,
    POSITION_SCALE,
    GRUEncoder,
    batched_kmeans,
    cluster_means,
    maybe_dropout,
    scale_motion,
    with_mask_channel,
)

GOAL = 0  # column of the goal ("stop here") option in the policy table
PROBABILITIES = ("rank", "size")
AGGREGATORS = ("kmeans", "mbrm")  # samples -> K modes at inference
MIN_MASS = 1e-4  # probability floor: ensembles read zero weight as padding


@dataclass
class PGPOutput(MemberOutput):
    edge_log_prob: torch.Tensor  # [Nl, 1 + max out-degree], column GOAL = stop
    edge_dest: torch.Tensor  # [Nl, 1 + max out-degree] destination node, -1 = none / goal


# -- graph encoder and policy (also used by the path ablation) ------------------------------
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


class GraphEncoder(nn.Module):
    """Target, surrounding agents and lane-graph nodes -> (target [B, D], nodes [Nl, D])."""

    def __init__(self, hidden: int, gat_layers: int, lane_stride: int, dropout: float):
        super().__init__()
        D = hidden
        self.lane_stride = lane_stride
        self.target_enc = GRUEncoder(6, D)
        self.agent_enc = GRUEncoder(6, D)
        self.agent_type = nn.Embedding(2, D)
        self.lane_enc = GRUEncoder(7, D)
        self.drop = maybe_dropout(dropout)
        # Agent -> node attention.
        self.a2n_q, self.a2n_k, self.a2n_v = nn.Linear(D, D), nn.Linear(D, D), nn.Linear(D, D)
        self.a2n_out = nn.Linear(D, D)
        self.a2n_drop = maybe_dropout(dropout)
        # Graph attention; successor edges are used in both directions, proximal ones as given.
        self.gat_succ = nn.ModuleList(GATConv(D, D, add_self_loops=True) for _ in range(gat_layers))
        self.gat_prox = nn.ModuleList(
            GATConv(D, D, add_self_loops=False) for _ in range(gat_layers)
        )
        self.gat_norm = nn.ModuleList(nn.LayerNorm(D) for _ in range(gat_layers))
        self.gat_drop = maybe_dropout(dropout)

    def forward(self, batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
        target = self.drop(
            self.target_enc(
                with_mask_channel(scale_motion(batch.hist), batch.hist_mask), batch.hist_mask
            )
        )
        # Every lane_stride-th pose: segments are smooth, and the GRU is the costliest part.
        stride = self.lane_stride
        poses, pose_mask = batch.lanes[:, ::stride], batch.lanes_mask[:, ::stride]
        nodes = self.drop(self.lane_enc(lane_features(poses, pose_mask), pose_mask))
        agents = self.agent_enc(
            with_mask_channel(scale_motion(batch.agents), batch.agents_mask), batch.agents_mask
        )
        agents = self.drop(agents + self.agent_type(batch.agents_type))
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
        return target, nodes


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
        ctx = target[batch.lanes_batch]
        logits = nodes.new_full(dest.shape, NEG_INF)
        logits[:, GOAL] = self.goal_scorer(torch.cat([nodes, ctx], dim=-1)).squeeze(-1)
        if src.numel():
            edge_in = torch.cat(
                [nodes[src], nodes[dst], ctx[src], F.one_hot(kind, 2).to(nodes.dtype)], dim=-1
            )
            logits = logits.index_put((src, slot), self.edge_scorer(edge_in).squeeze(-1))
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
    distinct traversal: the start node and the edge slots taken)."""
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
    visited = []
    for _ in range(steps):
        visited.append(torch.where(alive, current, torch.full_like(current, -1)))
        if prob.shape[0] == 0:
            key = key * width
            continue
        # Inverse-CDF draw of an edge slot (a multinomial per row, several times faster).
        row = cum[current]
        u = torch.rand(row.shape[0], 1, generator=generator, device=row.device) * row[:, -1:]
        choice = (u > row).sum(-1).clamp(max=width - 1)
        nxt = dest[current, choice]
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


def policy_nll(batch: SceneBatch, log_prob: torch.Tensor, dest: torch.Tensor) -> torch.Tensor:
    """Behaviour cloning: NLL of the ground-truth traversal, the edges between consecutively
    visited nodes (lane_visit order) and the goal at the last visited node, per sample.
    Transitions that are not edges of the graph are skipped."""
    visited = gt_sequence(batch)
    if visited.numel() == 0:
        return log_prob.sum() * 0.0
    b = batch.lanes_batch[visited]
    same = b[:-1] == b[1:]
    src, dst = visited[:-1][same], visited[1:][same]
    match = dest[src] == dst.unsqueeze(1)
    has_edge = match.any(1)
    edge_lp = log_prob[src[has_edge], match[has_edge].float().argmax(1)]
    is_last = torch.ones_like(b, dtype=torch.bool)
    is_last[:-1] = ~same
    goal_lp = log_prob[visited[is_last], GOAL]
    return -(edge_lp.sum() + goal_lp.sum()) / int(is_last.sum())


class TraversalAttention(nn.Module):
    """PGP's selective aggregation: attention, queried by the target, over the node
    encodings (plus a positional embedding) along each traversal."""

    def __init__(self, hidden: int, length: int, dropout: float):
        super().__init__()
        D = hidden
        self.q, self.k, self.v = nn.Linear(D, D), nn.Linear(D, D), nn.Linear(D, D)
        self.position = nn.Embedding(length, D)
        self.drop = maybe_dropout(dropout)

    def forward(self, nodes, target, visited, owner, node_owner) -> torch.Tensor:
        """Traversals visited [U, L] (node ids, -1 = none) of samples owner [U], over
        nodes [Nl, D] of samples node_owner [Nl] -> context [U, D] (zeros for an empty
        traversal).

        The projections are linear and a node only ever appears in its own sample's
        traversals, so every node's key score and value are computed once, not once per
        (traversal, position); positions add their own key score and value."""
        valid = visited >= 0
        if nodes.shape[0] == 0:
            return target.new_zeros(visited.shape[0], target.shape[1])
        L, scale = visited.shape[1], nodes.shape[1] ** -0.5
        position = self.position.weight[:L]
        query = self.q(target)  # [B, D]
        node_score = (self.k(nodes) * query[node_owner]).sum(-1)  # [Nl]
        pos_score = query @ (position @ self.k.weight.T).T  # [B, L]; k's bias is in node_score
        index = visited.clamp(min=0)
        score = (node_score[index] + pos_score[owner]) * scale
        weight = torch.softmax(score.masked_fill(~valid, NEG_INF), dim=-1)
        weight = self.drop(weight) * valid.any(-1, keepdim=True)
        values = self.v(nodes)[index]  # [U, L, D]
        return torch.einsum("ul,uld->ud", weight, values) + weight @ (position @ self.v.weight.T)


# -- clustering --------------------------------------------------------------------------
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


class PGPMember(MemberModule):
    def __init__(
        self,
        decoder: str = "xy",
        num_modes: int = 10,
        hidden: int = 32,
        lr: float = 6e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        gat_layers: int = 2,
        lane_stride: int = 4,
        latent_dim: int = 5,
        decoder_hidden: int = 128,
        max_traversal: int = 8,
        samples_train: int = 32,
        samples_val: int = 200,
        samples_eval: int = 1000,
        kmeans_iters: int = 10,
        kmeans_stride: int = 3,
        probabilities: str = "rank",
        aggregator: str = "kmeans",
        w_modes: float = 1.0,
        w_policy: float = 0.5,
        eval_seed: int = 0,
    ):
        super().__init__(num_modes=num_modes, lr=lr, weight_decay=weight_decay, dropout=dropout)
        self.check_decoder(decoder, "xy")
        if min(samples_train, samples_val, samples_eval) < num_modes:
            raise ModelError(
                f"PGPMember: samples_train/_val/_eval must be >= num_modes ({num_modes}) "
                "to cluster the samples into num_modes modes"
            )
        if probabilities not in PROBABILITIES:
            raise ModelError(
                f"PGPMember: probabilities={probabilities!r} is not one of {PROBABILITIES}"
            )
        if aggregator not in AGGREGATORS:
            raise ModelError(
                f"model.aggregator={aggregator!r} is not a PGP aggregator: use one of "
                f"{', '.join(AGGREGATORS)} (kmeans: PGP's own clustering, mbrm: the MBRM "
                "solver on the decoded samples)"
            )
        D = hidden
        self.graph = GraphEncoder(D, gat_layers, lane_stride, dropout)
        self.policy = Policy(D, dropout)
        self.aggregate = TraversalAttention(D, max_traversal, dropout)
        # The latent-variable decoder: [target, context, z] -> hidden -> T xy offsets.
        self.hidden = nn.Linear(2 * D + latent_dim, decoder_hidden)
        self.dec_drop = maybe_dropout(dropout)
        self.out = nn.Linear(decoder_hidden, 2 * FUTURE_STEPS)

    def _sample_count(self) -> int:
        h = self.hparams
        if self.training:
            return h.samples_train
        # Validation while fitting only picks the best checkpoint: fewer samples there.
        return h.samples_val if self.validating else h.samples_eval

    def _aggregate_distinct(self, nodes, target, visited, key) -> torch.Tensor:
        """(Context [U, D] of the distinct traversals, inverse [B * S] into them) for the
        traversals visited [B, S, L]: sampled traversals repeat a lot (a few routes per
        target), so each distinct one (key [B, S]) is aggregated once."""
        B, S, L = visited.shape
        if (nodes.shape[0] + 1) * self.policy_width**L >= 2**62:  # keys may overflow
            owner = torch.arange(B, device=visited.device).view(B, 1, 1).expand(B, S, 1)
            key = torch.cat([owner, visited], dim=-1).flatten(0, 1)
            _, inverse = torch.unique(key, dim=0, return_inverse=True)
        else:
            _, inverse = torch.unique(key.flatten(), return_inverse=True)
        first = torch.full((int(inverse.max()) + 1,), B * S, device=key.device)
        first = first.scatter_reduce(0, inverse, torch.arange(B * S, device=key.device), "amin")
        owner = first // S
        distinct = visited.flatten(0, 1)[first]
        return self.aggregate(nodes, target, distinct, owner, self._node_owner), inverse

    def _decode(self, target, context, inverse, z) -> torch.Tensor:
        """The LVM decoder on [target, traversal context, z] per sample -> [B * S, T * 2].

        Its first layer is linear, so it is applied to the target once per target and to
        the context once per distinct traversal (context [U, D], inverse [B * S] into it),
        then summed per sample with the z term: the same layer, without repeating its
        inputs 1000 times."""
        D, S = target.shape[1], z.shape[0] // target.shape[0]
        w_target, w_context, w_z = self.hidden.weight.split([D, D, z.shape[1]], dim=1)
        pre = (target @ w_target.T).repeat_interleave(S, 0) + (context @ w_context.T)[inverse]
        hidden = F.leaky_relu(pre + z @ w_z.T + self.hidden.bias)
        return self.out(self.dec_drop(hidden)) * POSITION_SCALE

    def forward(self, batch: SceneBatch) -> PGPOutput:
        h = self.hparams
        B, S, T = batch.size, self._sample_count(), FUTURE_STEPS
        generator = None
        if not self.training:  # repeatable evaluation: MC passes then differ only by dropout
            generator = torch.Generator(device=batch.hist.device).manual_seed(h.eval_seed)
        target, nodes = self.graph(batch)
        log_prob, dest = self.policy(batch, nodes, target)
        self.policy_width, self._node_owner = dest.shape[1], batch.lanes_batch
        visited, key = traverse(
            start_nodes(batch, S, generator), log_prob, dest, h.max_traversal, generator
        )
        context, inverse = self._aggregate_distinct(nodes, target, visited, key)
        z = torch.randn(B * S, h.latent_dim, generator=generator, device=target.device)
        samples = self._decode(target, context, inverse, z).view(B, S, T * 2)

        if h.get("aggregator", "kmeans") == "mbrm" and not self.training:
            traj, prob = self._mbrm_modes(samples.view(B, S, T, 2))
            return PGPOutput(traj=traj, prob=prob, edge_log_prob=log_prob, edge_dest=dest)
        K = self.num_modes
        coarse = samples.detach().view(B, S, T, 2)[:, :, h.kmeans_stride - 1 :: h.kmeans_stride]
        assign, size, centres = batched_kmeans(coarse.flatten(2), K, h.kmeans_iters)
        modes = cluster_means(samples, assign, K)
        if (size == 0).any():  # an emptied cluster: the sample nearest its centre
            nearest = torch.cdist(centres, coarse.flatten(2)).argmin(-1)  # [B, K]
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
        return PGPOutput(
            traj=modes.view(B, K, T, 2),
            prob=prob / prob.sum(1, keepdim=True),
            edge_log_prob=log_prob,
            edge_dest=dest,
        )

    def _mbrm_modes(self, samples: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """K modes of the samples [B, S, T, 2] (equal weights) by the default MBRM solver:
        (traj [B, K, T, 2], prob [B, K]), most probable first."""
        from sampling import get_sampler  # only members switched to mbrm pay for its import

        if getattr(self, "_mbrm", None) is None:
            self._mbrm = get_sampler("mbrm", seed=self.hparams.eval_seed)
        weight = torch.full(samples.shape[:2], 1.0 / samples.shape[1], dtype=samples.dtype)
        selection = self._mbrm(samples.detach(), weight.to(samples.device), self.num_modes)
        prob = selection.prob.to(samples.dtype).clamp_min(MIN_MASS)
        return selection.traj.to(samples.dtype), prob / prob.sum(1, keepdim=True)

    def losses(self, batch: SceneBatch, out: PGPOutput) -> dict[str, torch.Tensor]:
        # minADE_K of the cluster means, in metres (PGP's L2 ADE).
        ade = (out.traj - batch.gt.unsqueeze(1)).norm(dim=-1).mean(-1)  # [B, K]
        min_ade = ade.amin(dim=1).mean()
        policy = policy_nll(batch, out.edge_log_prob, out.edge_dest)
        loss = self.hparams.w_modes * min_ade + self.hparams.w_policy * policy
        return {"min_ade": min_ade, "policy": policy, "loss": loss}


def build(decoder: str = "xy", xy: dict | None = None, path: dict | None = None, **common):
    """The PGP member with its own latent-variable xy decoder (default) or the lane-path
    ablation."""
    from models.pgp_path import PGPPathMember

    return build_member(
        "pgp", decoder, {"xy": (PGPMember, xy), "path": (PGPPathMember, path)}, common
    )
