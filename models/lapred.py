"""LaPred-style member (Kim et al., CVPR 2021): lane-aware attention, K mode heads of xy.

Encoders (conv + LSTM, as in LaPred) read the target's history, every candidate lane
sequence and the nearest agent along it. The trajectory-lane feature extractor (TFE)
fuses [target, lane, lane-agent] per candidate; the lane-attention block scores the
candidates (trained to find the labelled lane) and pools their features into one
context. K mode heads regress xy from [target feature, lane-attention context] as
residuals around the constant-velocity rollout; a scorer that also sees each mode's
destination and shape gives the mode probabilities. Losses are LaPred's: winner-takes-all
smooth L1 regression, mode classification, lane classification and the off-lane term.

The lane-path decoder of earlier versions is the ablation ``decoder=path``
(models.lapred_path).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from data.batch import FUTURE_STEPS, SceneBatch
from models.base import MemberModule, MemberOutput, build_member
from models.layers import (
    MLP,
    NEG_INF,
    POSITION_SCALE,
    ConvLSTMEncoder,
    ModeHeads,
    maybe_dropout,
    pick_mode,
    scale_motion,
    with_mask_channel,
)

STEP_SECONDS = 0.5


@dataclass
class LaPredOutput(MemberOutput):
    mode_logits: torch.Tensor  # [B, K]
    lane_logits: torch.Tensor  # [B, C], padded candidates at NEG_INF


def constant_velocity(batch: SceneBatch) -> torch.Tensor:
    """[B, T, 2]: the current speed along the current heading (+y), LaPred's anchor."""
    speed = torch.nan_to_num(batch.hist[:, -1, 2], nan=0.0)
    t = torch.arange(1, FUTURE_STEPS + 1, device=speed.device, dtype=speed.dtype) * STEP_SECONDS
    y = speed.unsqueeze(1) * t
    return torch.stack([torch.zeros_like(y), y], dim=-1)


