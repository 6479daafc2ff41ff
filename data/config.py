"""The data settings: ``SampleSettings`` (what changes a sample) and the schema of the
``data`` config group (configs/data/*.yaml), with types and ranges."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from omegaconf import MISSING

from common.errors import DataError
from common.settings import editable, setting
from data.synthetic.presets import PRESETS


@dataclass(frozen=True)
class SampleSettings:
    """Every setting that changes a sample (all of them enter the cache key)."""

    extent: tuple[float, float, float, float] = (-50.0, 50.0, -20.0, 80.0)  # xmin xmax ymin ymax
    lane_resolution: float = setting(1.0, gt=0)  # m between lane poses
    proximal_radius: float = setting(4.0, gt=0)
    proximal_yaw: float = setting(float(np.pi / 4), gt=0, le=float(np.pi))
    start_radius: float = setting(4.0, gt=0)  # a start node has a pose this close to the target
    start_yaw: float = setting(float(np.pi / 4), gt=0, le=float(np.pi))  # ... heading within this
    visit_radius: float = setting(4.0, gt=0)  # a future step visits the nearest node within this
    agent_lane_radius: float = setting(3.0, gt=0)  # agent-lane edge: a pose this close to it
    cand_forward: float = setting(80.0, gt=0)
    cand_backward: float = setting(20.0, ge=0)
    cand_agent_radius: float = setting(2.0, gt=0)  # an agent this close to a candidate is along it
    cand_dedup: float = setting(1.0, ge=0)  # candidates closer than this (max pointwise, m) are one

    def __post_init__(self) -> None:
        extent = tuple(float(v) for v in self.extent)
        if len(extent) != 4 or not (extent[0] < extent[1] and extent[2] < extent[3]):
            raise DataError(
                f"data.sample.extent={list(extent)} is not [xmin, xmax, ymin, ymax] with "
                "xmin < xmax and ymin < ymax (metres, agent frame); fix the override"
            )
        object.__setattr__(self, "extent", extent)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["extent"] = list(self.extent)
        return d


SampleConfig = editable(SampleSettings, "SampleConfig")


@dataclass
class SyntheticConfig:
    preset: str = setting("demo", choices=tuple(PRESETS))
    seed: int = setting(0, ge=0, lt=2**32)


@dataclass
class DataConfig:
    _target_: str = "data.datamodule.NuScenesDataModule"
    _convert_: str = "all"  # the datamodule gets plain dicts and lists
    synthetic: SyntheticConfig | None = None  # generate this world at dataroot when missing
    dataroot: str = setting(
        MISSING,
        help="set data.dataroot to a nuScenes dataroot (the folder holding v1.0-trainval/ and "
        "maps/), or use data=synthetic",
    )
    version: str = "v1.0-trainval"
    cache_root: str = MISSING
    batch_size: int = setting(64, ge=1)  # global; per device = batch_size // world_size
    num_workers: int = setting(2, ge=0)  # DataLoader workers (0: in the training process)
    preprocess_workers: int = setting(2, ge=1)  # processes building the cache (1: in-process)
    flip_prob: float = setting(0.5, ge=0, le=1)
    skip_errors: bool = False
    shard_size: int = setting(256, ge=1)
    pin_memory: bool = False
    progress: bool = True
    sample: SampleConfig = field(default_factory=SampleConfig)
