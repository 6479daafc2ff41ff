"""LAformer's encoder: agents (target first) and short lane vectors, polyline-encoded, then
exchanging information agent-to-lane and lane-to-agent.

Contract: ``SceneEncoder(batch) -> LaneScene`` (the xy decoder's, LAformer's): the lane
vectors in reach of the target (``keep`` [Nv]) encoded by one MLP over their fixed points
(FlatVectorEncoder), packed [N, D] with their layout (``groups``), and the target after
the interaction [B, D] and before it [B, D]. The interaction is LAformer's: a multi-head
transformer decoder layer over the lanes (lane self-attention, lanes attending to the
agents, feed-forward), then one over the agents (agent self-attention, agents attending
to the lanes), each added to its input (``layers`` of each).
``RouteSceneEncoder(batch) -> Scene`` (the lane-path ablation's): a per-point MLP
max-pooled twice (VectorEncoder), lane vectors padded [B, V, D] with their mask, and one
single-head cross attention each way.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch_geometric.utils import to_dense_batch

from common.settings import setting
from data.batch import HISTORY_STEPS, VECTOR_POINTS, SceneBatch
from models.laformer.transformer import LaneGroups, LaneLayer, SetLayer
from models.layers import (
    POSITION_SCALE,
    CrossAttention,
    PolylineEncoder,
    maybe_dropout,
    scale_motion,
)

TARGET_TYPE = 2  # embedding index of the target (agents use AGENT_TYPE_* = 0, 1)


@dataclass
class EncoderSettings:
    vector_behind: float = setting(5.0, ge=0)  # m; lane vectors further behind are not encoded
    vector_side: float = setting(35.0, ge=0)  # m; nor those further to either side
    heads: int = setting(2, ge=1)  # attention heads of the interaction (LAformer: 8)
    layers: int = setting(1, ge=1)  # decoder layers each way (LAformer on nuScenes: 1)
    lane_self_attention: bool = True  # the lane layers' first branch (LAformer's)


@dataclass
class Scene:  # the lane-path ablation's
    keep: torch.Tensor  # [Nv] bool: the lane vectors encoded (vectors_in_reach)
    target: torch.Tensor  # [B, D] the target after interaction
    lanes: torch.Tensor  # [B, V, D] lane vectors after interaction
    lane_mask: torch.Tensor  # [B, V] real (unpadded) vectors
    local: torch.Tensor | None = None  # [B, D] the target's encoding before interaction


@dataclass
class LaneScene:  # LAformer's (the xy decoder's)
    keep: torch.Tensor  # [Nv] bool: the lane vectors encoded (vectors_in_reach)
    target: torch.Tensor  # [B, D] the target after interaction
    local: torch.Tensor  # [B, D] the target's own encoding before interaction
    lanes: torch.Tensor  # [N, D] the kept lane vectors after interaction, packed by sample
    groups: LaneGroups  # their layout (groups.batch [N]: the sample of each)


def agent_points(x: torch.Tensor) -> torch.Tensor:
    """[N, H, F_AGENT] -> per-step polyline points (scaled state, relative time)."""
    t = torch.linspace(-1.0, 0.0, HISTORY_STEPS, device=x.device, dtype=x.dtype)
    return torch.cat([scale_motion(x), t.view(1, -1, 1).expand(x.shape[0], -1, 1)], dim=-1)


def vector_points(vec: torch.Tensor) -> torch.Tensor:
    """(x, y, left, right, intersection, yaw) -> (x/10, y/10, left, right, inter, cos, sin)."""
    yaw = vec[..., 5:6]
    return torch.cat([vec[..., :2] / POSITION_SCALE, vec[..., 2:5], yaw.cos(), yaw.sin()], dim=-1)


def vectors_in_reach(batch: SceneBatch, behind: float, side: float) -> torch.Tensor:
    """[Nv] bool: lane vectors whose centre is at most `behind` metres behind the target
    and `side` metres to either side: the ground truth never ends up on the others (the
    dense labels are kept), and dropping them saves a third of the encoding."""
    centre = batch.vec[:, :, :2].mean(dim=1)
    return (centre[:, 1] >= -behind) & (centre[:, 0].abs() <= side)


class VectorEncoder(nn.Module):
    """PolylineEncoder for lane vectors, which have no padded points: a shared MLP per
    point, max-pooled, then [point, pooled] through a second layer (split into two linear
    maps, the same function as one on the concatenation) and pooled again. The lane
    vectors are most of the member's work, hence the lean version."""

    def __init__(self, in_dim: int, hidden: int):
        super().__init__()
        self.point = nn.Linear(in_dim, hidden)
        self.own = nn.Linear(hidden, hidden)
        self.pooled = nn.Linear(hidden, hidden, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [N, L, F] -> [N, hidden]
        h = torch.relu(self.point(x))
        return torch.relu(self.own(h) + self.pooled(h.amax(1, keepdim=True))).amax(1)


class FlatVectorEncoder(nn.Module):
    """A lane vector's fixed points, concatenated, through a two-layer MLP: the receptive
    field of VectorNet's point-level subgraph in one matrix product per layer. Lane vectors
    are most of the member's inputs (~150 a target); per-point layers multiply every
    elementwise operation by the number of points, and cost half the training step."""

    def __init__(self, in_dim: int, points: int, hidden: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(in_dim * points, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [N, L, F] -> [N, hidden]
        return self.mlp(x.flatten(1))


def encode_agents(batch: SceneBatch, encoder: nn.Module, types: nn.Embedding, drop: nn.Module):
    """The target (type TARGET_TYPE) and the other agents through one polyline encoder:
    (the target's own encoding [B, D], all agents [B, 1 + A, D] target first, their mask)."""
    B = batch.size
    local = encoder(agent_points(batch.hist), batch.hist_mask) + types.weight[TARGET_TYPE]
    others = encoder(agent_points(batch.agents), batch.agents_mask)
    others = others + types(batch.agents_type)
    others, others_mask = to_dense_batch(others, batch.agents_batch, batch_size=B)
    agents = drop(torch.cat([local.unsqueeze(1), others], dim=1))
    # The target row is always attendable (zeros when it has no valid past).
    agents_mask = torch.cat([others_mask.new_ones(B, 1), others_mask], dim=1)
    return local, agents, agents_mask


class SceneEncoder(nn.Module):
    def __init__(self, hidden: int, dropout: float, settings: EncoderSettings):
        super().__init__()
        D, s = hidden, settings
        self.reach = (s.vector_behind, s.vector_side)
        self.agent_enc = PolylineEncoder(6, D)
        self.agent_type = nn.Embedding(3, D)
        self.lane_enc = FlatVectorEncoder(7, VECTOR_POINTS, D)
        self.drop = maybe_dropout(dropout)
        # LAformer's feed-forward width is the hidden size.
        self.agent_to_lane = nn.ModuleList(
            LaneLayer(D, s.heads, D, dropout, s.lane_self_attention) for _ in range(s.layers)
        )
        self.lane_to_agent = nn.ModuleList(
            SetLayer(D, s.heads, D, dropout, True) for _ in range(s.layers)
        )

    def forward(self, batch: SceneBatch) -> LaneScene:
        keep = vectors_in_reach(batch, *self.reach)
        local, agents, agents_mask = encode_agents(
            batch, self.agent_enc, self.agent_type, self.drop
        )
        groups = LaneGroups.of(batch.vec_batch[keep], batch.size)
        lanes = self.drop(self.lane_enc(vector_points(batch.vec[keep])))
        # As LAformer: each stack's output is added to its input.
        x = lanes
        for layer in self.agent_to_lane:
            x = layer(x, groups, agents, agents_mask)
        lanes = lanes + x
        x = agents
        for layer in self.lane_to_agent:
            x = layer.to_lanes(x, agents_mask, lanes, groups)
        agents = agents + x
        return LaneScene(keep, agents[:, 0], self.drop(local), lanes, groups)


class RouteSceneEncoder(nn.Module):
    def __init__(self, hidden: int, dropout: float, settings: EncoderSettings):
        super().__init__()
        D = hidden
        self.reach = (settings.vector_behind, settings.vector_side)
        self.agent_enc = PolylineEncoder(6, D)
        self.agent_type = nn.Embedding(3, D)
        self.lane_enc = self.lane_encoder(D)
        self.drop = maybe_dropout(dropout)
        self.agent_to_lane = CrossAttention(D, dropout)
        self.lane_to_agent = CrossAttention(D, dropout)

    def interact(self, batch: SceneBatch):
        """(keep, the target's own encoding [B, D], agents [B, 1 + A, D] and lane vectors
        [B, V, D] after interaction, the lanes' mask [B, V])."""
        keep = vectors_in_reach(batch, *self.reach)
        local, agents, agents_mask = encode_agents(
            batch, self.agent_enc, self.agent_type, self.drop
        )
        lanes = self.drop(self.lane_enc(vector_points(batch.vec[keep])))
        lanes, lane_mask = to_dense_batch(lanes, batch.vec_batch[keep], batch_size=batch.size)
        lanes = self.agent_to_lane(lanes, agents, agents_mask)
        agents = self.lane_to_agent(agents, lanes, lane_mask)
        return keep, local, agents, lanes, lane_mask

    @staticmethod
    def lane_encoder(hidden: int) -> nn.Module:
        return VectorEncoder(7, hidden)

    def forward(self, batch: SceneBatch) -> Scene:
        keep, _, agents, lanes, lane_mask = self.interact(batch)
        return Scene(keep, agents[:, 0], lanes, lane_mask)
