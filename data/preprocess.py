"""Build the data cache of every split: ``python -m data.preprocess data=... [splits=[...]]``.

Prints per split the sample count, skipped count, cache size and build time. Bad input
prints one line naming the file or setting and the fix, and exits 2.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig

from common.entry import program
from common.settings import PathsConfig, build, check_settings, setting
from data.config import DataConfig
from data.devkit import SPLITS, check_dataroot


@dataclass
class PreprocessConfig:
    """configs/preprocess.yaml."""

    data: DataConfig = MISSING
    paths: PathsConfig = field(default_factory=PathsConfig)
    splits: list[str] = setting(list(SPLITS), choices=SPLITS, each=True)


ConfigStore.instance().store(name="preprocess_schema", node=PreprocessConfig)


def run(cfg: DictConfig) -> list[dict]:
    check_settings(cfg, PreprocessConfig)
    if cfg.data.synthetic is None or Path(cfg.data.dataroot).exists():
        check_dataroot(cfg.data.dataroot, cfg.data.version)  # fails before Lightning loads
    dm = build(cfg.data, "data")
    dm.ensure_world()
    with dm.devkit_context() as context:
        return [_build(dm, split, context) for split in cfg.splits]


def _build(dm, split: str, context) -> dict:
    started = time.perf_counter()
    manifest = dm.build_cache(split, context)
    seconds = time.perf_counter() - started
    n = manifest["counts"]["samples"]
    row = {
        "split": split,
        "samples": n,
        "skipped": manifest["counts"]["skipped"],
        "bytes": manifest["bytes"],
        "bytes_per_sample": manifest["bytes"] / max(n, 1),
        "seconds": round(seconds, 2),
        "dir": str(dm.split_dir(split)),
    }
    print(
        f"{split:>9}: {n} samples, {row['skipped']} skipped, "
        f"{row['bytes'] / 1e6:.1f} MB ({row['bytes_per_sample'] / 1e3:.1f} KB/sample), "
        f"{seconds:.1f} s -> {row['dir']}"
    )
    return row


main = program("data.preprocess", config_name="preprocess")(run)

if __name__ == "__main__":
    main()
