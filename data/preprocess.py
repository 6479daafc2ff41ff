"""Build the data cache of every split: ``python -m data.preprocess data=... [splits=[...]]``.

Prints per split the sample count, skipped count, cache size and build time.
Bad input prints one line naming the file or field and the fix, and exits 1.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig
from omegaconf.errors import MissingMandatoryValue

from data.errors import DataError

CONFIG_DIR = str(Path(__file__).resolve().parent.parent / "configs")


def run(cfg: DictConfig) -> list[dict]:
    from hydra.utils import instantiate

    dm = instantiate(cfg.data)
    dm.ensure_world()
    rows = []
    with dm.devkit_context() as context:
        for split in cfg.splits:
            rows.append(_build(dm, split, context))
    return rows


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


@hydra.main(config_path=CONFIG_DIR, config_name="preprocess", version_base="1.3")
def main(cfg: DictConfig) -> None:
    try:
        run(cfg)
    except DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
    except MissingMandatoryValue as exc:
        print(f"error: {exc.full_key} is not set: pass {exc.full_key}=<value>", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main()
