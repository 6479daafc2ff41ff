"""What predict.py feeds ``trainer.predict`` and how it collects the answer: whole batches per
rank (cut as train.py cuts the proposal files) and a callback that writes one submission."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from lightning.pytorch.callbacks import Callback
from torch.utils.data import DataLoader, Dataset, Sampler

from common.errors import EnsembleError
from data.dataset import collate_scenes


class ShardedBatches(Sampler):
    """Batches of ``batch_size`` consecutive samples; rank r of W takes batches r, r + W, ...

    Every batch is the one a single process would see, so predictions that depend on a
    batch's contents (seeded sampling, MC dropout) do not depend on the number of ranks."""

    def __init__(self, count: int, batch_size: int, rank: int = 0, world_size: int = 1):
        starts = range(0, count, batch_size)
        self.batches = [list(range(s, min(s + batch_size, count))) for s in starts]
        self.mine = self.batches[rank::world_size]

    def __iter__(self):
        return iter(self.mine)

    def __len__(self) -> int:
        return len(self.mine)


class _TokenScenes(Dataset):
    """Samples read from the dataroot by token (data.scene_reader.SceneReader), not from a cache."""

    def __init__(self, reader, tokens: list[str]):
        from data.sample_decode import record_to_sample

        self.tokens, self.samples = list(tokens), []
        for token in tokens:  # read up front: a bad token fails before any forward
            rec = reader.record(token)
            table = reader.maps[rec["map_name"]]
            self.samples.append(record_to_sample(rec, table, reader.settings))

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int):
        return self.samples[i]


def predict_loader(
    datamodule,
    split: str,
    tokens: list[str] | None,
    batch_size: int,
    rank: int = 0,
    world_size: int = 1,
) -> DataLoader:
    """The split's cached samples in targets order, or ``tokens`` read through the devkit."""
    if tokens is None:
        dataset = datamodule.dataset(split)
    else:
        from data.scene_reader import SceneReader

        if len(set(tokens)) != len(tokens):
            raise EnsembleError("tokens names a target twice: list each token once")
        reader = SceneReader(datamodule.dataroot, datamodule.version, datamodule.settings)
        dataset = _TokenScenes(reader, list(tokens))
    if len(dataset) == 0:
        raise EnsembleError(f"nothing to predict: split {split!r} has no targets")
    return DataLoader(
        dataset,
        batch_sampler=ShardedBatches(len(dataset), batch_size, rank, world_size),
        collate_fn=collate_scenes,
        num_workers=0,
    )


class SubmissionWriter(Callback):
    """Collects every rank's selections; rank 0 writes the devkit submission JSON (temp name,
    then renamed) in the loader's token order once all ranks are done."""

    def __init__(self, path: str | Path, order: list[str]):
        self.path = Path(path)
        self.order = list(order)
        self.count = 0
        self.traj: np.ndarray | None = None  # rank 0, once written: [A, k, T, 2] global
        self.prob: np.ndarray | None = None  # [A, k], in ``order``
        self._parts: list[tuple[list[str], np.ndarray, np.ndarray]] = []

    def on_predict_epoch_start(self, trainer, pl_module) -> None:
        self._parts = []

    def on_predict_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dl_idx=0):
        sel = outputs.selection
        self._parts.append(
            (list(outputs.tokens), sel.traj.double().cpu().numpy(), sel.prob.double().cpu().numpy())
        )

    def on_predict_epoch_end(self, trainer, pl_module) -> None:
        parts = self._parts
        if trainer.world_size > 1:
            gathered: list = [None] * trainer.world_size
            torch.distributed.all_gather_object(gathered, parts)
            parts = [part for rank in gathered for part in rank]
        if not trainer.is_global_zero:
            return
        from metrics.submission import write_submission

        tokens = [t for part in parts for t in part[0]]
        traj = np.concatenate([part[1] for part in parts])
        prob = np.concatenate([part[2] for part in parts])
        where = {token: i for i, token in enumerate(tokens)}  # ranks interleave batches
        index = np.array([where[t] for t in self.order])
        self.traj, self.prob = traj[index], prob[index]
        write_submission(self.path, self.order, self.traj, self.prob)
        self.count = len(self.order)
