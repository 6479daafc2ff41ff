"""The shared LightningDataModule: any nuScenes dataroot (real or synthetic) -> SceneBatch.

train = ``train``, validation = ``train_val``, test = ``val`` (the leaderboard split).
``prepare_data`` (rank 0 only, under Lightning) generates a missing synthetic world and
builds or repairs the caches; ``setup`` on every rank loads them, checking every file once.
"""

from __future__ import annotations

import gc
import logging
import os
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader

from common.errors import DataError
from data import devkit
from data.augment import EpochSampler, RandomFlip
from data.cache.build import build_split
from data.cache.format import cache_key
from data.cache.maps import read_maps
from data.cache.verify import load_split
from data.cache.workers import DevkitContext
from data.config import SampleSettings
from data.dataset import CachedSplit, collate_scenes
from data.lane_graph import MapTable

log = logging.getLogger(__name__)

STAGE_SPLITS = {"train": "train", "val": "train_val", "test": "val"}


def freeze_inherited_heap(_worker_id: int) -> None:
    """Move the objects a DataLoader worker inherits out of the GC's sight: the cyclic
    collector otherwise rescans them while samples are built (~30% of load time)."""
    gc.freeze()


class NuScenesDataModule(L.LightningDataModule):
    """Settings as in configs/data/*.yaml (their ranges: ``data.config.DataConfig``)."""

    def __init__(
        self,
        dataroot: str,
        version: str = "v1.0-trainval",
        cache_root: str = "artifacts/cache",
        batch_size: int = 64,
        num_workers: int = 0,
        preprocess_workers: int = 2,
        flip_prob: float = 0.5,
        skip_errors: bool = False,
        synthetic: dict | None = None,
        sample: dict | None = None,
        shard_size: int = 256,
        pin_memory: bool = False,
        progress: bool = True,
    ):
        super().__init__()
        self.dataroot = Path(dataroot).expanduser()
        self.version = version
        self.cache_root = Path(cache_root).expanduser()
        self.batch_size = batch_size  # global: divided by the world size under DDP
        self.num_workers = num_workers
        self.preprocess_workers = preprocess_workers
        self.flip_prob = flip_prob
        self.skip_errors = skip_errors
        self.synthetic = synthetic
        self.settings = SampleSettings(**(sample or {}))
        self.shard_size = shard_size
        self.pin_memory = pin_memory
        self.progress = progress
        self._key: str | None = None
        self._maps: dict[str, MapTable] | None = None
        self._datasets: dict[str, CachedSplit] = {}

    # -- where things are --------------------------------------------------------
    @property
    def cache_hash(self) -> str:
        if self._key is None:
            self.ensure_world()
            devkit.check_dataroot(self.dataroot, self.version)
            self._key = cache_key(self.dataroot, self.version, self.settings, self.shard_size)
        return self._key

    @property
    def key_dir(self) -> Path:
        return self.cache_root / self.cache_hash

    def split_dir(self, split: str) -> Path:
        if split not in devkit.SPLITS:
            raise DataError(f"split {split!r} is unknown: use one of {', '.join(devkit.SPLITS)}")
        return self.key_dir / split

    def targets_path(self, split: str) -> Path:
        return self.split_dir(split) / "targets.npz"

    def tokens(self, split: str) -> list[str]:
        """The split's target tokens in cache (and predict-loader) order."""
        self.dataset(split)  # builds or repairs the cache when needed
        with np.load(self.targets_path(split), allow_pickle=False) as z:
            return [str(t) for t in z["tokens"]]

    @property
    def per_device_batch_size(self) -> int:
        world = getattr(self.trainer, "world_size", 1) if self.trainer is not None else 1
        if self.batch_size % world:
            log.warning("global batch %d is not divisible by %d devices", self.batch_size, world)
        return max(1, self.batch_size // world)

    # -- building --------------------------------------------------------------------
    def ensure_world(self) -> None:
        if self.dataroot.exists() or not self.synthetic:
            return
        from data.synthetic import generate_world

        log.info("generating synthetic world %s at %s", self.synthetic, self.dataroot)
        generate_world(self.dataroot, **self.synthetic)

    def build_cache(self, split: str, context: DevkitContext | None = None) -> dict:
        """Build (or repair, or just verify) the cache of ``split``; returns its manifest."""
        manifest = build_split(
            self.dataroot,
            self.version,
            split,
            self.key_dir,
            self.settings,
            shard_size=self.shard_size,
            workers=self.preprocess_workers,
            skip_errors=self.skip_errors,
            progress=self.progress,
            context=context,
        )
        if manifest["counts"]["skipped"] and not self.skip_errors:
            first = manifest["skipped"][0]
            raise DataError(
                f"cache {self.split_dir(split)} skipped {manifest['counts']['skipped']} samples "
                f"(e.g. {first['token']}: {first['reason']}) but skip_errors is false: "
                "set data.skip_errors=true to accept them"
            )
        return manifest

    def prepare_data(self) -> None:
        self.ensure_world()
        self.build_all(devkit.SPLITS)

    def build_all(self, splits) -> list[dict]:
        """Build several splits, loading the devkit tables once."""
        with self.devkit_context() as context:
            return [self.build_cache(split, context) for split in splits]

    def devkit_context(self) -> DevkitContext:
        """A context sharing the worker pool and devkit tables across ``build_cache`` calls."""
        root = devkit.check_dataroot(self.dataroot, self.version)
        return DevkitContext(
            root, self.version, self.key_dir, self.settings, self.preprocess_workers
        )

    def setup(self, stage: str | None = None) -> None:
        stages = {"fit": ["train", "val"], "validate": ["val"], "test": ["test"]}.get(
            stage or "", list(STAGE_SPLITS)
        )
        for s in stages:
            self.dataset(STAGE_SPLITS[s])

    def dataset(self, split: str) -> CachedSplit:
        """The split's samples; a missing or corrupt cache file is rebuilt (with a warning)."""
        if split not in self._datasets:
            state = load_split(self.split_dir(split))
            if not state.complete or self._maps is None:
                maps, bad = read_maps(self.key_dir)
                if not state.complete or bad:
                    self.build_cache(split)
                    state = load_split(self.split_dir(split))
                    maps, bad = read_maps(self.key_dir)
                if not state.complete or bad:
                    raise DataError(
                        f"cache {self.split_dir(split)} changed while it was loaded: rerun "
                        "python -m data.preprocess"
                    )
                self._maps = maps
            self._datasets[split] = CachedSplit(
                self.split_dir(split), state.manifest, state.shards, self._maps
            )
        return self._datasets[split]

    # -- loaders -----------------------------------------------------------------
    def _loader(self, split: str, train: bool = False) -> DataLoader:
        dataset = self.dataset(split)
        sampler = None
        seed = int(os.environ.get("PL_GLOBAL_SEED", 0))  # set by L.seed_everything
        if train:  # shuffled and flipped per (seed, epoch): resumable runs repeat them
            sampler = EpochSampler(len(dataset), self.flip_prob, seed, self._current_epoch)
            dataset = RandomFlip(dataset, self.flip_prob)
        # Its own generator: each iterator draws a base seed (for workers), and from the
        # global RNG that draw would shift the epoch's training draws (PGP's traversals,
        # dropout) by whether Lightning made the iterator before the epoch's reseed (a
        # run's first epoch, a resumed run's) or after it (every later epoch).
        return DataLoader(
            dataset,
            batch_size=self.per_device_batch_size,
            sampler=sampler,
            shuffle=False,
            num_workers=self.num_workers,
            collate_fn=collate_scenes,
            pin_memory=self.pin_memory,
            persistent_workers=self.num_workers > 0,
            generator=torch.Generator().manual_seed(seed),
            worker_init_fn=freeze_inherited_heap if self.num_workers > 0 else None,
        )

    def _current_epoch(self) -> int:
        return self.trainer.current_epoch if self.trainer is not None else 0

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("train_val")

    def test_dataloader(self) -> DataLoader:
        return self._loader("val")

    def predict_dataloader(self, split: str = "val") -> DataLoader:
        """Ordered, unflipped: batch order is the order of ``targets_path(split)``."""
        return self._loader(split)
