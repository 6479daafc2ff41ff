"""LAformer-style member: temporally dense lane scoring conditioning a Laplace decoder.

Agents (target first) and short lane vectors are polyline-encoded, then exchange
information by agent-to-lane and lane-to-agent cross attention. For every future step
the lanes are scored against the target (trained on the dense per-step lane label);
the top-scoring lanes of each step condition a GRU decoder that emits, per mode, a
Laplace distribution (location + scale) per step, plus mode probabilities. An optional
second stage refines the locations from the first-stage trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from data.batch import FUTURE_STEPS, HISTORY_STEPS, SceneBatch
from models.base import MemberModule, MemberOutput
from models.layers import (
    MLP,
    NEG_INF,
    POSITION_SCALE,
    CrossAttention,
    PolylineEncoder,
    ade,
    constant_velocity_prior,
    dense_by_batch,
    maybe_dropout,
    pick_mode,
    scale_motion,
)

TARGET_TYPE = 2  # embedding index of the target (agents use AGENT_TYPE_* = 0, 1)


@dataclass
class LAformerOutput(MemberOutput):
    loc: torch.Tensor  # [B, N, T, 2] first-stage Laplace locations (metres)
    scale: torch.Tensor  # [B, N, T, 2] Laplace scales (metres)
    mode_logits: torch.Tensor  # [B, N]
    lane_log_prob: torch.Tensor  # [B, T, Vmax] per-step lane distribution
    lane_mask: torch.Tensor  # [B, Vmax] real (unpadded) vectors


def agent_points(x: torch.Tensor) -> torch.Tensor:
    """[N, H, F_AGENT] -> per-step polyline points (scaled state, relative time)."""
    t = torch.linspace(-1.0, 0.0, HISTORY_STEPS, device=x.device, dtype=x.dtype)
    return torch.cat([scale_motion(x), t.view(1, -1, 1).expand(x.shape[0], -1, 1)], dim=-1)


def vector_points(vec: torch.Tensor) -> torch.Tensor:
    """(x, y, left, right, intersection, yaw) -> (x/10, y/10, left, right, inter, cos, sin)."""
    yaw = vec[..., 5:6]
    return torch.cat([vec[..., :2] / POSITION_SCALE, vec[..., 2:5], yaw.cos(), yaw.sin()], dim=-1)


def lane_fit(
    traj: torch.Tensor,
    lane_log_prob: torch.Tensor,
    centres: torch.Tensor,
    lane_mask: torch.Tensor,
    sigma: float,
) -> torch.Tensor:
    """Mean over steps of log sum_v p_t(v) N(traj[t]; centre_v, sigma^2) (up to a constant):
    traj [B, K, T, 2], lane_log_prob [B, T, V], centres [B, V, 2] -> [B, K]."""
    d2 = (traj.unsqueeze(3) - centres[:, None, None]).pow(2).sum(-1)  # [B, K, T, V]
    log_kernel = (-0.5 * d2 / sigma**2).masked_fill(~lane_mask[:, None, None], NEG_INF)
    return torch.logsumexp(log_kernel + lane_log_prob.unsqueeze(1), dim=-1).clamp(min=-50).mean(-1)


def laplace_nll(loc: torch.Tensor, scale: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return (torch.log(2 * scale) + (x - loc).abs() / scale).mean()


class LAformerMember(MemberModule):
    def __init__(
        self,
        num_modes: int = 10,
        hidden: int = 32,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        top_lanes: int = 3,
        refine: bool = True,
        temperature: float = 1.0,
        w_laplace: float = 1.0,
        w_mode: float = 1.0,
        w_lane: float = 1.0,
        w_refine: float = 1.0,
        cv_anchor: bool = True,
        lane_sigma: float = 2.0,
    ):
        super().__init__(num_modes=num_modes, lr=lr, weight_decay=weight_decay, dropout=dropout)
        D = hidden
        self.top_lanes = top_lanes
        self.refine = refine
        self.cv_anchor = cv_anchor
        self.temperature = temperature
        self.weights = dict(laplace=w_laplace, mode=w_mode, lane=w_lane, refine=w_refine)

        self.agent_enc = PolylineEncoder(6, D)
        self.agent_type = nn.Embedding(3, D)
        self.lane_enc = PolylineEncoder(7, D)
        self.enc_drop = maybe_dropout(dropout)
        self.agent_to_lane = CrossAttention(D, dropout)
        self.lane_to_agent = CrossAttention(D, dropout)
        self.step_embed = nn.Embedding(FUTURE_STEPS, D)
        self.score_q, self.score_k = nn.Linear(D, D), nn.Linear(D, D)
        self.mode_embed = nn.Embedding(num_modes, D)
        self.dec_init = nn.Linear(2 * D, D)
        self.decoder = nn.GRU(2 * D, D, batch_first=True)
        self.dec_drop = maybe_dropout(dropout)
        self.dec_out = nn.Linear(D, 4)
        self.mode_scorer = MLP(3 * D + FUTURE_STEPS * 2, D, 1, dropout)
        self.lane_sigma = lane_sigma
        self.lane_fit_scale = nn.Parameter(torch.tensor(1.0))
        if refine:
            self.refiner = MLP(2 * D + FUTURE_STEPS * 2, 2 * D, FUTURE_STEPS * 2, dropout)

    def _encode(self, batch: SceneBatch):
        B = batch.size
        target = self.agent_enc(agent_points(batch.hist), batch.hist_mask)
        target = target + self.agent_type.weight[TARGET_TYPE]
        others = self.agent_enc(agent_points(batch.agents), batch.agents_mask)
        others = others + self.agent_type(batch.agents_type)
        others, others_mask = dense_by_batch(others, batch.agents_batch, B)
        agents = self.enc_drop(torch.cat([target.unsqueeze(1), others], dim=1))
        # The target row is always attendable (zeros when it has no valid past).
        agents_mask = torch.cat([others_mask.new_ones(B, 1), others_mask], dim=1)

        lanes = self.lane_enc(
            vector_points(batch.vec), torch.ones_like(batch.vec[..., 0], dtype=torch.bool)
        )
        lanes, lane_mask = dense_by_batch(self.enc_drop(lanes), batch.vec_batch, B)
        lanes = self.agent_to_lane(lanes, agents, agents_mask)
        agents = self.lane_to_agent(agents, lanes, lane_mask)
        return agents[:, 0], lanes, lane_mask

    def forward(self, batch: SceneBatch) -> LAformerOutput:
        target, lanes, lane_mask = self._encode(batch)
        B, V, D = lanes.shape
        T, K = FUTURE_STEPS, self.num_modes

        # Temporally dense lane scoring: one distribution over lanes per future step.
        query = self.score_q(target).unsqueeze(1) + self.step_embed.weight.unsqueeze(0)  # [B,T,D]
        logits = torch.einsum("btd,bvd->btv", query, self.score_k(lanes)) / D**0.5
        logits = logits.masked_fill(~lane_mask.unsqueeze(1), NEG_INF)
        lane_log_prob = torch.log_softmax(logits, dim=-1)
        top_logit, top_idx = logits.topk(min(self.top_lanes, V), dim=-1)  # [B, T, k]
        top_weight = torch.softmax(top_logit, dim=-1)
        top_lanes = lanes.gather(1, top_idx.flatten(1).unsqueeze(-1).expand(-1, -1, D))
        lane_ctx = (top_weight.unsqueeze(-1) * top_lanes.view(B, T, -1, D)).sum(2)  # [B, T, D]

        # GRU decoder, one sequence per (sample, mode).
        modes = self.mode_embed.weight.unsqueeze(0).expand(B, K, D)
        h0 = torch.tanh(self.dec_init(torch.cat([target.unsqueeze(1).expand(B, K, D), modes], -1)))
        steps_in = torch.cat(
            [lane_ctx.unsqueeze(1).expand(B, K, T, D), modes.unsqueeze(2).expand(B, K, T, D)], -1
        )
        hidden, _ = self.decoder(steps_in.reshape(B * K, T, 2 * D), h0.reshape(1, B * K, D))
        raw = self.dec_out(self.dec_drop(hidden)).view(B, K, T, 4)
        loc = raw[..., :2].cumsum(dim=2) * POSITION_SCALE
        if self.cv_anchor:
            loc = loc + constant_velocity_prior(batch.hist, T).unsqueeze(1)
        scale = (F.softplus(raw[..., 2:]) + 1e-2) * POSITION_SCALE

        traj = loc
        if self.refine:  # second stage: a residual on the whole first-stage trajectory
            refine_in = torch.cat(
                [target.unsqueeze(1).expand(B, K, D), modes, loc.flatten(2) / POSITION_SCALE], -1
            )
            traj = loc + self.refiner(refine_in).view(B, K, T, 2) * POSITION_SCALE

        # Mode scores see each mode's trajectory (detached: scoring must not bend the
        # regression) next to the target and the lanes it is heading for.
        summary = lane_ctx.mean(dim=1)
        mode_in = torch.cat(
            [
                target.unsqueeze(1).expand(B, K, D),
                summary.unsqueeze(1).expand(B, K, D),
                modes,
                traj.detach().flatten(2) / POSITION_SCALE,
            ],
            -1,
        )
        mode_logits = self.mode_scorer(mode_in).squeeze(-1)
        # Plus how well each mode follows the lanes scored for each step (LAformer's
        # lane-aware selection); a strong signal long before the scorer has learned much.
        centres, _ = dense_by_batch(batch.vec[:, :, :2].mean(dim=1), batch.vec_batch, B)
        fit = lane_fit(traj.detach(), lane_log_prob.detach(), centres, lane_mask, self.lane_sigma)
        mode_logits = mode_logits + self.lane_fit_scale * fit
        return LAformerOutput(
            traj=traj,
            prob=torch.softmax(mode_logits, dim=-1),
            loc=loc,
            scale=scale,
            mode_logits=mode_logits,
            lane_log_prob=lane_log_prob,
            lane_mask=lane_mask,
        )

    def losses(self, batch: SceneBatch, out: LAformerOutput) -> dict[str, torch.Tensor]:
        gt = batch.gt / POSITION_SCALE
        best = ade(out.loc, batch.gt).detach().argmin(dim=1)
        laplace = laplace_nll(
            pick_mode(out.loc, best) / POSITION_SCALE,
            pick_mode(out.scale, best) / POSITION_SCALE,
            gt,
        )
        final_dist = ade(out.traj, batch.gt).detach()
        soft_target = torch.softmax(-final_dist / self.temperature, dim=-1)
        mode = -(soft_target * torch.log_softmax(out.mode_logits, dim=-1)).sum(-1).mean()

        label, _ = dense_by_batch(batch.vec_label, batch.vec_batch, batch.size)  # [B, V, T]
        label = label.transpose(1, 2).to(out.lane_log_prob.dtype)  # [B, T, V]
        labelled = label.sum(-1) > 0
        if labelled.any():
            lane = -(label * out.lane_log_prob).sum(-1)[labelled].mean()
        else:
            lane = out.lane_log_prob.sum() * 0.0
        terms = dict(laplace=laplace, mode=mode, lane=lane)
        if self.refine:
            best_refined = final_dist.argmin(dim=1)
            terms["refine"] = F.smooth_l1_loss(
                pick_mode(out.traj, best_refined) / POSITION_SCALE, gt
            )
        terms["loss"] = sum(self.weights[name] * value for name, value in terms.items())
        return terms
