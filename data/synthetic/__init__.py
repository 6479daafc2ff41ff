"""Synthetic nuScenes worlds: roads, traffic and oracle futures in the real nuScenes format."""

from common.errors import WorldError
from data.synthetic.presets import PRESETS, Preset
from data.synthetic.world import ensure_world, generate_world

__all__ = ["PRESETS", "Preset", "WorldError", "ensure_world", "generate_world"]
