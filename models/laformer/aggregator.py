"""LAformer's aggregator: temporally dense lane scoring, and the context it gathers for
the decoder.

Contract: ``aggregator(batch, scene) -> LaneScores`` (xy) or ``-> Routes`` (path). Both
give per future step a distribution over the lane vectors (lane_log_prob [B, T, V],
trained on the dense per-step lane label). ``DenseLaneAggregator`` (LAformer's): every
vector is scored at every step from [target, vector, the vector after attending to the
target's own encoding, a multi-head transformer decoder layer]; the top-k vectors of every
step, with their scores, are aggregated by another decoder layer (the target as its
query) into the target's context [B, 2D] = [target, target + attended]. ``RouteAggregator``
(the lane-path ablation's): one query per step scores the vectors; each candidate route
collects the score mass of the vectors along it step by step (its evidence and that
step's context), and a route embedding (with path cues and what comes up along it) gives
the route logits [B, C].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch_geometric.utils import to_dense_batch

from common.settings import setting
from data.batch import FUTURE_STEPS, SceneBatch
from models.laformer.encoder import LaneScene, Scene
from models.laformer.routes import (
    EVENT_FEATURES,
    candidate_routes,
    events_along,
    vectors_on_paths,
)
from models.laformer.transformer import LaneGroups, LaneLayer, SetLayer
from models.lane_path import CUE_FEATURES, path_cues
from models.layers import MLP, NEG_INF, concat_linear

_MASS_FLOOR = 1e-4  # keeps log(score mass) finite on a route the scoring ignores


@dataclass
class DenseScoringSettings:
    topk: int = setting(4, ge=0)  # lane vectors per step aggregated (LAformer: 4 for 10 modes)
    heads: int = setting(2, ge=1)  # attention heads of its decoder layers (LAformer: 32)
    lane_self_attention: bool = True  # the scoring layer's first branch (LAformer's)


@dataclass
class RouteScoringSettings:
    on_path_radius: float = setting(1.5, gt=0)  # m: lane vectors this close lie along a route


@dataclass
class LaneScores:
    lane_log_prob: torch.Tensor  # [B, T, V] per-step distribution over lane vectors
    context: torch.Tensor  # [B, 2D] [target, the target after attending to the top-k]
    lane_mask: torch.Tensor  # [B, V] real (unpadded) vectors


@dataclass
class Routes:
    lane_log_prob: torch.Tensor  # [B, T, V] per-step distribution over lane vectors
    paths: torch.Tensor  # [B, C, P, 2] the candidate routes
    usable: torch.Tensor  # [B, C] routes that exist (the straight path where none does)
    rows_b: torch.Tensor  # [R] sample of each usable route (the packed rows)
    rows_c: torch.Tensor  # [R] its candidate slot
    route_paths: torch.Tensor  # [R, P, 2] the usable routes, packed
    context: torch.Tensor  # [R, T, D] per step, the score-weighted vectors along it
    log_mass: torch.Tensor  # [R, T] log of the score mass on it per step
    cues: torch.Tensor  # [R, CUE_FEATURES] path cues (curves, the leader)
    events: torch.Tensor  # [R, EVENT_FEATURES] the next branching, junction, stop line
    embedding: torch.Tensor  # [R, D] the route embedding
    route_logits: torch.Tensor  # [B, C] unusable routes at NEG_INF


def layer_mlp(in_dim: int, out_dim: int) -> nn.Sequential:
    """Linear -> LayerNorm -> ReLU (LAformer's MLP block)."""
    return nn.Sequential(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim), nn.ReLU())


class DenseLaneAggregator(nn.Module):
    def __init__(self, hidden: int, dropout: float, settings: DenseScoringSettings):
        super().__init__()
        D, s = hidden, settings
        self.topk = s.topk
        # Dense lane-aware scoring: each vector, after a decoder layer that attends to the
        # target's own encoding (its lane self-attention first), and [target, vector,
        # attended vector] through LAformer's DecoderResCat: T logits per vector.
        self.lane_attention = LaneLayer(D, s.heads, D, dropout, s.lane_self_attention, one_key=True)
        self.dense_hidden = layer_mlp(3 * D, D)
        self.dense_out = nn.Linear(4 * D, FUTURE_STEPS)
        # The top-k vectors of every step (with their log-scores) -> the target's context.
        self.topk_proj = layer_mlp(D + 1, D)
        self.aggregate = SetLayer(D, s.heads, D, dropout, one_query=True)

    def forward(self, batch: SceneBatch, scene: LaneScene) -> LaneScores:
        target, lanes, groups = scene.target, scene.lanes, scene.groups
        lane_log_prob = self.dense_lane_scores(scene.local, target, lanes, groups)
        context = torch.cat([target, self.lane_context(target, lanes, groups, lane_log_prob)], -1)
        return LaneScores(lane_log_prob, context, groups.dense_mask)

    def dense_lane_scores(self, local, target, lanes, groups: LaneGroups):
        """Per-step log-probabilities over each sample's lane vectors [B, T, V]."""
        B = target.shape[0]
        memory = local.unsqueeze(1)
        attended = lanes + self.lane_attention(lanes, groups, memory, memory.new_ones(B, 1) > 0)
        # DecoderResCat on [target, vector, attended]: out([x, hidden(x)]).
        first, norm_relu = self.dense_hidden[0], self.dense_hidden[1:]
        parts = [(target, groups.batch), (lanes, None), (attended, None)]
        hidden = norm_relu(concat_linear(first, parts))
        logits = concat_linear(self.dense_out, [*parts, (hidden, None)])
        padded, _ = to_dense_batch(logits, groups.batch, fill_value=NEG_INF, batch_size=B)
        return torch.log_softmax(padded.transpose(1, 2), dim=-1)

    def lane_context(self, target, lanes, groups: LaneGroups, lane_log_prob) -> torch.Tensor:
        """The target after attending to the top-k vectors of every step (LAformer: the
        target plus a decoder layer's output) [B, D]."""
        B, T, V = lane_log_prob.shape
        k = min(self.topk, V)
        if k == 0:  # no lane vectors in the batch
            return target
        score, index = lane_log_prob.topk(k, dim=-1)  # [B, T, k]
        counts = groups.dense_mask.sum(1)
        start = torch.cumsum(counts, 0) - counts
        valid = index < counts.view(B, 1, 1)  # fewer than k real vectors: padding
        rows = (start.view(B, 1, 1) + index).clamp(max=lanes.shape[0] - 1)
        picked = lanes[rows.flatten(1)]  # [B, T * k, D]
        tokens = self.topk_proj(torch.cat([picked, score.flatten(1).unsqueeze(-1)], dim=-1))
        query = target.unsqueeze(1)
        attended = self.aggregate.to_set(query, query.new_ones(B, 1) > 0, tokens, valid.flatten(1))
        return target + attended.squeeze(1)


