"""One member's fit, timed per epoch, with the code of any checkout (this one or an older one).

    python bench/fit_driver.py --checkout DIR --family pgp --root ROOT --epochs 3 --out r.json

Run by bench/bench_training.py in a process of its own, once per checkout, family and repeat.
It imports only what every checkout of the project has (train.py's config, demo.py's
member_overrides, training.build_trainer, common.settings.build), so the old code is timed
as it trains in its own `make demo`: its demo settings, its trainer and callbacks, one torch
thread. An epoch is timed from its start to its last training batch's end (loading,
collating, forward, backward, optimiser step; the epoch-end validation and checkpoints are
not). Nothing is predicted: this is the fit.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkout", type=Path, required=True)
    parser.add_argument("--family", required=True)
    parser.add_argument("--root", type=Path, required=True, help="paths.root with the world")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    checkout = args.checkout.resolve()
    sys.path.insert(0, str(checkout))
    os.chdir(checkout)

    import lightning as L
    import torch
    from hydra import compose, initialize_config_dir

    import demo
    import train
    from common.settings import build

    try:  # this checkout's name for train.py's Lightning side; older checkouts: training.py
        from trainer import Throughput, build_trainer
    except ImportError:
        from training import Throughput, build_trainer

    torch.set_num_threads(1)
    epochs: list[dict] = []

    class EpochClock(L.Callback):
        def on_train_epoch_start(self, trainer, pl_module) -> None:
            self.start = self.last = time.perf_counter()
            self.samples = 0

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            self.last = time.perf_counter()
            self.samples += batch.size

        def on_train_epoch_end(self, trainer, pl_module) -> None:
            epochs.append({"seconds": self.last - self.start, "samples": self.samples})

    with tempfile.TemporaryDirectory(prefix="bench-fit-") as member_dir:
        overrides = demo.member_overrides(
            args.root.resolve(), "xy", args.family, 0, "deterministic"
        )
        overrides += [
            f"model.max_epochs={args.epochs}",
            f"member_dir={member_dir}",
            "trainer.enable_progress_bar=false",
        ]
        with initialize_config_dir(config_dir=str(checkout / "configs"), version_base="1.3"):
            cfg = compose("train", overrides=overrides)
        train.check_config(cfg)
        L.seed_everything(0, workers=True, verbose=False)
        model = build(cfg.model.module, "model.module", dropout=0.0)
        datamodule = build(cfg.data, "data")
        datamodule.prepare_data()
        trainer, _ = build_trainer(cfg, Path(member_dir), Throughput(), model)
        trainer.callbacks.insert(0, EpochClock())
        trainer.fit(model, datamodule=datamodule)
    result = {
        "family": args.family,
        "checkout": str(checkout),
        "batch_size": int(datamodule.batch_size),
        "epochs": epochs,
    }
    args.out.write_text(json.dumps(result))


if __name__ == "__main__":
    main()
