"""The preprocessing cache: ``<cache_root>/<key>/<split>/`` shards, manifest and targets file.

Layout under ``<cache_root>/<key>/``:

- ``maps/<map>.npz`` the lane graph of each map (``MapTable``), with ``maps/manifest.json``;
- ``<split>/shard-NNNNN.npz`` records of ``shard_size`` consecutive split tokens,
  stored CSR-style (per variable-length field a flat array plus ``<field>__ptr``);
- ``<split>/targets.npz`` tokens, global gt, pose, map name (+ oracle futures);
- ``<split>/manifest.json`` settings, counts, skipped samples, sha256 of every file,
  written last: a split without it is unfinished.

The key hashes the sample settings, the shard size, a content fingerprint of the
dataroot and ``FORMAT_VERSION``. Every file is written to a temp name and renamed;
every read checks its sha256 first, and a mismatch rebuilds the file.
Only numpy arrays are stored, loaded with ``allow_pickle=False``.
"""

from __future__ import annotations

import gc
import hashlib
import json
import logging
import multiprocessing as mp
import os
import time
from collections import deque
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from tqdm import tqdm

from data import devkit
from data.errors import DataError, SampleError
from data.features import DevkitReader, SampleBuilder, SampleSettings
from data.lane_graph import MapTable, build_map_table

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
FIXED_FIELDS = ("pose", "gt_global", "hist", "hist_mask", "gt", "cand_label")
VARIABLE_FIELDS = (
    "agents",
    "agents_mask",
    "agents_type",
    "lane_ids",
    "lane_is_start",
    "lane_visit",
    "cand",
    "cand_agent",
)
EDGE_FIELDS = ("succ", "prox", "agent_lane")  # [2, E] per sample, stored as [E, 2]


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cache_key(dataroot: Path, version: str, settings: SampleSettings, shard_size: int) -> str:
    payload = {
        "format_version": FORMAT_VERSION,
        "version": version,
        "settings": settings.as_dict(),
        "shard_size": shard_size,
        "dataroot": devkit.dataroot_fingerprint(dataroot, version),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> str:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    digest = sha256_file(tmp)
    tmp.replace(path)
    return digest


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)