class RouteAggregator(nn.Module):
    def __init__(self, hidden: int, dropout: float, settings: RouteScoringSettings):
        super().__init__()
        D = hidden
        # Temporally dense lane scoring: one query per future step.
        self.step_embed = nn.Embedding(FUTURE_STEPS, D)
        self.score_q, self.score_k = nn.Linear(D, D), nn.Linear(D, D)
        # Routes: the dense evidence (how much score mass each step puts on the route)
        # plus a learned correction from what lies along the route.
        route_dim = 2 * D + CUE_FEATURES + EVENT_FEATURES + FUTURE_STEPS
        self.route_embed = MLP(route_dim, D, D, dropout)
        self.route_correction = nn.Linear(D, 1)
        self.dense_weight = nn.Parameter(torch.tensor(1.0))
        self.on_path_radius = settings.on_path_radius

    def forward(self, batch: SceneBatch, scene: Scene) -> Routes:
        target, lanes, lane_mask, keep = scene.target, scene.lanes, scene.lane_mask, scene.keep
        B, V, D = lanes.shape
        paths, usable = candidate_routes(batch)
        C = paths.shape[1]

        query = self.score_q(target).unsqueeze(1) + self.step_embed.weight.unsqueeze(0)  # [B,T,D]
        logits = torch.einsum("btd,bvd->btv", query, self.score_k(lanes)) / D**0.5
        lane_log_prob = torch.log_softmax(logits.masked_fill(~lane_mask.unsqueeze(1), NEG_INF), -1)

        # Score mass each step puts on each route, and that step's context along it.
        # Per vector: centre, heading (of its middle point) and in-junction flag.
        vec = batch.vec[keep]
        table = torch.cat([vec[:, :, :2].mean(dim=1), vec[:, 2, 5:6], vec[:, 2, 4:5]], dim=-1)
        table, _ = to_dense_batch(table, batch.vec_batch[keep], batch_size=B)
        vec_xy, vec_yaw, vec_junction = table[..., :2], table[..., 2], table[..., 3] > 0.5
        # Only usable routes are decoded: pack them into rows [R].
        rows_b, rows_c = usable.nonzero(as_tuple=True)
        route_paths = paths[rows_b, rows_c]
        on_path, vec_s = vectors_on_paths(
            route_paths, vec_xy[rows_b], vec_yaw[rows_b], lane_mask[rows_b], self.on_path_radius
        )
        events = events_along(
            batch,
            route_paths,
            rows_b,
            rows_c,
            usable,
            on_path,
            vec_s,
            vec_junction,
            self.on_path_radius,
        )
        weight = lane_log_prob.exp()[rows_b] * on_path.unsqueeze(1)  # [R, T, V]
        mass = weight.sum(-1)  # [R, T]
        context = torch.bmm(weight, lanes[rows_b]) / mass.clamp_min(_MASS_FLOOR).unsqueeze(-1)
        log_mass = mass.clamp_min(_MASS_FLOOR).log()

        last = batch.cand_agent[rows_b, rows_c, -1]
        has_leader = batch.cand_agent_mask[rows_b, rows_c, -1] & batch.cand_mask[rows_b, rows_c]
        cues = path_cues(route_paths, last[:, :2], last[:, 2], has_leader)
        route = self.route_embed(
            torch.cat([target[rows_b], context.mean(1), cues, events, log_mass / 5.0], dim=-1)
        )
        route_score = self.dense_weight * log_mass.mean(-1) + self.route_correction(route)[:, 0]
        route_logits = paths.new_full((B, C), NEG_INF)
        route_logits[rows_b, rows_c] = route_score
        return Routes(
            lane_log_prob=lane_log_prob,
            paths=paths,
            usable=usable,
            rows_b=rows_b,
            rows_c=rows_c,
            route_paths=route_paths,
            context=context,
            log_mass=log_mass,
            cues=cues,
            events=events,
            embedding=route,
            route_logits=route_logits,
        )
