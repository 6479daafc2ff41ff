"""What every ensemble member is: a LightningModule mapping a SceneBatch to N proposals.

Contract: a family's member composes its parts (encoder, aggregator, decoder) in
``forward(batch)``, which returns a ``MemberOutput`` subclass holding everything its
``losses(batch, out)`` read (nothing is left on the module between calls). This base
owns the training loop pieces (one shared step, logging, optimiser), the non-finite-loss
guard, MC-dropout prediction and the checkpoint layout, so every family behaves the same
under train.py. Hyperparameters are the constructor's arguments as plain values (numbers,
strings, bools and dicts of them), so checkpoints load with ``weights_only=True``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import lightning as L
import torch
from torch import nn

import metrics
from common.errors import ModelError, NonFiniteLossError
from common.settings import setting
from data.batch import SceneBatch
from models.settings import plain, read, read_groups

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


# Each family's own decoder (the default) and the lane-path ablation (models/lane_path.py).
DECODERS = ("xy", "path")
# Checkpoints of members written since models/ holds one package per family; older ones
# (no such key) name other classes and weights, and are retrained rather than loaded.
LAYOUT_KEY, LAYOUT = "member_layout", 2


def chosen(family: str, decoder: str, choices: Mapping[str, Any]) -> Any:
    """``choices[decoder]``; an unknown decoder is one line naming the valid ones."""
    if decoder not in choices:
        raise ModelError(
            f"model.decoder={decoder!r} is not a decoder of {family}: use one of "
            f"{', '.join(choices)} (xy: the family's own decoder, path: the lane-path ablation)"
        )
    return choices[decoder]


SCHEDULES = ("cosine", "step", "constant")


@dataclass
class ScheduleSettings:
    """The learning rate over the fit (``model.module.<decoder>.schedule``): ``cosine``
    decays per step to ``eta_min_ratio``·lr at the last step (0: to zero); ``step`` multiplies
    it by ``gamma`` every ``step_epochs`` epochs (the official PGP: 10 and 0.5); ``constant``
    keeps it."""

    kind: str = setting("cosine", choices=SCHEDULES)
    eta_min_ratio: float = setting(0.05, ge=0, le=1)
    step_epochs: int = setting(10, ge=1)
    gamma: float = setting(0.5, gt=0, le=1)


@dataclass(frozen=True)
class Design:
    """What one decoder choice composes: the classes of its parts, and its settings groups
    (group name -> dataclass; the "loss" group's dataclass is the loss part itself; see
    FamilyMember.compose for which part reads which group)."""

    encoder: type[nn.Module]
    aggregator: type[nn.Module]
    decoder: type[nn.Module]
    groups: Mapping[str, type]


@dataclass
class MemberOutput:
    traj: torch.Tensor  # [B, N, T, 2] agent frame, metres
    prob: torch.Tensor  # [B, N] non-negative, each row sums to 1


class MemberModule(L.LightningModule):
    """Base of all members. ``options`` are the member's constructor arguments, resolved
    (every settings group complete) and plain: saved as the hyperparameters, they rebuild
    the member on ``load_from_checkpoint``. Every member has num_modes, lr, weight_decay
    and dropout among them."""

    def __init__(self, options: dict[str, Any]):
        super().__init__()
        self.save_hyperparameters(options)
        self.stage_metrics = nn.ModuleDict(
            {stage: self._make_metrics() for stage in ("val", "test")}
        )
        # The loss terms' size-weighted sums over the training epoch (see _log_train).
        self._epoch_sums: dict[str, torch.Tensor] = {}
        self._epoch_samples = 0

    @property
    def num_modes(self) -> int:
        return int(self.hparams.num_modes)

    @property
    def dropout(self) -> float:
        return float(self.hparams.dropout)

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
        """Named loss terms; "loss" is the one optimised. A family's member sets
        ``self.criterion``, its loss part (the loss weights are its settings)."""
        return self.criterion(batch, out)

    # -- checkpoints ----------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[LAYOUT_KEY] = LAYOUT

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        if checkpoint.get(LAYOUT_KEY) != LAYOUT:
            raise ModelError(
                f"{type(self).__name__}: this checkpoint was written before models/ held one "
                "package per family, and its weights do not fit the member any more; retrain "
                "the member (the same train.py command with force=true)"
            )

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
        if stage == "train":
            self._log_train(losses, batch.size)
        else:
            for name, value in losses.items():
                self.log(
                    f"{stage}/{name}",
                    value.detach(),
                    batch_size=batch.size,
                    on_step=False,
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

    def _log_train(self, losses: dict[str, torch.Tensor], size: int) -> None:
        """The optimised loss per step (and its epoch mean); the other terms as epoch means
        only, summed here and logged once at the epoch's end: a Lightning ``log`` call costs
        about a millisecond on CPU, and LaPred's whole demo step about ten."""
        loss = losses["loss"].detach()
        self.log("train/loss", loss, batch_size=size, on_step=True, on_epoch=True, prog_bar=True)
        for name, value in losses.items():
            if name != "loss":
                self._epoch_sums[name] = self._epoch_sums.get(name, 0.0) + value.detach() * size
        self._epoch_samples += size

    def on_train_epoch_start(self) -> None:
        self._epoch_sums, self._epoch_samples = {}, 0

    def on_train_epoch_end(self) -> None:
        """Each loss term's size-weighted mean over the epoch (what on_epoch=True logs)."""
        for name, total in self._epoch_sums.items():
            self.log(f"train/{name}", total / self._epoch_samples, on_step=False, on_epoch=True)

    def training_step(self, batch: SceneBatch, batch_idx: int):
        return self._shared_step(batch, "train")

    def validation_step(self, batch: SceneBatch, batch_idx: int):
        return self._shared_step(batch, "val")

    def test_step(self, batch: SceneBatch, batch_idx: int):
        return self._shared_step(batch, "test")

    def configure_optimizers(self):
        lr = self.hparams.lr
        params = list(self.parameters())
        # AdamW's fused kernel (CPU and CUDA) updates every parameter in one call; the
        # default loops over them (on CPU 4x the time: 6 of LAformer's ~120 ms a step).
        fused = all(p.device.type in ("cpu", "cuda") for p in params)
        optimizer = torch.optim.AdamW(
            params, lr=lr, weight_decay=self.hparams.weight_decay, fused=fused or None
        )
        settings = read(ScheduleSettings, self.hparams.get("schedule"), "schedule")
        if settings.kind == "step":
            schedule = torch.optim.lr_scheduler.StepLR(
                optimizer, step_size=settings.step_epochs, gamma=settings.gamma
            )
            return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule}}
        if settings.kind == "constant":
            return optimizer
        # Cosine over the whole fit; Lightning knows the length once training starts.
        total = self.trainer.estimated_stepping_batches if self._trainer is not None else 1000
        total = max(int(total), 1) if math.isfinite(total) else 1000  # max_epochs=-1: no horizon
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizer, T_max=total, eta_min=settings.eta_min_ratio * lr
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


