"""Agent frame <-> global frame: the project's one transform, for numpy arrays and torch tensors.

The agent frame of a pose (x, y, yaw) has its origin at (x, y) and the heading along +y:
``global_to_local`` equals the devkit's ``convert_global_coords_to_local`` (a rotation by
pi/2 - yaw after the translation), ``local_to_global`` its ``convert_local_coords_to_global``.
``pose`` is ``[3]`` (one frame for all of ``xy``) or ``[B, 3]`` (one per leading row of ``xy``);
``xy`` is ``[..., 2]``; the result has the shape and the library of ``xy``.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def _rotation(pose, ndim: int):
    """cos and sin of pi/2 - yaw, shaped to broadcast against an ``ndim``-d ``xy``."""
    lib = torch if torch.is_tensor(pose) else np
    angle = math.pi / 2 - pose[..., 2]
    shape = tuple(angle.shape) + (1,) * (ndim - 1 - angle.ndim)
    return lib.cos(angle).reshape(shape), lib.sin(angle).reshape(shape)


def _stack(x, y):
    return torch.stack([x, y], -1) if torch.is_tensor(x) else np.stack([x, y], -1)


def global_to_local(xy, pose):
    """Global ``xy [..., 2]`` -> the agent frame of ``pose``."""
    xy = xy if torch.is_tensor(xy) else np.asarray(xy, dtype=float)
    pose = pose if torch.is_tensor(pose) else np.asarray(pose, dtype=float)
    c, s = _rotation(pose, xy.ndim)
    origin = pose[..., :2].reshape(tuple(c.shape) + (2,))
    d = xy - origin
    return _stack(c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1])


def local_to_global(xy, pose):
    """Inverse of ``global_to_local``: agent-frame ``xy [..., 2]`` -> global."""
    xy = xy if torch.is_tensor(xy) else np.asarray(xy, dtype=float)
    pose = pose if torch.is_tensor(pose) else np.asarray(pose, dtype=float)
    c, s = _rotation(pose, xy.ndim)
    origin = pose[..., :2].reshape(tuple(c.shape) + (2,))
    x, y = xy[..., 0], xy[..., 1]
    return _stack(c * x + s * y, -s * x + c * y) + origin
