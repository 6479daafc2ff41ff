"""A cached split as a torch Dataset of SceneSamples, and the collate to SceneBatch."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from data.batch import SceneBatch, SceneSample
from data.cache.format import unpack_record
from data.config import SampleSettings
from data.lane_graph import MapTable
from data.sample_decode import record_to_sample

# Built samples, per process and per cached split (keyed by its folder and shard checksums):
# building one (lanes into the agent frame, vectors, labels) costs ~3 ms, more than a
# training step spends on it, and every epoch, and every member of a multirun, asks for
# the same samples again. A few splits are kept (~50 KB a demo sample).
_BUILT: OrderedDict[tuple, dict] = OrderedDict()
_BUILT_SPLITS = 4


def _built_samples(key: tuple) -> dict:
    memo = _BUILT.pop(key, None)
    _BUILT[key] = {} if memo is None else memo
    while len(_BUILT) > _BUILT_SPLITS:
        _BUILT.popitem(last=False)
    return _BUILT[key]


class CachedSplit(Dataset):
    """All shards of one split held in memory (compact arrays), as ``verify.load_split``
    read and checked them; samples are decoded on first access and memoised."""

    def __init__(
        self,
        split_dir: Path,
        manifest: dict,
        shards: list[dict[str, np.ndarray]],
        maps: dict[str, MapTable],
    ):
        self.split_dir = Path(split_dir)
        self.manifest = manifest
        self.settings = SampleSettings(**manifest["settings"])
        self.maps = maps
        self.shards = shards
        self.index: list[tuple[int, int]] = [
            (k, i) for k, entry in enumerate(manifest["shards"]) for i in range(entry["count"])
        ]
        shas = tuple(entry["sha256"] for entry in manifest["shards"])
        self._built = _built_samples((str(self.split_dir.resolve()), shas))

    def __len__(self) -> int:
        return len(self.index)

    def record(self, i: int) -> dict:
        k, j = self.index[i]
        return unpack_record(self.shards[k], j)

    def __getitem__(self, i: int) -> SceneSample:
        """The sample, built once per process and shared (samples are read-only)."""
        sample = self._built.get(i)
        if sample is None:
            rec = self.record(i)
            sample = record_to_sample(rec, self.maps[rec["map_name"]], self.settings)
            self._built[i] = sample
        return sample


def collate_scenes(samples: list[SceneSample]) -> SceneBatch:
    """The DataLoader's collate: samples stacked field by field (SceneBatch.collate)."""
    return SceneBatch.collate(samples)
