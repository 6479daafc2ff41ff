"""Validation metrics of one family's member by training length: the learning curve.

    python -m experiments.learning_curve model=pgp epochs=[4,8,16,32,64] [seed=0]
        [paths.root=artifacts] [force=true] [model.* / data.* overrides, e.g. data.synthetic.seed=1]
        [train='["trainer=demo","data.num_workers=0","trainer.limit_val_batches=1.0"]']

Model and data overrides go on to train.py as given; ``train`` lists the other train.py
overrides of every member (the default: the demo's trainer, no loader workers).

For each epoch count N it trains one member with ``model.epochs.<decoder>=N`` through
train.py, as the demo trains (``train``: trainer=demo, no loader workers), into
``<paths.root>/curves/<model>/<decoder>/seed=<s>/epochs=<N>/``; a complete member is
reused. Each member's own proposal file for ``split`` is scored against the split's targets
with the official metrics (minADE_5, MR_5, minFDE_1; the proposals use the family's eval
sample count, not the smaller validation one member.yaml's metrics use), and
``<paths.root>/results/learning_curve-<model>/`` gets results.json (rows, markdown) and
table.md, atomically.

Not an evaluate.py experiment (experiments/registry.py): those only read members' proposal
files, while this one trains members. It runs train.py as a subprocess, so the
experiments layer imports nothing of the command-line layer (tests/test_import_rules.py),
and a member trained here is exactly the one ``python train.py`` makes.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import MISSING, DictConfig, OmegaConf

from common.entry import program
from common.markdown import table
from common.settings import PathsConfig, check_settings, setting
from data.devkit import SPLITS

REPO = Path(__file__).resolve().parents[1]
METRICS = ("minADE_5", "MR_5", "minFDE_1")
# The curve's own settings: never passed on to train.py.
OWN_KEYS = ("epochs", "seed", "split", "train", "name", "force", "paths.root")


@dataclass
class CurveConfig:
    """configs/learning_curve.yaml."""

    epochs: list[int] = setting([4, 8, 16, 32, 64], ge=1, each=True)
    seed: int = setting(0, ge=0)
    split: str = setting("val", choices=SPLITS)
    train: list[str] = field(default_factory=list)  # train.py overrides of every member
    name: str | None = None  # result folder; null: learning_curve-<model>[-<decoder>]
    force: bool = False  # retrain every member (train.py force=true), else reuse complete ones
    model: Any = MISSING
    data: Any = MISSING
    paths: PathsConfig = field(default_factory=PathsConfig)


ConfigStore.instance().store(name="learning_curve_schema", node=CurveConfig)


def check_curve(cfg: DictConfig) -> list[int]:
    """The epoch counts, ascending, once each; a bad setting is one line before any work."""
    from common.errors import ExperimentError

    check_settings(cfg, CurveConfig)
    if not cfg.epochs:
        raise ExperimentError("epochs=[] trains nothing: give epoch counts, e.g. epochs=[4,8,16]")
    decoder = cfg.model.get("decoder") or "xy"
    if not isinstance(cfg.model.get("epochs"), DictConfig) or decoder not in cfg.model.epochs:
        raise ExperimentError(
            f"model={cfg.model.name} has no model.epochs.{decoder}: a learning curve needs a "
            "trained family (lapred, pgp, laformer)"
        )
    return sorted(set(int(n) for n in cfg.epochs))


def member_dir(cfg: DictConfig, epochs: int) -> Path:
    decoder = cfg.model.get("decoder") or "xy"
    curves = Path(cfg.paths.root) / "curves" / cfg.model.name / decoder
    return curves / f"seed={cfg.seed}" / f"epochs={epochs}"


def passed_on() -> list[str]:
    """The command line's overrides train.py reads too (model.*, data.*, model=...)."""
    own = {*OWN_KEYS, "model"}
    overrides = HydraConfig.get().overrides.task
    return [o for o in overrides if o.split("=", 1)[0].lstrip("+~") not in own]


def quoted(path) -> str:
    """A path as a Hydra override value: quoted, since member folders hold '=' (seed=0)."""
    return "'" + str(path).replace("\\", "\\\\").replace("'", "\\'") + "'"


def train_overrides(cfg: DictConfig, epochs: int, extra: list[str]) -> list[str]:
    decoder = cfg.model.get("decoder") or "xy"
    return [
        f"model={cfg.model.name}",
        f"seed={cfg.seed}",
        f"paths.root={quoted(cfg.paths.root)}",
        *cfg.train,
        *extra,
        f"model.epochs.{decoder}={epochs}",
        f"member_dir={quoted(member_dir(cfg, epochs))}",
        f"predict_splits=[{cfg.split}]",
        f"force={str(bool(cfg.force)).lower()}",
    ]


