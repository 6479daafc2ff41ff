"""World sizes: how many maps, how big, how many scenes and targets per split."""

from __future__ import annotations

from dataclasses import dataclass

# Official map names and canvas sizes [width, height] in metres (nuscenes-devkit map_api).
CANVAS = {
    "boston-seaport": (2979.5, 2118.1),
    "singapore-onenorth": (1585.6, 2025.0),
    "singapore-hollandvillage": (2808.3, 2922.9),
    "singapore-queenstown": (3228.6, 3687.1),
}


@dataclass(frozen=True)
class Preset:
    name: str
    maps: tuple[str, ...]  # locations that get a street network (others: empty placeholders)
    min_extent_m: float  # each used map spans at least this much in x and y
    block_m: tuple[float, float]  # range of distances between neighbouring intersections
    scenes: dict[str, int]  # scenes per prediction split
    targets_per_scene: dict[str, int]  # prediction targets (instance, sample) per scene
    vehicles: int  # moving vehicles spawned per scene
    parked: int  # parked vehicles per scene (in car parks)
    pedestrians: int  # pedestrians per scene
    spawn_radius_m: float  # vehicles start on lanes within this radius of the scene centre
    target_radius_m: float  # targets are within this radius of the scene's central junction
    oracle_futures: int = 64


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny",
        maps=("boston-seaport",),
        min_extent_m=250.0,
        block_m=(70.0, 100.0),
        scenes={"train": 2, "train_val": 1, "val": 1},
        targets_per_scene={"train": 34, "train_val": 24, "val": 24},
        vehicles=16,
        parked=3,
        pedestrians=4,
        spawn_radius_m=200.0,
        target_radius_m=80.0,
    ),
    "demo": Preset(
        name="demo",
        maps=("boston-seaport", "singapore-onenorth"),
        min_extent_m=500.0,
        block_m=(70.0, 110.0),
        scenes={"train": 50, "train_val": 14, "val": 14},
        targets_per_scene={"train": 60, "train_val": 58, "val": 58},
        vehicles=30,
        parked=6,
        pedestrians=8,
        spawn_radius_m=220.0,
        target_radius_m=80.0,
    ),
    "full": Preset(
        name="full",
        maps=tuple(CANVAS),
        min_extent_m=1050.0,
        block_m=(70.0, 120.0),
        scenes={"train": 500, "train_val": 200, "val": 150},
        targets_per_scene={"train": 66, "train_val": 44, "val": 62},
        vehicles=32,
        parked=4,
        pedestrians=6,
        spawn_radius_m=240.0,
        target_radius_m=100.0,
    ),
}
