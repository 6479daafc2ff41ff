"""The Lightning side of train.py: the trainer with its callbacks, and the proposals of a split.

``build_trainer`` checkpoints every epoch (``last.ckpt``) and the best one by ``cfg.monitor``
(``best.ckpt``), reseeds every epoch from (seed, epoch) so a resumed run repeats the
uninterrupted one, and logs progress in lines off a terminal (``LogLines``).
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import lightning as L
import torch
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch.callbacks import Callback, ModelCheckpoint, ProgressBar
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf

from common.errors import SettingError
from common.progress import LOG_INTERVAL_S, on_terminal, progress_bar
from common.settings import build
from ensemble.inference import member_proposals


class EpochSeed(Callback):
    """Reseed every RNG at the start of each epoch from (seed, epoch).

    Shuffling, flips and dropout then depend only on the epoch, so a run
    resumed from last.ckpt reproduces the uninterrupted one exactly on CPU.
    """

    def __init__(self, seed: int) -> None:
        self.seed = seed

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        L.seed_everything(self.seed * 100_003 + trainer.current_epoch, workers=True, verbose=False)


class LogLines(ProgressBar):
    """Lightning's progress off a terminal: a line every LOG_INTERVAL_S seconds and one per
    epoch, instead of a bar redrawn at every step (which floods CI and SLURM logs)."""

    def __init__(self, interval: float = LOG_INTERVAL_S) -> None:
        super().__init__()
        self.interval = interval
        self.enabled = True
        self._last = 0.0

    def disable(self) -> None:
        self.enabled = False

    def enable(self) -> None:
        self.enabled = True

    def _line(self, trainer, pl_module, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or not (force or now - self._last >= self.interval):
            return
        self._last = now
        shown = {
            k: f"{v:.4g}" if isinstance(v, float) else v
            for k, v in self.get_metrics(trainer, pl_module).items()
            if k != "v_num"
        }
        metrics = ", ".join(f"{k} {v}" for k, v in shown.items())
        print(f"epoch {trainer.current_epoch + 1}/{trainer.max_epochs}: {text} {metrics}".rstrip())

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._line(trainer, pl_module, f"train batch {batch_idx + 1}/{self.total_train_batches}")

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self._line(trainer, pl_module, "done", force=True)


class Throughput(Callback):
    """Training samples per second over the fitted epochs: from each epoch's start to its
    last training batch's end, so loading, collating, forward, backward and the optimiser
    step count, and the epoch-end validation and checkpoints do not. Its counts and
    ``earlier_fit_seconds`` (the wall time of the fit before a resume) travel in last.ckpt,
    so a resumed member reports its whole fit."""

    def __init__(self) -> None:
        self.samples = 0
        self.seconds = 0.0
        self.earlier_fit_seconds = 0.0
        self._start = self._last = 0.0
        self._fit_start = time.perf_counter()

    def on_fit_start(self, trainer, pl_module) -> None:
        self._fit_start = time.perf_counter()

    def state_dict(self) -> dict:
        fit_seconds = self.earlier_fit_seconds + time.perf_counter() - self._fit_start
        return {"samples": self.samples, "seconds": self.seconds, "fit_seconds": fit_seconds}

    def load_state_dict(self, state: dict) -> None:
        self.samples, self.seconds = int(state["samples"]), float(state["seconds"])
        self.earlier_fit_seconds = float(state["fit_seconds"])

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        self._start = self._last = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._last = time.perf_counter()
        self.samples += batch.size

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        self.seconds += self._last - self._start

    @property
    def samples_per_second(self) -> float | None:
        return self.samples / self.seconds if self.seconds > 0 else None


def build_trainer(
    cfg: DictConfig, member_dir: Path, throughput: Throughput, model: L.LightningModule
) -> tuple[L.Trainer, ModelCheckpoint]:
    if (cfg.trainer.get("check_val_every_n_epoch") or 1) > 1:
        # Epochs without validation have no metric to monitor yet: expected, not a problem.
        warnings.filterwarnings("ignore", message=r".*could not find the monitored key")
    checkpoint = ModelCheckpoint(
        dirpath=member_dir / "checkpoints",
        filename="best",
        monitor=cfg.monitor,
        mode="min",
        save_top_k=1,
        enable_version_counter=False,
        save_on_train_epoch_end=True,  # after validation: the epoch is complete when resumed
    )
    # Every epoch's end, for resuming. Not ModelCheckpoint(save_last=True): since Lightning
    # 2.6 that writes last.ckpt only when the monitored metric improves, so a run killed
    # after its best epoch would redo every later epoch.
    latest = ModelCheckpoint(
        dirpath=member_dir / "checkpoints",
        filename="last",
        monitor=None,
        save_top_k=1,
        enable_version_counter=False,
        save_on_train_epoch_end=True,
    )
    callbacks = [checkpoint, latest, EpochSeed(cfg.seed), throughput]
    callbacks += [
        build(extra, f"extra_callbacks[{i}]") for i, extra in enumerate(cfg.extra_callbacks)
    ]
    if cfg.trainer.enable_progress_bar and not on_terminal():
        callbacks.append(LogLines())  # replaces Lightning's bar (see LogLines)
    trainer_args = OmegaConf.to_container(cfg.trainer, resolve=True)
    if not model.automatic_optimization:  # e.g. the cv floor: nothing to clip
        trainer_args.pop("gradient_clip_val", None)
    try:
        trainer = L.Trainer(
            **trainer_args,
            max_epochs=cfg.model.max_epochs,
            default_root_dir=str(member_dir),
            logger=TensorBoardLogger(
                str(member_dir), name="tb", version="", default_hp_metric=False
            ),
            callbacks=callbacks,
        )
    except (MisconfigurationException, TypeError, ValueError) as error:  # Lightning refusing
        # a trainer.* value or combination (its constructor only checks its arguments)
        raise SettingError(
            f"bad trainer setting: {' '.join(str(error).split())} (fix the trainer.* overrides)"
        ) from error
    return trainer, checkpoint


@torch.no_grad()
def predict_split(model, datamodule, split: str, passes: int, seed: int, device: torch.device):
    """All proposals of one split in the split's order, in global coordinates; each batch is
    seeded on its own (ensemble.inference), so the in-memory predictor reproduces them."""
    model.eval().to(device)
    tokens, trajs, probs = [], [], []
    batches = datamodule.predict_dataloader(split)
    for batch in progress_bar(batches, desc=f"proposals {split}", leave=False):
        traj, prob = member_proposals(model, batch.to(device), passes, seed)
        trajs.append(traj.cpu())
        probs.append(prob.cpu())
        tokens.extend(batch.tokens)
    return tokens, torch.cat(trajs).numpy(), torch.cat(probs).numpy()
