"""Is a split's cache complete and intact? Each file is read and hashed once per check.

A split is complete when its ``manifest.json`` (written last) is readable and every shard
and the targets file match the sha256 the manifest records.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data.cache.format import read_verified_npz, sha256_file

log = logging.getLogger(__name__)


@dataclass
class SplitState:
    """What a check found: the manifest (None: unfinished or unreadable), the indices of
    bad shards, whether the targets file is intact, and (``load_split``) the shard arrays."""

    manifest: dict | None
    bad_shards: list[int] = field(default_factory=list)
    targets_ok: bool = False
    shards: list[dict[str, np.ndarray]] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return self.manifest is not None and not self.bad_shards and self.targets_ok


def read_manifest(split_dir: Path) -> dict | None:
    path = split_dir / "manifest.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        log.warning("cache manifest %s is corrupt: rebuilding the split", path)
        return None


def _targets_ok(split_dir: Path, manifest: dict) -> bool:
    path = split_dir / manifest["targets"]["file"]
    return path.is_file() and sha256_file(path) == manifest["targets"]["sha256"]


def verify_split(split_dir: Path) -> tuple[dict | None, list[int], bool]:
    """(manifest, indices of bad shards, targets ok): hashes every file, keeps nothing."""
    manifest = read_manifest(split_dir)
    if manifest is None:
        return None, [], False
    bad = [
        s["index"]
        for s in manifest["shards"]
        if not (split_dir / s["file"]).is_file()
        or sha256_file(split_dir / s["file"]) != s["sha256"]
    ]
    return manifest, bad, _targets_ok(split_dir, manifest)


def load_split(split_dir: Path) -> SplitState:
    """The split's state with the arrays of every intact shard, in manifest order."""
    manifest = read_manifest(split_dir)
    if manifest is None:
        return SplitState(None)
    state = SplitState(manifest, targets_ok=_targets_ok(split_dir, manifest))
    for entry in manifest["shards"]:
        arrays = read_verified_npz(split_dir / entry["file"], entry["sha256"])
        if arrays is None:
            state.bad_shards.append(entry["index"])
        else:
            state.shards.append(arrays)
    return state
