"""Small pieces shared by tests (importable as ``tests.helpers`` from subprocesses too)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import lightning as L

REPO = Path(__file__).resolve().parents[1]


class KillMidEpoch(L.Callback):
    """SIGKILL the training process at (epoch, batch): an interrupted run, mid-epoch."""

    def __init__(self, epoch: int, batch: int) -> None:
        self.epoch = epoch
        self.batch = batch

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if trainer.current_epoch >= self.epoch and batch_idx >= self.batch:
            os.kill(os.getpid(), signal.SIGKILL)


def run_cli(*args: str, cwd: Path = REPO, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run one of the project's commands (``train.py ...``, ``-m data.synthetic ...``)."""
    env = {k: v for k, v in os.environ.items() if k != "MBRM_FULL_ERROR"}
    env["PYTHONPATH"] = str(REPO)
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )
