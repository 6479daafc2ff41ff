"""LAformer's own decoder: F modes unrolled by a GRU into Laplace xy, scored, and refined by
a second stage.

Contract: ``decoder(batch, scene, scores) -> LAformerOutput``. The context is projected
into F mode embeddings (F = num_modes), each joined with a small Gaussian z (``z_size``;
seeded by ``eval_seed`` at eval); a GRU started from the target's own encoding unrolls each
mode over the T steps into Laplace locations (xy offsets from the current position,
metres) and scales; a head scores the modes (from [local, mode embedding], the last state
of the GRU that encoded the mode's trajectory and how the dense lane scores rate it).
The second stage (``refine``: motion refinement) encodes each mode's full trajectory,
past and predicted, with its own GRU and regresses a per-step xy correction; ``traj`` is
the refined trajectory, ``loc`` the first stage's.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.utils import to_dense_batch

from common.settings import setting
from data.batch import FUTURE_STEPS, SceneBatch
from models.laformer.aggregator import LaneScores
from models.laformer.encoder import LaneScene
from models.layers import MLP, POSITION_SCALE, maybe_dropout, nearest_points
from models.member import MemberOutput

_FAR = 1e6  # metres: where padded lane slots are put when looking for the nearest vector


@dataclass
class XYDecoderSettings:
    z_size: int = setting(2, ge=1)  # Gaussian z per mode, as in LAformer
    refine: bool = True  # the second stage (motion refinement)
    min_scale: float = setting(1e-3, ge=0)  # floor of the Laplace scales (metres)
    eval_seed: int = 0  # the z drawn at eval, so deterministic members repeat exactly


@dataclass
class LAformerOutput(MemberOutput):
    loc: torch.Tensor  # [B, F, T, 2] first-stage Laplace locations (metres)
    scale: torch.Tensor  # [B, F, T, 2] their Laplace scales (metres)
    mode_logits: torch.Tensor  # [B, F]
    lane_log_prob: torch.Tensor  # [B, T, V] per-step distribution over lane vectors
    lane_mask: torch.Tensor  # [B, V] real (unpadded) vectors
    keep: torch.Tensor  # [Nv] the lane vectors encoded (vectors_in_reach)
    refined: bool  # traj is the second stage's (else traj is loc)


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


class LaplaceGRUDecoder(nn.Module):
    def __init__(self, num_modes: int, hidden: int, dropout: float, settings: XYDecoderSettings):
        super().__init__()
        D, Fm, T = hidden, num_modes, FUTURE_STEPS
        self.num_modes, self.settings = num_modes, settings
        self.mode_proj = nn.Sequential(nn.Linear(2 * D, Fm * D), nn.LayerNorm(Fm * D), nn.ReLU())
        self.with_z = nn.Sequential(nn.Linear(D + settings.z_size, D), nn.LayerNorm(D), nn.ReLU())
        self.gru = nn.GRU(D, D, batch_first=True)
        self.dec_drop = maybe_dropout(dropout)
        self.loc = Head(D, D, 2, dropout)
        self.scale = Head(D, D, 2, dropout)
        self.pi = Head(3 * D + 2 * T, D, 1, dropout)
        if settings.refine:
            self.traj_embed = MLP(2, D, D)
            self.traj_embed2 = MLP(D, D, D)
            self.refine_gru = nn.GRU(D, D, batch_first=True)
            self.delta = Head(4 * D, D, 2, dropout)

    def forward(self, batch: SceneBatch, scene: LaneScene, scores: LaneScores) -> LAformerOutput:
        h = self.settings
        B, Fm, T = batch.size, self.num_modes, FUTURE_STEPS
        local, keep, lane_mask = scene.local, scene.keep, scores.lane_mask
        lane_log_prob, context = scores.lane_log_prob, scores.context
        D = local.shape[-1]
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
            stage_two = self.encode_trajectory(batch, loc.reshape(B * Fm, T, 2))
            summary = stage_two[:, -1]
            # delta's first layer on [out, stage two, mode input, local], its weight split
            # by part: the last two are the same at every step, so they go in once.
            first = self.delta[0]
            w = first.weight.split(D, dim=1)
            once = step_in[:, 0] @ w[2].T + h0[0] @ w[3].T + first.bias
            hidden = out @ w[0].T + stage_two @ w[1].T + once.unsqueeze(1)
            for layer in list(self.delta)[1:]:
                hidden = layer(hidden)
            traj = loc + (hidden * POSITION_SCALE).view(B, Fm, T, 2)
        # Mode scores from [local, mode embedding] (LAformer), the last state of the GRU
        # that encoded the mode's trajectory (the refinement's, when it runs) and how the
        # dense lane scores rate the mode: at every step, the score of the lane vector
        # nearest the mode, and how near it is. A fixed input: as in LAformer, the mode
        # loss reaches neither the trajectories nor the dense lane scorer.
        with torch.no_grad():
            agreement = self.lane_agreement(
                batch, keep, traj.detach(), lane_log_prob.detach(), lane_mask
            )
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
            refined=h.refine,
        )

    def encode_trajectory(self, batch: SceneBatch, loc: torch.Tensor) -> torch.Tensor:
        """The second stage's GRU over each mode's [past, predicted] points (loc [B*F, T, 2],
        metres) -> its states at the predicted steps [B*F, T, D]. The past is the same for
        every mode of a sample, so its part of the GRU runs once per sample."""
        Fm = self.num_modes
        past = batch.hist[..., :2] * batch.hist_mask.unsqueeze(-1)

        def embed(points):
            e = self.traj_embed(points / POSITION_SCALE)
            return self.traj_embed2(e) + e

        _, after_past = self.refine_gru(embed(past))
        stage_two, _ = self.refine_gru(embed(loc), after_past.repeat_interleave(Fm, 1))
        return stage_two

    @staticmethod
    def lane_agreement(batch, keep, traj, lane_log_prob, lane_mask) -> torch.Tensor:
        """[B, F, 2T]: per mode and step, the dense log-score of the lane vector nearest
        the mode's position (/5, floored at -10) and that vector's distance (/5 m, capped
        at 10 m); zeros for a sample without lane vectors."""
        B, Fm, T, _ = traj.shape
        centres, _ = to_dense_batch(
            batch.vec[keep][:, :, :2].mean(1), batch.vec_batch[keep], batch_size=B
        )
        if centres.shape[1] == 0:
            return traj.new_zeros(B, Fm, 2 * T)
        # Padding slots sit far away, so they are never the nearest of a real vector.
        centres = torch.where(lane_mask.unsqueeze(-1), centres, centres.new_tensor(_FAR))
        squared, nearest = nearest_points(traj.reshape(B, Fm * T, 2), centres)
        dist = squared.view(B, Fm, T).sqrt()
        nearest = nearest.view(B, Fm, T).transpose(1, 2)  # [B, T, F]
        score = lane_log_prob.gather(2, nearest).transpose(1, 2)  # [B, F, T]
        has = lane_mask.any(1).view(B, 1, 1)
        score = (score.clamp(min=-10.0) / 5.0) * has
        dist = (dist.clamp(max=10.0) / 5.0) * has
        return torch.cat([score, dist], dim=-1)
