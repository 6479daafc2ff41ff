"""The parallel half of a cache build: devkit reads here, geometry in worker processes.

The main process holds the devkit tables and reads each shard's samples (``read_shard``);
a fork pool started *before* the tables load turns them into records and writes the shard
(``build_shard``), so workers never hold a copy of the tables.
"""

from __future__ import annotations

import gc
import multiprocessing as mp
from collections import deque
from pathlib import Path

from common.errors import DataError, SampleError
from common.progress import progress_bar
from data import devkit
from data.cache.format import pack_records, write_npz
from data.cache.maps import ensure_maps
from data.config import SampleSettings
from data.features import DevkitReader, SampleBuilder
from data.lane_graph import MapTable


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


def init_worker(key_dir: str, settings: dict) -> None:
    global _BUILDER
    _BUILDER = SampleBuilder(LazyMaps(Path(key_dir)), SampleSettings(**settings))


def build_shard(task: tuple[int, list[dict], str, bool]) -> dict:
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
    sha = write_npz(path, pack_records(records))
    return {
        "index": index,
        "file": path.name,
        "sha256": sha,
        "count": len(records),
        "tokens": len(raws),
        "skipped": skipped,
        "bytes": path.stat().st_size,
    }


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
                self.workers, init_worker, (str(self.key_dir), self.settings.as_dict())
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


def read_shard(reader: DevkitReader, tokens: list[str], skip_errors: bool) -> list[dict]:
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


def run_shards(context, chunks, todo, split_dir, skip_errors, results, progress, split) -> None:
    """Read each shard with the devkit here while the pool builds earlier ones."""
    global _BUILDER
    reader = context.reader([t for i in todo for t in chunks[i]])
    pool = context.pool()
    if pool is None:
        _BUILDER = SampleBuilder(context.tables, context.settings)
    bar = progress_bar(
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
            task = (i, read_shard(reader, chunks[i], skip_errors), split_dir, skip_errors)
            if pool is None:
                collect(build_shard(task))
                continue
            pending.append(pool.apply_async(build_shard, (task,)))
            while len(pending) > 2 * context.workers:  # bound the reads held in memory
                collect(pending.popleft().get())
        while pending:
            collect(pending.popleft().get())
    finally:
        bar.close()
