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
