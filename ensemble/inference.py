"""One member's proposals for one batch, in global coordinates: the one computation behind
both the proposal files (train.py) and the in-memory predictor, so the two agree exactly."""

from __future__ import annotations

import zlib

import torch

from data.batch import SceneBatch
from data.frames import local_to_global


def batch_seed(member_seed: int, tokens: list[str]) -> int:
    """The torch seed of a member's forward on a batch: its seed and the batch's first token.

    A batch's proposals then depend on neither the batches before it nor the process that
    runs it (one process, DDP ranks, the predictor), only on where the batches are cut."""
    first = tokens[0].encode() if tokens else b""
    return (int(member_seed) * 1_000_003 + zlib.crc32(first)) % (2**63 - 1)


@torch.no_grad()
def member_proposals(
    model, batch: SceneBatch, passes: int, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(traj [B, P, N, T, 2] float32 global, prob [B, P, N] float32) of ``model`` on ``batch``."""
    torch.manual_seed(batch_seed(seed, batch.tokens))
    traj, prob = model.predict_proposals(batch, passes=passes)
    return local_to_global(traj.double(), batch.pose.double()).float(), prob.float()