class LaPredMember(MemberModule):
    def __init__(
        self,
        decoder: str = "xy",
        num_modes: int = 10,
        hidden: int = 32,
        lr: float = 3e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        lane_stride: int = 4,
        w_regression: float = 1.0,
        w_mode: float = 1.0,
        w_lane: float = 0.3,
        w_offlane: float = 1.0,
    ):
        super().__init__(num_modes=num_modes, lr=lr, weight_decay=weight_decay, dropout=dropout)
        self.check_decoder(decoder, "xy")
        D, K, T = hidden, num_modes, FUTURE_STEPS
        self.target_enc = ConvLSTMEncoder(6, D)
        # Lane points (x, y, dx, dy); the strided convolution halves the 50-point sequence.
        self.lane_enc = ConvLSTMEncoder(4, D, stride=lane_stride)
        self.lane_agent_enc = ConvLSTMEncoder(6, D)
        self.enc_drop = maybe_dropout(dropout)
        self.tfe = MLP(3 * D, D, D, dropout)
        # Lane attention: each candidate's score sees its own feature and a summary of all.
        self.attention = MLP(2 * D, D, 1, dropout)
        self.att_drop = maybe_dropout(dropout)
        self.heads = ModeHeads(K, 2 * D, 2 * D, 2 * T, dropout)
        # Mode scorer (LaPred's AttDest): the mode's destination and whole shape, the
        # target's past and [target, context].
        self.dest = nn.Sequential(nn.Linear(2, D), nn.ReLU())
        self.shape = nn.Sequential(nn.Linear(2 * T + 10, D), nn.ReLU())
        self.scorer = MLP(4 * D, D, 1, dropout)

    # -- forward -----------------------------------------------------------------------
    def _lane_features(self, batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """(target feature [B, D], TFE feature per candidate [B, C, D], zeros on padding).

        Only the valid candidates are encoded (about 4 of the 15 slots on the demo world):
        the lane LSTM is most of the member's work."""
        B, C, P, _ = batch.cand.shape
        target = self.enc_drop(
            self.target_enc(with_mask_channel(scale_motion(batch.hist), batch.hist_mask))
        )
        rows_b, rows_c = batch.cand_mask.nonzero(as_tuple=True)
        pts = batch.cand[rows_b, rows_c] / POSITION_SCALE  # [R, P, 2]
        steps = torch.diff(pts, dim=1, prepend=pts[:, :1])
        lanes = self.lane_enc(torch.cat([pts, steps], dim=-1))
        near_mask = batch.cand_agent_mask[rows_b, rows_c]
        near = with_mask_channel(scale_motion(batch.cand_agent[rows_b, rows_c]), near_mask)
        near = self.lane_agent_enc(near) * near_mask.any(-1, keepdim=True)  # no agent: zeros
        packed = self.tfe(
            torch.cat([target[rows_b], self.enc_drop(lanes), self.enc_drop(near)], dim=-1)
        )
        tfe = packed.new_zeros(B, C, packed.shape[-1])
        tfe[rows_b, rows_c] = packed
        return target, tfe

    def forward(self, batch: SceneBatch) -> LaPredOutput:
        target, tfe = self._lane_features(batch)
        B, C, D = tfe.shape
        K, T = self.num_modes, FUTURE_STEPS
        valid = batch.cand_mask
        summary = tfe.masked_fill(~valid.unsqueeze(-1), NEG_INF).amax(1) * valid.any(1, True)
        lane_logits = self.attention(torch.cat([tfe, summary.unsqueeze(1).expand_as(tfe)], -1))
        lane_logits = lane_logits.squeeze(-1).masked_fill(~valid, NEG_INF)
        weights = self.att_drop(torch.softmax(lane_logits, dim=-1)) * valid.any(1, True)
        context = torch.einsum("bc,bcd->bd", weights, tfe)

        joint = torch.cat([target, context], dim=-1)
        residual = self.heads(joint).view(B, K, T, 2) * POSITION_SCALE
        traj = constant_velocity(batch).unsqueeze(1) + residual

        past = (batch.hist[..., :2] * batch.hist_mask.unsqueeze(-1)).flatten(1) / POSITION_SCALE
        shape = torch.cat([traj.detach().flatten(2), past.unsqueeze(1).expand(B, K, -1)], -1)
        score_in = torch.cat(
            [
                joint.unsqueeze(1).expand(B, K, -1),
                self.dest(traj[:, :, -1].detach() / POSITION_SCALE),
                self.shape(shape / POSITION_SCALE),
            ],
            dim=-1,
        )
        mode_logits = self.scorer(score_in).squeeze(-1)
        return LaPredOutput(
            traj=traj,
            prob=torch.softmax(mode_logits, dim=-1),
            mode_logits=mode_logits,
            lane_logits=lane_logits,
        )

    # -- losses ------------------------------------------------------------------------
    def losses(self, batch: SceneBatch, out: LaPredOutput) -> dict[str, torch.Tensor]:
        gt = batch.gt
        err = out.traj.detach() - gt.unsqueeze(1)  # [B, K, T, 2]
        # LaPred's choices: the regressed mode is the one with the closest endpoint, the
        # classification target the one with the least squared error overall.
        winner = err[:, :, -1].norm(dim=-1).argmin(dim=1)
        best = pick_mode(out.traj, winner)
        regression = F.smooth_l1_loss(best, gt)  # metres, 1 m knee
        mode = F.cross_entropy(out.mode_logits, err.square().sum((2, 3)).argmin(dim=1))

        B, C = batch.cand_mask.shape
        label = batch.cand_label.clamp(0, C - 1)
        labelled = (batch.cand_label >= 0) & (batch.cand_label < C)
        labelled = labelled & pick_mode(batch.cand_mask, label)
        if labelled.any():
            lane = F.cross_entropy(out.lane_logits[labelled], label[labelled])
            # Off-lane: the regressed mode may not be further from the labelled lane than
            # the ground truth is (point to polyline distance, per step).
            polyline = pick_mode(batch.cand, label)[labelled]  # [b, P, 2]
            d_pred = torch.cdist(best[labelled], polyline).amin(-1)
            d_gt = torch.cdist(gt[labelled], polyline).amin(-1)
            offlane = F.relu(d_pred - d_gt).mean()
        else:
            lane = offlane = best.sum() * 0.0
        terms = dict(regression=regression, mode=mode, lane=lane, offlane=offlane)
        weights = self.hparams
        terms["loss"] = (
            weights.w_regression * regression
            + weights.w_mode * mode
            + weights.w_lane * lane
            + weights.w_offlane * offlane
        )
        return terms


def build(decoder: str = "xy", xy: dict | None = None, path: dict | None = None, **common):
    """The LaPred member with its own xy decoder (default) or the lane-path ablation."""
    from models.lapred_path import LaPredPathMember

    return build_member(
        "lapred", decoder, {"xy": (LaPredMember, xy), "path": (LaPredPathMember, path)}, common
    )
