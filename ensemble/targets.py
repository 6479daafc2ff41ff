"""The split's ground truth, read from the data cache the members were made from.

``<root>/cache/<data_hash>/<split>/targets.npz``: tokens [A], gt [A, T, 2] global,
pose [A, 3] (x, y, yaw), map_name [A], optional oracle [A, F, T, 2] global;
``manifest.json`` beside it names the dataroot (for off-road and map drawing).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ensemble.errors import EnsembleError


@dataclass
class Targets:
    tokens: list[str]
    gt: np.ndarray  # [A, T, 2] global
    pose: np.ndarray  # [A, 3] x, y, yaw
    map_name: list[str]
    oracle: np.ndarray | None  # [A, F, T, 2] global, synthetic worlds only
    dataroot: Path | None
    path: Path

    def subset(self, index: np.ndarray) -> Targets:
        """The targets of agents ``index`` (e.g. a tuning subsample), same files."""
        return Targets(
            tokens=[self.tokens[i] for i in index],
            gt=self.gt[index],
            pose=self.pose[index],
            map_name=[self.map_name[i] for i in index],
            oracle=None if self.oracle is None else self.oracle[index],
            dataroot=self.dataroot,
            path=self.path,
        )

    @property
    def origin(self) -> np.ndarray:
        """``[A, 2]`` current positions: the offset that makes coordinates target-centred."""
        return self.pose[:, :2].astype(np.float32)


def targets_path(root: str | Path, data_hash: str, split: str) -> Path:
    return Path(root) / "cache" / str(data_hash) / split / "targets.npz"


def load_targets(root: str | Path, data_hash: str, split: str) -> Targets:
    path = targets_path(root, data_hash, split)
    if not path.is_file():
        raise EnsembleError(
            f"targets file {path} is missing: the members were made from data cache "
            f"{data_hash}; re-run preprocessing (python train.py ... rebuilds the cache)"
        )
    _verify_checksum(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise EnsembleError(
            f"{path}: corrupted or truncated targets file ({type(exc).__name__}); delete the "
            "cache folder to rebuild it"
        ) from exc
    for field in ("tokens", "gt", "pose", "map_name"):
        if field not in arrays:
            raise EnsembleError(f"{path}: targets file lacks {field!r}; rebuild the data cache")
    gt = arrays["gt"].astype(np.float32)
    count = len(arrays["tokens"])
    if gt.ndim != 3 or gt.shape[0] != count or gt.shape[-1] != 2:
        raise EnsembleError(f"{path}: gt has shape {gt.shape}, expected [{count}, T, 2]")
    oracle = arrays.get("oracle")
    if oracle is not None:
        oracle = oracle.astype(np.float32)
        if oracle.ndim != 4 or oracle.shape[0] != count or oracle.shape[2:] != gt.shape[1:]:
            raise EnsembleError(
                f"{path}: oracle has shape {oracle.shape}, expected [{count}, F, {gt.shape[1]}, 2]"
            )
    return Targets(
        tokens=[str(t) for t in arrays["tokens"].tolist()],
        gt=gt,
        pose=arrays["pose"].astype(np.float64),
        map_name=[str(m) for m in arrays["map_name"].tolist()],
        oracle=oracle,
        dataroot=_dataroot(path.parent / "manifest.json"),
        path=path,
    )


def _verify_checksum(path: Path) -> None:
    """Compare with the sha256 the cache manifest recorded, when it recorded one."""
    manifest_path = path.parent / "manifest.json"
    try:
        recorded = json.loads(manifest_path.read_text())["targets"]["sha256"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError):
        return
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    if digest.hexdigest() != recorded:
        raise EnsembleError(
            f"{path}: checksum differs from {manifest_path} (corrupted targets file); "
            "re-run preprocessing to rebuild the split"
        )


def _dataroot(manifest_path: Path) -> Path | None:
    if not manifest_path.is_file():
        return None
    try:
        manifest = json.loads(manifest_path.read_text())
    except (json.JSONDecodeError, OSError):
        return None
    dataroot = manifest.get("dataroot")
    return Path(dataroot) if dataroot else None
