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


TINY_DATA = (
    "data.synthetic.preset=tiny",
    "data.num_workers=0",
    "data.preprocess_workers=1",
    "data.batch_size=16",
    "data.progress=false",
)
TINY_MEMBERS = (("lapred", "deterministic"), ("pgp", "deterministic"), ("lapred", "dropout"))


@pytest.fixture(scope="session")
def trained_root(tmp_path_factory):
    """A paths.root holding TINY_MEMBERS (seed 0), each trained for 1 epoch on the tiny world
    with its val and train_val proposal files: real checkpoints for the predictor and the
    experiments that need a map (about 30 s)."""
    from hydra import compose, initialize_config_dir

    import train

    root = tmp_path_factory.mktemp("trained")
    configs = Path(__file__).resolve().parents[1] / "configs"
    for model, variant in TINY_MEMBERS:
        overrides = [f"paths.root={root}", *TINY_DATA, f"model={model}", f"variant={variant}"]
        overrides += ["seed=0", "model.max_epochs=1", "trainer.enable_progress_bar=false"]
        with initialize_config_dir(config_dir=str(configs), version_base="1.3"):
            train.train_member(compose("train", overrides=overrides))
    return root
