"""Latency of the in-memory ensemble (EnsemblePredictor) per batch: members' forward, pooling,
the sampler and the total, in ms (medians over repeats), at batch 1 and batch 64.

    python bench/bench_predictor.py [--root artifacts] [--ensemble 4x_mixed] [--sampler mbrm]

Needs the demo's members under --root. Batches are the first ones of the val split; the
first call of each batch size is a warm-up (member loading, numba's cached kernels).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_benchmark(
    root: str | Path | None = None,
    ensemble: str = "4x_mixed",
    sampler: str = "mbrm",
    k: int = 10,
    batch_sizes: tuple[int, ...] = (1, 64),
    repeats: int = 5,
    device: str = "cpu",
    threads: int = 1,
) -> dict:
    sys.path.insert(0, str(REPO))
    import torch
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate
    from torch.utils.data import DataLoader

    import predict  # noqa: F401 (registers the schema of configs/predict.yaml)
    from data.dataset import collate_scenes
    from ensemble.predictor import EnsemblePredictor

    torch.set_num_threads(threads)
    root = Path(root or REPO / "artifacts").resolve()
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        cfg = compose("predict", overrides=[f"paths.root={root}", "out=unused.json"])
    datamodule = instantiate(cfg.data)
    predictor = EnsemblePredictor.from_ensemble(
        ensemble, root, sampler, k, data_hash=datamodule.cache_hash
    ).to(device)
    predictor.load_members()
    dataset = datamodule.dataset("val")
    rows = []
    for size in batch_sizes:
        batch = next(iter(DataLoader(dataset, batch_size=size, collate_fn=collate_scenes)))
        predictor(batch)  # warm-up
        laps = [predictor(batch).timings_ms for _ in range(repeats)]
        row = {"batch": size, "device": device, "repeats": repeats}
        for stage in ("members", "pool", "sampler"):
            row[f"{stage}_ms"] = statistics.median(lap[stage] for lap in laps)
        row["total_ms"] = statistics.median(sum(lap.values()) for lap in laps)
        row["sampler_over_members"] = row["sampler_ms"] / row["members_ms"]
        rows.append(row)
    proposals = sum(r.proposals or 0 for r in predictor.records)
    return {
        "name": f"EnsemblePredictor {ensemble} + {sampler}, k = {k}",
        "members": len(predictor.records),
        "proposals": proposals,
        "threads": threads,
        "rows": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default=None)
    parser.add_argument("--ensemble", default="4x_mixed")
    parser.add_argument("--sampler", default="mbrm")
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    result = run_benchmark(
        args.root,
        args.ensemble,
        args.sampler,
        args.k,
        repeats=args.repeats,
        device=args.device,
        threads=args.threads,
    )
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
