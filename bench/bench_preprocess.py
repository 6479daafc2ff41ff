"""Preprocessing benchmark: throughput, cache size, peak memory and epoch load time.

    python -m bench.bench_preprocess [--preset demo] [--workers 2] [--json]

Builds all three splits of a synthetic world into a fresh cache (the world itself
is generated once under ``--root``/worlds and reused), then iterates one epoch of
the train split from the cache. Targets (issue 3): >= 150 samples/s with 2 workers
on the demo world, <= 20 KB per sample, one demo train epoch < 10 s, peak memory
< 6 GB.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

from common.errors import DataError
from data.cache.workers import DevkitContext
from data.datamodule import NuScenesDataModule
from data.devkit import SPLITS, check_dataroot


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def run_benchmark(
    preset: str = "demo",
    seed: int = 0,
    workers: int = 2,
    root: str | Path = "artifacts",
    batch_size: int = 64,
    loader_workers: int = 2,
) -> dict:
    root = Path(root)
    dataroot = root / "worlds" / f"{preset}-seed{seed}"
    with tempfile.TemporaryDirectory(dir=root if root.is_dir() else None) as cache_root:
        dm = NuScenesDataModule(
            dataroot=str(dataroot),
            cache_root=cache_root,
            batch_size=batch_size,
            num_workers=loader_workers,
            preprocess_workers=workers,
            synthetic={"preset": preset, "seed": seed},
            progress=False,
        )
        dm.ensure_world()
        key = dm.cache_hash  # fingerprinting the dataroot is part of the cost
        started = time.perf_counter()
        per_split = {}
        context = DevkitContext(
            check_dataroot(dataroot, dm.version), dm.version, dm.key_dir, dm.settings
        )
        for split in SPLITS:
            t0 = time.perf_counter()
            m = dm.build_cache(split, context)
            per_split[split] = {
                "samples": m["counts"]["samples"],
                "seconds": time.perf_counter() - t0,
            }
        build_s = time.perf_counter() - started
        samples = sum(v["samples"] for v in per_split.values())
        cache_bytes = _dir_bytes(Path(cache_root) / key)
        shard_bytes = sum(f.stat().st_size for f in (Path(cache_root) / key).glob("*/shard-*.npz"))

        t0 = time.perf_counter()
        dm.setup("fit")
        setup_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        n = 0
        for batch in dm.train_dataloader():
            n += batch.size
        epoch_s = time.perf_counter() - t0

    self_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    child_peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
    return {
        "preset": preset,
        "workers": workers,
        "samples": samples,
        "splits": per_split,
        "build_seconds": round(build_s, 2),
        "samples_per_second": round(samples / build_s, 1),
        "cache_bytes": cache_bytes,
        # everything: shards, map tables, targets files (with oracle futures)
        "bytes_per_sample": round(cache_bytes / max(samples, 1), 1),
        "shard_bytes_per_sample": round(shard_bytes / max(samples, 1), 1),
        "setup_seconds": round(setup_s, 2),
        "epoch_seconds": round(epoch_s, 2),
        "epoch_samples": n,
        "loader_workers": loader_workers,
        # main and the largest worker; their sum bounds the concurrent peak
        "peak_rss_gb_main": round(self_peak, 2),
        "peak_rss_gb_worker": round(child_peak, 2),
        "peak_rss_gb_bound": round(self_peak + workers * child_peak, 2),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="demo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--root", default="artifacts")
    p.add_argument("--loader-workers", type=int, default=2)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        r = run_benchmark(
            args.preset, args.seed, args.workers, args.root, loader_workers=args.loader_workers
        )
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(r, indent=1))
    else:
        print(
            f"{r['preset']}: {r['samples']} samples in {r['build_seconds']} s with {r['workers']} workers "
            f"= {r['samples_per_second']} samples/s (target >= 150)\n"
            f"cache {r['cache_bytes'] / 1e6:.1f} MB = {r['bytes_per_sample'] / 1e3:.1f} KB/sample (target <= 20), "
            f"samples alone {r['shard_bytes_per_sample'] / 1e3:.1f} KB\n"
            f"train epoch from cache: {r['epoch_samples']} samples in {r['epoch_seconds']} s (target < 10), "
            f"setup {r['setup_seconds']} s\n"
            f"peak RSS: main {r['peak_rss_gb_main']} GB, worker {r['peak_rss_gb_worker']} GB, "
            f"bound {r['peak_rss_gb_bound']} GB (target < 6)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
