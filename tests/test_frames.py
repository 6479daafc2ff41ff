"""data.frames matches the devkit's agent-frame conversions."""

import numpy as np
import torch
from nuscenes.prediction.helper import (
    convert_global_coords_to_local,
    convert_local_coords_to_global,
)

from data.frames import global_to_local, local_to_global


def _quaternion(yaw: float) -> list[float]:
    return [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]


def test_matches_devkit_both_ways():
    rng = np.random.default_rng(0)
    poses = np.column_stack(
        [rng.uniform(100, 900, 6), rng.uniform(100, 900, 6), rng.uniform(-3.1, 3.1, 6)]
    )
    local = rng.normal(0, 20, (6, 12, 2))
    ours = local_to_global(torch.tensor(local), torch.tensor(poses)).numpy()
    for b in range(6):
        translation = [poses[b, 0], poses[b, 1], 0.0]
        expected = convert_local_coords_to_global(local[b], translation, _quaternion(poses[b, 2]))
        np.testing.assert_allclose(ours[b], expected, atol=1e-9)
        back = convert_global_coords_to_local(expected, translation, _quaternion(poses[b, 2]))
        np.testing.assert_allclose(back, local[b], atol=1e-9)
    np.testing.assert_allclose(
        global_to_local(torch.tensor(ours), torch.tensor(poses)).numpy(), local, atol=1e-9
    )


def test_extra_dims_are_carried():
    pose = torch.tensor([[10.0, 20.0, 0.3]])
    xy = torch.randn(1, 3, 10, 12, 2)
    out = local_to_global(xy, pose)
    assert out.shape == xy.shape
    torch.testing.assert_close(local_to_global(xy[:, 1], pose), out[:, 1])


def test_numpy_arrays_and_one_pose_for_all_points():
    """The same transform on numpy arrays (preprocessing): one pose [3] for a whole [..., 2]."""
    rng = np.random.default_rng(1)
    pose = np.array([350.0, -20.0, 2.2])
    xy = rng.normal(0, 30, (4, 7, 2))
    translation, rotation = [pose[0], pose[1], 0.0], _quaternion(pose[2])
    local = global_to_local(xy, pose)
    assert isinstance(local, np.ndarray) and local.shape == xy.shape
    for row in range(4):
        expected = convert_global_coords_to_local(xy[row], translation, rotation)
        np.testing.assert_allclose(local[row], expected, atol=1e-9)
    np.testing.assert_allclose(local_to_global(local, pose), xy, atol=1e-9)
    torch.testing.assert_close(
        global_to_local(torch.tensor(xy), torch.tensor(pose)), torch.tensor(local)
    )