def load_verified_npz(path: Path, sha256: str) -> dict[str, np.ndarray] | None:
    """The arrays of ``path`` if its checksum matches, else None (never a half-read file)."""
    if not path.is_file() or sha256_file(path) != sha256:
        return None
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# -- shards -----------------------------------------------------------------
def pack_records(records: list[dict]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {
        "token": np.asarray([r["token"] for r in records], dtype=str),
        "map_name": np.asarray([r["map_name"] for r in records], dtype=str),
    }
    for f in FIXED_FIELDS:
        out[f] = np.stack([np.asarray(r[f]) for r in records]) if records else np.zeros(0)
    for f in VARIABLE_FIELDS + EDGE_FIELDS:
        parts = [np.asarray(r[f]).T if f in EDGE_FIELDS else np.asarray(r[f]) for r in records]
        sizes = [len(p) for p in parts]
        out[f] = np.concatenate(parts) if parts else np.zeros(0)
        out[f + "__ptr"] = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    return out


def unpack_record(shard: dict[str, np.ndarray], i: int) -> dict:
    rec = {"token": str(shard["token"][i]), "map_name": str(shard["map_name"][i])}
    for f in FIXED_FIELDS:
        rec[f] = shard[f][i]
    for f in VARIABLE_FIELDS + EDGE_FIELDS:
        ptr = shard[f + "__ptr"]
        part = shard[f][ptr[i] : ptr[i + 1]]
        rec[f] = part.T if f in EDGE_FIELDS else part
    return rec


# -- worker side --------------------------------------------------------------
class LazyMaps(dict):
    """Map tables read from ``<key>/maps/`` on first use (in a worker process)."""

    def __init__(self, key_dir: Path):
        super().__init__()
        self.key_dir = Path(key_dir)

    def _path(self, name: str) -> Path:
        return self.key_dir / "maps" / f"{name}.npz"

    def __contains__(self, name) -> bool:
        return super().__contains__(name) or self._path(name).is_file()

    def __missing__(self, name: str) -> MapTable:
        self[name] = table = MapTable.load(self._path(name))
        return table


_BUILDER: SampleBuilder | None = None  # the geometry half, one per process


def _init_worker(key_dir: str, settings: dict) -> None:
    global _BUILDER
    _BUILDER = SampleBuilder(LazyMaps(Path(key_dir)), SampleSettings(**settings))


def _build_shard(task: tuple[int, list[dict], str, bool]) -> dict:
    """Turn the devkit reads of one shard into records and write the shard file."""
    index, raws, split_dir, skip_errors = task
    records, skipped = [], []
    for raw in raws:
        token = raw["token"]
        reason = raw.get("skip")
        if reason is None:
            try:
                records.append(_BUILDER.build(raw))
                continue
            except SampleError as exc:
                reason = exc.reason
            except Exception as exc:  # a geometry failure on one sample: report it by token
                reason = f"{type(exc).__name__}: {exc}"
        if not skip_errors:
            return {"error": str(SampleError(token, reason))}
        skipped.append({"token": token, "reason": reason})
    path = Path(split_dir) / f"shard-{index:05d}.npz"
    sha = _write_npz(path, pack_records(records))
    return {
        "index": index,
        "file": path.name,
        "sha256": sha,
        "count": len(records),
        "tokens": len(raws),
        "skipped": skipped,
        "bytes": path.stat().st_size,
    }


# -- maps ------------------------------------------------------------------
def ensure_maps(
    key_dir: Path, dataroot: Path, map_names: list[str], settings: SampleSettings
) -> dict[str, MapTable]:
    """Load (or build) the lane-graph tables of ``map_names`` under ``key_dir/maps``."""
    mdir = key_dir / "maps"
    mdir.mkdir(parents=True, exist_ok=True)
    mpath = mdir / "manifest.json"
    manifest = json.loads(mpath.read_text()) if mpath.is_file() else {}
    tables = {}
    for name in sorted(set(map_names)):
        path = mdir / f"{name}.npz"
        if name in manifest and path.is_file():
            if sha256_file(path) == manifest[name]:
                tables[name] = MapTable.load(path)
                continue
            log.warning("map table %s failed its checksum: rebuilding it", path)
        table = build_map_table(
            devkit.load_map(dataroot, name),
            resolution=settings.lane_resolution,
            proximal_radius=settings.proximal_radius,
            proximal_yaw=settings.proximal_yaw,
        )
        table.save(path)
        manifest[name] = sha256_file(path)
        _write_json(mpath, manifest)
        tables[name] = table
    return tables


def bad_maps(key_dir: Path) -> list[str]:
    """Names of map tables under ``key_dir/maps`` that are missing or fail their checksum."""
    mpath = key_dir / "maps" / "manifest.json"
    if not mpath.is_file():
        return ["*"]
    manifest = json.loads(mpath.read_text())
    return [
        name
        for name, sha in manifest.items()
        if not (key_dir / "maps" / f"{name}.npz").is_file()
        or sha256_file(key_dir / "maps" / f"{name}.npz") != sha
    ]


def load_maps(key_dir: Path) -> dict[str, MapTable]:
    mdir = key_dir / "maps"
    mpath = mdir / "manifest.json"
    if not mpath.is_file():
        raise DataError(f"{mpath} is missing: run python -m data.preprocess to build the cache")
    tables = {}
    for name, sha in json.loads(mpath.read_text()).items():
        path = mdir / f"{name}.npz"
        if not path.is_file() or sha256_file(path) != sha:
            raise DataError(f"map table {path} is corrupt: delete {mdir} and rerun preprocessing")
        tables[name] = MapTable.load(path)
    return tables


class DevkitContext:
    """What a preprocessing run shares between splits: the worker pool, the devkit
    tables (loaded once, in this process only) and the map tables.

    The pool is started before the devkit tables are loaded, so the forked workers
    never hold a copy of them: they get small per-sample reads and do the geometry.
    Use as a context manager, or call ``close()``.
    """

    def __init__(
        self,
        dataroot: Path,
        version: str,
        key_dir: Path,
        settings: SampleSettings,
        workers: int = 2,
    ):
        self.dataroot, self.version, self.key_dir = Path(dataroot), version, Path(key_dir)
        self.settings, self.workers = settings, int(workers)
        self._pool = None
        self._reader: DevkitReader | None = None
        self.tables: dict[str, MapTable] = {}

    def pool(self):
        if self._pool is None and self.workers > 1:
            self._pool = mp.get_context("fork").Pool(
                self.workers, _init_worker, (str(self.key_dir), self.settings.as_dict())
            )
        return self._pool

    def reader(self, tokens: list[str]) -> DevkitReader:
        """The devkit reader, with the map tables of ``tokens`` built or loaded."""
        from nuscenes.prediction import PredictHelper

        self.pool()  # fork first: the workers must not inherit the tables
        if self._reader is None:
            nusc = devkit.load_nuscenes(self.dataroot, self.version)
            self._reader = DevkitReader(nusc, PredictHelper(nusc), self.settings)
            # Millions of long-lived table records: keep the cyclic GC from rescanning
            # them on every collection while samples are read (undone in close()).
            gc.freeze()
        helper = self._reader.helper
        try:
            names = {helper.get_map_name_from_sample_token(t.split("_")[1]) for t in tokens}
        except KeyError as exc:
            raise DataError(
                f"{devkit.prediction_scenes_path(self.dataroot)} names sample {exc} that is not in "
                f"{self.dataroot / self.version}/sample.json: regenerate or re-download it"
            ) from None
        missing = sorted(names - set(self.tables))
        if missing:
            self.tables.update(ensure_maps(self.key_dir, self.dataroot, missing, self.settings))
        return self._reader

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None
        if self._reader is not None:
            # free the tables now (the devkit objects hold reference cycles), not at some
            # later collection: a training run goes on in this process
            self._reader = None
            self.tables = {}
            gc.unfreeze()
            gc.collect()

    def __enter__(self) -> DevkitContext:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _read_shard(reader: DevkitReader, tokens: list[str], skip_errors: bool) -> list[dict]:
    raws = []
    for token in tokens:
        try:
            raws.append(reader.read(token))
        except SampleError as exc:
            if not skip_errors:
                raise
            raws.append({"token": token, "skip": exc.reason})
        except Exception as exc:  # a devkit failure on one sample: report it by token
            if not skip_errors:
                raise SampleError(token, f"{type(exc).__name__}: {exc}") from exc
            raws.append({"token": token, "skip": f"{type(exc).__name__}: {exc}"})
    return raws


# -- split build ---------------------------------------------------------------
def verify_split(split_dir: Path) -> tuple[dict | None, list[int], bool]:
    """(manifest, indices of bad shards, targets ok) of an existing split cache."""
    mpath = split_dir / "manifest.json"
    if not mpath.is_file():
        return None, [], False
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError:
        log.warning("cache manifest %s is corrupt: rebuilding the split", mpath)
        return None, [], False
    bad = [
        s["index"]
        for s in manifest["shards"]
        if not (split_dir / s["file"]).is_file()
        or sha256_file(split_dir / s["file"]) != s["sha256"]
    ]
    tpath = split_dir / manifest["targets"]["file"]
    targets_ok = tpath.is_file() and sha256_file(tpath) == manifest["targets"]["sha256"]
    return manifest, bad, targets_ok


def build_split(
    dataroot: str | Path,
    version: str,
    split: str,
    key_dir: Path,
    settings: SampleSettings,
    shard_size: int = 256,
    workers: int = 2,
    skip_errors: bool = False,
    progress: bool = True,
    context: DevkitContext | None = None,
) -> dict:
    """Build (or repair) the cache of one split; returns its manifest.

    Pass one ``context`` to several calls to load the devkit tables only once.
    """
    split_dir = key_dir / split
    manifest, bad, targets_ok = verify_split(split_dir)
    if manifest is not None and not bad and targets_ok:
        broken = bad_maps(key_dir)
        if not broken:
            return manifest
        if broken != ["*"]:  # the samples are fine, a shared map table is not: rebuild it
            ensure_maps(key_dir, devkit.check_dataroot(dataroot, version), broken, settings)
            return manifest
        log.warning("map tables of %s are missing: rebuilding split %s", key_dir, split)
        manifest = None
    for index in bad:
        log.warning(
            "cache shard %s failed its checksum (truncated or modified): rebuilding it",
            split_dir / f"shard-{index:05d}.npz",
        )
    if manifest is not None and not targets_ok and not bad:
        log.warning("targets file in %s failed its checksum: rebuilding it", split_dir)

    started = time.perf_counter()
    root = devkit.check_dataroot(dataroot, version)
    tokens = devkit.split_tokens(root, split)
    chunks = [tokens[i : i + shard_size] for i in range(0, len(tokens), shard_size)]
    todo = list(range(len(chunks))) if manifest is None else bad
    split_dir.mkdir(parents=True, exist_ok=True)

    results = {s["index"]: s for s in manifest["shards"]} if manifest else {}
    workers = context.workers if context is not None else workers
    if todo:
        own = context is None
        context = context or DevkitContext(root, version, key_dir, settings, workers)
        try:
            _run_shards(
                context, chunks, todo, str(split_dir), skip_errors, results, progress, split
            )
        finally:
            if own:
                context.close()

    shards = [results[i] for i in range(len(chunks))]
    targets = _write_targets(root, split, split_dir, shards)
    skipped = [s for shard in shards for s in shard["skipped"]]
    manifest = {
        "format_version": FORMAT_VERSION,
        "key": key_dir.name,
        "split": split,
        "dataroot": str(root),
        "version": version,
        "settings": settings.as_dict(),
        "shard_size": shard_size,
        "counts": {
            "tokens": len(tokens),
            "samples": sum(s["count"] for s in shards),
            "skipped": len(skipped),
        },
        "skipped": skipped,
        "shards": shards,
        "targets": targets,
        "bytes": sum(s["bytes"] for s in shards) + targets["bytes"],
        "build_seconds": round(time.perf_counter() - started, 3),
        "built_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "workers": workers,
    }
    _write_json(split_dir / "manifest.json", manifest)
    return manifest


def _run_shards(context, chunks, todo, split_dir, skip_errors, results, progress, split) -> None:
    """Read each shard with the devkit here while the pool builds earlier ones."""
    global _BUILDER
    reader = context.reader([t for i in todo for t in chunks[i]])
    pool = context.pool()
    if pool is None:
        _BUILDER = SampleBuilder(context.tables, context.settings)
    bar = tqdm(
        total=sum(len(chunks[i]) for i in todo),
        desc=f"preprocess {split}",
        unit="sample",
        disable=not progress,
    )

    def collect(out: dict) -> None:
        if "error" in out:
            raise DataError(out["error"])
        results[out["index"]] = out
        bar.update(out["tokens"])

    pending: deque = deque()
    try:
        for i in todo:
            task = (i, _read_shard(reader, chunks[i], skip_errors), split_dir, skip_errors)
            if pool is None:
                collect(_build_shard(task))
                continue
            pending.append(pool.apply_async(_build_shard, (task,)))
            while len(pending) > 2 * context.workers:  # bound the reads held in memory
                collect(pending.popleft().get())
        while pending:
            collect(pending.popleft().get())
    finally:
        bar.close()


def _write_targets(root: Path, split: str, split_dir: Path, shards: list[dict]) -> dict:
    tokens, gt, pose, map_name = [], [], [], []
    for s in shards:
        path = split_dir / s["file"]
        arrays = load_verified_npz(path, s["sha256"])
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
    opath = devkit.oracle_path(root, split)
    if opath.is_file():
        with np.load(opath, allow_pickle=False) as z:
            if "tokens" not in z.files or "futures" not in z.files:
                raise DataError(
                    f"oracle file {opath} lacks 'tokens' or 'futures': regenerate the world"
                )
            where = {str(t): i for i, t in enumerate(z["tokens"])}
            missing = [t for t in out["tokens"] if str(t) not in where]
            if missing:
                raise DataError(
                    f"oracle file {opath} has no futures for {len(missing)} targets "
                    f"(e.g. {missing[0]}): regenerate the world"
                )
            out["oracle"] = z["futures"][[where[str(t)] for t in out["tokens"]]]
    path = split_dir / "targets.npz"
    sha = _write_npz(path, out)
    return {
        "file": path.name,
        "sha256": sha,
        "count": len(out["tokens"]),
        "bytes": path.stat().st_size,
    }
