"""A split's targets for forecasts that were not made from our cache (prediction files from
any predictor): preprocessing's targets file when the split is cached, else the same arrays
read straight from the devkit, without building a single sample.

    targets, how = split_targets(dataroot, version, split, key_dir)

``key_dir`` is the data cache of ``dataroot`` (``<cache_root>/<cache_key>``, the folder
``python -m data.preprocess`` fills). Its ``<split>/targets.npz`` is used when that split is
complete (its manifest.json is written last); otherwise the targets alone are read through
the devkit (tokens, ground truth, poses, map names and a synthetic world's oracle futures:
what a targets file holds, in the same order) into ``<key_dir>/targets/<split>/`` with a
manifest, written under a temp name and renamed, and reused by the next run. On real
nuScenes that is the devkit's table load plus one lookup per target (about a minute for
val), against the whole split's features for preprocessing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.errors import DataError
from data import devkit
from data.batch import FUTURE_STEPS
from data.cache.format import write_json, write_npz
from data.features import STEP_SECONDS, quaternion_yaw
from data.targets import Targets, oracle_futures, read_targets

TARGETS_ONLY = "targets"  # <key_dir>/targets/<split>/: targets without the split's samples


def devkit_targets(dataroot: Path, version: str, split: str) -> dict[str, np.ndarray]:
    """The arrays of a targets file for ``split`` of ``dataroot``, read through the devkit."""
    from nuscenes.prediction import PredictHelper

    helper = PredictHelper(devkit.load_nuscenes(dataroot, version))
    tokens = devkit.split_tokens(dataroot, split)
    gt, pose, map_name = [], [], []
    for token in tokens:
        instance, sample = token.split("_")
        try:
            ann = helper.get_sample_annotation(instance, sample)
        except KeyError:
            raise DataError(
                f"{devkit.prediction_scenes_path(dataroot)}: target {token} of the {split} "
                f"split has no sample_annotation in {Path(dataroot) / version}; the tables "
                "and the prediction split disagree: re-extract the dataroot"
            ) from None
        future = helper.get_future_for_agent(
            instance, sample, FUTURE_STEPS * STEP_SECONDS, in_agent_frame=False
        )
        if len(future) < FUTURE_STEPS:
            raise DataError(
                f"target {token} of the {split} split has {len(future)} of {FUTURE_STEPS} "
                f"future steps in {dataroot}: the prediction split lists only targets with a "
                "full future; re-extract the dataroot"
            )
        gt.append(np.asarray(future[:FUTURE_STEPS], float))
        pose.append([*ann["translation"][:2], quaternion_yaw(ann["rotation"])])
        map_name.append(helper.get_map_name_from_sample_token(sample))
    arrays = {
        "tokens": np.array(tokens, dtype=np.str_),
        "gt": np.stack(gt),
        "pose": np.array(pose, dtype=np.float64),
        "map_name": np.array(map_name, dtype=np.str_),
    }
    oracle = oracle_futures(Path(dataroot), split, tokens)
    if oracle is not None:
        arrays["oracle"] = oracle
    return arrays


def split_targets(
    dataroot: str | Path, version: str, split: str, key_dir: Path
) -> tuple[Targets, str]:
    """The targets of ``split`` and how they were found: "cache" (preprocessing's), "reused"
    (an earlier targets-only read) or "built" (read through the devkit now)."""
    dataroot = devkit.check_dataroot(dataroot, version)
    cached = key_dir / split
    if (cached / "manifest.json").is_file() and (cached / "targets.npz").is_file():
        return read_targets(cached / "targets.npz"), "cache"
    folder = key_dir / TARGETS_ONLY / split
    path = folder / "targets.npz"
    if (folder / "manifest.json").is_file() and path.is_file():
        return read_targets(path), "reused"
    arrays = devkit_targets(dataroot, version, split)
    folder.mkdir(parents=True, exist_ok=True)
    sha = write_npz(path, arrays)
    manifest = {
        "split": split,
        "dataroot": str(dataroot),
        "version": version,
        "key": key_dir.name,
        "built": "targets only, read through the devkit (no samples)",
        "targets": {"file": path.name, "sha256": sha, "count": len(arrays["tokens"])},
    }
    write_json(folder / "manifest.json", manifest)  # last: it marks the folder complete
    return read_targets(path), "built"
