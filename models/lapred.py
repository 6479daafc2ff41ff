"""LaPred-style member: lane-aware attention over candidate lane sequences.

The target history, every candidate lane and the nearest agent along it are encoded
with conv + LSTM encoders; a feature per lane fuses [target, lane, lane-agent]; a
softmax over the candidates (trained to find the labelled lane) pools them into a
context. K mode-specific heads regress trajectories, head k seeing the context and
the k-th best-scored candidate lane (cycling through the valid ones), which spreads
the modes over the lanes; a scorer gives their probabilities.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from data.batch import FUTURE_STEPS, SceneBatch
from models.base import MemberModule, MemberOutput
from models.layers import (
    MLP,
    NEG_INF,
    POSITION_SCALE,
    ConvLSTMEncoder,
    ModeHeads,
    ade,
    constant_velocity_prior,
    maybe_dropout,
    pick_mode,
    scale_motion,
    with_mask_channel,
)


@dataclass
class LaPredOutput(MemberOutput):
    mode_logits: torch.Tensor  # [B, N]
    lane_logits: torch.Tensor  # [B, CANDIDATES], padded candidates at NEG_INF


class LaPredMember(MemberModule):
    def __init__(
        self,
        num_modes: int = 10,
        hidden: int = 32,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        lane_stride: int = 2,
        w_regression: float = 1.0,
        w_mode: float = 0.5,
        w_lane: float = 0.5,
        w_offlane: float = 0.1,
        offlane_margin: float = 2.0,
        cv_anchor: bool = True,
    ):
        super().__init__(num_modes=num_modes, lr=lr, weight_decay=weight_decay, dropout=dropout)
        self.hidden = hidden
        self.weights = dict(regression=w_regression, mode=w_mode, lane=w_lane, offlane=w_offlane)
        self.offlane_margin = offlane_margin
        self.cv_anchor = cv_anchor
        self.target_enc = ConvLSTMEncoder(6, hidden)
        # Lane points: (x, y, dx, dy); strided conv halves the 50-point sequence.
        self.lane_enc = ConvLSTMEncoder(4, hidden, stride=lane_stride)
        self.lane_agent_enc = ConvLSTMEncoder(6, hidden)
        self.enc_drop = maybe_dropout(dropout)
        self.lane_feature = MLP(3 * hidden, hidden, hidden, dropout)
        self.attn_score = nn.Linear(hidden, 1)
        self.attn_drop = maybe_dropout(dropout)
        self.heads = ModeHeads(num_modes, 3 * hidden, hidden, FUTURE_STEPS * 2, dropout)
        self.scorer = MLP(3 * hidden + FUTURE_STEPS * 2, hidden, 1, dropout)

    def _encode(self, batch: SceneBatch):
        B, C, P, _ = batch.cand.shape
        target = self.target_enc(with_mask_channel(scale_motion(batch.hist), batch.hist_mask))

        pts = batch.cand / POSITION_SCALE
        steps = torch.diff(pts, dim=2, prepend=pts[:, :, :1])
        lanes = self.lane_enc(torch.cat([pts, steps], dim=-1).reshape(B * C, P, 4)).view(B, C, -1)

        H = batch.cand_agent.shape[2]
        ca = with_mask_channel(scale_motion(batch.cand_agent), batch.cand_agent_mask)
        lane_agent = self.lane_agent_enc(ca.reshape(B * C, H, -1)).view(B, C, -1)
        lane_agent = lane_agent * batch.cand_agent_mask.any(-1, keepdim=True)  # no agent: zeros
        return self.enc_drop(target), self.enc_drop(lanes), self.enc_drop(lane_agent)

    def forward(self, batch: SceneBatch) -> LaPredOutput:
        target, lanes, lane_agent = self._encode(batch)
        B, C, _ = lanes.shape
        per_lane = self.lane_feature(
            torch.cat([target.unsqueeze(1).expand(B, C, -1), lanes, lane_agent], dim=-1)
        )
        lane_logits = self.attn_score(per_lane).squeeze(-1).masked_fill(~batch.cand_mask, NEG_INF)
        attention = self.attn_drop(torch.softmax(lane_logits, dim=-1))
        context = torch.einsum("bc,bcd->bd", attention, per_lane)
        K = self.num_modes
        joint = torch.cat([target, context], dim=-1).unsqueeze(1).expand(B, K, -1)
        joint = torch.cat([joint, self._ranked_lanes(per_lane, lane_logits, batch.cand_mask)], -1)

        traj = self.heads(joint).view(B, K, FUTURE_STEPS, 2) * POSITION_SCALE
        if self.cv_anchor:
            traj = traj + constant_velocity_prior(batch.hist, FUTURE_STEPS).unsqueeze(1)
        score_in = torch.cat([joint, traj.detach().flatten(2) / POSITION_SCALE], dim=-1)
        mode_logits = self.scorer(score_in).squeeze(-1)
        return LaPredOutput(
            traj=traj,
            prob=torch.softmax(mode_logits, dim=-1),
            mode_logits=mode_logits,
            lane_logits=lane_logits,
        )

    def _ranked_lanes(self, per_lane, lane_logits, cand_mask) -> torch.Tensor:
        """[B, K, D]: for mode k the k-th best-scored valid candidate (cycled when fewer than
        K are valid; zeros for a sample with none)."""
        B, C, D = per_lane.shape
        ranked = lane_logits.detach().argsort(dim=1, descending=True)
        valid = cand_mask.sum(1, keepdim=True).clamp(min=1)
        slot = torch.arange(self.num_modes, device=per_lane.device).unsqueeze(0) % valid
        pick = ranked.gather(1, slot)  # [B, K]
        lanes = per_lane.gather(1, pick.unsqueeze(-1).expand(B, -1, D))
        return lanes * cand_mask.any(1).view(B, 1, 1).to(lanes.dtype)

    def losses(self, batch: SceneBatch, out: LaPredOutput) -> dict[str, torch.Tensor]:
        lane_logits = out.lane_logits
        best = ade(out.traj, batch.gt).detach().argmin(dim=1)
        best_traj = pick_mode(out.traj, best)
        regression = F.smooth_l1_loss(best_traj / POSITION_SCALE, batch.gt / POSITION_SCALE)
        mode = F.cross_entropy(out.mode_logits, best)

        B, C = batch.cand_mask.shape
        label = batch.cand_label.clamp(0, C - 1)
        has_label = (
            (batch.cand_label >= 0) & (batch.cand_label < C) & pick_mode(batch.cand_mask, label)
        )
        if has_label.any():
            lane = F.cross_entropy(lane_logits[has_label], label[has_label])
            # Off-lane hinge: distance of the best mode's points to the labelled polyline.
            polyline = pick_mode(batch.cand, label)[has_label]  # [b, P, 2]
            dist = torch.cdist(best_traj[has_label], polyline).amin(dim=-1)  # [b, T]
            offlane = F.relu(dist - self.offlane_margin).mean() / POSITION_SCALE
        else:
            lane = offlane = best_traj.sum() * 0.0
        terms = dict(regression=regression, mode=mode, lane=lane, offlane=offlane)
        terms["loss"] = sum(self.weights[name] * value for name, value in terms.items())
        return terms
