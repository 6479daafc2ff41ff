"""The targets file of a split: ``<cache_root>/<key>/<split>/targets.npz``.

Fields: ``tokens [A]``, ``gt [A, T, 2]`` global, ``pose [A, 3]`` (x, y, yaw), ``map_name [A]``,
and for a synthetic world ``oracle [A, F, T, 2]`` global. The split's ``manifest.json``
beside it records its sha256 and the dataroot (for off-road rates and map drawing).
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import DataError
from data import devkit
from data.cache.format import read_verified_npz, write_npz


def write_targets(root: Path, split: str, split_dir: Path, shards: list[dict]) -> dict:
    """The targets file of a split from its written shards (+ the world's oracle futures);
    returns its manifest entry."""
    tokens, gt, pose, map_name = [], [], [], []
    for s in shards:
        path = split_dir / s["file"]
        arrays = read_verified_npz(path, s["sha256"])
        if arrays is None:
            raise DataError(f"cache shard {path} changed while building: rerun preprocessing")
        if s["count"]:
            tokens.append(arrays["token"])
            gt.append(arrays["gt_global"])
            pose.append(arrays["pose"])
            map_name.append(arrays["map_name"])
    if not tokens:
        raise DataError(
            f"split {split!r} has no buildable targets in {root}: every sample was skipped "
            f"(see {split_dir / 'manifest.json'})"
        )
    out = {
        "tokens": np.concatenate(tokens),
        "gt": np.concatenate(gt),
        "pose": np.concatenate(pose),
        "map_name": np.concatenate(map_name),
    }
    oracle = oracle_futures(root, split, out["tokens"])
    if oracle is not None:
        out["oracle"] = oracle
    path = split_dir / "targets.npz"
    sha = write_npz(path, out)
    return {
        "file": path.name,
        "sha256": sha,
        "count": len(out["tokens"]),
        "bytes": path.stat().st_size,
    }


def oracle_futures(root: Path, split: str, tokens) -> np.ndarray | None:
    """A synthetic world's oracle futures [A, F, T, 2] of ``tokens`` (None without them)."""
    opath = devkit.oracle_path(root, split)
    if not opath.is_file():
        return None
    with np.load(opath, allow_pickle=False) as z:
        if "tokens" not in z.files or "futures" not in z.files:
            raise DataError(
                f"oracle file {opath} lacks 'tokens' or 'futures': regenerate the world"
            )
        where = {str(t): i for i, t in enumerate(z["tokens"])}
        missing = [t for t in tokens if str(t) not in where]
        if missing:
            raise DataError(
                f"oracle file {opath} has no futures for {len(missing)} targets "
                f"(e.g. {missing[0]}): regenerate the world"
            )
        return z["futures"][[where[str(t)] for t in tokens]]


@dataclass
class Targets:
    """A split's targets as read for evaluation (float64 gt and pose, float32 oracle)."""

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
    """The targets of ``split`` in the cache ``data_hash`` under ``root/cache``, checked
    against the sha256 the manifest records (when it records one)."""
    path = targets_path(root, data_hash, split)
    if not path.is_file():
        raise DataError(
            f"targets file {path} is missing: the members were made from data cache "
            f"{data_hash}; re-run preprocessing (python train.py ... rebuilds the cache)"
        )
    return read_targets(path)


def read_targets(path: Path) -> Targets:
    """The targets file ``path``, checked against the sha256 its manifest.json records."""
    manifest = _manifest(path.parent / "manifest.json")
    data = path.read_bytes()
    recorded = (manifest.get("targets") or {}).get("sha256")
    if recorded is not None and hashlib.sha256(data).hexdigest() != recorded:
        raise DataError(
            f"{path}: checksum differs from {path.parent / 'manifest.json'} (corrupted targets "
            "file); re-run preprocessing to rebuild the split"
        )
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise DataError(
            f"{path}: corrupted or truncated targets file ({type(exc).__name__}); delete the "
            "cache folder to rebuild it"
        ) from exc
    for field in ("tokens", "gt", "pose", "map_name"):
        if field not in arrays:
            raise DataError(f"{path}: targets file lacks {field!r}; rebuild the data cache")
    gt = arrays["gt"].astype(np.float64)  # as written: metrics match the devkit's to 1e-6
    count = len(arrays["tokens"])
    if gt.ndim != 3 or gt.shape[0] != count or gt.shape[-1] != 2:
        raise DataError(f"{path}: gt has shape {gt.shape}, expected [{count}, T, 2]")
    oracle = arrays.get("oracle")
    if oracle is not None:
        oracle = oracle.astype(np.float32)
        if oracle.ndim != 4 or oracle.shape[0] != count or oracle.shape[2:] != gt.shape[1:]:
            raise DataError(
                f"{path}: oracle has shape {oracle.shape}, expected [{count}, F, {gt.shape[1]}, 2]"
            )
    dataroot = manifest.get("dataroot")
    return Targets(
        tokens=[str(t) for t in arrays["tokens"].tolist()],
        gt=gt,
        pose=arrays["pose"].astype(np.float64),
        map_name=[str(m) for m in arrays["map_name"].tolist()],
        oracle=oracle,
        dataroot=Path(dataroot) if dataroot else None,
        path=path,
    )


def _manifest(path: Path) -> dict:
    """The split's manifest, or {} when it is missing or unreadable (nothing to check)."""
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return manifest if isinstance(manifest, dict) else {}
