"""LAformer-style member (Liu et al., 2023): temporally dense lane scoring, a Laplace GRU
decoder of xy modes and a second stage that refines them.

Agents (target first) and short lane vectors are polyline-encoded, then exchange
information by agent-to-lane and lane-to-agent cross attention. The dense lane-aware
module scores every lane vector at every future step (trained on the per-step label of
the vector nearest the ground truth); at each step the top-k vectors, with their
scores, are aggregated by cross attention into the target's global context. That
context is projected into F mode embeddings (F = num_modes, 10), each joined with a
small Gaussian z; a GRU started from the target's own encoding unrolls each mode over the
T steps into Laplace locations (xy offsets from the current position) and scales, and a
head scores the modes. The second stage (motion refinement) encodes each mode's full
trajectory, past and predicted, with its own GRU and regresses a per-step xy
correction. Losses are LAformer's: the Laplace NLL of the best mode, the refinement's
offset regression, a soft-target cross-entropy over the modes and the dense lane NLL.

The lane-path decoder of earlier versions is the ablation ``decoder=path``
(models.laformer_path).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.utils import to_dense_batch

from data.batch import FUTURE_STEPS, HISTORY_STEPS, VECTOR_POINTS, SceneBatch
from models.base import MemberModule, MemberOutput, build_member
from models.layers import (
    MLP,
    NEG_INF,
    POSITION_SCALE,
    CrossAttention,
    PolylineEncoder,
    maybe_dropout,
    pick_mode,
    scale_motion,
)

TARGET_TYPE = 2  # embedding index of the target (agents use AGENT_TYPE_* = 0, 1)


@dataclass
class LAformerOutput(MemberOutput):
    loc: torch.Tensor  # [B, F, T, 2] first-stage Laplace locations (metres)
    scale: torch.Tensor  # [B, F, T, 2] their Laplace scales (metres)
    mode_logits: torch.Tensor  # [B, F]
    lane_log_prob: torch.Tensor  # [B, T, V] per-step distribution over lane vectors
    lane_mask: torch.Tensor  # [B, V] real (unpadded) vectors
    keep: torch.Tensor  # [Nv] the lane vectors encoded (vectors_in_reach)


# -- encoders (also used by the path ablation) --------------------------------------------
def agent_points(x: torch.Tensor) -> torch.Tensor:
    """[N, H, F_AGENT] -> per-step polyline points (scaled state, relative time)."""
    t = torch.linspace(-1.0, 0.0, HISTORY_STEPS, device=x.device, dtype=x.dtype)
    return torch.cat([scale_motion(x), t.view(1, -1, 1).expand(x.shape[0], -1, 1)], dim=-1)


def vector_points(vec: torch.Tensor) -> torch.Tensor:
    """(x, y, left, right, intersection, yaw) -> (x/10, y/10, left, right, inter, cos, sin)."""
    yaw = vec[..., 5:6]
    return torch.cat([vec[..., :2] / POSITION_SCALE, vec[..., 2:5], yaw.cos(), yaw.sin()], dim=-1)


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


def vectors_in_reach(batch: SceneBatch, behind: float, side: float) -> torch.Tensor:
    """[Nv] bool: lane vectors whose centre is at most `behind` metres behind the target
    and `side` metres to either side: the ground truth never ends up on the others (the
    dense labels are kept), and dropping them saves a third of the encoding."""
    centre = batch.vec[:, :, :2].mean(dim=1)
    return (centre[:, 1] >= -behind) & (centre[:, 0].abs() <= side)


class SceneEncoder(nn.Module):
    """Target, agents and lane vectors -> (target before interaction [B, D], target after
    [B, D], lane vectors [B, V, D], their mask [B, V])."""

    def __init__(self, hidden: int, dropout: float):
        super().__init__()
        D = hidden
        self.agent_enc = PolylineEncoder(6, D)
        self.agent_type = nn.Embedding(3, D)
        self.lane_enc = FlatVectorEncoder(7, VECTOR_POINTS, D)
        self.drop = maybe_dropout(dropout)
        self.agent_to_lane = CrossAttention(D, dropout)
        self.lane_to_agent = CrossAttention(D, dropout)

    def forward(self, batch: SceneBatch, keep: torch.Tensor):
        B = batch.size
        local = self.agent_enc(agent_points(batch.hist), batch.hist_mask)
        local = local + self.agent_type.weight[TARGET_TYPE]
        others = self.agent_enc(agent_points(batch.agents), batch.agents_mask)
        others = others + self.agent_type(batch.agents_type)
        others, others_mask = to_dense_batch(others, batch.agents_batch, batch_size=B)
        agents = self.drop(torch.cat([local.unsqueeze(1), others], dim=1))
        # The target row is always attendable (zeros when it has no valid past).
        agents_mask = torch.cat([others_mask.new_ones(B, 1), others_mask], dim=1)
        lanes = self.drop(self.lane_enc(vector_points(batch.vec[keep])))
        lanes, lane_mask = to_dense_batch(lanes, batch.vec_batch[keep], batch_size=B)
        lanes = self.agent_to_lane(lanes, agents, agents_mask)
        agents = self.lane_to_agent(agents, lanes, lane_mask)
        return self.drop(local), agents[:, 0], lanes, lane_mask


def laplace_nll(loc: torch.Tensor, scale: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return (torch.log(2 * scale) + (x - loc).abs() / scale).mean()


class Head(nn.Sequential):
    """Linear -> LayerNorm -> ReLU -> Linear (LAformer's output heads)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, dropout: float = 0.0):
        super().__init__(
            nn.Linear(in_dim, hidden),
            nn.LayerNorm(hidden),
            nn.ReLU(),
            maybe_dropout(dropout),
            nn.Linear(hidden, out_dim),
        )


class LAformerMember(MemberModule):
    def __init__(
        self,
        decoder: str = "xy",
        num_modes: int = 10,
        hidden: int = 32,
        lr: float = 3e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        topk: int = 4,
        z_size: int = 2,
        refine: bool = True,
        vector_behind: float = 5.0,
        vector_side: float = 35.0,
        min_scale: float = 1e-3,
        w_laplace: float = 1.0,
        w_refine: float = 5.0,
        w_mode: float = 1.0,
        w_lane: float = 0.9,
        eval_seed: int = 0,
    ):
        super().__init__(num_modes=num_modes, lr=lr, weight_decay=weight_decay, dropout=dropout)
        self.check_decoder(decoder, "xy")
        D, Fm, T = hidden, num_modes, FUTURE_STEPS
        self.scene = SceneEncoder(D, dropout)
        # Dense lane-aware scoring: per vector, T logits from [target, vector, the vector
        # after attending to the agents].
        # Each vector attends to the target's own encoding (LAformer's dense-label cross
        # attention); with that single key the softmax is 1 and the update is the
        # target's projected value, added to every vector before a LayerNorm.
        self.lane_att_value = nn.Linear(D, D)
        self.lane_att_norm = nn.LayerNorm(D)
        self.dense_hidden = MLP(3 * D, D, D, dropout)
        self.dense_out = nn.Linear(4 * D, T)
        # The top-k vectors of every step (with their log-scores) -> the target's context.
        self.topk_proj = MLP(D + 1, D, D, dropout)
        self.aggregate = CrossAttention(D, dropout)
        self.mode_proj = nn.Sequential(nn.Linear(2 * D, Fm * D), nn.LayerNorm(Fm * D), nn.ReLU())
        self.with_z = nn.Sequential(nn.Linear(D + z_size, D), nn.LayerNorm(D), nn.ReLU())
        self.gru = nn.GRU(D, D, batch_first=True)
        self.dec_drop = maybe_dropout(dropout)
        self.loc = Head(D, D, 2, dropout)
        self.scale = Head(D, D, 2, dropout)
        self.pi = Head(3 * D + 2 * T, D, 1, dropout)
        if refine:
            self.traj_embed = MLP(2, D, D)
            self.traj_embed2 = MLP(D, D, D)
            self.refine_gru = nn.GRU(D, D, batch_first=True)
            self.delta = Head(4 * D, D, 2, dropout)

    # -- forward ----------------------------------------------------------------------
    def _dense_lane_scores(self, local, target, lanes, lane_mask):
        """Per-step log-probabilities over the lane vectors [B, T, V]."""
        B, V, D = lanes.shape
        attended = self.lane_att_norm(lanes + self.lane_att_value(local).unsqueeze(1))
        features = torch.cat([target.unsqueeze(1).expand(B, V, D), lanes, attended], dim=-1)
        logits = self.dense_out(torch.cat([features, self.dense_hidden(features)], dim=-1))
        logits = logits.transpose(1, 2).masked_fill(~lane_mask.unsqueeze(1), NEG_INF)
        return torch.log_softmax(logits, dim=-1)

    def _lane_context(self, target, lanes, lane_mask, lane_log_prob) -> torch.Tensor:
        """The target's context from the top-k vectors of every step [B, D]."""
        B, T, V = lane_log_prob.shape
        k = min(self.hparams.topk, V)
        if k == 0:
            return torch.zeros_like(target)
        score, index = lane_log_prob.topk(k, dim=-1)  # [B, T, k]
        picked = lanes.gather(1, index.flatten(1).unsqueeze(-1).expand(-1, -1, lanes.shape[-1]))
        valid = lane_mask.gather(1, index.flatten(1))  # fewer than k real vectors: padding
        tokens = self.topk_proj(torch.cat([picked, score.flatten(1).unsqueeze(-1)], dim=-1))
        return self.aggregate(target.unsqueeze(1), tokens, valid).squeeze(1)

    @staticmethod
    def _lane_agreement(batch, keep, traj, lane_log_prob, lane_mask) -> torch.Tensor:
        """[B, F, 2T]: per mode and step, the dense log-score of the lane vector nearest
        the mode's position (/5, floored at -10) and that vector's distance (/5 m, capped
        at 10 m); zeros for a sample without lane vectors."""
        B, Fm, T, _ = traj.shape
        centres, _ = to_dense_batch(
            batch.vec[keep][:, :, :2].mean(1), batch.vec_batch[keep], batch_size=B
        )
        if centres.shape[1] == 0:
            return traj.new_zeros(B, Fm, 2 * T)
        gap = torch.cdist(traj.reshape(B, Fm * T, 2), centres)
        gap = gap.masked_fill(~lane_mask.unsqueeze(1), float("inf"))
        dist, nearest = gap.min(-1)  # [B, F * T]
        score = lane_log_prob.gather(2, nearest.view(B, Fm, T).transpose(1, 2))  # [B, T, F]
        has = lane_mask.any(1).view(B, 1, 1)
        score = (score.transpose(1, 2).clamp(min=-10.0) / 5.0) * has
        dist = (dist.view(B, Fm, T).clamp(max=10.0) / 5.0) * has
        return torch.cat([score, dist], dim=-1)

    def forward(self, batch: SceneBatch) -> LAformerOutput:
        h = self.hparams
        B, Fm, T = batch.size, self.num_modes, FUTURE_STEPS
        keep = vectors_in_reach(batch, h.vector_behind, h.vector_side)
        local, target, lanes, lane_mask = self.scene(batch, keep)
        D = local.shape[-1]
        lane_log_prob = self._dense_lane_scores(local, target, lanes, lane_mask)
        context = torch.cat(
            [target, self._lane_context(target, lanes, lane_mask, lane_log_prob)], -1
        )
        modes = self.mode_proj(context).view(B, Fm, D)

        generator = None
        if not self.training:  # repeatable evaluation: MC passes then differ only by dropout
            generator = torch.Generator(device=local.device).manual_seed(h.eval_seed)
        z = torch.randn(B, Fm, h.z_size, generator=generator, device=local.device)
        step_in = self.with_z(torch.cat([modes, z], dim=-1)).reshape(B * Fm, 1, D)
        h0 = local.repeat_interleave(Fm, 0).unsqueeze(0)
        out, _ = self.gru(step_in.expand(B * Fm, T, D).contiguous(), h0)
        out = self.dec_drop(out)
        loc = (self.loc(out) * POSITION_SCALE).view(B, Fm, T, 2)
        scale = (F.elu(self.scale(out)) + 1.0 + h.min_scale).view(B, Fm, T, 2)

        traj, summary = loc, out[:, -1]
        if h.refine:  # second stage: encode the whole trajectory, past and predicted
            past = (batch.hist[..., :2] * batch.hist_mask.unsqueeze(-1)).repeat_interleave(Fm, 0)
            full = torch.cat([past, loc.reshape(B * Fm, T, 2)], dim=1) / POSITION_SCALE
            embed = self.traj_embed(full)
            embed = self.traj_embed2(embed) + embed
            stage_two, _ = self.refine_gru(embed)
            summary = stage_two[:, -1]
            delta_in = torch.cat(
                [
                    out,
                    stage_two[:, -T:],
                    step_in.expand(B * Fm, T, D),
                    h0[0].unsqueeze(1).expand(B * Fm, T, D),
                ],
                dim=-1,
            )
            traj = loc + (self.delta(delta_in) * POSITION_SCALE).view(B, Fm, T, 2)
        # Mode scores from [local, mode embedding] (LAformer), the last state of the GRU
        # that encoded the mode's trajectory (the refinement's, when it runs) and how the
        # dense lane scores rate the mode: at every step, the score of the lane vector
        # nearest the mode, and how near it is.
        agreement = self._lane_agreement(batch, keep, traj.detach(), lane_log_prob, lane_mask)
        score_in = [local.unsqueeze(1).expand(B, Fm, D), modes, summary.view(B, Fm, D), agreement]
        mode_logits = self.pi(torch.cat(score_in, dim=-1))
        return LAformerOutput(
            traj=traj,
            prob=torch.softmax(mode_logits.squeeze(-1), dim=-1),
            loc=loc,
            scale=scale,
            mode_logits=mode_logits.squeeze(-1),
            lane_log_prob=lane_log_prob,
            lane_mask=lane_mask,
            keep=keep,
        )

    # -- losses -----------------------------------------------------------------------
    def losses(self, batch: SceneBatch, out: LAformerOutput) -> dict[str, torch.Tensor]:
        h = self.hparams
        gt, T = batch.gt, FUTURE_STEPS
        # LAformer's best mode: the least summed displacement of the (refined) trajectory.
        l2 = (out.traj.detach() - gt.unsqueeze(1)).norm(dim=-1).sum(-1)  # [B, F]
        best = l2.argmin(dim=1)
        laplace = laplace_nll(pick_mode(out.traj, best), pick_mode(out.scale, best), gt)
        soft = torch.softmax(-l2 / T, dim=-1)
        mode = -(soft * F.log_softmax(out.mode_logits, -1)).sum(-1).mean()

        label, _ = to_dense_batch(
            batch.vec_label[out.keep], batch.vec_batch[out.keep], batch_size=batch.size
        )
        label = label.transpose(1, 2).to(out.lane_log_prob.dtype)  # [B, T, V]
        has_label = label.sum(-1) > 0
        if has_label.any():
            lane = -(label * out.lane_log_prob).sum(-1)[has_label].mean()
        else:
            lane = out.lane_log_prob.sum() * 0.0
        terms = dict(laplace=laplace, mode=mode, lane=lane)
        loss = h.w_laplace * laplace + h.w_mode * mode + h.w_lane * lane
        if h.refine:
            # The correction of the best mode regresses what its first stage missed.
            first = pick_mode(out.loc, best)
            delta = pick_mode(out.traj, best) - first
            terms["refine"] = (delta - (gt - first)).norm(dim=-1).mean()
            loss = loss + h.w_refine * terms["refine"]
        terms["loss"] = loss
        return terms


def build(decoder: str = "xy", xy: dict | None = None, path: dict | None = None, **common):
    """The LAformer member with its own Laplace GRU xy decoder (default) or the lane-path
    ablation."""
    from models.laformer_path import LAformerPathMember

    return build_member(
        "laformer",
        decoder,
        {"xy": (LAformerMember, xy), "path": (LAformerPathMember, path)},
        common,
    )