def train(cfg: DictConfig, epochs: int, extra: list[str]) -> Path:
    """The member of ``epochs`` epochs, trained by train.py (or reused when complete)."""
    from common.errors import ExperimentError

    command = [sys.executable, str(REPO / "train.py"), *train_overrides(cfg, epochs, extra)]
    done = subprocess.run(command)  # in this cwd: relative paths mean what they mean here
    if done.returncode != 0:
        raise ExperimentError(
            f"train.py failed for epochs={epochs} (exit {done.returncode}; its message is "
            f"above): python {' '.join(command[1:])}"
        )
    return member_dir(cfg, epochs)


def score(member: Path, split: str) -> dict[str, Any]:
    """The official metrics of the member's own proposals for ``split``, with its fit time."""
    import numpy as np
    import torch

    from data.targets import read_targets
    from ensemble.proposals import load_proposals
    from metrics import min_ade, min_fde, miss_rate

    record = yaml.safe_load((member / "member.yaml").read_text())
    cache_root = Path(record["config"]["data"]["cache_root"])
    targets = read_targets(cache_root / record["data_hash"] / split / "targets.npz")
    proposals = load_proposals(member / "proposals" / f"{split}.npz", targets.tokens)
    pred = torch.from_numpy(proposals.traj[:, 0]).double()  # one pass: deterministic
    prob = torch.from_numpy(proposals.prob[:, 0]).double()
    gt = torch.from_numpy(targets.gt).double()
    return {
        "epochs": int(record["config"]["model"]["max_epochs"]),
        "minADE_5": float(min_ade(pred, prob, gt, 5).mean()),
        "MR_5": float(miss_rate(pred, prob, gt, 5).mean()),
        "minFDE_1": float(min_fde(pred, prob, gt, 1).mean()),
        "fit_seconds": float(record["fit_seconds"]),
        "train_samples_per_second": record.get("train_samples_per_second"),
        "agents": len(targets.tokens),
        "proposals": int(np.shape(proposals.traj)[2]),
        "member": str(member),
        "checkpoint_sha256": record["checkpoint_sha256"],
    }


def markdown(results: dict) -> str:
    rows = [
        [r["epochs"], *(f"{r[m]:.3f}" for m in METRICS), f"{r['fit_seconds']:.0f}"]
        for r in results["rows"]
    ]
    head = (
        f"{results['model']} ({results['decoder']} decoder), seed {results['seed']}: one member "
        f"per training length, trained as the demo trains; its own proposals on "
        f"{results['split']} ({results['rows'][0]['agents']} targets), official metrics."
    )
    header = ["epochs", *METRICS, "fit s"]
    return f"{head}\n\n{table(header, rows, align='rrrrr')}\n"


def write(cfg: DictConfig, rows: list[dict]) -> Path:
    from experiments.results import write_folder

    decoder = cfg.model.get("decoder") or "xy"
    name = cfg.name or f"learning_curve-{cfg.model.name}" + (
        "" if decoder == "xy" else f"-{decoder}"
    )
    results = {
        "name": name,
        "model": cfg.model.name,
        "decoder": decoder,
        "seed": int(cfg.seed),
        "split": cfg.split,
        "rows": rows,
        "members": [r["member"] for r in rows],
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    results["markdown"] = markdown(results)

    def fill(folder: Path) -> None:
        (folder / "table.md").write_text(results["markdown"])
        (folder / "results.json").write_text(json.dumps(results, indent=2))

    return write_folder(Path(cfg.paths.root) / "results", name, fill)


def run(cfg: DictConfig) -> Path:
    counts = check_curve(cfg)
    extra = passed_on()
    rows = []
    for i, epochs in enumerate(counts, 1):
        print(f"learning_curve: {cfg.model.name} epochs={epochs} ({i}/{len(counts)})", flush=True)
        start = time.perf_counter()
        row = score(train(cfg, epochs, extra), cfg.split)
        rows.append(row)
        shown = ", ".join(f"{m} {row[m]:.3f}" for m in METRICS)
        print(
            f"learning_curve: epochs={epochs}: {shown}, fit {row['fit_seconds']:.0f} s "
            f"({time.perf_counter() - start:.0f} s in all, with its proposals)",
            flush=True,
        )
    out = write(cfg, rows)
    print(markdown(json.loads((out / "results.json").read_text())))
    print(f"written to {out}/")
    return out


main = program("experiments.learning_curve", config_name="learning_curve")(run)

if __name__ == "__main__":
    main()
