"""Off-road rate per agent, as the devkit's ``OffRoadRate`` defines it, loading only maps in use.

The devkit's definition, reproduced exactly:

- each mode is reduced to its distinct points in order of first appearance (exact float
  equality); with more than 3 of them it is replaced by a smoothing cubic spline
  (``splprep(k=3, s=0.1)``) evaluated at 200 evenly spaced parameters, otherwise the
  distinct points themselves are used;
- a point (x, y) in global metres falls on pixel row ``int(10 y)``, column ``int(10 x)``
  (truncation towards zero, so -0.1 < x < 0 still lands on column 0) of the drivable-area
  mask that ``NuScenesMap.get_map_mask`` rasterises for the whole map at 10 px/m;
- a mode is off-road when any point is outside the mask or on a zero pixel;
- the per-agent value is the fraction of its modes (all K, whatever k) that are off-road.

Where the devkit rasterises all four maps on construction (~3 GB, seconds), this builds a
mask only when a map is first asked for and keeps it bit-packed (1/8 of the memory) in a
process-wide cache keyed by dataroot, map name and the map file's size and mtime.
"""

from __future__ import annotations

import os
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy import interpolate

from common.errors import MetricsError

PIXELS_PER_METER = 10
SPLINE_POINTS = 200


@dataclass(frozen=True)
class DrivableMask:
    """The drivable-area raster of one map (rows = 10 y, columns = 10 x), bit-packed in
    row-major order (1/8 of the devkit's uint8 mask; packing the flat array is the fast way)."""

    packed: np.ndarray  # [ceil(rows * cols / 8)] uint8, np.packbits big-endian bit order
    rows: int
    cols: int

    def lookup(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Boolean drivable flag per pixel; row/col must be in bounds."""
        flat = row * self.cols + col
        return ((self.packed[flat >> 3] >> (7 - (flat & 7))) & 1).astype(bool)


_MASKS: dict[tuple, DrivableMask] = {}
_MASKS_LOCK = threading.Lock()
# Off-road verdict per mode (its exact bytes) per mask: scoring the first k of one selection
# for several k, or proposals shared by samplers, fits each spline once.
_VERDICTS: dict[tuple, dict[bytes, bool]] = {}
_MAX_VERDICTS = 2_000_000


def _map_file(dataroot: Path, map_name: str) -> Path:
    return dataroot / "maps" / "expansion" / f"{map_name}.json"


def _mask_key(dataroot: str | os.PathLike, map_name: str) -> tuple:
    """What identifies a mask: the dataroot, the map, and the map file's size and mtime (so a
    regenerated world at the same path is never served a stale mask)."""
    from nuscenes.map_expansion.map_api import locations  # the devkit's list of maps

    if map_name not in locations:
        raise MetricsError(f"map name {map_name!r} is not a nuScenes map; use one of {locations}")
    root = Path(dataroot).resolve()
    path = _map_file(root, map_name)
    if not path.is_file():
        raise MetricsError(
            f"{path}: map expansion file missing; point dataroot at a nuScenes dataroot with maps"
        )
    stat = path.stat()
    return (str(root), map_name, stat.st_size, stat.st_mtime_ns)


def drivable_mask(dataroot: str | os.PathLike, map_name: str) -> DrivableMask:
    """The cached drivable-area mask of ``map_name`` under ``dataroot`` (built on first use)."""
    key = _mask_key(dataroot, map_name)
    with _MASKS_LOCK:
        if key not in _MASKS:
            _MASKS[key] = _rasterise(Path(key[0]), map_name)
        return _MASKS[key]


def clear_mask_cache() -> None:
    """Forget every cached mask and per-mode verdict (frees their memory)."""
    with _MASKS_LOCK:
        _MASKS.clear()
        _VERDICTS.clear()


def _rasterise(root: Path, map_name: str) -> DrivableMask:
    from nuscenes.map_expansion.map_api import NuScenesMap

    # The devkit's own call (OffRoadRate.load_drivable_area_masks), so pixels match exactly.
    nusc_map = NuScenesMap(dataroot=str(root), map_name=map_name)
    mask = nusc_map.get_map_mask(
        patch_box=None, patch_angle=0, layer_names=["drivable_area"], canvas_size=None
    )[0]
    rows, cols = mask.shape
    # packbits counts any non-zero byte as set, as the devkit's truth test does.
    return DrivableMask(packed=np.packbits(mask.reshape(-1)), rows=rows, cols=cols)


def _distinct_points(modes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per mode [N, T, 2]: a mask [N, T] of points seen for the first time, and their count."""
    same = (modes[:, :, None, :] == modes[:, None, :, :]).all(-1)  # [N, T, T]
    earlier = np.tril(np.ones(same.shape[1:], dtype=bool), k=-1)  # j < i
    first = ~(same & earlier).any(-1)
    return first, first.sum(-1)


