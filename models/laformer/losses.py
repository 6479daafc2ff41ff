"""LAformer's losses, one class per decoder: the weights are the settings, calling one gives
the named terms.

Contract: ``loss(batch, out) -> {term: scalar}`` with "loss" the weighted sum that is
optimised. ``LAformerLoss`` (xy) is LAformer's, reduced as its code does: the Laplace NLL
of the best (refined) mode (summed over x and y, averaged over the steps), a soft-target
cross-entropy over the modes, the dense lane NLL (summed over the steps) and the
refinement's offset regression (averaged over the steps). ``LAformerPathLoss`` (the lane-path ablation): the same over (route, mode)
pairs of the right routes, plus the route classification.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch_geometric.utils import to_dense_batch

from common.settings import setting
from data.batch import FUTURE_STEPS, SceneBatch
from models.laformer.decoder_path import LAformerPathOutput
from models.laformer.decoder_xy import LAformerOutput
from models.lane_path import best_pair, right_lane_nll, right_lanes
from models.layers import pick_mode, weighted_sum


def laplace_nll(loc: torch.Tensor, scale: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Mean over every coordinate (the lane-path ablation's)."""
    return (torch.log(2 * scale) + (x - loc).abs() / scale).mean()


def laplace_nll_xy(loc: torch.Tensor, scale: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """LAformer's: summed over x and y, averaged over the steps and samples."""
    return (torch.log(2 * scale) + (x - loc).abs() / scale).sum(-1).mean()


def step_lane_nll(batch: SceneBatch, keep: torch.Tensor, lane_log_prob: torch.Tensor):
    """[B, T] NLL of the per-step lane label (the vector nearest the ground truth at each
    step) under lane_log_prob [B, T, V] over the encoded vectors keep [Nv], and [B, T]
    whether the step has a label among them."""
    label, _ = to_dense_batch(batch.vec_label[keep], batch.vec_batch[keep], batch_size=batch.size)
    label = label.transpose(1, 2).to(lane_log_prob.dtype)  # [B, T, V]
    return -(label * lane_log_prob).sum(-1), label.sum(-1) > 0


def dense_lane_nll(batch: SceneBatch, keep: torch.Tensor, lane_log_prob: torch.Tensor):
    """The step NLL averaged over the labelled steps (the lane-path ablation's)."""
    nll, has_label = step_lane_nll(batch, keep, lane_log_prob)
    if has_label.any():
        return nll[has_label].mean()
    return lane_log_prob.sum() * 0.0


def summed_lane_nll(batch: SceneBatch, keep: torch.Tensor, lane_log_prob: torch.Tensor):
    """LAformer's: the step NLL summed over a sample's labelled steps, averaged over the
    samples with a label."""
    nll, has_label = step_lane_nll(batch, keep, lane_log_prob)
    labelled = has_label.any(1)
    if labelled.any():
        return (nll * has_label).sum(1)[labelled].mean()
    return lane_log_prob.sum() * 0.0


@dataclass
class LAformerLoss:
    w_laplace: float = setting(1.0, ge=0)
    w_refine: float = setting(5.0, ge=0)  # LAformer's weight of the refinement's regression
    w_mode: float = setting(1.0, ge=0)  # soft-target cross-entropy over the modes
    w_lane: float = setting(0.9, ge=0)  # dense lane NLL (LAformer on nuScenes: 0.9)

    def __call__(self, batch: SceneBatch, out: LAformerOutput) -> dict[str, torch.Tensor]:
        gt, T = batch.gt, FUTURE_STEPS
        # LAformer's best mode: the least summed displacement of the (refined) trajectory.
        l2 = (out.traj.detach() - gt.unsqueeze(1)).norm(dim=-1).sum(-1)  # [B, F]
        best = l2.argmin(dim=1)
        laplace = laplace_nll_xy(pick_mode(out.traj, best), pick_mode(out.scale, best), gt)
        soft = torch.softmax(-l2 / T, dim=-1)
        mode = -(soft * F.log_softmax(out.mode_logits, -1)).sum(-1).mean()
        lane = summed_lane_nll(batch, out.keep, out.lane_log_prob)
        terms = dict(laplace=laplace, mode=mode, lane=lane)
        loss = self.w_laplace * laplace + self.w_mode * mode + self.w_lane * lane
        if out.refined:
            # The correction of the best mode regresses what its first stage missed.
            first = pick_mode(out.loc, best)
            delta = pick_mode(out.traj, best) - first
            terms["refine"] = (delta - (gt - first)).norm(dim=-1).mean()
            loss = loss + self.w_refine * terms["refine"]
        terms["loss"] = loss
        return terms


@dataclass
class LAformerPathLoss:
    w_laplace: float = setting(1.0, ge=0)  # Laplace NLL of the best (route, mode), first stage
    w_mode: float = setting(0.5, ge=0)  # soft-target CE over the winning route's modes
    w_route: float = setting(0.5, ge=0)  # probability of the right routes
    w_lane: float = setting(0.5, ge=0)  # dense lane NLL
    w_refine: float = setting(1.0, ge=0)  # smooth L1 of the best refined (route, mode)
    temperature: float = setting(1.0, gt=0)  # of the soft mode targets (ADE in metres)
    lane_tolerance: float = setting(1.0, ge=0)  # m: a route the truth stays this close to is right

    def __call__(self, batch: SceneBatch, out: LAformerPathOutput) -> dict[str, torch.Tensor]:
        pairs = out.pairs
        rows = torch.arange(pairs.loc.shape[0], device=pairs.loc.device)
        # Right routes: the ones the ground truth follows (the labelled one always counts);
        # where none is right every usable route may win.
        right = right_lanes(batch, out.paths, self.lane_tolerance)
        allowed = torch.where(right.any(1)[:, None], right, out.usable)
        lane, head, _ = best_pair(pairs.loc, batch.gt, allowed)
        laplace = laplace_nll(pairs.loc[rows, lane, head], pairs.scale[rows, lane, head], batch.gt)
        # Soft cross-entropy over the modes of the winning route: closer modes, more mass.
        r_lane, r_head, err = best_pair(pairs.traj, batch.gt, allowed)
        soft = torch.softmax(-err[rows, r_lane] / self.temperature, dim=-1)
        mode = -(soft * F.log_softmax(pairs.logits[rows, r_lane], -1)).sum(-1).mean()
        route = right_lane_nll(out.route_logits, right)
        dense = dense_lane_nll(batch, out.keep, out.lane_log_prob)
        terms = dict(laplace=laplace, mode=mode, route=route, lane=dense)
        if out.refined:
            # In metres with a 1 m knee: L1-like on the errors that decide a miss (> 2 m).
            terms["refine"] = F.smooth_l1_loss(pairs.traj[rows, r_lane, r_head], batch.gt)
        terms["loss"] = weighted_sum(terms, self)
        return terms
