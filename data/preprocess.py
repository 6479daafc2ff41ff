"""Build the data cache of every split: ``python -m data.preprocess data=... [splits=[...]]``.

Prints per split the sample count, skipped count, cache size and build time.
Bad input prints one line naming the file or field and the fix, and exits 1.
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
from omegaconf import DictConfig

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
    from cli import one_line_errors

    with one_line_errors("data.preprocess"):
        run(cfg)


if __name__ == "__main__":
    from cli import exit_on_bad_arguments

    exit_on_bad_arguments("data.preprocess", Path(__file__).resolve().parents[1] / "configs")
    main()
