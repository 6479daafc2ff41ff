"""LaPred's losses, one class per decoder: the weights are the settings, calling one gives
the named terms.

Contract: ``loss(batch, out) -> {term: scalar}`` with "loss" the weighted sum that is
optimised. ``LaPredLoss`` (xy) is LaPred's: winner-takes-all smooth L1 on the mode with
the closest endpoint (summed over x and y, averaged over the steps), mode classification
on the mode with the least squared error, lane classification on the lane attention and
the off-lane term, both skipping LaPred's "no lane" samples. ``LaPredPathLoss`` is the
lane-path ablation's: the same four ideas over (lane, head) pairs, the right lanes being
every candidate the ground truth follows.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from common.settings import setting
from data.batch import SceneBatch
from models.lane_path import best_pair, project, right_lane_nll, right_lanes
from models.lapred.decoder_path import LaPredPathOutput
from models.lapred.decoder_xy import LaPredOutput
from models.layers import pick_mode, weighted_sum


def lane_labelled(batch: SceneBatch, lane_radius: float) -> torch.Tensor:
    """[B] bool: samples whose lane label counts. LaPred labels "no lane" a target with no
    lane within ``lane_radius`` of its current position; the data labels every sample, so
    that case is read from the candidates: no valid one passes within the radius of the
    origin (the target now). A label outside the valid candidates never counts either."""
    B, C = batch.cand_mask.shape
    label = batch.cand_label.clamp(0, C - 1)
    labelled = (batch.cand_label >= 0) & (batch.cand_label < C) & pick_mode(batch.cand_mask, label)
    rows_b, rows_c = batch.cand_mask.nonzero(as_tuple=True)  # only the valid candidates
    lanes = batch.cand[rows_b, rows_c]
    _, offset = project(lanes, lanes.new_zeros(len(lanes), 2))  # the target to each polyline
    near = torch.zeros_like(labelled)
    near[rows_b[offset.abs() <= lane_radius]] = True
    return labelled & near


@dataclass
class LaPredLoss:
    w_regression: float = setting(1.0, ge=0)  # winner-takes-all smooth L1 (closest endpoint)
    w_mode: float = setting(1.0, ge=0)  # mode classification (CE on the least squared error)
    w_lane: float = setting(0.3, ge=0)  # lane classification (lane attention on cand_label)
    w_offlane: float = setting(1.0, ge=0)  # further from the labelled lane than the truth
    lane_radius: float = setting(5.0, gt=0)  # m: no candidate this close: "no lane" (skipped)

    def __call__(self, batch: SceneBatch, out: LaPredOutput) -> dict[str, torch.Tensor]:
        gt = batch.gt
        err = out.traj.detach() - gt.unsqueeze(1)  # [B, K, T, 2]
        # LaPred's choices: the regressed mode is the one with the closest endpoint, the
        # classification target the one with the least squared error overall.
        winner = err[:, :, -1].norm(dim=-1).argmin(dim=1)
        best = pick_mode(out.traj, winner)
        # Smooth L1 (metres, 1 m knee) summed over x and y, averaged over the steps.
        regression = F.smooth_l1_loss(best, gt, reduction="none").sum(-1).mean()
        mode = F.cross_entropy(out.mode_logits, err.square().sum((2, 3)).argmin(dim=1))

        labelled = lane_labelled(batch, self.lane_radius)
        label = batch.cand_label.clamp(0, batch.cand_mask.shape[1] - 1)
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
        terms["loss"] = weighted_sum(terms, self)
        return terms


@dataclass
class LaPredPathLoss:
    w_regression: float = setting(1.0, ge=0)  # smooth L1 of the best (lane, head) of a right lane
    w_mode: float = setting(0.5, ge=0)  # CE over the winning lane's heads
    w_lane: float = setting(0.5, ge=0)  # probability of the right lanes
    w_offlane: float = setting(0.1, ge=0)  # hinge on the winner's offset from its lane
    offlane_margin: float = setting(1.0, ge=0)  # metres from the lane before the hinge bites
    lane_tolerance: float = setting(
        1.0, ge=0
    )  # m: a candidate the truth stays this close to is right

    def __call__(self, batch: SceneBatch, out: LaPredPathOutput) -> dict[str, torch.Tensor]:
        B, C, J, T, _ = out.pair_traj.shape
        rows = torch.arange(B, device=out.pair_traj.device)
        # Right lanes: the ones the ground truth follows (the labelled one always counts).
        right = right_lanes(batch, out.paths, self.lane_tolerance)
        # Winner takes all among the heads of the right lanes (of the straight-ahead heads
        # for a sample without one).
        first = torch.arange(C, device=right.device) == 0
        allowed = torch.where(right.any(1)[:, None], right, first.expand(B, C))
        lane, head, _ = best_pair(out.pair_traj, batch.gt, allowed)
        best_traj = out.pair_traj[rows, lane, head]
        # In metres with a 1 m knee: L1-like on the errors that decide a miss (> 2 m).
        regression = F.smooth_l1_loss(best_traj, batch.gt)
        mode = F.cross_entropy(out.head_logits[rows, lane], head)
        lane_term = right_lane_nll(out.lane_logits, right)
        # Off-lane hinge: the winning head may leave its lane only as far as a lane change.
        offset = out.pair_lateral[rows, lane, head].abs()
        offlane = F.relu(offset - self.offlane_margin).mean()
        terms = dict(regression=regression, mode=mode, lane=lane_term, offlane=offlane)
        terms["loss"] = weighted_sum(terms, self)
        return terms
