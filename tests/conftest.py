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


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small tensors: one thread avoids thread hand-off costs on the shared 2-core box.
    Modules opt in with `pytestmark = pytest.mark.usefixtures("one_torch_thread")`."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
