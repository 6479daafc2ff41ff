"""The numba kernels of models/cpu_kernels.py inside the training step, against their torch
references (models.layers.CPU_KERNELS = False), side by side in one process.

    python bench/bench_kernels.py [--root artifacts] [--families pgp,laformer] [--steps 30]

For each family that calls a kernel (PGP: k-means of its samples; LAformer: the nearest
lane vector of its modes), the member is built at its demo settings and trained on
``--steps`` demo-world batches, every batch once with the kernels and once with the torch
references, in alternating order (1 torch thread; thread CPU time per step: forward, loss,
backward, AdamW). Every timed step starts from the same weights, so the two paths do the
same work (the kernels are bit for bit the references: tests/test_layers.py). Prints one
JSON object; bench/run.py --only kernels renders it into BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def step_times(family: str, root: Path, steps: int) -> dict:
    import lightning as L
    import torch

    import models.layers as layers
    from bench.bench_training import build_member, timed_step
    from common.settings import build

    L.seed_everything(0, verbose=False)
    cfg, model = build_member(family, "demo", root)  # the demo's member and batch
    datamodule = build(cfg.data, "data")
    datamodule.prepare_data()
    datamodule.setup("fit")
    batches = []
    for batch in datamodule.train_dataloader():
        batches.append(batch)
        if len(batches) == steps + 2:
            break
    model.train()
    start = copy.deepcopy(model.state_dict())
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, fused=True)

    def one_step(batch) -> float:
        model.load_state_dict(start)
        return timed_step(model, optimizer, batch, clock=time.thread_time)

    times: dict[str, list[float]] = {"numba": [], "torch": []}
    for index, batch in enumerate(batches):
        order = ("numba", "torch") if index % 2 else ("torch", "numba")
        for path in order:
            layers.CPU_KERNELS = path == "numba"
            seconds = one_step(batch)
            if index >= 2:  # the first two: numba's cache load, allocator warm-up
                times[path].append(seconds)
    layers.CPU_KERNELS = True
    median = {path: statistics.median(values) * 1000 for path, values in times.items()}
    ratios = [t / n for n, t in zip(times["numba"], times["torch"], strict=True)]
    return {
        "family": family,
        "batch": batches[0].size,
        "steps": len(times["numba"]),
        "numba_ms": median["numba"],
        "torch_ms": median["torch"],
        "ratio": median["torch"] / median["numba"],
        "ratio_quartiles": statistics.quantiles(ratios, n=4),
    }


def run_benchmark(root: str = "artifacts", families: str = "pgp,laformer", steps: int = 30):
    import torch

    torch.set_num_threads(1)
    os.chdir(REPO)
    rows = [step_times(f, Path(root).resolve(), steps) for f in families.split(",")]
    return {"rows": rows, "threads": 1}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="artifacts")
    parser.add_argument("--families", default="pgp,laformer")
    parser.add_argument("--steps", type=int, default=30)
    args = parser.parse_args()
    print(json.dumps(run_benchmark(args.root, args.families, args.steps)))


if __name__ == "__main__":
    main()
