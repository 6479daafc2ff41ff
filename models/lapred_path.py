"""LaPred-style member: lane-aware attention over candidate lane sequences.

The target history, every candidate lane and the nearest agent along it are encoded
with conv + LSTM encoders; a feature per lane fuses [target, lane, lane-agent] (plus the
lane's shape ahead and the gap to that agent); a softmax over the candidates (trained to
find the labelled lane) pools them into a context. For every candidate, J mode-specific
heads decode a speed profile and lateral offsets along that lane (models.paths), a
scorer gives each head's probability given the lane, and the N proposals are the N most
probable (lane, head) pairs under p(lane) p(head | lane).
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
    maybe_dropout,
    scale_motion,
    with_mask_channel,
)
from models.paths import (
    CUE_FEATURES,
    MOTION_FEATURES,
    ProfileHead,
    decode_along,
    path_cues,
    project,
    recent_motion,
    right_lanes,
    select_diverse,
    straight_path,
)

LANE_CUES = CUE_FEATURES + 1  # path_cues + the target's lateral offset from the lane


@dataclass
class LaPredOutput(MemberOutput):
    lane_logits: torch.Tensor  # [B, C], padded candidates at NEG_INF
    head_logits: torch.Tensor  # [B, C, J] log p(head | lane), unnormalised
    pair_traj: torch.Tensor  # [B, C, J, T, 2] every (lane, head) trajectory
    pair_lateral: torch.Tensor  # [B, C, J, T] their offsets from the lane
    paths: torch.Tensor  # [B, C, P, 2] the lanes decoded along


class LaPredPathMember(MemberModule):
    def __init__(
        self,
        decoder: str = "path",
        num_modes: int = 10,
        hidden: int = 32,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        lane_stride: int = 2,
        heads_per_lane: int = 6,
        w_regression: float = 1.0,
        w_mode: float = 0.5,
        w_lane: float = 0.5,
        w_offlane: float = 0.1,
        offlane_margin: float = 1.0,
        lane_tolerance: float = 1.0,
        nms_distance: float = 1.0,
        shortlist: int = 30,
    ):
        super().__init__(num_modes=num_modes, lr=lr, weight_decay=weight_decay, dropout=dropout)
        self.check_decoder(decoder, "path")
        self.weights = dict(regression=w_regression, mode=w_mode, lane=w_lane, offlane=w_offlane)
        self.shortlist = max(shortlist, num_modes)
        self.target_enc = ConvLSTMEncoder(6, hidden)
        # Lane points: (x, y, dx, dy); strided conv halves the 50-point sequence.
        self.lane_enc = ConvLSTMEncoder(4, hidden, stride=lane_stride)
        self.lane_agent_enc = ConvLSTMEncoder(6, hidden)
        self.enc_drop = maybe_dropout(dropout)
        self.lane_feature = MLP(3 * hidden + LANE_CUES, hidden, hidden, dropout)
        self.attn_score = nn.Linear(hidden, 1)
        self.attn_drop = maybe_dropout(dropout)
        self.head_embedding = nn.Embedding(heads_per_lane, hidden)
        head_dim = 4 * hidden + LANE_CUES + MOTION_FEATURES
        self.profile = ProfileHead(head_dim, 4 * hidden, FUTURE_STEPS, dropout)
        self.scorer = MLP(head_dim + FUTURE_STEPS, hidden, 1, dropout)

    def _paths(self, batch: SceneBatch) -> torch.Tensor:
        """Candidates [B, C, P, 2]; padded ones replaced by the straight-ahead path."""
        return torch.where(batch.cand_mask[..., None, None], batch.cand, straight_path(batch.cand))

    def _encode(self, batch: SceneBatch, paths: torch.Tensor):
        B, C, P, _ = paths.shape
        target = self.target_enc(with_mask_channel(scale_motion(batch.hist), batch.hist_mask))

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
        return self.enc_drop(target), self.enc_drop(lanes), self.enc_drop(lane_agent), cues

    def forward(self, batch: SceneBatch) -> LaPredOutput:
        paths = self._paths(batch)
        target, lanes, lane_agent, cues = self._encode(batch, paths)
        B, C, _ = lanes.shape
        J, T = self.hparams.heads_per_lane, FUTURE_STEPS
        per_lane = self.lane_feature(
            torch.cat([target.unsqueeze(1).expand(B, C, -1), lanes, lane_agent, cues], dim=-1)
        )
        lane_logits = self.attn_score(per_lane).squeeze(-1).masked_fill(~batch.cand_mask, NEG_INF)
        attention = self.attn_drop(torch.softmax(lane_logits, dim=-1))
        context = torch.einsum("bc,bcd->bd", attention, per_lane)

        lane_in = torch.cat(
            [target.unsqueeze(1).expand(B, C, -1), context.unsqueeze(1).expand(B, C, -1)], -1
        )
        motion = recent_motion(batch).unsqueeze(1).expand(B, C, -1)
        lane_in = torch.cat([lane_in, per_lane, cues, motion], dim=-1)
        head_in = torch.cat(
            [
                lane_in.unsqueeze(2).expand(B, C, J, -1),
                self.head_embedding.weight.expand(B, C, J, -1),
            ],
            dim=-1,
        )
        speed_now = torch.nan_to_num(batch.hist[:, -1, 2], nan=0.0)
        travelled, lateral = self.profile(head_in, speed_now.view(B, 1, 1).expand(B, C, J))
        pair_traj = decode_along(paths.unsqueeze(2).expand(B, C, J, -1, -1), travelled, lateral)
        score_in = torch.cat([head_in, travelled.detach() / POSITION_SCALE], dim=-1)
        head_logits = self.scorer(score_in).squeeze(-1)  # [B, C, J]

        joint = F.log_softmax(lane_logits, -1).unsqueeze(-1) + F.log_softmax(head_logits, -1)
        joint = joint.masked_fill(~batch.cand_mask.unsqueeze(-1), NEG_INF)
        if not batch.cand_mask.any(1).all():  # no candidate: the straight-ahead heads
            none = ~batch.cand_mask.any(1)
            joint[none, 0] = F.log_softmax(head_logits[none, 0], -1)
        # Suppression among the most probable pairs only: its pairwise distance table is
        # quadratic in the pairs and dominated the training step over all C x J of them.
        short = joint.flatten(1).topk(min(self.shortlist, C * J), dim=1)
        flat = pair_traj.flatten(1, 2).gather(
            1, short.indices.view(B, -1, 1, 1).expand(-1, -1, T, 2)
        )
        pick, prob = select_diverse(
            flat.detach(), short.values, self.num_modes, self.hparams.nms_distance
        )
        traj = flat.gather(1, pick.view(B, -1, 1, 1).expand(-1, -1, T, 2))
        return LaPredOutput(
            traj=traj,
            prob=prob,
            paths=paths,
            lane_logits=lane_logits,
            head_logits=head_logits,
            pair_traj=pair_traj,
            pair_lateral=lateral,
        )

    def losses(self, batch: SceneBatch, out: LaPredOutput) -> dict[str, torch.Tensor]:
        B, C, J, T, _ = out.pair_traj.shape
        rows = torch.arange(B, device=out.pair_traj.device)
        # Right lanes: the ones the ground truth follows (the labelled one always counts).
        right = right_lanes(batch, out.paths, self.hparams.lane_tolerance)
        has_lane = right.any(1)
        # Winner takes all among the heads of the right lanes (of the straight-ahead heads
        # for a sample without one).
        err = (out.pair_traj - batch.gt[:, None, None]).norm(dim=-1).mean(-1)  # [B, C, J]
        first = torch.arange(C, device=err.device) == 0
        allowed = torch.where(has_lane[:, None], right, first.expand(B, C))
        err = err.detach().masked_fill(~allowed.unsqueeze(-1), float("inf"))
        best = err.flatten(1).argmin(1)
        lane, head = best // J, best % J
        best_traj = out.pair_traj[rows, lane, head]
        # In metres with a 1 m knee: L1-like on the errors that decide a miss (> 2 m).
        regression = F.smooth_l1_loss(best_traj, batch.gt)
        mode = F.cross_entropy(out.head_logits[rows, lane], head)
        if has_lane.any():
            log_p = F.log_softmax(out.lane_logits[has_lane], -1)
            lane_term = -torch.logsumexp(
                log_p.masked_fill(~right[has_lane], NEG_INF), dim=-1
            ).mean()
        else:
            lane_term = out.lane_logits.sum() * 0.0
        # Off-lane hinge: the winning head may leave its lane only as far as a lane change.
        offset = out.pair_lateral[rows, lane, head].abs()
        offlane = F.relu(offset - self.hparams.offlane_margin).mean()
        terms = dict(regression=regression, mode=mode, lane=lane_term, offlane=offlane)
        terms["loss"] = sum(self.weights[name] * value for name, value in terms.items())
        return terms
