"""A signed distance field of each map's drivable area, for risks that penalise leaving it.

The drivable area is the devkit's own: ``NuScenesMap.get_map_mask`` over the
``drivable_area`` layer (the layer ``OffRoadRate`` rasterises), here at a coarser
resolution over the area's bounding box plus a margin. The field is in metres, negative
on the drivable area and positive off it (distance to the nearest cell of the other
kind, measured between cell centres).
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from common.errors import MetricsError
from metrics.offroad import _mask_key

DEFAULT_RESOLUTION = 0.5  # metres per cell
DEFAULT_MARGIN = 50.0  # metres of off-road border around the drivable area


@dataclass(frozen=True)
class DrivableField:
    """sdf [H, W] float32 metres; cell (i, j) is centred at origin + (j + 0.5, i + 0.5) * resolution
    in global (x, y)."""

    sdf: np.ndarray
    origin: tuple[float, float]
    resolution: float

    def sample(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear samples [...] at global points xy [..., 2]; outside the grid the edge value
        (at least `margin` metres off-road) is used."""
        u = (xy[..., 0] - self.origin[0]) / self.resolution - 0.5
        v = (xy[..., 1] - self.origin[1]) / self.resolution - 0.5
        h, w = self.sdf.shape
        u = np.clip(u, 0.0, w - 1.0)
        v = np.clip(v, 0.0, h - 1.0)
        j0 = np.minimum(np.floor(u).astype(np.int64), w - 2)
        i0 = np.minimum(np.floor(v).astype(np.int64), h - 2)
        fu, fv = u - j0, v - i0
        s = self.sdf
        top = s[i0, j0] * (1 - fu) + s[i0, j0 + 1] * fu
        bottom = s[i0 + 1, j0] * (1 - fu) + s[i0 + 1, j0 + 1] * fu
        return top * (1 - fv) + bottom * fv


_FIELDS: dict[tuple, DrivableField] = {}
_LOCK = threading.Lock()


def drivable_field(
    dataroot: str | os.PathLike,
    map_name: str,
    resolution: float = DEFAULT_RESOLUTION,
    margin: float = DEFAULT_MARGIN,
) -> DrivableField:
    """The drivable-area SDF of ``map_name`` under ``dataroot`` (built once per process)."""
    if not resolution > 0 or not margin >= 0:
        raise MetricsError(
            f"drivable_field: resolution must be > 0 and margin >= 0, got {resolution}, {margin}"
        )
    key = (*_mask_key(dataroot, map_name), float(resolution), float(margin))
    with _LOCK:
        if key not in _FIELDS:
            _FIELDS[key] = _build(Path(key[0]), map_name, resolution, margin)
        return _FIELDS[key]


def _build(root: Path, map_name: str, resolution: float, margin: float) -> DrivableField:
    from nuscenes.map_expansion.map_api import NuScenesMap

    nusc_map = NuScenesMap(dataroot=str(root), map_name=map_name)
    tokens = [t for area in nusc_map.drivable_area for t in area["polygon_tokens"]]
    if not tokens:  # a map with no drivable area: everything is off-road, by the margin
        sdf = np.full((2, 2), float(margin) + resolution, dtype=np.float32)
        return DrivableField(sdf=sdf, origin=(0.0, 0.0), resolution=float(resolution))
    bounds = np.array([nusc_map.extract_polygon(t).bounds for t in tokens])
    x0, y0 = bounds[:, 0].min() - margin, bounds[:, 1].min() - margin
    x1, y1 = bounds[:, 2].max() + margin, bounds[:, 3].max() + margin
    width = int(np.ceil((x1 - x0) / resolution))
    height = int(np.ceil((y1 - y0) / resolution))
    x1, y1 = x0 + width * resolution, y0 + height * resolution
    box = ((x0 + x1) / 2, (y0 + y1) / 2, y1 - y0, x1 - x0)  # the devkit's [xc, yc, h, w]
    mask = nusc_map.get_map_mask(box, 0, layer_names=["drivable_area"], canvas_size=(height, width))
    drivable = mask[0] > 0
    # Distance from each off-road cell to the nearest drivable one, and vice versa.
    outside = ndimage.distance_transform_edt(~drivable) * resolution
    inside = ndimage.distance_transform_edt(drivable) * resolution
    sdf = np.where(drivable, -inside, outside).astype(np.float32)
    return DrivableField(sdf=sdf, origin=(float(x0), float(y0)), resolution=float(resolution))


def clear_field_cache() -> None:
    with _LOCK:
        _FIELDS.clear()
