"""LaPred's own decoder: K mode heads of xy and a mode scorer.

Contract: ``decoder(batch, encoding, attention) -> LaPredOutput``. K two-layer heads
regress xy from [target feature, lane-attention context] as residuals around the
constant-velocity rollout (agent frame, metres); the scorer (LaPred's AttDest) sees each
mode's destination and whole shape with the target's past and [target, context] and gives
the mode probabilities (softmax of mode_logits). The output carries the lane logits for
the lane-classification loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from data.batch import FUTURE_STEPS, SceneBatch
from models.lapred.aggregator import LaneContext
from models.lapred.encoder import LaneEncoding
from models.layers import MLP, POSITION_SCALE, STEP_SECONDS, ModeHeads
from models.member import MemberOutput


@dataclass
class XYDecoderSettings:
    """LaPred's xy decoder has no settings beyond the member's num_modes and hidden."""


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


class ModeDecoder(nn.Module):
    def __init__(self, num_modes: int, hidden: int, dropout: float, settings: XYDecoderSettings):
        super().__init__()
        D, K, T = hidden, num_modes, FUTURE_STEPS
        self.num_modes = num_modes
        self.heads = ModeHeads(K, 2 * D, 2 * D, 2 * T, dropout)
        # Mode scorer (LaPred's AttDest): the mode's destination and whole shape, the
        # target's past and [target, context].
        self.dest = nn.Sequential(nn.Linear(2, D), nn.ReLU())
        self.shape = nn.Sequential(nn.Linear(2 * T + 10, D), nn.ReLU())
        self.scorer = MLP(4 * D, D, 1, dropout)

    def forward(
        self, batch: SceneBatch, encoding: LaneEncoding, attention: LaneContext
    ) -> LaPredOutput:
        B, K, T = batch.size, self.num_modes, FUTURE_STEPS
        joint = torch.cat([encoding.target, attention.context], dim=-1)
        residual = self.heads(joint).view(B, K, T, 2) * POSITION_SCALE
        traj = constant_velocity(batch).unsqueeze(1) + residual

        # The mode's shape and the target's past, both in metres here and scaled once below.
        past = (batch.hist[..., :2] * batch.hist_mask.unsqueeze(-1)).flatten(1)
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
            lane_logits=attention.lane_logits,
        )
