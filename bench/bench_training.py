"""Training by member family: throughput at the demo's settings against a baseline checkout,
parameters at demo and official scale, and the official-scale training step on CPU.

    python bench/bench_training.py [--root artifacts] [--baseline /path/to/old/checkout]
        [--families lapred,pgp,laformer] [--epochs 3] [--repeats 3]

Throughput: each family's member is fitted for ``--epochs`` epochs by bench/fit_driver.py, in
a process of its own, once per checkout and repeat, the checkouts alternating (this one,
then the baseline), so both see the same load. Samples/s are over the epochs after the
first (the first also builds the samples; its seconds are reported apart); the median over
repeats is reported. The official step: one optimiser step (forward, loss, backward, AdamW)
of the member built at ``model.scale=official``, on a batch of ``--official-batch`` demo-world
samples, median of a few after a warm-up.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DRIVER = REPO / "bench" / "fit_driver.py"
FAMILIES = ("lapred", "pgp", "laformer")
SCALES = ("demo", "official")


def fit_once(checkout: Path, family: str, root: Path, epochs: int) -> dict:
    """One timed fit (fit_driver.py) with ``checkout``'s code, in a fresh process."""
    with tempfile.TemporaryDirectory(prefix="bench-training-") as scratch:
        out = Path(scratch) / "fit.json"
        args = ["--checkout", str(checkout), "--family", family, "--root", str(root)]
        args += ["--epochs", str(epochs), "--out", str(out)]
        done = subprocess.run([sys.executable, str(DRIVER), *args], capture_output=True, text=True)
        if done.returncode != 0:
            tail = " | ".join(done.stderr.strip().splitlines()[-3:])
            raise SystemExit(f"bench_training: {family} at {checkout} failed: {tail}")
        return json.loads(out.read_text())


def steady_rate(fit: dict) -> float:
    """Samples per second over the epochs after the first."""
    later = fit["epochs"][1:]
    return sum(e["samples"] for e in later) / sum(e["seconds"] for e in later)


def throughput(checkouts: list[Path], families, root: Path, epochs: int, repeats: int) -> list:
    fits: dict[tuple[str, str], list[dict]] = {}
    for repeat in range(repeats):
        for family in families:
            for checkout in checkouts:  # alternating: both under the same load
                print(f"  fit {family} ({checkout}), repeat {repeat + 1}/{repeats}", flush=True)
                fits.setdefault((family, str(checkout)), []).append(
                    fit_once(checkout, family, root, epochs)
                )
    rows = []
    for family in families:
        for checkout in checkouts:
            runs = fits[(family, str(checkout))]
            rates = [steady_rate(run) for run in runs]
            rows.append(
                {
                    "family": family,
                    "checkout": str(checkout),
                    "batch_size": runs[0]["batch_size"],
                    "samples_per_second_median": statistics.median(rates),
                    "samples_per_second_all": rates,
                    "first_epoch_seconds_median": statistics.median(
                        run["epochs"][0]["seconds"] for run in runs
                    ),
                    "epoch_samples": runs[0]["epochs"][0]["samples"],
                }
            )
    return rows


def build_member(family: str, scale: str, root: Path, batch_size: int | None = None):
    """The member and datamodule train.py would build for ``family`` at ``scale``."""
    from hydra import compose, initialize_config_dir

    import train
    from common.settings import build

    overrides = [f"model={family}", "seed=0", f"model.scale={scale}", f"paths.root={root}"]
    overrides += ["data.num_workers=0"]
    if batch_size is not None:
        overrides.append(f"data.batch_size={batch_size}")
    with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    train.check_config(cfg)
    model = build(cfg.model.module, "model.module", dropout=0.0)
    return cfg, model


def parameters(families, root: Path) -> list[dict]:
    rows = []
    for family in families:
        row = {"family": family}
        for scale in SCALES:
            cfg, model = build_member(family, scale, root)
            row[f"{scale}_parameters"] = sum(p.numel() for p in model.parameters())
            row[f"{scale}_batch_size"] = int(cfg.model.batch_size)
            row[f"{scale}_epochs"] = int(cfg.model.max_epochs)
        rows.append(row)
    return rows


