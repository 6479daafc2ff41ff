"""The constant-velocity floor (``model=cv``): a member with no learned parameters that
every family must beat.

Contract: ``ConstantVelocity(batch)`` is one mode [B, 1, T, 2] with probability 1, the
current speed along the current heading; nothing is fitted (Lightning only validates).
"""

from __future__ import annotations

import torch

from common.errors import ModelError
from data.batch import FUTURE_STEPS, SceneBatch
from models.layers import STEP_SECONDS
from models.member import MemberModule, MemberOutput

SPEED = 2  # index of the speed feature in the agent state


class ConstantVelocity(MemberModule):
    """The devkit's ConstantVelocityHeading in the agent frame: the current speed along the
    current heading (+y), one mode with probability 1.

    ``speed_from="feature"`` uses the speed feature (the devkit's velocity magnitude; NaN
    counts as 0 as in the devkit); ``"history"`` uses the displacement between the last
    two valid history steps instead.
    """

    def __init__(self, num_modes: int = 1, speed_from: str = "feature", **unused):
        if num_modes != 1:
            raise ModelError(f"ConstantVelocity predicts one mode; got num_modes={num_modes}")
        if speed_from not in ("feature", "history"):
            raise ModelError(
                f"ConstantVelocity: speed_from must be 'feature' or 'history', got {speed_from!r}"
            )
        super().__init__(
            dict(num_modes=1, lr=0.0, weight_decay=0.0, dropout=0.0, speed_from=speed_from)
        )
        self.speed_from = speed_from
        self.automatic_optimization = False  # nothing to fit

    def speed(self, batch: SceneBatch) -> torch.Tensor:
        if self.speed_from == "feature":
            return torch.nan_to_num(batch.hist[:, -1, SPEED], nan=0.0)
        steps = torch.arange(batch.hist.shape[1], device=batch.hist.device)
        valid_steps = torch.where(batch.hist_mask, steps, torch.full_like(steps, -1))
        last2 = valid_steps.topk(2, dim=1).values  # latest first; -1 where missing
        rows = torch.arange(batch.size, device=steps.device)
        a, b = (
            batch.hist[rows, last2[:, 0].clamp(min=0), :2],
            batch.hist[rows, last2[:, 1].clamp(min=0), :2],
        )
        gap = (last2[:, 0] - last2[:, 1]).clamp(min=1) * STEP_SECONDS
        speed = (a - b).norm(dim=-1) / gap
        return torch.where(last2[:, 1] >= 0, speed, torch.zeros_like(speed))

    def forward(self, batch: SceneBatch) -> MemberOutput:
        t = torch.arange(1, FUTURE_STEPS + 1, device=batch.hist.device, dtype=batch.hist.dtype)
        y = self.speed(batch).unsqueeze(1) * t * STEP_SECONDS  # [B, T]
        traj = torch.stack([torch.zeros_like(y), y], dim=-1).unsqueeze(1)
        return MemberOutput(traj=traj, prob=traj.new_ones(batch.size, 1))

    def losses(self, batch: SceneBatch, out: MemberOutput) -> dict[str, torch.Tensor]:
        ade = (out.traj[:, 0] - batch.gt).norm(dim=-1).mean()
        return {"ade": ade, "loss": ade}

    def training_step(self, batch: SceneBatch, batch_idx: int):
        return None  # no parameters: Lightning only runs validation

    def configure_optimizers(self):
        return None
