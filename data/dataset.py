"""A cached split as a torch Dataset of HeteroData samples, and the collate to SceneBatch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from torch.utils.data import Dataset
from torch_geometric.data import Batch

from data.batch import SceneBatch
from data.cache.format import unpack_record
from data.config import SampleSettings
from data.lane_graph import MapTable
from data.scene import record_to_hetero


class CachedSplit(Dataset):
    """All shards of one split held in memory (compact arrays), as ``verify.load_split``
    read and checked them; samples are decoded on access."""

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

    def __len__(self) -> int:
        return len(self.index)

    def record(self, i: int) -> dict:
        k, j = self.index[i]
        return unpack_record(self.shards[k], j)

    def __getitem__(self, i: int):
        rec = self.record(i)
        return record_to_hetero(rec, self.maps[rec["map_name"]], self.settings)


def collate_scenes(samples) -> SceneBatch:
    """PyG batching (edge indices offset per sample), then the typed view."""
    return SceneBatch.from_hetero(Batch.from_data_list(samples))