def timed_step(model, optimiser, batch, clock=time.perf_counter) -> float:
    """Seconds of one optimiser step (forward, loss, backward, AdamW) by ``clock``."""
    start = clock()
    loss = model.losses(batch, model(batch))["loss"]
    optimiser.zero_grad()
    loss.backward()
    optimiser.step()
    return clock() - start


def official_step(families, root: Path, batch_size: int, steps: int) -> list[dict]:
    """Milliseconds of one official-scale training step on CPU (one thread)."""
    import torch

    from common.settings import build

    rows = []
    for family in families:
        cfg, model = build_member(family, "official", root, batch_size)
        datamodule = build(cfg.data, "data")
        datamodule.prepare_data()
        batch = next(iter(datamodule.train_dataloader()))
        optimiser = torch.optim.AdamW(model.parameters(), lr=float(cfg.model.module.xy.lr))
        model.train()
        timed_step(model, optimiser, batch)  # warm-up
        laps = [timed_step(model, optimiser, batch) for _ in range(steps)]
        rows.append(
            {
                "family": family,
                "batch_size": batch.size,
                "step_ms_median": 1000 * statistics.median(laps),
                "steps": steps,
            }
        )
    return rows


def run_benchmark(
    root="artifacts",
    baseline=None,
    families=FAMILIES,
    epochs=3,
    repeats=3,
    official_batch=16,
    official_steps=3,
) -> dict:
    import os

    import torch

    torch.set_num_threads(1)
    root = Path(root).resolve()
    checkouts = [REPO] + ([Path(baseline).resolve()] if baseline else [])
    load_before = os.getloadavg()[1]
    result = {
        "threads": 1,
        "epochs": epochs,
        "repeats": repeats,
        "checkouts": [str(c) for c in checkouts],
        "throughput": throughput(checkouts, list(families), root, epochs, repeats),
        "parameters": parameters(list(families), root),
        "official_step": official_step(list(families), root, official_batch, official_steps),
    }
    # The machine's 5-minute load average before and after: on a shared machine the absolute
    # rates move with it; the ratios of the alternating fits much less.
    result["load_average"] = [load_before, os.getloadavg()[1]]
    return result


def training_table(result: dict) -> str:
    """Throughput side by side (this checkout, the baseline, the ratio), then parameters at
    both scales with the official step time."""
    from common.markdown import table

    this, *others = result["checkouts"]
    by = {(r["family"], r["checkout"]): r for r in result["throughput"]}
    families = list(dict.fromkeys(r["family"] for r in result["throughput"]))
    header = ["family", "batch", "samples/s (this commit)", "first epoch s"]
    if others:
        header += ["batch (baseline)", "samples/s (baseline)", "first epoch s (baseline)", "ratio"]
    rows = []
    for family in families:
        mine = by[(family, this)]
        row = [
            family,
            mine["batch_size"],
            f"{mine['samples_per_second_median']:.0f}",
            f"{mine['first_epoch_seconds_median']:.1f}",
        ]
        if others:
            old = by[(family, others[0])]
            ratio = mine["samples_per_second_median"] / old["samples_per_second_median"]
            row += [
                old["batch_size"],
                f"{old['samples_per_second_median']:.0f}",
                f"{old['first_epoch_seconds_median']:.1f}",
                f"{ratio:.2f}x",
            ]
        rows.append(row)
    steps = {r["family"]: r for r in result["official_step"]}
    scale_rows = [
        [
            r["family"],
            f"{r['demo_parameters']:,}",
            f"{r['official_parameters']:,}",
            f"{r['demo_batch_size']} / {r['official_batch_size']}",
            f"{r['demo_epochs']} / {r['official_epochs']}",
            f"{steps[r['family']]['step_ms_median']:.0f} ms (batch {steps[r['family']]['batch_size']})",
        ]
        for r in result["parameters"]
    ]
    scale_header = ["family", "parameters (demo)", "parameters (official)", "batch demo / official"]
    scale_header += ["epochs demo / official", "official step on CPU"]
    return "\n".join([table(header, rows), "", table(scale_header, scale_rows, align="lrrrrr")])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="artifacts", help="paths.root holding the demo world")
    parser.add_argument("--baseline", help="an older checkout to time side by side")
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--official-batch", type=int, default=16)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    result = run_benchmark(
        args.root,
        args.baseline,
        args.families.split(","),
        args.epochs,
        args.repeats,
        args.official_batch,
    )
    print(training_table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
