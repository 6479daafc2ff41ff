"""LaPred's encoders: conv + LSTM over the target's history, over every candidate lane
sequence and over the nearest agent along it, fused per candidate.

Contract: ``encoder(batch) -> LaneEncoding``: the target's feature [B, D] and one feature
per candidate lane [B, C, D]. ``LaneEncoder`` (the xy decoder's) fuses [target, lane,
lane agent] with LaPred's trajectory-lane feature extractor (TFE) and encodes only the
valid candidates (zeros on padding); ``PathLaneEncoder`` (the lane-path ablation's) also
encodes every padded slot as the straight path ahead and adds cues of each lane (path
cues, the target's offset from it), which the path decoder reads again.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from common.errors import ModelError
from common.settings import setting
from data.batch import CANDIDATE_POINTS, SceneBatch
from models.lane_path import CUE_FEATURES, path_cues, project, straight_path
from models.layers import (
    MLP,
    POSITION_SCALE,
    ConvLSTMEncoder,
    maybe_dropout,
    scale_motion,
    with_mask_channel,
)

LANE_CUES = CUE_FEATURES + 1  # path_cues + the target's lateral offset from the lane


def unread_points(points: int, kernel: int, stride: int) -> int:
    """How many of ``points`` no window of a Conv1d (``kernel``, ``stride``, padding
    kernel // 2, as ConvLSTMEncoder's) reaches."""
    pad = kernel // 2
    windows = (points + 2 * pad - kernel) // stride + 1
    read = {i * stride - pad + k for i in range(windows) for k in range(kernel)}
    return sum(p not in read for p in range(points))


@dataclass
class EncoderSettings:
    lane_stride: int = setting(4, ge=1)  # conv stride over the 50 candidate points
    # Conv width over the lane points; null: the narrowest odd width of at least 3 whose
    # windows reach every point at this stride (3 at stride 2, 5 at stride 4).
    lane_kernel: int | None = setting(None, ge=1)

    def kernel(self) -> int:
        if self.lane_kernel is not None:
            return self.lane_kernel
        width = 3
        while unread_points(CANDIDATE_POINTS, width, self.lane_stride):
            width += 2
        return width


@dataclass
class LaneEncoding:
    target: torch.Tensor  # [B, D] the target's history
    lanes: torch.Tensor  # [B, C, D] one feature per candidate lane
    paths: torch.Tensor | None = None  # [B, C, P, 2] the lanes (path ablation)
    cues: torch.Tensor | None = None  # [B, C, LANE_CUES] their cues (path ablation)


class _Encoders(nn.Module):
    """The three conv + LSTM encoders: target history, lane points (x, y, dx, dy; a strided
    convolution may shorten the 50-point sequence, its windows still covering every point),
    the nearest agent along a lane."""

    def __init__(self, hidden: int, dropout: float, settings: EncoderSettings):
        super().__init__()
        kernel, stride = settings.kernel(), settings.lane_stride
        unread = unread_points(CANDIDATE_POINTS, kernel, stride)
        if unread:
            raise ModelError(
                f"LaPred encoder: lane_kernel={kernel} at lane_stride={stride} leaves {unread} "
                f"of the {CANDIDATE_POINTS} lane points outside every conv window: widen "
                "model.module.<decoder>.encoder.lane_kernel or set it to null"
            )
        self.target_enc = ConvLSTMEncoder(6, hidden)
        self.lane_enc = ConvLSTMEncoder(4, hidden, kernel=kernel, stride=stride)
        self.lane_agent_enc = ConvLSTMEncoder(6, hidden)
        self.enc_drop = maybe_dropout(dropout)

    def encode_target(self, batch: SceneBatch) -> torch.Tensor:
        return self.target_enc(with_mask_channel(scale_motion(batch.hist), batch.hist_mask))


class LaneEncoder(_Encoders):
    def __init__(self, hidden: int, dropout: float, settings: EncoderSettings):
        super().__init__(hidden, dropout, settings)
        self.tfe = MLP(3 * hidden, hidden, hidden, dropout)

    def forward(self, batch: SceneBatch) -> LaneEncoding:
        """Only the valid candidates are encoded (about 4 of the 15 slots on the demo world):
        the lane LSTM is most of the member's work."""
        B, C, P, _ = batch.cand.shape
        target = self.enc_drop(self.encode_target(batch))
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
        return LaneEncoding(target=target, lanes=tfe)


class PathLaneEncoder(_Encoders):
    def __init__(self, hidden: int, dropout: float, settings: EncoderSettings):
        super().__init__(hidden, dropout, settings)
        self.lane_feature = MLP(3 * hidden + LANE_CUES, hidden, hidden, dropout)

    def forward(self, batch: SceneBatch) -> LaneEncoding:
        # Candidates [B, C, P, 2]; padded ones replaced by the straight-ahead path.
        paths = torch.where(batch.cand_mask[..., None, None], batch.cand, straight_path(batch.cand))
        B, C, P, _ = paths.shape
        target = self.encode_target(batch)

        pts = paths / POSITION_SCALE
        steps = torch.diff(pts, dim=2, prepend=pts[:, :, :1])
        lanes = self.lane_enc(torch.cat([pts, steps], dim=-1).reshape(B * C, P, 4)).view(B, C, -1)

        H = batch.cand_agent.shape[2]
        ca = with_mask_channel(scale_motion(batch.cand_agent), batch.cand_agent_mask)
        lane_agent = self.lane_agent_enc(ca.reshape(B * C, H, -1)).view(B, C, -1)
        has_agent = batch.cand_agent_mask[..., -1]
        lane_agent = lane_agent * batch.cand_agent_mask.any(-1, keepdim=True)  # no agent: zeros
        last = batch.cand_agent[:, :, -1]
        cues = path_cues(paths, last[..., :2], last[..., 2], has_agent)
        # How far the target is from each lane now: the first cue for which lane it is on.
        _, offset = project(paths, paths.new_zeros(B, C, 2))
        cues = torch.cat([cues, (offset / 2.0).clamp(-5.0, 5.0).unsqueeze(-1)], dim=-1)
        target, lanes, lane_agent = (
            self.enc_drop(target),
            self.enc_drop(lanes),
            self.enc_drop(lane_agent),
        )
        per_lane = self.lane_feature(
            torch.cat([target.unsqueeze(1).expand(B, C, -1), lanes, lane_agent, cues], dim=-1)
        )
        return LaneEncoding(target=target, lanes=per_lane, paths=paths, cues=cues)
