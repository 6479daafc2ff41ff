"""What every ensemble member is: a LightningModule mapping a SceneBatch to N proposals.

Subclasses implement ``forward`` and ``losses``; this base owns the training loop
pieces (one shared step, logging, optimiser), the non-finite-loss guard and MC-dropout
prediction, so every family behaves the same under train.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import lightning as L
import torch
from torch import nn

import metrics
from data.batch import SceneBatch
from models.errors import ModelError, NonFiniteLossError

# (name, metric class, k) logged on validation and test epochs.
LOGGED_METRICS = (
    ("minADE_1", "MinADE", 1),
    ("minADE_5", "MinADE", 5),
    ("minADE_10", "MinADE", 10),
    ("minFDE_1", "MinFDE", 1),
    ("minFDE_5", "MinFDE", 5),
    ("MR_5", "MissRate", 5),
    ("MR_10", "MissRate", 10),
)


# Each family's own decoder (the default) and the lane-path ablation (models/paths.py).
DECODERS = ("xy", "path")


def build_member(family: str, decoder: str, choices: dict, common: dict) -> MemberModule:
    """The member class of ``family`` for ``decoder`` (choices: decoder -> (class, its
    options)), built from its options plus ``common`` ones (e.g. dropout from the variant).
    An unknown decoder is one line naming the valid ones."""
    if decoder not in choices:
        raise ModelError(
            f"model.decoder={decoder!r} is not a decoder of {family}: use one of "
            f"{', '.join(choices)} (xy: the family's own decoder, path: the lane-path ablation)"
        )
    cls, options = choices[decoder]
    if options is not None and not isinstance(options, dict):
        from omegaconf import OmegaConf

        options = OmegaConf.to_container(options, resolve=True)
    return cls(decoder=decoder, **{**(options or {}), **common})


@dataclass
class MemberOutput:
    traj: torch.Tensor  # [B, N, T, 2] agent frame, metres
    prob: torch.Tensor  # [B, N] non-negative, each row sums to 1


class MemberModule(L.LightningModule):
    """Base of all members. Family options arrive as keyword arguments and are saved as
    plain hyperparameters (numbers, strings, bools), so checkpoints load with
    ``weights_only=True``."""

    def __init__(
        self,
        num_modes: int = 10,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        **family_options,
    ):
        super().__init__()
        # Collects the subclass's own constructor arguments too (Lightning walks the
        # __init__ frames), so each family's options end up in the checkpoint; code reads
        # them back from self.hparams rather than keeping copies.
        self.save_hyperparameters()
        self.stage_metrics = nn.ModuleDict(
            {stage: self._make_metrics() for stage in ("val", "test")}
        )

    @property
    def num_modes(self) -> int:
        return int(self.hparams.num_modes)

    @property
    def dropout(self) -> float:
        return float(self.hparams.dropout)

    def check_decoder(self, decoder: str, expected: str) -> None:
        """A family class implements one decoder; ``build_member`` picks the class."""
        if decoder != expected:
            raise ModelError(
                f"{type(self).__name__} is the decoder={expected!r} member; got "
                f"decoder={decoder!r} (build it through its family's build(), which picks "
                f"the class: one of {', '.join(DECODERS)})"
            )

    @property
    def validating(self) -> bool:
        """Inside Lightning's validation loop (not when predicting or testing)."""
        return self._trainer is not None and bool(self.trainer.validating)

    @staticmethod
    def _make_metrics() -> nn.ModuleDict:
        return nn.ModuleDict({name: getattr(metrics, cls)(k) for name, cls, k in LOGGED_METRICS})

    # -- to implement -------------------------------------------------------
    def forward(self, batch: SceneBatch) -> MemberOutput:
        raise NotImplementedError

    def losses(self, batch: SceneBatch, out: MemberOutput) -> dict[str, torch.Tensor]:
        """Named loss terms; "loss" is the one optimised."""
        raise NotImplementedError

    # -- the loop -----------------------------------------------------------
    def _check_finite(self, losses: dict[str, torch.Tensor], batch: SceneBatch) -> None:
        bad = [name for name, value in losses.items() if not torch.isfinite(value).all()]
        if bad:
            shown = ", ".join(batch.tokens[:8]) + (" ..." if len(batch.tokens) > 8 else "")
            raise NonFiniteLossError(
                f"{type(self).__name__}: non-finite loss term(s) {bad} at global step "
                f"{self.global_step} on samples [{shown}]; lower model.module.lr or check "
                f"those samples' features"
            )

    def _shared_step(self, batch: SceneBatch, stage: str) -> torch.Tensor | None:
        out = self(batch)
        losses = self.losses(batch, out)
        self._check_finite(losses, batch)
        on_step = stage == "train"
        for name, value in losses.items():
            self.log(
                f"{stage}/{name}",
                value.detach(),
                batch_size=batch.size,
                on_step=on_step,
                on_epoch=True,
                prog_bar=name == "loss",
            )
        if stage in self.stage_metrics:
            for name, metric in self.stage_metrics[stage].items():
                metric.update(out.traj.detach(), out.prob.detach(), batch.gt)
                self.log(
                    f"{stage}/{name}",
                    metric,
                    on_step=False,
                    on_epoch=True,
                    batch_size=batch.size,
                    prog_bar=name == "minADE_5",
                )
        return losses["loss"]

    def training_step(self, batch: SceneBatch, batch_idx: int):
        return self._shared_step(batch, "train")

    def validation_step(self, batch: SceneBatch, batch_idx: int):
        return self._shared_step(batch, "val")

    def test_step(self, batch: SceneBatch, batch_idx: int):
        return self._shared_step(batch, "test")

    def configure_optimizers(self):
        lr = self.hparams.lr
        optimizer = torch.optim.AdamW(
            self.parameters(), lr=lr, weight_decay=self.hparams.weight_decay
        )
        # Cosine decay over the whole fit; Lightning knows the length once training starts.
        total = self.trainer.estimated_stepping_batches if self._trainer is not None else 1000
        total = max(int(total), 1) if math.isfinite(total) else 1000  # max_epochs=-1: no horizon
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizer, T_max=total, eta_min=0.05 * lr
        )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": schedule, "interval": "step"},
        }

    # -- prediction ---------------------------------------------------------
    @torch.no_grad()
    def predict_proposals(
        self, batch: SceneBatch, passes: int = 1
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """P forward passes in the agent frame: (traj [B, P, N, T, 2], prob [B, P, N]).

        Everything runs in eval mode except nn.Dropout modules when dropout > 0 (MC
        dropout); with dropout == 0 the passes are identical.
        """
        if passes < 1:
            raise ModelError(f"predict_proposals: passes must be >= 1, got {passes}")
        was_training = self.training
        self.eval()
        if self.dropout > 0:
            for module in self.modules():
                if isinstance(module, nn.Dropout):
                    module.train()
        try:
            outs = [self(batch) for _ in range(passes)]
        finally:
            self.train(was_training)
        traj = torch.stack([o.traj for o in outs], dim=1)
        prob = torch.stack([o.prob for o in outs], dim=1)
        return traj, prob