class FamilyMember(MemberModule):
    """One family's member class: ``decoder`` chooses its Design (the class's DESIGNS), the
    settings groups (keyword arguments named as in Design.groups: plain dicts; absent or
    None: the defaults) are read into their dataclasses, and ``compose`` builds the parts
    from them; the loss group is the loss part, ``criterion``. ``own`` holds a family's
    further top-level options (plain values), saved with the rest."""

    FAMILY: ClassVar[str]
    DESIGNS: ClassVar[Mapping[str, Design]]

    def __init__(
        self,
        decoder: str = "xy",
        num_modes: int = 10,
        hidden: int = 32,
        lr: float = 3e-3,
        weight_decay: float = 0.0,
        dropout: float = 0.0,
        schedule: Mapping[str, Any] | None = None,
        own: Mapping[str, Any] | None = None,
        **groups: Mapping[str, Any] | None,
    ):
        design = chosen(self.FAMILY, decoder, self.DESIGNS)
        where = f"model.module.{decoder}"
        schedule = plain(read(ScheduleSettings, schedule, f"{where}.schedule"))
        unknown = sorted(set(groups) - set(design.groups))
        if unknown:
            raise ModelError(
                f"{where}.{unknown[0]} is not a setting of the {self.FAMILY} member with "
                f"decoder={decoder}: its groups are {', '.join(design.groups)}"
            )
        settings = read_groups(design.groups, groups, where)
        super().__init__(
            dict(
                decoder=decoder,
                num_modes=num_modes,
                hidden=hidden,
                lr=lr,
                weight_decay=weight_decay,
                dropout=dropout,
                schedule=schedule,
                **(own or {}),
                **{name: plain(group) for name, group in settings.items()},
            )
        )
        self.compose(design, settings)
        self.criterion = settings["loss"]

    def compose(self, design: Design, settings: dict[str, Any]) -> None:
        """The parts, in the order their weights are initialised, each from the member's
        sizes and its own settings group: the encoder from "encoder", the aggregator from
        "aggregator" (where the design has one), the decoder from "head"."""
        h = self.hparams
        self.encoder = design.encoder(h.hidden, h.dropout, settings["encoder"])
        extra = [settings["aggregator"]] if "aggregator" in settings else []
        self.aggregator = design.aggregator(h.hidden, h.dropout, *extra)
        self.decoder = design.decoder(h.num_modes, h.hidden, h.dropout, settings["head"])

    def forward(self, batch: SceneBatch) -> MemberOutput:
        """encoder -> aggregator -> decoder (the output holds what the loss reads)."""
        encoding = self.encoder(batch)
        return self.decoder(batch, encoding, self.aggregator(batch, encoding))

    @classmethod
    def build(cls, decoder: str = "xy", xy: dict | None = None, path: dict | None = None, **common):
        """The member with ``decoder`` (the config's ``model.decoder``) from the config's
        options block for it, plus ``common`` ones (e.g. dropout from the variant)."""
        options = chosen(cls.FAMILY, decoder, {"xy": xy, "path": path})
        if options is not None and not isinstance(options, dict):
            from omegaconf import OmegaConf

            options = OmegaConf.to_container(options, resolve=True)
        return cls(decoder=decoder, **{**(options or {}), **common})
