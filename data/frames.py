"""Agent frame <-> global frame, with the devkit's convention.

The agent frame has its origin at the target's position and the target's
heading along +y (``PredictHelper(..., in_agent_frame=True)``). For a pose
(x, y, yaw), yaw being the annotation's heading from the global x axis, the
devkit's ``convert_local_coords_to_global`` is a rotation by (yaw - pi/2)
followed by the translation; these batched versions match it exactly.
"""

from __future__ import annotations

import math

import torch


def _rotation(pose: torch.Tensor, sign: float) -> torch.Tensor:
    angle = sign * (pose[..., 2] - math.pi / 2)
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # [..., 2, 2]


def local_to_global(xy: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """xy [B, ..., 2] in each sample's agent frame, pose [B, 3] -> global [B, ..., 2]."""
    rot = _rotation(pose, 1.0)
    flat = xy.reshape(xy.shape[0], -1, 2)
    out = torch.einsum("bij,bnj->bni", rot, flat) + pose[:, None, :2]
    return out.reshape(xy.shape)


def global_to_local(xy: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Inverse of ``local_to_global``."""
    rot = _rotation(pose, -1.0)
    flat = xy.reshape(xy.shape[0], -1, 2) - pose[:, None, :2]
    return torch.einsum("bij,bnj->bni", rot, flat).reshape(xy.shape)