def resample_modes(modes: np.ndarray) -> np.ndarray:
    """The devkit's points for each mode [N, T, 2] -> [N, P, 2] (P = 200, or T when no mode has
    more than 3 distinct points); short modes are padded by repeating their first point, which
    leaves "every point drivable" unchanged."""
    n, t = modes.shape[:2]
    first, count = _distinct_points(modes)
    width = SPLINE_POINTS if (count > 3).any() else t
    out = np.repeat(modes[:, :1], width, axis=1)
    parameters = np.linspace(0, 1, SPLINE_POINTS)
    with warnings.catch_warnings():
        # FITPACK warns when s=0.1 is not met within 20 iterations; the devkit uses the
        # spline regardless, and so do we.
        warnings.simplefilter("ignore", RuntimeWarning)
        for i in np.flatnonzero(count > 3):  # FITPACK fits one curve per call
            points = modes[i][first[i]]
            knots, _ = interpolate.splprep([points[:, 0], points[:, 1]], k=3, s=0.1)
            out[i] = np.stack(interpolate.splev(parameters, knots), axis=-1)
    few = np.flatnonzero(count <= 3)
    if len(few):
        # Distinct points first (stable order), the padding after them.
        n_take = min(3, t)
        order = np.argsort(~first[few], axis=1, kind="stable")[:, :n_take]
        picked = np.take_along_axis(modes[few], order[..., None], axis=1)
        keep = np.arange(n_take)[None, :] < count[few, None]
        out[few, :n_take] = np.where(keep[..., None], picked, modes[few, :1])
    return out


def offroad_modes(points: np.ndarray, mask: DrivableMask) -> np.ndarray:
    """Per mode [N, P, 2] global metres -> off-road flag [N]."""
    # astype(int) truncates towards zero, exactly as the devkit's indexing does.
    row = (points[..., 1] * PIXELS_PER_METER).astype(np.int64)
    col = (points[..., 0] * PIXELS_PER_METER).astype(np.int64)
    inside = (row >= 0) & (row < mask.rows) & (col >= 0) & (col < mask.cols)
    drivable = np.zeros(row.shape, dtype=bool)
    drivable[inside] = mask.lookup(row[inside], col[inside])
    return ~drivable.all(-1)


def offroad_rate(pred_global, map_names: list[str], dataroot: str | os.PathLike) -> torch.Tensor:
    """Per-agent off-road rate [A] of ``pred_global [A, K, T, 2]`` (global metres, numpy or
    torch) on the maps ``map_names [A]`` of ``dataroot``; torch result on ``pred``'s device,
    in its floating dtype (float64 for numpy input)."""
    device = pred_global.device if isinstance(pred_global, torch.Tensor) else torch.device("cpu")
    if isinstance(pred_global, torch.Tensor):
        dtype = pred_global.dtype if pred_global.is_floating_point() else torch.float64
        pred = pred_global.detach().to("cpu", torch.float64).numpy()
    else:
        dtype = torch.float64
        pred = np.asarray(pred_global, dtype=np.float64)
    if pred.ndim != 4 or pred.shape[-1] != 2 or pred.shape[1] < 1 or pred.shape[2] < 1:
        raise MetricsError(f"pred_global must be [A, K>=1, T>=1, 2]; got shape {pred.shape}")
    a, n_modes = pred.shape[:2]
    if len(map_names) != a:
        raise MetricsError(f"map_names has {len(map_names)} entries for {a} agents; give one each")
    if not np.isfinite(pred).all():
        bad = int(np.flatnonzero(~np.isfinite(pred).reshape(a, -1).all(-1))[0])
        raise MetricsError(f"pred_global[{bad}] has non-finite coordinates; fix the predictions")

    names = np.asarray(map_names)
    offroad = np.zeros((a, n_modes), dtype=bool)
    for name in np.unique(names):
        agents = np.flatnonzero(names == name)
        modes = np.ascontiguousarray(pred[agents].reshape(-1, *pred.shape[2:]))
        offroad[agents] = _offroad_memoised(modes, dataroot, str(name)).reshape(-1, n_modes)
    rate = offroad.sum(-1) / n_modes
    return torch.from_numpy(rate).to(device=device, dtype=dtype)


def _offroad_memoised(modes: np.ndarray, dataroot, map_name: str) -> np.ndarray:
    """offroad_modes(resample_modes(modes)) for modes [N, T, 2], reusing earlier verdicts."""
    key = _mask_key(dataroot, map_name)
    mask = drivable_mask(dataroot, map_name)
    with _MASKS_LOCK:
        verdicts = _VERDICTS.setdefault(key, {})
        if len(verdicts) > _MAX_VERDICTS:
            verdicts.clear()
    raw = modes.tobytes()
    size = modes[0].nbytes if len(modes) else 0
    keys = [raw[i * size : (i + 1) * size] for i in range(len(modes))]
    known = [verdicts.get(k) for k in keys]
    todo = np.array([v is None for v in known], dtype=bool)
    out = np.array([bool(v) for v in known], dtype=bool)
    if todo.any():
        out[todo] = offroad_modes(resample_modes(modes[todo]), mask)
        verdicts.update(zip((k for k, t in zip(keys, todo) if t), out[todo].tolist()))
    return out
