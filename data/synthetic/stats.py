"""Multi-modality of oracle futures: do the endpoints form separate groups?"""

from __future__ import annotations

import numpy as np


def endpoint_groups(endpoints: np.ndarray, gap: float = 5.0, min_size: int = 1) -> int:
    """Number of groups of endpoints [F, 2] under single linkage at `gap` metres (two
    endpoints share a group when a chain of endpoints less than `gap` apart joins them),
    counting only groups of at least `min_size` endpoints."""
    n = len(endpoints)
    d = np.linalg.norm(endpoints[:, None] - endpoints[None], axis=-1)
    label = np.arange(n)
    linked = d < gap
    while True:  # propagate the smallest label through the links until stable
        new = np.where(linked, label[None, :], n).min(1)
        if np.array_equal(new, label):
            _, sizes = np.unique(label, return_counts=True)
            return int((sizes >= min_size).sum())
        label = new


def multimodal_share(futures: np.ndarray, gap: float = 5.0, min_fraction: float = 0.0) -> float:
    """Share of targets (futures [A, F, T, 2]) whose endpoints form >= 2 groups, each
    holding at least `min_fraction` of the futures (0: any group, even one future)."""
    if len(futures) == 0:
        return 0.0
    min_size = max(1, int(np.ceil(min_fraction * futures.shape[1])))
    return float(np.mean([endpoint_groups(f[:, -1], gap, min_size) >= 2 for f in futures]))
