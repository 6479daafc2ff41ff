"""The lane-graph tables of a cache key: ``<key>/maps/<map>.npz`` and ``maps/manifest.json``
(map name -> sha256). Shared by every split of the key."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from common.errors import DataError
from common.locks import LOCK_FILE, FolderLock
from data import devkit
from data.cache.format import read_verified_npz, sha256_file, write_json
from data.config import SampleSettings
from data.lane_graph import MapTable, build_map_table

log = logging.getLogger(__name__)


def _manifest(key_dir: Path) -> dict[str, str] | None:
    path = key_dir / "maps" / "manifest.json"
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def read_maps(key_dir: Path) -> tuple[dict[str, MapTable], list[str]]:
    """(tables that pass their checksum, names that are missing or fail it; ["*"] when the
    maps manifest itself is missing). Each file is read and hashed once."""
    manifest = _manifest(key_dir)
    if manifest is None:
        return {}, ["*"]
    tables, bad = {}, []
    for name, sha in manifest.items():
        arrays = read_verified_npz(key_dir / "maps" / f"{name}.npz", sha)
        if arrays is None:
            bad.append(name)
        else:
            tables[name] = MapTable.from_arrays(arrays)
    return tables, bad


def bad_maps(key_dir: Path) -> list[str]:
    """Names of map tables that are missing or fail their checksum (["*"]: no manifest);
    hashes each file once, loads nothing."""
    manifest = _manifest(key_dir)
    if manifest is None:
        return ["*"]
    return [
        name
        for name, sha in manifest.items()
        if not (key_dir / "maps" / f"{name}.npz").is_file()
        or sha256_file(key_dir / "maps" / f"{name}.npz") != sha
    ]


def build_table(dataroot: Path, map_name: str, settings: SampleSettings) -> MapTable:
    """The lane-graph table of one map, from the devkit's map expansion."""
    return build_map_table(
        devkit.load_map(dataroot, map_name),
        resolution=settings.lane_resolution,
        proximal_radius=settings.proximal_radius,
        proximal_yaw=settings.proximal_yaw,
    )


def ensure_maps(
    key_dir: Path, dataroot: Path, map_names: list[str], settings: SampleSettings
) -> dict[str, MapTable]:
    """The tables of ``map_names``, loaded, or built from the map expansion (and recorded).

    Under the key's maps lock (``maps/.lock``): runs building two splits of one key share
    these tables and their manifest, which one run at a time reads, extends and rewrites."""
    mdir = key_dir / "maps"
    mdir.mkdir(parents=True, exist_ok=True)
    with FolderLock(mdir / LOCK_FILE) as lock:
        lock.wait(lambda holder: log.warning(BUSY, mdir, holder))
        return _ensure_maps(mdir, dataroot, map_names, settings)


BUSY = "map tables %s are being built by %s: waiting for them"


def _ensure_maps(mdir: Path, dataroot: Path, map_names: list[str], settings) -> dict:
    manifest = _manifest(mdir.parent) or {}
    tables = {}
    for name in sorted(set(map_names)):
        path = mdir / f"{name}.npz"
        if name in manifest and path.is_file():
            arrays = read_verified_npz(path, manifest[name])
            if arrays is not None:
                tables[name] = MapTable.from_arrays(arrays)
                continue
            log.warning("map table %s failed its checksum: rebuilding it", path)
        table = build_table(dataroot, name, settings)
        table.save(path)
        manifest[name] = sha256_file(path)
        write_json(mdir / "manifest.json", manifest)
        tables[name] = table
    return tables


def require_maps(key_dir: Path) -> dict[str, MapTable]:
    """Every table of the key, verified; a missing or corrupt one names the fix."""
    tables, bad = read_maps(key_dir)
    if bad == ["*"]:
        raise DataError(
            f"{key_dir / 'maps' / 'manifest.json'} is missing: run python -m data.preprocess "
            "to build the cache"
        )
    if bad:
        raise DataError(
            f"map table {key_dir / 'maps' / bad[0]}.npz is corrupt: delete {key_dir / 'maps'} "
            "and rerun preprocessing"
        )
    return tables
