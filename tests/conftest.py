"""Shared fixtures: tiny synthetic worlds generated into tmp dirs."""

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """A tiny synthetic nuScenes dataroot (seconds to generate), shared by the session."""
    from data.synthetic import generate_world

    out = tmp_path_factory.mktemp("world") / "tiny-seed0"
    generate_world(out, preset="tiny", seed=0)
    return out


@pytest.fixture(scope="session")
def tiny_datamodule(tiny_world, tmp_path_factory):
    """A NuScenesDataModule over ``tiny_world`` with every split cached (prepared and set up)."""
    from data.datamodule import NuScenesDataModule

    dm = NuScenesDataModule(
        dataroot=str(tiny_world),
        cache_root=str(tmp_path_factory.mktemp("cache")),
        batch_size=8,
        num_workers=0,
        preprocess_workers=2,
        flip_prob=0.5,
        shard_size=64,
        progress=False,
    )
    dm.prepare_data()
    dm.setup()
    return dm
