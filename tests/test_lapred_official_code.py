"""LaPred as the official code (bdokim/LaPred, Lapred_original.py) does it, on small cases
worked out by hand: the scorer's inputs at one scale, every lane point read by the lane
encoder, smooth L1 summed over x and y, and the "no lane" samples the lane terms skip."""

from __future__ import annotations

import math

import pytest
import torch

from common.errors import ModelError
from data.batch import CANDIDATE_POINTS, FUTURE_STEPS, HISTORY_STEPS
from models.lapred import build
from models.lapred.decoder_xy import LaPredOutput
from models.lapred.encoder import EncoderSettings, unread_points
from models.lapred.losses import LaPredLoss
from models.layers import NEG_INF
from tests.fixtures.batch import random_batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def member(**xy):
    torch.manual_seed(0)
    return build(decoder="xy", xy={"hidden": 8, **xy})


def test_the_mode_scorer_sees_the_past_at_the_trajectory_scale():
    """AttDest's shape input is [mode xy, past xy], both divided by POSITION_SCALE once."""
    model = member().eval()
    batch = random_batch(3, seed=4)
    seen = {}
    model.decoder.shape.register_forward_pre_hook(lambda _, args: seen.update(x=args[0]))
    out = model(batch)
    T, H = FUTURE_STEPS, HISTORY_STEPS
    x = seen["x"]  # [B, K, 2T + 2H]
    past = (batch.hist[..., :2] * batch.hist_mask.unsqueeze(-1)).flatten(1)
    torch.testing.assert_close(x[..., 2 * T :], (past / 10).unsqueeze(1).expand(3, 10, 2 * H))
    torch.testing.assert_close(x[..., : 2 * T], out.traj.flatten(2) / 10)
    # A target 12 m behind at the oldest step reads 1.2 here, as its mode endpoints do.
    assert float(x[1, 0, 2 * T + 1]) == pytest.approx(float(batch.hist[1, 0, 1]) / 10)


def lane_points_read(encoder) -> list[int]:
    """The lane points whose value changes the lane conv's output (one point at a time)."""
    conv = encoder.lane_enc.conv
    base = conv(torch.zeros(1, 4, CANDIDATE_POINTS))
    read = []
    for p in range(CANDIDATE_POINTS):
        x = torch.zeros(1, 4, CANDIDATE_POINTS)
        x[0, :, p] = 1.0
        if not torch.equal(conv(x), base):
            read.append(p)
    return read


@pytest.mark.parametrize("stride", [1, 2, 3, 4, 5, 8])
def test_the_lane_conv_reads_every_one_of_the_50_points(stride):
    """With kernel 3 and stride 4 the points 2, 6, ..., 46 (12 of 50) fell between the
    windows; the default width covers every point at any stride."""
    model = member(encoder={"lane_stride": stride})
    assert lane_points_read(model.encoder) == list(range(CANDIDATE_POINTS))


def test_a_lane_kernel_that_leaves_points_unread_is_one_line():
    with pytest.raises(ModelError, match=r"lane_kernel=3 at lane_stride=4 leaves 12 of the 50"):
        member(encoder={"lane_stride": 4, "lane_kernel": 3})
    assert unread_points(CANDIDATE_POINTS, 3, 4) == 12  # the old encoder's
    assert EncoderSettings(lane_stride=4).kernel() == 5
    assert EncoderSettings(lane_stride=2).kernel() == 3  # the path ablation's, unchanged


def output(batch, traj, lane_logits) -> LaPredOutput:
    B, K = traj.shape[:2]
    return LaPredOutput(
        traj=traj,
        prob=torch.full((B, K), 1.0 / K),
        mode_logits=torch.zeros(B, K),
        lane_logits=lane_logits,
    )


