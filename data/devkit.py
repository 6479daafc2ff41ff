"""Opening a nuScenes dataroot through the devkit, with clear errors for bad input.

Everything the pipeline reads from a dataroot goes through here: the tables
(``NuScenes``), the prediction helper, the challenge split and the map expansion.
Checks run before the devkit so that a missing file gives a message naming the
file and the fix instead of a KeyError deep inside the devkit.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
from pathlib import Path

from common.errors import DataError

TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
SPLITS = ("train", "train_val", "val")


def prediction_scenes_path(dataroot: Path) -> Path:
    return Path(dataroot) / "maps" / "prediction" / "prediction_scenes.json"


def map_expansion_path(dataroot: Path, map_name: str) -> Path:
    return Path(dataroot) / "maps" / "expansion" / f"{map_name}.json"


def oracle_path(dataroot: Path, split: str) -> Path:
    return Path(dataroot) / "oracle" / f"{split}.npz"


def check_dataroot(dataroot: str | Path, version: str) -> Path:
    """Fail early, with the fix, on a dataroot the devkit could not load."""
    root = Path(dataroot).expanduser()
    if not root.is_dir():
        raise DataError(
            f"dataroot {root} does not exist: set data.dataroot to a nuScenes dataroot, "
            "or use data=synthetic to generate a world"
        )
    vdir = root / version
    if not vdir.is_dir():
        raise DataError(
            f"version folder {vdir} is missing: set data.version to a folder of {root} "
            "holding the nuScenes tables (e.g. v1.0-trainval)"
        )
    for table in TABLES:
        if not (vdir / f"{table}.json").is_file():
            raise DataError(
                f"table {vdir / (table + '.json')} is missing: the dataroot is incomplete, "
                "re-extract the nuScenes metadata into it"
            )
    scenes = prediction_scenes_path(root)
    if not scenes.is_file():
        raise DataError(
            f"{scenes} is missing: download the nuScenes map expansion (which holds "
            "maps/prediction/prediction_scenes.json) into the dataroot"
        )
    return root.resolve()


def load_nuscenes(dataroot: Path, version: str):
    """The devkit's NuScenes object, quietly (its loader prints a table summary)."""
    from nuscenes import NuScenes

    check_dataroot(dataroot, version)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (KeyError, AssertionError, json.JSONDecodeError) as exc:
        raise DataError(
            f"the devkit cannot load the tables in {Path(dataroot) / version}: "
            f"{type(exc).__name__}: {exc} (the tables are inconsistent; regenerate or re-extract them)"
        ) from exc


def load_map(dataroot: Path, map_name: str):
    """The devkit's NuScenesMap for one location."""
    from nuscenes.map_expansion.map_api import NuScenesMap, locations

    path = map_expansion_path(dataroot, map_name)
    if map_name not in locations:  # the devkit's own list of maps
        raise DataError(
            f"map name {map_name!r} (log.location in {Path(dataroot)}) is rejected by the devkit: "
            f"it must be one of {', '.join(locations)}"
        )
    if not path.is_file():
        raise DataError(
            f"map expansion file {path} is missing: download the nuScenes map expansion "
            "(v1.3) into <dataroot>/maps/expansion/"
        )
    try:
        return NuScenesMap(dataroot=str(dataroot), map_name=map_name)
    except Exception as exc:  # the devkit raises bare Exception/KeyError for bad files
        raise DataError(
            f"map expansion file {path} cannot be loaded by the devkit: {type(exc).__name__}: {exc} "
            "(replace it with a v1.3 map expansion file)"
        ) from exc


def split_tokens(dataroot: Path, split: str) -> list[str]:
    """The prediction-challenge tokens ``<instance>_<sample>`` of one split, in the devkit's order."""
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    if split not in SPLITS:
        raise DataError(f"split {split!r} is unknown: use one of {', '.join(SPLITS)}")
    scenes = prediction_scenes_path(dataroot)
    if not scenes.is_file():
        raise DataError(
            f"{scenes} is missing: download the nuScenes map expansion (which holds "
            "maps/prediction/prediction_scenes.json) into the dataroot"
        )
    try:
        tokens = get_prediction_challenge_split(split, dataroot=str(dataroot))
    except json.JSONDecodeError as exc:
        raise DataError(
            f"{scenes} is not valid JSON ({exc}): regenerate or re-download it"
        ) from exc
    if not tokens:
        raise DataError(
            f"split {split!r} has no targets in {scenes}: its scenes (the devkit's official "
            f"scene names for {split}) list no '<instance>_<sample>' tokens; regenerate the world "
            "or check the dataroot"
        )
    return tokens


def _file_digest(path: Path, whole_below: int = 64 << 20) -> str:
    """Content digest; files above ``whole_below`` bytes hash size plus head and tail (fast)."""
    h = hashlib.sha256()
    size = path.stat().st_size
    h.update(str(size).encode())
    with open(path, "rb") as fh:
        if size <= whole_below:
            h.update(fh.read())
        else:
            h.update(fh.read(1 << 20))
            fh.seek(size - (1 << 20))
            h.update(fh.read())
    return h.hexdigest()


def dataroot_fingerprint(dataroot: Path, version: str) -> str:
    """A digest of everything in the dataroot that a sample or a targets file depends on.

    Content based (not mtimes), so a copied dataroot keeps its caches, and a
    regenerated or edited one gets new ones.
    """
    root = Path(dataroot)
    files = [root / version / f"{t}.json" for t in TABLES]
    files.append(prediction_scenes_path(root))
    files += sorted((root / "maps" / "expansion").glob("*.json"))
    files += sorted((root / "oracle").glob("*.npz"))
    h = hashlib.sha256()
    for f in files:
        if f.is_file():
            h.update(str(f.relative_to(root)).encode())
            h.update(_file_digest(f).encode())
    return h.hexdigest()
