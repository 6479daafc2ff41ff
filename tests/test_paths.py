"""models.paths: decoding along lane paths, the soft lane labels and the mode suppression."""

from __future__ import annotations

import math

import torch

from data.batch import FUTURE_STEPS
from models.paths import (
    CUE_FEATURES,
    ProfileHead,
    compact_polyline,
    decode_along,
    frenet_to_xy,
    lanes_followed,
    path_cues,
    point_at,
    project,
    recent_motion,
    select_diverse,
    straight_path,
)
from tests.fixtures.batch import random_batch

STEPS = torch.arange(1, FUTURE_STEPS + 1) * 0.5


def arc(radius: float = 20.0, points: int = 400) -> torch.Tensor:
    """A left-turning arc through the origin heading +y there (centre at (-radius, 0))."""
    angle = torch.linspace(-0.6, 4.0, points, dtype=torch.float64)
    return torch.stack([radius * (angle.cos() - 1.0), radius * angle.sin()], dim=-1)


def test_project_inverts_point_at_and_signs_the_left_side():
    path = arc()
    s = torch.tensor([5.0, 12.5, 30.0], dtype=torch.float64)
    s0, _ = project(path, torch.zeros(2, dtype=torch.float64))
    xy, tangent = point_at(path, s0 + s)
    back, lateral = project(path.expand(3, -1, -1), xy)
    torch.testing.assert_close(back - s0, s, atol=1e-6, rtol=0)
    torch.testing.assert_close(lateral, torch.zeros(3, dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(tangent.norm(dim=-1), torch.ones(3, dtype=torch.float64))
    # A point 1 m to the left of the path (towards the arc's centre) has offset +1.
    left = frenet_to_xy(path, (s0 + s)[:1], torch.ones(1, dtype=torch.float64))
    assert (left - torch.tensor([-20.0, 0.0], dtype=torch.float64)).norm() < 20.0
    _, offset = project(path, left[0])
    assert math.isclose(float(offset), 1.0, abs_tol=1e-3)


def test_point_at_extrapolates_beyond_both_ends():
    path = torch.tensor([[0.0, 0.0], [0.0, 1.0], [0.0, 2.0]])
    xy, _ = point_at(path, torch.tensor([-3.0, 5.0]))
    torch.testing.assert_close(xy, torch.tensor([[0.0, -3.0], [0.0, 5.0]]))


def test_compact_polyline_moves_valid_points_forward_and_extends_the_end():
    points = torch.tensor([[[0.0, 0.0], [9.0, 9.0], [0.0, 1.0], [0.0, 2.0], [7.0, 7.0]]])
    mask = torch.tensor([[True, False, True, True, False]])
    path = compact_polyline(points, mask, spacing=1.0)
    expected = torch.tensor([[[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [0.0, 3.0], [0.0, 4.0]]])
    torch.testing.assert_close(path, expected)
    empty = compact_polyline(points, torch.zeros_like(mask))
    torch.testing.assert_close(empty[0, :, 0], torch.zeros(5))  # straight along +y
    assert (empty[0, 1:, 1] > empty[0, :-1, 1]).all()


def test_zero_residual_profile_keeps_the_current_speed_along_a_curve():
    head = ProfileHead(in_dim=7, hidden=16, steps=FUTURE_STEPS)
    with torch.no_grad():
        head.net[-1].weight.zero_()
        head.net[-1].bias.zero_()
    speed = torch.tensor([0.0, 3.0, 12.0])
    travelled, lateral = head(torch.randn(3, 7), speed)
    torch.testing.assert_close(travelled, speed[:, None] * STEPS, atol=1e-2, rtol=0)
    assert torch.equal(lateral, torch.zeros_like(lateral))
    traj = decode_along(arc().float().expand(3, -1, -1), travelled, lateral)
    radius = (traj - torch.tensor([-20.0, 0.0])).norm(dim=-1)
    torch.testing.assert_close(radius, torch.full_like(radius, 20.0), atol=1e-3, rtol=0)


def test_decode_along_starts_from_the_targets_own_offset():
    path = straight_path(torch.zeros(50, 2)) + torch.tensor([1.5, 0.0])  # lane 1.5 m right
    travelled = (5.0 * STEPS).unsqueeze(0)
    traj = decode_along(path.unsqueeze(0), travelled, torch.zeros(1, FUTURE_STEPS))
    assert abs(float(traj[0, 0, 0]) - 1.5 / FUTURE_STEPS) < 0.2  # near the origin at first
    assert math.isclose(float(traj[0, -1, 0]), 1.5, abs_tol=1e-5)  # on the lane at the end
    torch.testing.assert_close(traj[0, :, 1], 5.0 * STEPS)


def test_lanes_followed_marks_only_the_lanes_the_future_stays_on():
    straight = straight_path(torch.zeros(50, 2))
    curve = arc().float()[::8][:50]
    beside = straight + torch.tensor([3.5, 0.0])
    paths = torch.stack([straight, curve, beside]).unsqueeze(0)
    gt = torch.stack([torch.zeros(FUTURE_STEPS), 6.0 * STEPS], -1).unsqueeze(0)
    assert lanes_followed(paths, gt, tolerance=1.0).tolist() == [[True, False, False]]


def test_select_diverse_folds_near_duplicates_into_one_mode():
    base = torch.stack([torch.zeros(FUTURE_STEPS), STEPS * 5], -1)
    traj = torch.stack([base, base + 0.2, base + torch.tensor([5.0, 0.0]), base + 0.3])
    log_prob = torch.log(torch.tensor([0.4, 0.3, 0.2, 0.1]))
    pick, prob = select_diverse(traj.unsqueeze(0), log_prob.unsqueeze(0), 3, min_distance=1.0)
    assert pick[0, :2].tolist() == [0, 2]
    torch.testing.assert_close(prob[0], torch.tensor([0.8, 0.2, 0.0]), atol=1e-3, rtol=0)
    assert pick[0, 2].item() in (1, 3)  # an empty slot takes the best leftover ...
    assert 0 < prob[0, 2] < 1e-3  # ... with a floor mass: still a proposal, not padding


def test_path_cues_and_recent_motion_shapes():
    batch = random_batch(4, seed=3)
    paths = batch.cand
    last = batch.cand_agent[:, :, -1]
    cues = path_cues(paths, last[..., :2], last[..., 2], batch.cand_agent_mask[..., -1])
    assert cues.shape == (*paths.shape[:2], CUE_FEATURES)
    assert torch.isfinite(cues).all()
    motion = recent_motion(batch)
    assert motion.shape[0] == 4 and torch.isfinite(motion).all()
