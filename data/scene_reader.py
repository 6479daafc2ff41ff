"""Samples of any devkit-loadable dataroot by token, built in memory with the cache's own
feature code (``DevkitReader`` + ``SampleBuilder`` + ``record_to_sample``): what the
in-memory predictor reads a new scene with."""

from __future__ import annotations

from pathlib import Path

from nuscenes.prediction import PredictHelper

from common.errors import DataError, SampleError
from data import devkit
from data.cache.format import pack_records, unpack_record
from data.cache.maps import build_table
from data.config import SampleSettings
from data.dataset import collate_scenes
from data.features import DevkitReader, SampleBuilder
from data.lane_graph import MapTable
from data.sample_decode import record_to_sample


class SceneReader:
    """``batch(tokens)`` -> the SceneBatch of those ``<instance>_<sample>`` tokens.

    The devkit tables load once, each map's lane graph on first use."""

    def __init__(self, dataroot: str | Path, version: str, settings: dict | SampleSettings):
        self.dataroot = devkit.check_dataroot(dataroot, version)
        self.settings = (
            settings if isinstance(settings, SampleSettings) else SampleSettings(**settings)
        )
        nusc = devkit.load_nuscenes(self.dataroot, version)
        self.reader = DevkitReader(nusc, PredictHelper(nusc), self.settings)
        self.maps: dict[str, MapTable] = {}
        self.builder = SampleBuilder(self.maps, self.settings)

    def record(self, token: str) -> dict:
        """The cache record of ``token`` (as a shard would hold it)."""
        try:
            raw = self.reader.read(token, require_future=False)
        except SampleError as error:
            raise DataError(
                f"{token}: {error.reason} in {self.dataroot}; pass an instance_token and "
                "sample_token of that dataroot"
            ) from None
        if raw["map_name"] not in self.maps:
            self.maps[raw["map_name"]] = build_table(self.dataroot, raw["map_name"], self.settings)
        return unpack_record(pack_records([self.builder.build(raw)]), 0)

    def batch(self, tokens: list[str]):
        samples = []
        for token in tokens:
            rec = self.record(token)
            samples.append(record_to_sample(rec, self.maps[rec["map_name"]], self.settings))
        return collate_scenes(samples)
