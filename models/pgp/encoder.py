"""PGP's encoder: the target, the surrounding agents and the lane-graph nodes.

Contract: ``encoder(batch) -> GraphEncoding``: the target's feature [B, D] and one feature
per lane-graph node [Nl, D] (nodes of all samples, grouped by ``batch.lanes_batch``).
GRUs encode the target's and the agents' histories and every node's poses; the agents
reach the nodes through agent-to-node attention, the nodes each other through graph
attention (``graph_attention``): ``pgp``, PGP's own (scaled dot-product attention over the
graph's edges, successor and proximal, both ways, and self loops, added to the node), or
``gatconv`` (the lane-path ablation's: PyG GATConv over successor edges both ways plus one
over proximal edges, ReLU, LayerNorm).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.nn import GATConv
from torch_geometric.utils import softmax as edge_softmax

from common.settings import setting
from data.batch import SceneBatch
from models.layers import (
    POSITION_SCALE,
    GRUEncoder,
    gather_rows,
    maybe_dropout,
    scale_motion,
    with_mask_channel,
)

GRAPH_ATTENTIONS = ("pgp", "gatconv")


@dataclass
class EncoderSettings:
    gat_layers: int = setting(2, ge=0)  # graph attention layers over successor + proximal edges
    lane_stride: int = setting(4, ge=1)  # the node GRU reads every lane_stride-th pose
    graph_attention: str = setting("gatconv", choices=GRAPH_ATTENTIONS)  # see the docstring
    embedding: int | None = setting(None, ge=1)  # the GRUs' input embedding (PGP: 16); None: hidden


@dataclass
class GraphEncoding:
    target: torch.Tensor  # [B, D]
    nodes: torch.Tensor  # [Nl, D]


def lane_features(lanes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(x, y, yaw, stop, crossing) -> (x/10, y/10, cos, sin, stop, crossing, valid)."""
    yaw = lanes[..., 2:3]
    x = torch.cat([lanes[..., :2] / POSITION_SCALE, yaw.cos(), yaw.sin(), lanes[..., 3:5]], dim=-1)
    return with_mask_channel(x, mask)


def graph_edges(batch: SceneBatch) -> torch.Tensor:
    """PGP's adjacency as edges [2, E] (source, destination): successor and proximal edges
    in both directions and a self loop at every node, each pair once."""
    Nl = batch.lanes.shape[0]
    loops = torch.arange(Nl, device=batch.lanes.device).expand(2, -1)
    edges = torch.cat([batch.succ_edge_index, batch.prox_edge_index], dim=1)
    edges = torch.cat([edges, edges.flip(0), loops], dim=1)
    pairs = torch.unique(edges[0] * Nl + edges[1])
    return torch.stack([pairs // max(Nl, 1), pairs % max(Nl, 1)])


class NodeGraphAttention(nn.Module):
    """One PGP GAT layer: single-head scaled dot-product attention of every node over its
    neighbours (edges [2, E], self loops included), projected and added to the node."""

    def __init__(self, hidden: int, dropout: float):
        super().__init__()
        D = hidden
        self.q, self.k, self.v, self.out = (nn.Linear(D, D) for _ in range(4))
        self.drop = maybe_dropout(dropout)

    def forward(self, nodes: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
        src, dst = edges
        query, key = gather_rows(self.q(nodes), dst), gather_rows(self.k(nodes), src)
        score = (query * key).sum(-1) / nodes.shape[1] ** 0.5
        weight = self.drop(edge_softmax(score, dst, num_nodes=nodes.shape[0]))
        message = torch.zeros_like(nodes).index_add_(
            0, dst, weight.unsqueeze(-1) * gather_rows(self.v(nodes), src)
        )
        return nodes + self.out(message)


class GraphEncoder(nn.Module):
    def __init__(self, hidden: int, dropout: float, settings: EncoderSettings):
        super().__init__()
        D, layers, E = hidden, settings.gat_layers, settings.embedding
        self.lane_stride, self.graph_attention = settings.lane_stride, settings.graph_attention
        self.target_enc = GRUEncoder(6, D, E)
        self.agent_enc = GRUEncoder(6, D, E)
        self.agent_type = nn.Embedding(2, D)
        self.lane_enc = GRUEncoder(7, D, E)
        self.drop = maybe_dropout(dropout)
        # Agent -> node attention.
        self.a2n_q, self.a2n_k, self.a2n_v = nn.Linear(D, D), nn.Linear(D, D), nn.Linear(D, D)
        self.a2n_out = nn.Linear(D, D)
        self.a2n_drop = maybe_dropout(dropout)
        if self.graph_attention == "pgp":
            self.gat = nn.ModuleList(NodeGraphAttention(D, dropout) for _ in range(layers))
        else:  # GATConv: successor edges in both directions, proximal ones as given
            self.gat_succ = nn.ModuleList(GATConv(D, D, add_self_loops=True) for _ in range(layers))
            self.gat_prox = nn.ModuleList(
                GATConv(D, D, add_self_loops=False) for _ in range(layers)
            )
            self.gat_norm = nn.ModuleList(nn.LayerNorm(D) for _ in range(layers))
            self.gat_drop = maybe_dropout(dropout)

    def forward(self, batch: SceneBatch) -> GraphEncoding:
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
            query, key = gather_rows(self.a2n_q(nodes), n), gather_rows(self.a2n_k(agents), a)
            score = (query * key).sum(-1) / nodes.shape[1] ** 0.5
            weight = self.a2n_drop(edge_softmax(score, n, num_nodes=nodes.shape[0]))
            message = torch.zeros_like(nodes).index_add_(
                0, n, weight.unsqueeze(-1) * gather_rows(self.a2n_v(agents), a)
            )
            nodes = nodes + self.a2n_out(message)
        return GraphEncoding(target=target, nodes=self.graph_layers(batch, nodes))

    def graph_layers(self, batch: SceneBatch, nodes: torch.Tensor) -> torch.Tensor:
        if self.graph_attention == "pgp":
            edges = graph_edges(batch)
            for layer in self.gat:
                nodes = layer(nodes, edges)
            return nodes
        succ = torch.cat([batch.succ_edge_index, batch.succ_edge_index.flip(0)], dim=1)
        for gat_s, gat_p, norm in zip(self.gat_succ, self.gat_prox, self.gat_norm):
            update = gat_s(nodes, succ) + gat_p(nodes, batch.prox_edge_index)
            nodes = norm(nodes + self.gat_drop(F.relu(update)))
        return nodes