def test_smooth_l1_is_summed_over_x_and_y_and_averaged_over_the_steps():
    """The winner (closest endpoint) is 0.5 m off in x and 2 m off in y at every step:
    smooth L1 (knee 1 m) is 0.5 * 0.5^2 = 0.125 in x and 2 - 0.5 = 1.5 in y, so 1.625 a
    step (the old mean over x and y gave half of it)."""
    batch = random_batch(2, seed=5)
    traj = batch.gt.unsqueeze(1).repeat(1, 3, 1, 1)
    traj[:, 0] += torch.tensor([0.5, 2.0])
    traj[:, 1] += 10.0
    traj[:, 2] -= 10.0
    lane_logits = torch.zeros(2, batch.cand_mask.shape[1])
    terms = LaPredLoss()(batch, output(batch, traj, lane_logits))
    assert float(terms["regression"]) == pytest.approx(1.625)


def lane_batch():
    """Two samples with two valid candidates each, the first one labelled. Sample 0's
    labelled lane runs through the target (x = 0); sample 1's lanes are both 20 m to the
    side, LaPred's "no lane" case (no lane within 5 m)."""
    batch = random_batch(2, seed=6)
    C, P = batch.cand_mask.shape[1], CANDIDATE_POINTS
    # Along x = 0, with a point level with each future step of sample 0 (its ground truth
    # moves ahead, y > 0), the others behind the target.
    ahead = batch.gt[0, :, 1]
    assert (ahead > 0).all()
    y = torch.cat([torch.linspace(-20.0, -1.0, P - FUTURE_STEPS), ahead])
    line = torch.stack([torch.zeros(P), y], dim=-1)
    batch.cand_mask[:] = False
    batch.cand_mask[:, :2] = True
    batch.cand_label[:] = 0
    batch.cand[0, 0] = line
    batch.cand[0, 1] = line + torch.tensor([3.5, 0.0])
    batch.cand[1, 0] = line + torch.tensor([20.0, 0.0])
    batch.cand[1, 1] = line + torch.tensor([23.5, 0.0])
    # p(label) = 3/4 for sample 0 (CE ln 4/3) and 1/4 for sample 1 (CE ln 4).
    lane_logits = torch.full((2, C), NEG_INF)
    lane_logits[0, :2] = torch.tensor([math.log(3.0), 0.0])
    lane_logits[1, :2] = torch.tensor([0.0, math.log(3.0)])
    return batch, lane_logits


def test_a_sample_without_a_lane_within_5_m_gets_no_lane_terms():
    batch, lane_logits = lane_batch()
    # Every mode is 2 m right of the ground truth. At each step the nearest lane point of
    # sample 0 is level with it, so the distances are |x| and off-lane is the mean over the
    # steps of relu(|x_gt + 2| - |x_gt|); sample 1 (no lane) adds nothing to either term.
    traj = (batch.gt + torch.tensor([2.0, 0.0])).unsqueeze(1).repeat(1, 2, 1, 1)
    terms = LaPredLoss()(batch, output(batch, traj, lane_logits))
    assert float(terms["lane"]) == pytest.approx(math.log(4.0 / 3.0), rel=1e-5)
    gt_x = batch.gt[0, :, 0]
    expected = torch.relu((gt_x + 2.0).abs() - gt_x.abs()).mean()
    assert float(terms["offlane"]) == pytest.approx(float(expected), rel=1e-4)


def test_a_batch_with_no_lane_at_all_has_zero_lane_terms_that_stay_finite():
    batch, lane_logits = lane_batch()
    batch.cand[0] += torch.tensor([20.0, 0.0])
    traj = batch.gt.unsqueeze(1).repeat(1, 2, 1, 1).requires_grad_()
    terms = LaPredLoss()(batch, output(batch, traj, lane_logits))
    assert float(terms["lane"].detach()) == 0.0 and float(terms["offlane"].detach()) == 0.0
    terms["loss"].backward()
    assert torch.isfinite(traj.grad).all()
    # A wider radius makes both samples labelled again: the mean of ln 4/3 and ln 4.
    wide = LaPredLoss(lane_radius=30.0)(batch, output(batch, traj, lane_logits))
    assert float(wide["lane"]) == pytest.approx(0.5 * math.log(16.0 / 3.0), rel=1e-5)
